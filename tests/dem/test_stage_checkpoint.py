"""Mid-stage checkpoints of the campaign stages (granular_jax.dem.stages): a resumable stage
interrupted after a checkpoint and rerun ends bit for bit as the uninterrupted stage, with the
stage's own carry restored, and its part file is gone once the stage's file is written; a
finished stage reloads from its npz (no pickle) bit for bit."""

import os
import zipfile

import numpy as np
import pytest

from granular_jax.dem.files import load_sim
from granular_jax.dem.driver import restart
from granular_jax.dem.ramps import ramp
from granular_jax.dem.series import series_si
from granular_jax.protocol import Protocol
from granular_jax.dem.stages import Stages, read_stage, resumable

DURATION_S = 0.1  # about 6 chunks of 4000 steps (0.018 s) at stiffness / 1000


class Interrupted(Exception):
    pass


def tree(packing, series, stop_after=None):
    """base: the packing; ramp: a 10 deg/s stop ramp from 24 deg for DURATION_S, resumable; the
    series of every ramp that ends is appended to ``series``; it counts its chunks in its carry."""
    def base(_, cb):
        return load_sim(packing, protocol=Protocol.constant(24.0))[0], {}

    @resumable
    def stop_ramp(sim, cb, resumed, carry):
        if not resumed:
            sim = restart(sim, Protocol.stop(10.0, 7e-4, 24.0))
        seen = [0]

        def on_chunk(s, ser):
            carry["chunks"] = carry.get("chunks", 0) + 1
            cb(s, ser)  # the stage's bookkeeping first: the checkpoint is written there
            seen[0] += 1
            if stop_after is not None and seen[0] == stop_after:
                raise Interrupted

        sim, r = ramp(sim, max_duration_s=DURATION_S - sim.time_s, on_chunk=on_chunk)
        series.append(series_si(sim))  # from the stage's start: a ramp's detection reads it whole
        return sim, dict(detected=[bool(x) for x in np.atleast_1d(r["detected"])], chunks=carry["chunks"])

    return {"base": (None, base), "ramp": ("base", stop_ramp)}


def test_interrupted_stage_resumes_bit_for_bit(small_packing, tmp_path):
    packing = small_packing[0]
    kv = lambda *a: None  # noqa: E731
    series = []
    ref, ref_info = Stages(str(tmp_path / "ref"), "t", tree(packing, series), kv, quiet=True)["ramp"]

    d = str(tmp_path / "cut")
    with pytest.raises(Interrupted):
        Stages(d, "t", tree(packing, series, stop_after=3), kv, quiet=True, checkpoint_s=0.0)["ramp"]
    part = os.path.join(d, "t_ramp.part.npz")
    assert os.path.isfile(part) and not os.path.isfile(os.path.join(d, "t_ramp.npz"))
    lines = []
    sim, info = Stages(d, "t", tree(packing, series), lambda k, v: lines.append(k), quiet=True,
                       checkpoint_s=0.0)["ramp"]
    assert "stage_t_ramp_resumed" in lines
    assert not os.path.isfile(part) and os.path.isfile(os.path.join(d, "t_ramp.npz"))
    assert sim.time_s == ref.time_s and sim.time_s >= DURATION_S
    for a, b in ((sim.state.pos, ref.state.pos), (sim.state.vel, ref.state.vel), (sim.state.omega, ref.state.omega),
                 (sim.state.contacts.shear, ref.state.contacts.shear), (sim.state.contacts.bshear,
                                                                         ref.state.contacts.bshear)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert len(series) == 2 and len(series[0]["t_s"]) > 3 * 20
    for key in ("t_s", "u_top_m_s", "theta_deg"):
        np.testing.assert_array_equal(series[1][key], series[0][key])
    assert info["cpu_s"] > 0
    assert info["chunks"] == ref_info["chunks"] == len(series[0]["t_s"]) // sim.blocks_per_chunk

    # the finished stage as a later run loads it: the same state, its info, no pickle in the file
    path = os.path.join(d, "t_ramp.npz")
    with zipfile.ZipFile(path) as z:
        assert all(n.endswith(".npy") for n in z.namelist())
    again, again_info = read_stage(path)
    for a, b in ((again.state.pos, sim.state.pos), (again.state.force, sim.state.force),
                 (again.state.contacts.shear, sim.state.contacts.shear), (again.chute.radius, sim.chute.radius)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert again.time_s == sim.time_s and again_info == info
