"""What every ``granular-jax`` command shares: one-line errors, number parsing, output
directories, float64, the material flags and the exit statuses.

Exit statuses: 0 success; :data:`EXIT_USAGE` (2) bad input or a missing optional
dependency (one line naming the parameter or the package, nothing written);
:data:`EXIT_BLOWUP` (3) a DEM run blew up (the last good checkpoint is kept and named);
130 interrupted.
"""

from __future__ import annotations

import argparse
import os

import jax

from .._checks import check_range, parse_numbers
from ..params import Material, Rheology, range_text

EXIT_USAGE = 2
EXIT_BLOWUP = 3
N_CELLS_RANGE = (3, 4097)  # grid cells of continuum solves (open interval)


class Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line (no usage dump) and exit 2."""

    def error(self, message):
        raise ValueError(f"{self.prog}: {message}")


def numbers(name: str):
    """argparse ``type=``: ``10,20,30`` or an inclusive range ``10:150:10`` -> list of floats."""

    def parse(text):
        try:
            return parse_numbers(name, text)
        except ValueError as e:
            raise argparse.ArgumentTypeError(str(e)) from None

    parse.__name__ = name
    return parse


CACHE_ENV = "GRANULAR_JAX_CACHE"  # the compilation cache's directory; "off": none


def compile_cache() -> str | None:
    """JAX's persistent compilation cache for a command run as a program: compiled programs are
    kept in ``$GRANULAR_JAX_CACHE`` (default ``~/.cache/granular_jax/jax``; ``off``: none; a
    ``JAX_COMPILATION_CACHE_DIR`` of the user's wins), so that a rerun with the same shapes
    skips XLA's compilation (``dem run`` at N = 400: 21 s of start-up -> 8 s, 6 s of them
    imports; about 2 MB per run's shapes; JAX evicts nothing without the optional ``filelock``
    package: delete the directory to reclaim it). Call before any JAX array exists. Returns
    the directory or None."""
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return os.environ["JAX_COMPILATION_CACHE_DIR"]
    path = os.environ.get(CACHE_ENV)
    if path is None:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        path = os.path.join(base, "granular_jax", "jax")
    if path.strip().lower() in ("", "off", "0", "none"):
        return None
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)  # the DEM's many small programs too
    return path


def dem_threads(argv) -> str | None:
    """For a ``dem`` command run as a program on a CPU, where the user set no ``XLA_FLAGS``: XLA
    on one thread (``--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1``). XLA's
    intra-op threads slow the DEM's small per-step operations down (a 395-grain chunk: 234-310 us
    a step with the default threads on 2 cores, 171-178 us with one thread, measured). One device:
    an ensemble spread over two host devices ran slower than on one (2.18e6 against 3.01e6
    particle-steps/s for 4 x 395 grains, measured; not understood). Call before any JAX array
    exists. Returns the flags set, or None."""
    if not argv or argv[0] != "dem" or "XLA_FLAGS" in os.environ:
        return None
    flags = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
    os.environ["XLA_FLAGS"] = flags
    return flags


def enable_x64(enabled: bool = True) -> None:
    """float64 for the computation (the library itself never flips this)."""
    if enabled:
        jax.config.update("jax_enable_x64", True)


def _existing_ancestor(path: str) -> str:
    """The nearest ancestor of ``path`` (absolute) that exists (a directory or not)."""
    p = os.path.abspath(path)
    while not os.path.lexists(p):
        up = os.path.dirname(p)
        if up == p:
            break
        p = up
    return p


def _try_create_in(directory: str, name: str, what: str) -> None:
    """Create and remove a probe file in ``directory``: raise naming ``name`` if that fails
    (os.access is not enough: root passes it on a read-only mount, sysfs says W_OK and refuses)."""
    import tempfile

    try:
        fd, probe = tempfile.mkstemp(prefix=".granular_jax_write_test_", dir=directory)
    except OSError as e:
        raise ValueError(f"{name}: cannot write in {what} {directory!r} ({e.strerror or e})") from None
    os.close(fd)
    os.remove(probe)


def _check_parent(path: str, name: str) -> str:
    """The parent directory of ``path``, checked: it exists, is a directory, and a file can be
    created in it (tried, then removed)."""
    parent = os.path.dirname(os.path.abspath(path)) or "."
    if not os.path.isdir(parent):
        found = _existing_ancestor(parent)
        if os.path.lexists(found) and not os.path.isdir(found):
            raise ValueError(f"{name}: {found!r} is a file, not a directory (in the path {path!r})")
        raise ValueError(f"{name}: parent directory {parent!r} does not exist")
    _try_create_in(parent, name, "the directory")
    return parent


def check_out(path: str, name: str = "out") -> None:
    """Raise unless ``path`` can become an output directory: it is an existing directory in
    which a file can be created, or its parent is one in which it can be made (both tried and
    undone: nothing is left behind). Call before any work; :func:`prepare_out` makes it after."""
    if not path:
        raise ValueError(f"{name} must be a path")
    if os.path.lexists(path) and not os.path.isdir(path):
        raise ValueError(f"{name}: {path!r} is a file, not a directory")
    if os.path.isdir(path):
        _try_create_in(path, name, "the output directory")
        return
    parent = _check_parent(path, name)
    try:
        os.mkdir(path)
    except OSError as e:
        raise ValueError(f"{name}: cannot create the directory {path!r} in {parent!r} ({e.strerror or e})") from None
    try:
        _try_create_in(path, name, "the output directory")
    finally:
        os.rmdir(path)


def check_out_file(path: str, name: str = "out") -> None:
    """Raise unless the file ``path`` can be written (atomically: a temporary file beside it,
    renamed): its parent directory exists and takes a new file (tried, then removed), and
    ``path`` is not a directory. Nothing is created."""
    if not path:
        raise ValueError(f"{name} must be a path")
    if os.path.isdir(path):
        raise ValueError(f"{name}: {path!r} is a directory, not a file")
    _check_parent(path, name)


def prepare_out(path: str, name: str = "out") -> str:
    """:func:`check_out`, then create the directory; returns ``path``."""
    check_out(path, name)
    os.makedirs(path, exist_ok=True)
    return path


def check_work(what: str, count: float, limit: float, detail: str, memory_bytes: float | None = None,
               hint: str = "split it into several commands") -> None:
    """Raise (one line, with the estimate) when a command's work ``count`` exceeds ``limit`` or its
    estimated memory exceeds half of this machine's: ``what``: e.g. "sweep"; ``detail``: how
    ``count`` comes from the flags."""
    mem = "" if memory_bytes is None else f", about {memory_bytes / 2**30:.3g} GiB of memory"
    if count > limit:
        raise ValueError(f"{what}: {detail} = {count:.3g}{mem}: more than {limit:.3g}; {hint}")
    avail = _memory_bytes()
    if memory_bytes is not None and avail and memory_bytes > 0.5 * avail:
        raise ValueError(f"{what}: {detail} = {count:.3g}, about {memory_bytes / 2**30:.3g} GiB of memory, more "
                         f"than half of this machine's {avail / 2**30:.3g} GiB; {hint}")


def _memory_bytes() -> float | None:
    try:
        return float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return None


def check_n_cells(n_cells: int) -> int:
    check_range("n_cells", n_cells, *N_CELLS_RANGE)
    return int(n_cells)


def add_material(p, *, rheology: bool = True, grain: bool = True, table_defaults: bool = False) -> None:
    """The material flags with the paper's values (Table II) as defaults: ``--mu-s --beta``
    (``rheology``), ``--phi --d`` (``grain``) and ``--rho``.

    ``table_defaults``: ``--phi`` and ``--d`` only fill in where an input table gives no value
    (their default is None, read as the paper's value by :func:`material`)."""
    m, r = Material(), Rheology()
    if rheology:
        p.add_argument("--mu-s", type=float, default=r.mu_s,
                       help=f"static friction coefficient (default {r.mu_s}; range {range_text('mu_s')})")
        p.add_argument("--beta", type=float, default=r.beta,
                       help=f"mu(I) slope beta (default {r.beta}; range {range_text('beta')})")
    if grain:
        where = " where a table gives none" if table_defaults else ""
        p.add_argument("--phi", type=float, default=None if table_defaults else m.phi,
                       help=f"solid fraction{where} (default {m.phi}; range {range_text('phi')})")
        p.add_argument("--d", type=float, default=None if table_defaults else m.d,
                       help=f"grain diameter [m]{where} (default {m.d}; range {range_text('d')})")
    p.add_argument("--rho", type=float, default=m.rho,
                   help=f"grain density [kg/m^3] (default {m.rho}; range {range_text('rho')})")


def material(args) -> tuple[Rheology | None, Material]:
    """(Rheology, Material) from :func:`add_material`'s flags, validated. The Rheology is
    None where the command has no ``--mu-s/--beta``; absent or None ``--phi/--d`` take the
    paper's values."""
    m = Material()
    rheology = Rheology(mu_s=args.mu_s, beta=args.beta).validate() if hasattr(args, "mu_s") else None
    d, phi = getattr(args, "d", None), getattr(args, "phi", None)
    mat = Material(rho=args.rho, d=m.d if d is None else d, phi=m.phi if phi is None else phi).validate()
    return rheology, mat
