"""A small prepared packing shared by the DEM tests (h = 8 d, L_x = 8 d, stiffness / 1000).

The DEM tests run under the strict dtype promotion of tests/conftest.py like the rest:
granular_jax.dem casts explicitly and calls jax-md (which mixes its float32 box with the
positions' dtype) under standard promotion itself (``neighbors._jax_md``).
"""

import pytest

from granular_jax.dem.system import Law, Units
from granular_jax.params import Contact, Material

STIFFNESS = 1000.0


@pytest.fixture(scope="session")
def small_packing(tmp_path_factory):
    from granular_jax.dem.files import packing_meta, save_state
    from granular_jax.dem.prepare import prepare
    mat, con = Material(), Contact()
    law = Law.from_si(con, mat, 0.1, STIFFNESS)
    sim, info = prepare(8, 8, 0, law, Units.of(mat), pour_s=0.3, flow_s=0.2, settle_s=0.4, log=lambda m: None)
    path = str(tmp_path_factory.mktemp("pk") / "pk.npz")
    save_state(path, sim, packing_meta(info, mat, con, STIFFNESS, 0.1))
    return path, info


@pytest.fixture(scope="session")
def packing_pair(small_packing, tmp_path_factory):
    """Two packings of one thickness and period (seeds 0 and 1): an ensemble's members."""
    from granular_jax.dem.files import packing_meta, save_state
    from granular_jax.dem.prepare import prepare
    mat, con = Material(), Contact()
    law = Law.from_si(con, mat, 0.1, STIFFNESS)
    sim, info = prepare(8, 8, 1, law, Units.of(mat), pour_s=0.3, flow_s=0.2, settle_s=0.4, log=lambda m: None)
    path = str(tmp_path_factory.mktemp("pk1") / "pk1.npz")
    save_state(path, sim, packing_meta(info, mat, con, STIFFNESS, 0.1))
    return small_packing[0], path
