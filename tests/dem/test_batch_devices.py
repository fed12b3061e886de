"""A batch spread over two host devices by member (``runs.new_sim``) runs the trajectories it
runs on one device: bit for bit where each device holds what the one device held (XLA
compiles the same program for the same local shape; a batch of 2 on two devices, one member
each, differs from it in rounding only: 1e-16 grew to 1e-6 over 2000 steps). Slow (a minute:
two compilations of a small batch, one in a two-device process), so skipped by default:
``benchmarks/bench_dem.py --devices 2`` makes the same check (``devices_check``)."""

import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

HERE = pathlib.Path(__file__).parent
sys.path.insert(0, str(HERE))
from batch_worker import run  # noqa: E402


@pytest.mark.slow
def test_batch_over_two_devices_is_the_one_device_batch(small_packing, tmp_path):
    out = tmp_path / "two.npz"
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    p = subprocess.Popen([sys.executable, str(HERE / "batch_worker.py"), small_packing[0], str(out), "24,26,24,26"],
                         env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    one = run(small_packing[0], [24.0, 26.0])  # this process: one device
    _, err = p.communicate(timeout=300)
    assert p.returncode == 0, err[-2000:]
    two = np.load(out)
    assert one["devices"] == 1 and int(two["devices"]) == 2
    assert np.all(one["step"] >= 300) and np.all(two["step"] == one["step"][0])
    # the members differ (24 vs 26 deg): a batch mixed up across devices would show
    assert np.max(np.abs(one["vel"][0] - one["vel"][1])) > 1e-3
    for key in ("pos", "vel"):
        np.testing.assert_array_equal(two[key][:2], one[key])  # device 0
        np.testing.assert_array_equal(two[key][2:], one[key])  # device 1
