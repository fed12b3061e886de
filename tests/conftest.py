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
