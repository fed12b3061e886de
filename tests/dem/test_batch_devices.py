"""A batch spread over two host devices by member (``sim.new_sim``) runs the trajectories it
runs on one device, to round-off: where each device holds what the one device held, the
partitioned program rounds differently from the one-device program (measured with jax 0.10.2:
1e-11 d in positions after the 600 steps of this test; a batch of 2 on two devices, one member
each, likewise differs in rounding only: 1e-16 grew to 1e-6 over 2000 steps). A member placed
on the wrong device or mixed with another would differ by the 1e-3 that separates the 24 and 26
deg members. A minute: two compilations of a small batch, one in a two-device process (this file run as a script);
``benchmarks/bench_dem.py --devices 2`` makes the same check (``devices_check``)."""

import os
import pathlib
import subprocess
import sys

import jax
import numpy as np

from granular_jax.dem.batch import batch_sims
from granular_jax.dem.driver import advance
from granular_jax.dem.files import load_sim
from granular_jax.protocol import Protocol


def run(packing: str, angles) -> dict:
    """A batch of the packing at each of ``angles`` [deg] advanced three chunks of two blocks
    (of a fixed length: one compilation): positions, velocities, step counters and the number
    of devices holding the batch."""
    sim = load_sim(packing)[0]
    b = batch_sims([sim] * len(angles), [Protocol.constant(float(a)) for a in angles])
    b = advance(b.replace(blocks_per_chunk=2, max_block_steps=b.block_steps), 3)
    return dict(pos=np.asarray(b.state.pos), vel=np.asarray(b.state.vel), step=np.asarray(b.state.step),
                devices=len(b.state.pos.sharding.device_set))


def test_batch_over_two_devices_is_the_one_device_batch(small_packing, tmp_path):
    out = tmp_path / "two.npz"
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    p = subprocess.Popen([sys.executable, str(pathlib.Path(__file__)), small_packing[0], str(out), "24,26,24,26"],
                         env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    one = run(small_packing[0], [24.0, 26.0])  # this process: one device
    _, err = p.communicate(timeout=300)
    assert p.returncode == 0, err[-2000:]
    two = np.load(out)
    assert one["devices"] == 1 and int(two["devices"]) == 2
    assert np.all(one["step"] >= 300) and np.all(two["step"] == one["step"][0])
    # the members differ (24 vs 26 deg): a batch mixed up across devices would show
    assert np.max(np.abs(one["vel"][0] - one["vel"][1])) > 1e-3
    for key in ("pos", "vel"):  # round-off after 600 steps (measured 1e-11), far below the members' 1e-3
        np.testing.assert_allclose(two[key][:2], one[key], rtol=0, atol=1e-9)  # device 0
        np.testing.assert_allclose(two[key][2:], one[key], rtol=0, atol=1e-9)  # device 1


if __name__ == "__main__":  # the two-device process: python test_batch_devices.py PACKING.npz OUT.npz ANGLES
    jax.config.update("jax_enable_x64", True)
    np.savez(sys.argv[2], **run(sys.argv[1], sys.argv[3].split(",")))
