"""Test configuration: float64 everywhere, slow cases opt-in with --runslow."""

import jax
import pytest

jax.config.update("jax_enable_x64", True)


def pytest_addoption(parser):
    parser.addoption("--runslow", action="store_true", default=False, help="run tests marked slow")


def pytest_collection_modifyitems(config, items):
    if config.getoption("--runslow"):
        return
    skip = pytest.mark.skip(reason="slow: run with --runslow (the same case runs in benchmarks/)")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)
