"""Test configuration: float64 everywhere, strict dtype promotion (as diffrax's own test suite:
no silent int/float or weak-type mixing), slow cases opt-in with --runslow, and one JAX
compilation cache for the run.

The cache: a directory new for each run (cold, as on a fresh machine), shared by the xdist
workers and by the commands the tests start as programs ($GRANULAR_JAX_CACHE), so that a
program several tests compile with the same shapes is compiled once per run. Without it a run
on a machine with a warm ~/.cache/granular_jax (the commands' default) was faster than on CI."""

import os
import tempfile

import jax
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")

_RUN = os.environ.get("PYTEST_XDIST_TESTRUNUID") or f"solo{os.getpid()}"
_CACHE = os.path.join(tempfile.gettempdir(), f"granular_jax_tests_{_RUN}")
os.environ["GRANULAR_JAX_CACHE"] = _CACHE
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

# jax_md builds its predefined rigid-body shapes at import time with int64 / float32 mixing
# (jax_md/rigid_body.py: ``shape.points / shape.point_count``), which strict promotion
# rejects: import it once under standard promotion; our own code stays strict.
with jax.numpy_dtype_promotion("standard"):
    import jax_md  # noqa: F401


def pytest_addoption(parser):
    parser.addoption("--runslow", action="store_true", default=False, help="run tests marked slow")


def pytest_collection_modifyitems(config, items):
    if config.getoption("--runslow"):
        return
    skip = pytest.mark.skip(reason="slow: run with --runslow (the same case runs in benchmarks/)")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)
