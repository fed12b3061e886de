"""The open chute (continuum/erosion.py): the default ``granular-jax erosion`` grid, timed after
compilation, and the slow cases of tests/test_open_chute.py with their numbers.

    python benchmarks/bench_erosion.py            # everything (about 10 minutes on one core)
    python benchmarks/bench_erosion.py --only grid

Prints ``key: value`` lines.
"""

from __future__ import annotations

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from granular_jax import Material, Protocol, Rheology  # noqa: E402
from granular_jax.continuum import threshold_angle  # noqa: E402
from granular_jax.continuum.erosion import (  # noqa: E402
    ChuteGeometry,
    ChuteOptions,
    chute_protocol,
    erosion_run,
    erosion_sweep,
)
from granular_jax.rheology import theta_start_qs  # noqa: E402

D = Material().d
U_STOP = 0.005
LONG = ChuteGeometry(length_m=20.0, camera_m=10.0, window_m=0.5, n_cells=100)
CONV_RUNS = np.array([[10.0, 1.0, 0.1], [20.0, 1.0, 0.1], [40.0, 1.0, 0.1]])


def _batch(geometry, options=ChuteOptions(), runs=CONV_RUNS):
    def one(row):
        return erosion_run(row[0] * D, chute_protocol(row[1], row[2]), U_STOP, geometry=geometry, options=options)

    return jax.device_get(jax.jit(jax.vmap(one))(jnp.asarray(runs)))


def _fmt(a):
    return "[" + ", ".join(f"{float(v):.4f}" for v in np.atleast_1d(a)) + "]"


def grid():
    """The default grid: h_start 10:40:10 d x rates 0.1, 1 deg/s x u_t 0.05, 0.1 m/s (16 runs)."""
    args = ([10.0, 20.0, 30.0, 40.0], [0.1, 1.0], [0.05, 0.1], [U_STOP])
    t0 = time.perf_counter()
    erosion_sweep(*args, progress=False)
    t1 = time.perf_counter()
    rows, _ = erosion_sweep(*args, progress=False)
    t2 = time.perf_counter()
    print(f"grid_runs: {len(rows['h_start_over_d'])}")
    print(f"grid_first_call_s: {t1 - t0:.1f}")
    print(f"grid_compiled_s: {t2 - t1:.1f}")
    print(f"grid_detected: {int(rows['detected'].sum())}")
    print(f"grid_steps_max: {int(rows['num_steps'].max())}")
    for i in range(len(rows["h_start_over_d"])):
        print(f"run_h{rows['h_start_over_d'][i]:g}_rate{rows['rate_deg_s'][i]:g}_ut{rows['u_t_m_s'][i]:g}: "
              f"theta_start {rows['theta_start_deg'][i]:.3f} deg (qs {rows['theta_start_qs_deg'][i]:.3f}), "
              f"h_stop {rows['h_stop_over_d'][i]:.3f} d (qs {rows['h_stop_qs_over_d'][i]:.3f}), "
              f"t_stop {rows['t_stop_s'][i]:.1f} s")


def convergence():
    a = _batch(ChuteGeometry(n_cells=200))
    b = _batch(ChuteGeometry(n_cells=400))
    c = _batch(ChuteGeometry(n_cells=200), ChuteOptions(rtol=1e-4, atol=1e-6))
    print(f"conv_theta_start_n200: {_fmt(a.theta_start_deg)}")
    print(f"conv_theta_start_n400: {_fmt(b.theta_start_deg)}")
    print(f"conv_h_stop_n200: {_fmt(a.h_stop_over_d)}")
    print(f"conv_h_stop_n400: {_fmt(b.h_stop_over_d)}")
    print(f"conv_dtheta_grid_max_deg: {np.max(np.abs(b.theta_start_deg - a.theta_start_deg)):.4f}")
    print(f"conv_dh_grid_max_rel: {np.max(np.abs(b.h_stop_over_d / a.h_stop_over_d - 1)):.4f}")
    print(f"conv_dtheta_rtol_max_deg: {np.max(np.abs(c.theta_start_deg - a.theta_start_deg)):.2e}")
    print(f"conv_dh_rtol_max_rel: {np.max(np.abs(c.h_stop_over_d / a.h_stop_over_d - 1)):.2e}")


