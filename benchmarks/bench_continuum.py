"""Continuum sweep timings (issue 2). Prints one ``key: value`` line per figure.

    python benchmarks/bench_continuum.py [--quick] [--nonlocal [--only sweep|checks|notebook ...]]

The default grid is the paper's Fig. 3: rates 0.1, 1, 10 deg/s x h/d = 10..150 step 10,
start (u_t = 0.1 m/s) and stop, 90 solves; --quick uses 3 thicknesses. ``--nonlocal`` times the
same grid with the NGF rheology (issue 13: A = 0.48, t0 = 1e-3 s, u_stop = 7e-4 m/s) and runs the
slow cases of tests/test_nonlocal.py (arrest at h_stop, hold above/below h_stop, seed, local limit
of u_top(t), grid/step convergence, gradients against finite differences) and notebook 06 at its small
size (the case of tests/test_notebook_06.py). ``--only`` picks parts: ``sweep`` (the Fig. 3 grid with
NGF and, in the same process, the local model: trace/lower, XLA compile and run, ahead of time),
``checks`` (the slow-test cases), ``notebook``.
"""

import argparse
import os
import shutil
import subprocess
import tempfile
import time

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

from granular_jax import Protocol  # noqa: E402
from granular_jax.continuum import threshold_angle  # noqa: E402
from granular_jax.sweep import sweep  # noqa: E402

from granular_jax.continuum.numpy_reference import threshold_angle_numpy  # noqa: E402


