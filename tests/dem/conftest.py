"""A small prepared packing shared by the DEM tests (h = 8 d, L_x = 8 d, stiffness / 1000).

The DEM tests run under standard dtype promotion for now (tests/conftest.py makes the rest
strict): jax-md's neighbour lists cast the box to float32 (jax_md/partition.py,
``box = f32(box)``) and granular_jax.dem mixes int32/int64 and int/float in a few places.
Drop ``_standard_promotion`` (and the ``with`` in ``small_packing``) once granular_jax.dem
calls jax-md under ``jax.numpy_dtype_promotion("standard")`` and casts those explicitly.
"""

import jax
import pytest

from granular_jax.params import Contact, Material
from granular_jax.dem.system import Law, Units

STIFFNESS = 1000.0


@pytest.fixture(autouse=True)
def _standard_promotion():
    with jax.numpy_dtype_promotion("standard"):
        yield


@pytest.fixture(scope="session")
def small_packing(tmp_path_factory):
    from granular_jax.dem.io import save_state
    from granular_jax.dem.prepare import prepare
    import dataclasses
    mat, con = Material(), Contact()
    law = Law.from_si(con, mat, 0.1, STIFFNESS)
    with jax.numpy_dtype_promotion("standard"):
        sim, info = prepare(8, 8, 0, law, Units.of(mat), pour_s=0.3, flow_s=0.2, settle_s=0.4, log=lambda m: None)
    path = str(tmp_path_factory.mktemp("pk") / "pk.npz")
    meta = dict(info, material={f.name: float(getattr(mat, f.name)) for f in dataclasses.fields(mat)},
                contact={f.name: float(getattr(con, f.name)) for f in dataclasses.fields(con)},
                stiffness_scale=STIFFNESS, dt_over_tcol=0.1, phi_ref=0.52)
    save_state(path, sim, meta)
    return path, info
