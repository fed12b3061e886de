"""Test configuration: float64 everywhere, strict dtype promotion (as diffrax's own test suite:
no silent int/float or weak-type mixing), slow cases opt-in with --runslow."""

import jax
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")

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