def length():
    a = _batch(ChuteGeometry(length_m=1.0, camera_m=0.5, n_cells=200))
    b = _batch(ChuteGeometry(length_m=2.0, camera_m=1.0, n_cells=400))
    print(f"length_h_stop_L1: {_fmt(a.h_stop_over_d)}")
    print(f"length_h_stop_L2: {_fmt(b.h_stop_over_d)}")
    print(f"length_dh_max_rel: {np.max(np.abs(b.h_stop_over_d / a.h_stop_over_d - 1)):.4f}")
    print(f"length_theta_start_L2: {_fmt(b.theta_start_deg)}")


def slow_rate():
    r = _batch(LONG, runs=np.array([[20.0, 0.01, 0.05], [20.0, 0.02, 0.05], [20.0, 1.0, 0.05]]))
    qs = np.rad2deg(float(theta_start_qs(20 * D, 0.05)))
    print(f"slow_eq7_deg: {qs:.4f}")
    print(f"slow_excess_deg_rate_0.01_0.02_1: {_fmt(r.theta_start_deg - qs)}")


def resolved():
    rows = np.array([[10.0, 1.0, 0.05], [20.0, 1.0, 0.05], [40.0, 1.0, 0.05], [40.0, 0.1, 0.05]])
    r = _batch(LONG, runs=rows)
    for row, th in zip(rows, r.theta_start_deg):
        ref = float(threshold_angle(row[0] * D, Protocol.start(row[1], row[2], theta0_deg=14.3)).theta_deg)
        print(f"resolved_h{row[0]:g}_rate{row[1]:g}: open {th:.4f} resolved {ref:.4f} diff {th - ref:+.4f} deg")


def gradient():
    geo = ChuteGeometry(length_m=0.5, camera_m=0.25, window_m=0.05, n_cells=50)

    def f(mu_s):
        r = erosion_run(20 * D, chute_protocol(1.0, 0.1), U_STOP, Rheology(mu_s=mu_s), geometry=geo)
        return r.theta_start_deg, r.t_stop_s, r.h_stop_over_d

    t0 = time.perf_counter()
    grads = [float(jax.jit(jax.grad(lambda m, k=k: f(m)[k]))(0.274)) for k in range(3)]
    t1 = time.perf_counter()
    ff = jax.jit(f)
    eps = 3e-4
    plus, minus = ff(0.274 + eps), ff(0.274 - eps)
    for name, g, p, m in zip(("theta_start", "t_stop", "h_stop"), grads, plus, minus):
        fd = float(p - m) / (2 * eps)
        print(f"grad_d{name}_dmu_s: {g:.6g} (fd {fd:.6g}, rel {g / fd - 1:+.2e})")
    print(f"grad_s: {t1 - t0:.1f}")


def notebook():
    """notebooks/05_erosion.ipynb executed at its small size (GRANULAR_JAX_SMALL=1, the case of
    tests/test_notebook_05.py)."""
    import os
    import pathlib
    import tempfile

    import nbformat  # the test extra
    from nbclient import NotebookClient

    os.environ["GRANULAR_JAX_SMALL"] = "1"
    nb = nbformat.read(pathlib.Path(__file__).resolve().parents[1] / "notebooks" / "05_erosion.ipynb", as_version=4)
    with tempfile.TemporaryDirectory() as tmp:
        NotebookClient(nb, timeout=900, kernel_name="python3", resources={"metadata": {"path": tmp}}).execute()
    text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []))
    print(f"notebook_ok: {'thresholds alone' in text}")


CASES = dict(grid=grid, convergence=convergence, length=length, slow_rate=slow_rate, resolved=resolved,
             gradient=gradient, notebook=notebook)

if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--only", choices=tuple(CASES), action="append")
    for name in ap.parse_args().only or CASES:
        t = time.perf_counter()
        CASES[name]()
        print(f"{name}_wall_s: {time.perf_counter() - t:.1f}")
