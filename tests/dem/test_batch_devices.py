"""A batch spread over two host devices by member (``runs.new_sim``) runs the trajectories it
runs on one device: bit for bit where each device holds what the one device held (XLA
compiles the same program for the same local shape; a batch of 2 on two devices, one member
each, differs from it in rounding only, 1e-16 growing to 1e-6 over 2000 steps)."""

import os
import pathlib
import subprocess
import sys

import numpy as np

WORKER = str(pathlib.Path(__file__).with_name("batch_worker.py"))


def test_batch_over_two_devices_is_the_one_device_batch(small_packing, tmp_path):
    runs = {1: "24,26", 2: "24,26,24,26"}  # devices: the members' angles (deg)
    procs = {}
    for n, angles in runs.items():
        env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={n}")
        procs[n] = subprocess.Popen([sys.executable, WORKER, small_packing[0], str(tmp_path / f"d{n}.npz"), angles],
                                    env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    for p in procs.values():
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err[-2000:]
    one, two = (np.load(tmp_path / f"d{n}.npz") for n in (1, 2))
    assert int(one["devices"]) == 1 and int(two["devices"]) == 2
    assert np.all(one["step"] >= 3000) and np.all(two["step"] == one["step"][0])
    # the members differ (24 vs 26 deg): a batch mixed up across devices would show
    assert np.max(np.abs(one["vel"][0] - one["vel"][1])) > 1e-3
    for key in ("pos", "vel"):
        np.testing.assert_array_equal(two[key][:2], one[key])  # device 0
        np.testing.assert_array_equal(two[key][2:], one[key])  # device 1
