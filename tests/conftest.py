"""Test configuration: float64 everywhere, strict dtype promotion (as diffrax's own test suite:
no silent int/float or weak-type mixing), and a compilation cache for the commands the tests
start as programs ($GRANULAR_JAX_CACHE) that is new for each run (cold, as on CI's fresh
machine, shared by the xdist workers, under pytest's own temporary directory): with the
commands' default, a warm ~/.cache/granular_jax, a local run was faster than CI's."""

import os

import jax
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")

# jax_md builds its predefined rigid-body shapes at import time with int64 / float32 mixing
# (jax_md/rigid_body.py: ``shape.points / shape.point_count``), which strict promotion
# rejects: import it once under standard promotion; our own code stays strict.
with jax.numpy_dtype_promotion("standard"):
    import jax_md  # noqa: F401


@pytest.fixture(scope="session", autouse=True)
def _command_cache(tmp_path_factory):
    base = tmp_path_factory.getbasetemp()  # per worker; their parent is the run's (pytest prunes old runs)
    os.environ["GRANULAR_JAX_CACHE"] = str((base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "jax")


def pytest_collection_modifyitems(config, items):
    # Under xdist (--dist loadgroup, pyproject's addopts: a worker only groups when the option
    # is on its command line, so not set from a hook here) the modules that use the session's small
    # DEM packing run on one worker, which prepares it (and their module fixtures, and compiles
    # their programs) once, not once per worker.
    shared = {item.path for item in items if "small_packing" in getattr(item, "fixturenames", ())}
    for item in items:
        if item.path in shared:
            item.add_marker(pytest.mark.xdist_group("small_packing"))


class CliRun:
    """One in-process command and the checks of its refusal (the bad-input tests)."""

    def __init__(self, capsys):
        self.capsys = capsys

    def __call__(self, argv):
        """(status, stderr lines) of ``granular-jax ARGV``."""
        from granular_jax.cli import main  # noqa: PLC0415

        code = main([str(a) for a in argv])
        err = [line for line in self.capsys.readouterr().err.splitlines() if line.strip()]
        return code, err

    @staticmethod
    def assert_clean(code, err, names, out=None, every=False):
        """Exit 2, one stderr line without a traceback naming one of ``names`` (``every``: all
        of them; case-insensitive), nothing written under ``out``."""
        assert code == 2, (code, err)
        assert len(err) == 1, err
        assert "Traceback" not in err[0] and "codec" not in err[0], err
        names = (names,) if isinstance(names, str) else tuple(names)
        found = [n.lower() in err[0].lower() for n in names]
        assert all(found) if every else any(found), (names, err[0])
        if out is not None:
            out = str(out)
            assert not os.path.exists(out) or (os.path.isdir(out) and not os.listdir(out)), out


@pytest.fixture
def cli(capsys):
    """:class:`CliRun` on pytest's captured stderr."""
    return CliRun(capsys)