def _sweep_block(hs, rates, ngf):
    """The first block of the columns ``sweep`` builds for this grid (solve_batch's blocking)."""
    from granular_jax import Material
    from granular_jax.sweep import NONLOCAL_FIELDS, protocol_columns

    rows = [(p, h, r) for p in ("start", "stop") for h in hs for r in rates]
    thr = [0.1 if p == "start" else (7e-4 if ngf is not None else 0.0) for p, _, _ in rows]
    prot = Protocol.from_columns([p for p, _, _ in rows], [r for _, _, r in rows], thr,
                                 [8.0 if p == "start" else 24.0 for p, _, _ in rows])
    cols = dict(h=np.array([h for _, h, _ in rows]) * Material().d, **protocol_columns(prot),
                mu_s=np.full(len(rows), 0.274), beta=np.full(len(rows), 0.93))
    if ngf is not None:
        cols.update({k: np.full(len(rows), float(getattr(ngf, k))) for k in NONLOCAL_FIELDS})
    n, ndev = len(rows), len(jax.devices())
    nblocks = max(1, -(-n // (ndev * 64)))
    block = -(-n // (nblocks * ndev)) * ndev
    return {k: v[:block] for k, v in cols.items()}, nblocks


def nonlocal_sweep(hs, rates, hlo_dump=None):
    """The Fig. 3 grid with NGF and with the local model, in the same process: sweep() end to end
    (first call - second call = compilation), then the compiled block ahead of time, split into trace +
    lower and XLA compile, with the size of the optimised HLO. Each time is wall clock with the process's
    CPU time beside it (on a shared core the CPU time is the better estimate of the time on an idle one)."""
    import re

    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    from granular_jax import Material, Rheology
    from granular_jax.rheology import Nonlocal
    from granular_jax.sweep import BATCH_FIELDS, NONLOCAL_FIELDS, _solve_sharded
    from granular_jax.continuum import SolverOptions

    d = Material().d
    for name, ngf in (("nonlocal", Nonlocal()), ("local", None)):
        jax.clear_caches()  # each model compiled from scratch, ahead of time first
        cols, nblocks = _sweep_block(hs, rates, ngf)
        mesh = Mesh(np.array(jax.devices()), ("batch",))
        sh = NamedSharding(mesh, PartitionSpec("batch"))
        fields = BATCH_FIELDS + (NONLOCAL_FIELDS if ngf is not None else ())
        args = (tuple(jax.device_put(np.asarray(cols[k], dtype=float), sh) for k in fields), Material(),
                SolverOptions(), "map", mesh)
        clock = lambda: (time.perf_counter(), time.process_time())  # noqa: E731
        c0 = clock()
        lowered = _solve_sharded.lower(*args)
        c1 = clock()
        compiled = lowered.compile()
        c2 = clock()
        hlo = compiled.as_text()
        if hlo_dump:
            os.makedirs(hlo_dump, exist_ok=True)
            with open(os.path.join(hlo_dump, f"{name}_sweep_block.hlo"), "w") as f:
                f.write(hlo)
        ops = [m.group(1) for m in (re.search(r"=\s.*?\s([a-z][a-z0-9-]*)\(", ln) for ln in hlo.splitlines()
                                    if " = " in ln) if m]
        span = lambda a, b: f"{b[0] - a[0]:.2f} (cpu {b[1] - a[1]:.2f})"  # noqa: E731
        print(f"{name}_aot_trace_lower_s: {span(c0, c1)}")
        print(f"{name}_aot_xla_compile_s: {span(c1, c2)} (block of {len(cols['h'])} solves, {nblocks} blocks)")
        print(f"{name}_aot_first_call_s: {span(c0, c2)}")
        print(f"{name}_hlo_instructions: {len(ops)} (while {ops.count('while')}, fusion {ops.count('fusion')}, "
              f"conditional {ops.count('conditional')}, custom-call {ops.count('custom-call')})")
        jax.clear_caches()
        kw = dict(u_stop=7e-4, nonlocal_rheology=ngf) if ngf is not None else {}
        c0 = clock()
        ds = sweep(hs, rates, progress=False, **kw)
        c1 = clock()
        ds = sweep(hs, rates, progress=False, **kw)
        c2 = clock()
        n = int(ds.attrs["solves"])
        first, second = (c1[0] - c0[0], c1[1] - c0[1]), (c2[0] - c1[0], c2[1] - c1[1])
        print(f"{name}_solves: {n}")
        print(f"{name}_compile_s: {first[0] - second[0]:.2f} (cpu {first[1] - second[1]:.2f}; sweep: first call - "
              "second call, every cache cleared)")
        print(f"{name}_sweep_compiled_s: {second[0]:.3f} (cpu {second[1]:.3f})")
        print(f"{name}_per_solve_ms: {1e3 * second[0] / n:.2f}")
    # compile alone (ahead of time), robust to a loaded machine: one NGF solve against the local one
    for name, rh in (("local", Rheology()), ("nonlocal", Nonlocal())):
        t0 = time.perf_counter()
        jax.jit(threshold_angle).lower(20 * d, Protocol.make("start", 1.0), rh).compile()
        print(f"compile_one_solve_aot_s_{name}: {time.perf_counter() - t0:.2f}")


def nonlocal_notebook():
    """notebooks/06_inertia_vs_nonlocal.ipynb executed at its small size (GRANULAR_JAX_SMALL=1, the case
    of tests/test_notebook_06.py, which checks its numbers); prints its result lines."""
    import pathlib

    import nbformat  # the test extra
    from nbclient import NotebookClient

    os.environ["GRANULAR_JAX_SMALL"] = "1"
    nb = nbformat.read(pathlib.Path(__file__).resolve().parents[1] / "notebooks" / "06_inertia_vs_nonlocal.ipynb",
                       as_version=4)
    with tempfile.TemporaryDirectory() as tmp:
        NotebookClient(nb, timeout=900, kernel_name="python3", resources={"metadata": {"path": tmp}}).execute()
    text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []))
    for line in text.splitlines():
        if "accounts for" in line or line.startswith("{"):
            print(f"notebook_06: {line}")
    print(f"notebook_06_ok: {'accounts for' in text}")


def nonlocal_main(hs, rates, only=None, hlo_dump=None):
    """The NGF lines (issue 13); the checks are the cases of the slow tests in tests/test_nonlocal.py."""
    only = set(only or ("sweep", "checks", "notebook"))
    if "sweep" in only:
        nonlocal_sweep(hs, rates, hlo_dump)
    if "checks" in only:
        nonlocal_checks()
    if "notebook" in only:
        nonlocal_notebook()


def nonlocal_checks():
    import jax.numpy as jnp

    from granular_jax import Material, Rheology
    from granular_jax.continuum import SolverOptions, relax, surface_velocity
    from granular_jax.continuum.model import nonlocal_steady_state
    from granular_jax.continuum.ramps import chute_args
    from granular_jax.rheology import Nonlocal
    from granular_jax.sweep import protocol_columns, solve_batch

    d = Material().d
    ngf = Nonlocal()

    def batch(rows):
        p = Protocol.from_columns([r["protocol"] for r in rows], [r["rate"] for r in rows],
                                  [r["threshold"] for r in rows], [r["theta0"] for r in rows])
        cols = dict(h=np.array([r["h_over_d"] for r in rows]) * d, **protocol_columns(p))
        for k in ("mu_s", "beta", "A", "t0", "g_min"):
            cols[k] = np.array([r.get(k, getattr(ngf, k)) for r in rows], dtype=float)
        return solve_batch(cols, progress=False)["theta_deg"]

    theta_star = float(np.rad2deg(np.arctan(ngf.mu_s + (0.5 * np.pi * ngf.A / 10.0) ** 2)))
    cases = [(1e-4, 0.01), (1e-3, 0.01), (1e-4, 0.1), (1e-3, 0.1)]
    th = batch([dict(t0=a, rate=r, h_over_d=10.0, protocol="stop", threshold=1e-5, theta0=17.0) for a, r in cases])
    print(f"nonlocal_theta_at_h_stop_10d_deg: {theta_star:.4f}")
    for (a, r), v in zip(cases, th):
        print(f"nonlocal_stop_lag_deg_t0_{a:g}_rate_{r:g}: {theta_star - v:.4f}")

    r = Nonlocal(t0=1e-4)
    _, above = relax(10.5 * d, theta_star, 30.0, r)
    _, below = relax(9.5 * d, theta_star, 30.0, r)
    args = chute_args(10.5 * d, Protocol.constant(theta_star), r, Material())
    steady_u = float(nonlocal_steady_state(args.theta0, args, 64)[0][-1] * Material().velocity_scale)
    print(f"nonlocal_hold_1.05_h_stop_u_top_m_s: {float(above[-1]):.4e} (steady {steady_u:.4e})")
    print(f"nonlocal_hold_0.95_h_stop_u_top_m_s: {float(below[-1]):.2e}")

    cases = [(g, rate) for rate in (1.0, 0.1) for g in (1e-4, 1e-6, 1e-8)]
    th = batch([dict(g_min=g, rate=rr, h_over_d=20.0, protocol="start", threshold=0.1, theta0=8.0)
                for g, rr in cases]).reshape(2, 3)
    print(f"nonlocal_seed_spread_deg_1deg_s: {np.ptp(th[0]):.4f}")
    print(f"nonlocal_seed_spread_deg_0.1deg_s: {np.ptp(th[1]):.2e}")

    ts = np.linspace(0.5, 12.0, 24)
    worst = 0.0
    for prot in (Protocol.make("start", 1.0), Protocol.make("stop", 1.0)):
        loc = surface_velocity(ts, 30 * d, prot, Rheology())
        nl = surface_velocity(ts, 30 * d, prot, Nonlocal(A=0.0, t0=0.0, g_min=0.0))
        worst = max(worst, float(jnp.max(jnp.abs(nl - loc))))
    print(f"nonlocal_local_limit_u_top_max_diff_m_s: {worst:.2e}")
    kw = dict(h_over_d=[10.0, 60.0], rate_deg_s=[1.0, 10.0], u_t=[0.1], u_stop=7e-4, progress=False)
    loc, nl0 = sweep(**kw), sweep(**kw, nonlocal_rheology=Nonlocal(A=0.0, t0=0.0, g_min=0.0))
    for v in ("theta_start", "theta_stop"):
        print(f"nonlocal_local_limit_{v}_max_diff_deg: {float(np.max(np.abs(nl0[v].values - loc[v].values))):.2e}")

    ref = None
    for opt in (SolverOptions(), SolverOptions(n_cells=128), SolverOptions(rtol=1e-6, atol=1e-8),
                SolverOptions(n_cells=128, rtol=1e-6, atol=1e-8)):
        ds = sweep([20.0, 60.0], [1.0, 10.0], u_stop=7e-4, options=opt, progress=False, nonlocal_rheology=ngf)
        v = np.concatenate([ds.theta_start.values.ravel(), ds.theta_stop.values.ravel()])
        if ref is None:
            ref = v
        else:
            print(f"nonlocal_convergence_max_diff_deg_n{opt.n_cells}_rtol{opt.rtol:g}: {np.max(np.abs(v - ref)):.4f}")

    opts = SolverOptions(rtol=1e-6, atol=1e-8, max_steps=65536)  # the gradient case of the slow test
    p0 = jnp.array([0.274, 0.93, 0.48])
    for kind, thr in (("start", 0.1), ("stop", 7e-4)):
        prot = Protocol.make(kind, 1.0, thr)

        def angle(p, prot=prot):
            return threshold_angle(20 * d, prot, Nonlocal(mu_s=p[0], beta=p[1], A=p[2]), options=opts).theta_deg

        grad = np.asarray(jax.jit(jax.grad(angle))(p0))
        f = jax.jit(angle)
        fd = np.array([(float(f(p0.at[i].add(1e-4))) - float(f(p0.at[i].add(-1e-4)))) / 2e-4 for i in range(3)])
        print(f"nonlocal_grad_{kind}_mu_s_beta_A: {grad[0]:.4f} {grad[1]:.4f} {grad[2]:.4f} "
              f"(finite differences {fd[0]:.4f} {fd[1]:.4f} {fd[2]:.4f})")

    # debias --model both on angles made by the NGF model (the slow test's case)
    from granular_jax.debias import debias

    rows = [dict(protocol=p, h_over_d=h, rate=1.0, threshold=0.1 if p == "start" else 7e-4,
                 theta0=8.0 if p == "start" else 24.0) for p in ("start", "stop") for h in (10.0, 20.0, 40.0)]
    opt32 = SolverOptions(n_cells=32)
    p = Protocol.from_columns([r["protocol"] for r in rows], [r["rate"] for r in rows],
                              [r["threshold"] for r in rows], [r["theta0"] for r in rows])
    cols = dict(h=np.array([r["h_over_d"] for r in rows]) * d, **protocol_columns(p))
    for k in ("mu_s", "beta", "A", "t0", "g_min"):
        cols[k] = np.full(len(rows), float(getattr(ngf, k)))
    th = solve_batch(cols, Material(), opt32, progress=False)["theta_deg"]
    data = dict(h_over_d=np.array([r["h_over_d"] for r in rows]), d_m=np.full(len(rows), d),
                rate_deg_s=np.full(len(rows), 1.0), protocol=np.array([r["protocol"] for r in rows], dtype=object),
                theta_deg=th, u_t_m_s=np.array([r["threshold"] for r in rows]), theta_std_deg=np.full(len(rows), 0.05))
    t0 = time.perf_counter()
    fit_ngf = debias(data, options=opt32, model="nonlocal", x0=dict(A=0.3))
    fit_loc = debias(data, options=opt32, model="local")
    print(f"debias_nonlocal_mu_s_beta_A: {fit_ngf.mu_s:.4f} {fit_ngf.beta:.4f} {fit_ngf.fit.values['A']:.4f} "
          f"(true 0.274 0.93 0.48)")
    print(f"debias_bic_nonlocal_local: {fit_ngf.bic:.2f} {fit_loc.bic:.2f}")
    print(f"debias_both_s: {time.perf_counter() - t0:.1f}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--nonlocal", dest="ngf", action="store_true", help="the NGF lines (issue 13) instead")
    ap.add_argument("--only", action="append", choices=("sweep", "checks", "notebook"),
                    help="with --nonlocal: only these parts (repeatable)")
    ap.add_argument("--hlo-dump", help="with --nonlocal: write the optimised HLO of the sweep blocks to this folder")
    args = ap.parse_args()
    hs = [10.0, 80.0, 150.0] if args.quick else list(np.arange(10.0, 151.0, 10.0))
    rates = [0.1, 1.0, 10.0]
    print(f"backend: {jax.default_backend()} devices: {len(jax.devices())}")
    if args.ngf:
        return nonlocal_main(hs, rates, args.only, args.hlo_dump)
    for method in ("map", "vmap"):
        t0 = time.perf_counter()
        ds = sweep(hs, rates, method=method, progress=False)
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        ds = sweep(hs, rates, method=method, progress=False)
        second = time.perf_counter() - t0
        n = int(ds.attrs["solves"])
        tag = "" if method == "map" else "_vmap"
        if method == "map":
            print(f"solves: {n}")
            per_solve_map_ms = 1e3 * second / n
        print(f"compile_s{tag}: {first - second:.2f}")
        print(f"sweep_compiled_s{tag}: {second:.3f}")
        print(f"per_solve_ms{tag}: {1e3 * second / n:.2f}")

    solve = jax.jit(threshold_angle)
    configs = [(p, r, h) for p in ("start", "stop") for r in rates for h in hs]
    jax.block_until_ready(solve(hs[0] * 0.75e-3, Protocol.make("start", 1.0)).theta_deg)
    t0 = time.perf_counter()
    for p, r, h in configs:
        jax.block_until_ready(solve(h * 0.75e-3, Protocol.make(p, r)).theta_deg)
    loop = time.perf_counter() - t0
    print(f"loop_per_solve_ms: {1e3 * loop / len(configs):.2f}")

    ref_cases = [("start", 1.0, 30.0), ("stop", 1.0, 30.0)] if args.quick else \
        [("start", 1.0, 30.0), ("stop", 1.0, 30.0), ("start", 0.1, 110.0), ("stop", 10.0, 110.0)]
    t0 = time.perf_counter()
    for p, r, h in ref_cases:
        threshold_angle_numpy(h, p, r, 0.1 if p == "start" else 0.0)
    numpy_ms = 1e3 * (time.perf_counter() - t0) / len(ref_cases)
    print(f"numpy_implicit_per_solve_ms: {numpy_ms:.1f}")
    print(f"speedup_vs_numpy: {numpy_ms / per_solve_map_ms:.0f}")

    if not args.quick:
        exe = shutil.which("granular-jax")
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            subprocess.run([exe, "sweep", "--out", tmp, "--quiet"], check=True, capture_output=True)
            print(f"cli_sweep_end_to_end_s: {time.perf_counter() - t0:.1f}")


if __name__ == "__main__":
    main()
