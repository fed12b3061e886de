"""``granular-jax``: the command line.

Subcommands: ``sweep`` (paper Figs. 3 and 4), ``history`` (Fig. 2), ``quasi-static``
(eqs 7 and 9 as a table), ``compare`` (DEM angles against the continuum), ``calibrate``,
``debias`` and ``dem ...`` (the particle model). Lists are ``10,20,30``, ranges
``10:150:10`` (inclusive); material flags are SI. Bad input prints one line naming the
parameter and exits with status 2, before anything is written (see :mod:`.common`).
"""

from __future__ import annotations

import os
import sys

from .. import __version__
from . import calibrate, continuum, debias, dem, erosion, erosion_fit
from .common import EXIT_BLOWUP, EXIT_USAGE, Parser, compile_cache, dem_threads


def build_parser() -> Parser:
    parser = Parser(prog="granular-jax", description=__doc__.split("\n\n")[0])
    parser.add_argument("--version", action="version", version=f"granular-jax {__version__}")
    sub = parser.add_subparsers(dest="command", parser_class=Parser)
    sub.required = True
    for group in (continuum, erosion, erosion_fit, calibrate, debias, dem):
        group.register(sub)
    return parser


def main(argv=None) -> int:
    """Run one command; every user error is one line on stderr and exit status 2 (a DEM
    blow-up: exit status 3). Run as a program (``argv`` None: the console script, ``python -m
    granular_jax.cli``) it keeps compiled programs in a persistent cache
    (:func:`.common.compile_cache`)."""
    if argv is None:
        compile_cache()
        dem_threads(sys.argv[1:])
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args = build_parser().parse_args(argv)
        return int(args.func(args))
    except ValueError as e:
        return _fail(e, EXIT_USAGE)
    except ModuleNotFoundError as e:
        if (e.name or "").split(".")[0] == __name__.split(".")[0]:
            raise  # a module of this package: a bug, not a missing dependency
        print(f"granular-jax: error: {missing_dependency_hint(e)}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("granular-jax: interrupted", file=sys.stderr)
        return 130
    except MemoryError as e:  # numpy's _ArrayMemoryError too: an input the checks let through
        detail = (str(e).splitlines() or [""])[0]
        return _fail(ValueError(f"out of memory{': ' + detail if detail else ''}; the input is too large for this "
                                "machine (a smaller grid, fewer cells or grains)"), EXIT_USAGE)
    except RuntimeError as e:
        runs = sys.modules.get(__name__.split(".")[0] + ".dem.errors")  # loaded by any command that ran the DEM
        if runs is not None and isinstance(e, runs.BlowUpError):
            return _fail(e, EXIT_BLOWUP)
        if os.environ.get(TRACEBACK_ENV):
            raise
        # a solver that gave up on a valid-looking input (diffrax, optimistix, equinox's run-time checks)
        text = " ".join(line.strip() for line in str(e).splitlines() if line.strip()
                        and not line.startswith(("Traceback", "  File", "---")))
        return _fail(RuntimeError(f"{_solver_line(text or type(e).__name__)} (set {TRACEBACK_ENV}=1 for the "
                                  "traceback)"), EXIT_USAGE)


TRACEBACK_ENV = "GRANULAR_JAX_TRACEBACK"  # set: a solver's RuntimeError is raised with its traceback
EXTRAS = {"lammps": "lammps", "mpich": "lammps", "mpi4py": "lammps"}  # optional package -> extra that brings it


def missing_dependency_hint(error: ModuleNotFoundError) -> str:
    """The one line for a missing optional dependency: the error's own message where the package
    wrote one (it says how to install, e.g. dem/lammps' "pip install 'granular-jax[lammps]'"),
    else the package and the extra that brings it (``pip install 'granular-jax[EXTRA]'``)."""
    name = (error.name or str(error)).split(".")[0]
    own = (str(error).splitlines() or [""])[0]
    if own and not own.startswith("No module named"):
        return own
    extra = EXTRAS.get(name)
    how = f"pip install 'granular-jax[{extra}]'" if extra else f"pip install {name}"
    return f"the optional dependency {name!r} is not installed ({how})"


def _solver_line(text: str) -> str:
    """The useful part of a solver's run-time error: equinox's checks put our one-line message
    after the callback's traceback ("...: beta must be > 0 (a traced value ...)")."""
    for marker in ("_EquinoxRuntimeError: ", "EquinoxRuntimeError: "):
        if marker in text:
            text = text.split(marker, 1)[1]
            break
    text = text.split(" -------", 1)[0].split(" An error occurred during the runtime", 1)[0]
    return text[:300]


def _fail(error: Exception, status: int) -> int:
    text = (str(error).splitlines() or [type(error).__name__])[0]
    prefix = "granular-jax: "  # the root parser's own errors name it already
    print(f"{prefix}error: {text[len(prefix):] if text.startswith(prefix) else text}", file=sys.stderr)
    return status
