"""``granular-jax``: the command line.

Subcommands: ``sweep`` (paper Figs. 3 and 4), ``history`` (Fig. 2), ``quasi-static``
(eqs 7 and 9 as a table), ``compare`` (DEM angles against the continuum), ``calibrate``,
``debias`` and ``dem ...`` (the particle model). Lists are ``10,20,30``, ranges
``10:150:10`` (inclusive); material flags are SI. Bad input prints one line naming the
parameter and exits with status 2, before anything is written (see :mod:`.common`).
"""

from __future__ import annotations

import sys

from .. import __version__
from . import calibrate, continuum, debias, dem, erosion
from .common import EXIT_BLOWUP, EXIT_USAGE, Parser, compile_cache


def build_parser() -> Parser:
    parser = Parser(prog="granular-jax", description=__doc__.split("\n\n")[0])
    parser.add_argument("--version", action="version", version=f"granular-jax {__version__}")
    sub = parser.add_subparsers(dest="command", parser_class=Parser)
    sub.required = True
    for group in (continuum, erosion, calibrate, debias, dem):
        group.register(sub)
    return parser


def main(argv=None) -> int:
    """Run one command; every user error is one line on stderr and exit status 2 (a DEM
    blow-up: exit status 3). Run as a program (``argv`` None: the console script, ``python -m
    granular_jax.cli``) it keeps compiled programs in a persistent cache
    (:func:`.common.compile_cache`)."""
    if argv is None:
        compile_cache()
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args = build_parser().parse_args(argv)
        return int(args.func(args))
    except ValueError as e:
        return _fail(e, EXIT_USAGE)
    except ModuleNotFoundError as e:
        if (e.name or "").split(".")[0] == __name__.split(".")[0]:
            raise  # a module of this package: a bug, not a missing dependency
        name = (e.name or str(e)).split(".")[0]
        print(f"granular-jax: error: the optional dependency {name!r} is not installed (pip install {name})",
              file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("granular-jax: interrupted", file=sys.stderr)
        return 130
    except RuntimeError as e:
        runs = sys.modules.get(__name__.split(".")[0] + ".dem.errors")  # loaded by any command that ran the DEM
        if runs is not None and isinstance(e, runs.BlowUpError):
            return _fail(e, EXIT_BLOWUP)
        raise


def _fail(error: Exception, status: int) -> int:
    text = (str(error).splitlines() or [type(error).__name__])[0]
    prefix = "granular-jax: "  # the root parser's own errors name it already
    print(f"{prefix}error: {text[len(prefix):] if text.startswith(prefix) else text}", file=sys.stderr)
    return status
