"""A small prepared packing shared by the DEM tests (h = 8 d, L_x = 8 d, stiffness / 1000)."""

import pytest

from granular_jax.params import Contact, Material
from granular_jax.dem.system import Law, Units

STIFFNESS = 1000.0


@pytest.fixture(scope="session")
def small_packing(tmp_path_factory):
    from granular_jax.dem.io import save_state
    from granular_jax.dem.prepare import prepare
    import dataclasses
    mat, con = Material(), Contact()
    law = Law.from_si(con, mat, 0.1, STIFFNESS)
    sim, info = prepare(8, 8, 0, law, Units.of(mat), pour_s=0.3, flow_s=0.2, settle_s=0.4, log=lambda m: None)
    path = str(tmp_path_factory.mktemp("pk") / "pk.npz")
    meta = dict(info, material={f.name: float(getattr(mat, f.name)) for f in dataclasses.fields(mat)},
                contact={f.name: float(getattr(con, f.name)) for f in dataclasses.fields(con)},
                stiffness_scale=STIFFNESS, dt_over_tcol=0.1, phi_ref=0.52)
    save_state(path, sim, meta)
    return path, info
