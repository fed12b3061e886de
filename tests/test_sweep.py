"""Sweeps: labelled output, one compile, and the same numbers on 1, 4 devices and 2 hosts."""

import json
import os
import socket
import subprocess
import sys

import numpy as np
import pytest

from granular_jax.sweep import sweep, to_table

# the tests share the module fixture single_device: under xdist one worker builds it (pyproject's --dist loadgroup)
pytestmark = pytest.mark.xdist_group("sweep")

WORKER = os.path.join(os.path.dirname(__file__), "sweep_worker.py")


@pytest.fixture(scope="module")
def single_device():
    return sweep([10.0, 40.0, 150.0], [1.0, 10.0], progress=False)


def test_dataset_layout(single_device):
    ds = single_device
    assert ds.theta_start.dims == ("h_over_d", "rate_deg_s", "u_t_m_s", "mu_s", "beta")
    assert ds.theta_start.attrs["units"] == "deg" and ds["u_t_m_s"].attrs["units"] == "m/s"
    assert ds.attrs["solves"] == 12 and bool(ds.start_detected.all()) and bool(ds.stop_detected.all())
    rows = to_table(ds)
    assert len(rows) == 12
    assert {"protocol", "h_over_d", "rate_deg_s", "u_t_m_s", "theta_deg", "theta_qs_deg"} <= set(rows[0])


def test_mixed_batch_equals_single_solves(single_device):
    """A member of a batch gets the same angle as when solved alone (up to the round-off of
    a differently fused program, which can flip an adaptive step decision: ~1e-7 deg)."""
    import jax

    from granular_jax import Protocol
    from granular_jax.continuum import threshold_angle

    r = jax.jit(threshold_angle)(40 * 0.75e-3, Protocol.make("stop", 10.0))
    assert float(r.theta_deg) == pytest.approx(float(single_device.theta_stop.values[1, 1, 0, 0]), abs=1e-6)


def test_bad_input_names_the_parameter():
    for kwargs, name in [(dict(h_over_d=[-1.0], rate_deg_s=[1.0]), "h"),
                         (dict(h_over_d=[10.0], rate_deg_s=[0.0]), "rate"),
                         (dict(h_over_d=[10.0], rate_deg_s=[1.0], u_t=[-0.1]), "u_t"),
                         (dict(h_over_d=[10.0], rate_deg_s=[1.0], mu_s=[0.0]), "mu_s")]:
        with pytest.raises(ValueError, match=rf"^{name} must be"):
            sweep(progress=False, **kwargs)


def _run_worker(out, env_extra=None, args=()):
    env = dict(os.environ, **(env_extra or {}))
    return subprocess.Popen([sys.executable, WORKER, str(out), *args], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def test_four_devices_give_the_same_numbers(single_device, tmp_path):
    out = tmp_path / "four.json"
    p = _run_worker(out, {"XLA_FLAGS": "--xla_force_host_platform_device_count=4"})
    _, err = p.communicate(timeout=300)
    assert p.returncode == 0, err[-2000:]
    res = json.loads(out.read_text())
    assert res["devices"] == 4
    np.testing.assert_allclose(res["theta_start"], single_device.theta_start.values.ravel(), atol=1e-9)
    np.testing.assert_allclose(res["theta_stop"], single_device.theta_stop.values.ravel(), atol=1e-9)


def test_two_hosts_give_the_same_numbers(single_device, tmp_path):
    """Two processes joined by jax.distributed (CPU, gloo); each holds half of the batch."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    coord = f"127.0.0.1:{port}"
    env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=1"}
    procs = [_run_worker(tmp_path / "two.json", env, (coord, "2", str(i))) for i in range(2)]
    for p in procs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err[-2000:]
    res = json.loads((tmp_path / "two.json").read_text())
    assert res["processes"] == 2 and res["devices"] == 2 and res["local_devices"] == 1
    np.testing.assert_allclose(res["theta_start"], single_device.theta_start.values.ravel(), atol=1e-9)
    np.testing.assert_allclose(res["theta_stop"], single_device.theta_stop.values.ravel(), atol=1e-9)
