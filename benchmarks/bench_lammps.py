"""Our DEM against LAMMPS (issue 12): speed, steady statistics, a start ramp, MPI. Prints
``key: value`` lines.

    python benchmarks/bench_lammps.py [--case speed,steady,fresh,start,stop,mpi] [--duration 2] [--steps 4000]
    python benchmarks/bench_lammps.py --steady [--transient 0.5 --window 3 --block-s 0.1 --packings 2]

- ``speed``: particle-steps/s (mobile grains x steps / wall time) of both engines on the
  same system, one process each, float64: the 24 deg Bagnold-sheared lattice of
  benchmarks/bench_dem.py (stiffness / 100) at L_x = h = 20 d (~400 grains) and L_x = 200 d,
  h = 20 d (~4000); ours timed after its warm-up (compile), LAMMPS's "Loop time" over the
  same number of steps from the same start.
- ``steady``: u_top at 24 deg on L_x = h = 20 d, stiffness / 100, from the two steady flows
  at 24 deg of studies/dem_stiffness (state/100_float32_s24.npz, cast to float64), --duration
  seconds each, window the second half; standard errors by block averaging (10 blocks), for
  the two-packing mean the larger of that and the scatter between the packings;
  LAMMPS starts with fresh springs, ours with the packing's.
- ``fresh``: what the fresh springs of the LAMMPS export cost, in our engine only: packing 0
  with its springs kept, with every spring zeroed at t = 0, and with the springs kept and the
  positions perturbed by --perturb d (--realisations: the realisation scatter), a start ramp
  (10 deg/s from rest at 8 deg) and a short steady run at 24 deg (see :func:`case_fresh`).
- ``mpi``: a LAMMPS steady run of packing 0 (--mpi-duration, 0.03 s) with ``--np 2`` (slabs
  along x) against ``--np 1``: u_top sample by sample (the decomposition changes only the
  order of sums: round-off growth) and over the window.
- ``stop``: a stop ramp at 10 deg/s from the steady flow at 24 deg (state 100_float32_s24),
  u_stop = 7e-4 m/s, windowed u_top (protocol.DETECT_WINDOW_S), both engines, --packings.
- ``--steady``: the same-statistics check over several seconds (see :func:`steady_long`).
- ``start``: a start ramp at 10 deg/s from the packings at rest at 8 deg of studies/dem_stiffness
  (state/100_float32_settle.npz), u_t = 0.1 m/s, both engines.
"""

from __future__ import annotations

import argparse
import os
import time

from granular_jax.dem import timing

HERE = os.path.dirname(os.path.abspath(__file__))
STATE = os.path.join(HERE, "..", "studies", "dem_stiffness", "state")


_LAST_DIR = [None]


def out(key, value):
    print(f"{key}: {value}", flush=True)


def f64_members(name):
    """Single-system float64 Sims of the members of a studies/dem_stiffness stage file."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from granular_jax.dem.stages import read_stage
    from granular_jax.dem.neighbors import History
    from granular_jax.dem.batch import member
    from granular_jax.dem.sim import new_sim

    path = os.path.join(STATE, name + ".npz")
    if not os.path.isfile(path):
        raise SystemExit(f"state: {path} is missing: make it with python studies/dem_stiffness/dem_stiffness.py "
                         "--scales 1e2 --float32 (its stages pour, s24, stop, settle)")
    batch = read_stage(path)[0]
    sims = []
    for i in range(np.asarray(batch.state.step).shape[0]):
        m = member(batch, i)
        f64 = lambda t: jax.tree_util.tree_map(  # noqa: E731
            lambda a: a.astype(jnp.float64) if jnp.issubdtype(a.dtype, jnp.floating) else a, t)
        c = m.state.contacts
        hist = History(c.nbrs.idx, f64(c.shear), c.bi, c.bk, f64(c.bshear))
        sims.append(new_sim(f64(m.state.pos), f64(m.state.vel), f64(m.state.omega), f64(m.chute), f64(m.law),
                            f64(m.protocol), m.units, history=hist, skin=m.skin))
    return sims


def packing_or_members(a, name):
    """``--packing FILE``: that one packing (float64, its springs kept), else the members of the
    studies/dem_stiffness stage ``name``."""
    if a.packing:
        from granular_jax.dem.files import load_sim
        return [load_sim(a.packing)[0]]
    return f64_members(name)


def fresh(sim):
    """The same single Sim with every tangential spring zeroed (what a LAMMPS data file starts from)."""
    from granular_jax.dem import lammps as L
    return L.fresh_springs(sim)


def variant(sim, *, springs=True, perturb=0.0, seed=0):
    """A single Sim from ``sim``'s state at t = 0: the contact history kept (``springs``, as
    ``dem run`` does) or zeroed (:func:`granular_jax.dem.lammps.fresh_springs`: the LAMMPS
    export's start), the mobile grains' positions perturbed by ``perturb`` [d] (standard normal
    per coordinate, ``seed``: a realisation of the same packing), forces evaluated at t = 0."""
    import jax.numpy as jnp
    import numpy as np

    from granular_jax.dem.neighbors import capacities
    from granular_jax.dem.sim import new_sim

    if perturb:
        st = sim.state
        mob = np.asarray(sim.chute.inv_mass) > 0
        dx = np.random.default_rng(seed).standard_normal(st.pos.shape) * perturb * mob[:, None]
        sim = new_sim(st.pos + jnp.asarray(dx, st.pos.dtype), st.vel, st.omega, sim.chute, sim.law, sim.protocol,
                      sim.units, history=st.contacts, skin=sim.skin, min_capacity=capacities(st.contacts))
    return sim if springs else fresh(sim)


def block_se(u, blocks=10):
    import numpy as np
    u = np.asarray(u, float)
    n = len(u) // blocks
    means = u[: n * blocks].reshape(blocks, n).mean(1)
    return float(means.mean()), float(means.std(ddof=1) / np.sqrt(blocks))


def lammps_run(sim, protocol, duration, np_=1, **kw):
    d, wall, loops = timing.lammps_run(sim, protocol, duration, np_, **kw)
    _LAST_DIR[:] = [d]
    return d, wall, loops


def case_speed(a):
    import jax.numpy as jnp

    from granular_jax.dem.timing import single_sim, timed
    from granular_jax.protocol import Protocol

    for label, lx in (("N400", 20.0), ("N4000", 200.0)):
        sim, n_mob = single_sim(20.0, lx, jnp.float64)
        steps = a.steps if lx < 100 else max(500, a.steps // 4)
        dt_s = float(sim.law.dt) * sim.units.time
        d, wall, loops = lammps_run(sim, Protocol.constant(24.0), steps * dt_s * (1 - 1e-9), sample_every=1000)
        lmp_rate = n_mob * steps / loops[-1]
        ours = timed(sim, n_mob, f"ours_{label}_float64", steps=steps, warmup=3000, out=lambda s: None)
        out(f"particle_steps_per_s_{label}_ours_float64", f"{ours:.4g}")
        out(f"particle_steps_per_s_{label}_lammps", f"{lmp_rate:.4g}")
        out(f"lammps_over_ours_{label}", f"{lmp_rate / ours:.3g}")
        out(f"grains_{label}", n_mob)


def _ours_steady(sims, duration):
    import numpy as np

    from granular_jax.dem.batch import batch_sims
    from granular_jax.dem.series import series_si
    from granular_jax.dem.steady import steady_measure
    from granular_jax.protocol import Protocol

    batch = batch_sims(sims, Protocol.constant(24.0))
    t0 = time.perf_counter()
    batch, _ = steady_measure(batch, duration)
    wall = time.perf_counter() - t0
    s = series_si(batch)
    t = s["t_s"][:, 0]
    w = t > 0.5 * duration
    return [block_se(s["u_top_m_s"][w, i]) for i in range(len(sims))], wall, np.asarray(s["u_top_m_s"])


def _lammps_steady(sim, duration, np_=1):
    import json

    import numpy as np

    from granular_jax.dem import lammps as L
    from granular_jax.protocol import Protocol

    d, wall, _ = lammps_run(sim, Protocol.constant(24.0), duration, np_=np_)
    with open(os.path.join(d, "export.json")) as f:
        desc = json.load(f)
    ts = L.lammps_series_si(desc, L.read_series(os.path.join(d, "series_run.txt")))
    w = ts["t_s"] > 0.5 * duration
    return block_se(ts["u_top_m_s"][w]), wall, np.asarray(ts["u_top_m_s"])


def _compare(tag, x, y):
    import numpy as np
    (ma, sa), (mb, sb) = x, y
    comb = float(np.hypot(sa, sb))
    out(f"{tag}_diff_m_s", f"{ma - mb:+.4g}")
    out(f"{tag}_combined_se_m_s", f"{comb:.3g}")
    out(f"{tag}_diff_over_se", f"{abs(ma - mb) / comb:.3g}")


def case_steady(a):
    import numpy as np
    sims = f64_members("100_float32_s24")
    ours, wall, _ = _ours_steady(sims, a.duration)
    out("steady_ours_wall_s", f"{wall:.1f}")
    lmp = []
    for i, sim in enumerate(sims):
        r, wall, _ = _lammps_steady(sim, a.duration)
        lmp.append(r)
        out(f"steady_lammps_{i}_wall_s", f"{wall:.1f}")
    for i in range(len(sims)):
        out(f"u_top_24_ours_{i}_m_s", f"{ours[i][0]:.4f} +- {ours[i][1]:.4f}")
        out(f"u_top_24_lammps_{i}_m_s", f"{lmp[i][0]:.4f} +- {lmp[i][1]:.4f}")

    def mean(rs):
        """Mean over packings and its standard error: the larger of the block estimate and the
        scatter between packings (short windows: the block errors miss the slow fluctuations)."""
        m = np.array([r[0] for r in rs])
        block = float(np.sqrt(np.sum([r[1] ** 2 for r in rs])) / len(rs))
        scatter = float(np.std(m, ddof=1) / np.sqrt(len(m))) if len(m) > 1 else 0.0
        return float(m.mean()), max(block, scatter)

    mo, ml = mean(ours), mean(lmp)
    out("u_top_24_ours_m_s", f"{mo[0]:.4f} +- {mo[1]:.4f}")
    out("u_top_24_lammps_m_s", f"{ml[0]:.4f} +- {ml[1]:.4f}")
    _compare("steady_ours_vs_lammps", mo, ml)


def case_mpi(a):
    """LAMMPS with --np 2 against --np 1 on packing 0 (steady 24 deg, --mpi-duration)."""
    import numpy as np
    sim = packing_or_members(a, "100_float32_s24")[0]
    r1, w1, u1 = _lammps_steady(sim, a.mpi_duration, np_=1)
    r2, w2, u2 = _lammps_steady(sim, a.mpi_duration, np_=2)
    n = min(len(u1), len(u2))
    early = np.abs(u2[:n] - u1[:n]) / np.abs(u1[:n])
    for k in sorted({1, 10, n // 2, n - 1}):
        out(f"mpi_u_top_rel_diff_sample_{k}", f"{early[k]:.3g}")
    out("u_top_24_lammps_np1_m_s", f"{r1[0]:.4f} +- {r1[1]:.4f}")
    out("u_top_24_lammps_np2_m_s", f"{r2[0]:.4f} +- {r2[1]:.4f}")
    out("mpi_np1_wall_s", f"{w1:.1f}")
    out("mpi_np2_wall_s", f"{w2:.1f}")
    _compare("mpi_np2_vs_np1", r2, r1)


def case_start(a):
    import numpy as np

    from granular_jax.dem import lammps as L
    from granular_jax.dem.batch import batch_sims
    from granular_jax.dem.ramps import ramp
    from granular_jax.protocol import Protocol

    sims = packing_or_members(a, "100_float32_settle")[: a.packings]
    prot = Protocol.start(10.0, u_t=0.1, theta0_deg=8.0)
    lmp = []
    for i, sim in enumerate(sims):
        d, wall, _ = lammps_run(sim, prot, 8.0)
        lmp.append(L.import_run(d, os.path.join(d, "imported"))["theta_start_deg"])
        out(f"start_lammps_{i}_wall_s", f"{wall:.1f}")
    batch = batch_sims(sims, prot) if len(sims) > 1 else sims[0].replace(protocol=prot)
    t0 = time.perf_counter()
    batch, r = ramp(batch, max_duration_s=8.0)
    out("start_ours_wall_s", f"{time.perf_counter() - t0:.1f}")
    diffs = []
    for i in range(len(sims)):
        th_o, th_l = float(r["theta_detect_deg"][i]), lmp[i]
        out(f"theta_start_ours_{i}_deg", f"{th_o:.3f}")
        out(f"theta_start_lammps_{i}_deg", f"{th_l:.3f}")
        out(f"theta_start_diff_{i}_deg", f"{th_l - th_o:+.3f}")
        diffs.append(th_l - th_o)
    out("theta_start_max_abs_diff_deg", f"{np.max(np.abs(diffs)):.3f}")


def _blocks(t, u, block_s):
    """Block means of u over consecutive blocks of ``block_s`` seconds of the window (samples
    by time: the engines sample at different intervals); the mean of the blocks and its
    standard error std(block means, ddof=1) / sqrt(n_blocks)."""
    import numpy as np
    t, u = np.asarray(t, float), np.asarray(u, float)
    k = np.floor((t - t[0]) / block_s).astype(int)
    n = int((t[-1] - t[0]) // block_s)  # whole blocks only
    means = np.array([u[k == b].mean() for b in range(n) if np.any(k == b)])
    if len(means) < 2:
        return float("nan"), float("nan"), len(means)
    return float(means.mean()), float(means.std(ddof=1) / np.sqrt(len(means))), len(means)


def steady_long(a):
    """``--steady``: the "same statistics" check over several seconds. Both packings of
    studies/dem_stiffness flowing at 24 deg (steady already: the end of its 2 s stage at 24 deg),
    --transient s discarded, then --window s measured; u_top standard errors from block
    averages over --block-s blocks (also printed for other block lengths: the plateau shows the
    blocks are longer than the correlation time). Series saved to --save (npz) when given."""
    import numpy as np

    sims = f64_members("100_float32_s24")[: a.packings]
    total = a.transient + a.window
    out("steady_transient_s", a.transient)
    out("steady_window_s", a.window)
    series = {}
    lmp = []
    for i, sim in enumerate(sims):
        _, wall, _ = _lammps_steady(sim, total)
        d = _LAST_DIR[0]
        import json

        from granular_jax.dem import lammps as L
        with open(os.path.join(d, "export.json")) as f:
            desc = json.load(f)
        ts = L.lammps_series_si(desc, L.read_series(os.path.join(d, "series_run.txt")))
        series[f"lammps_{i}_t"], series[f"lammps_{i}_u"] = ts["t_s"], ts["u_top_m_s"]
        out(f"steady_lammps_{i}_wall_s", f"{wall:.1f}")
        lmp.append((ts["t_s"], ts["u_top_m_s"]))
    from granular_jax.dem.batch import batch_sims
    from granular_jax.dem.driver import advance
    from granular_jax.dem.series import series_si
    from granular_jax.protocol import Protocol
    batch = (batch_sims(sims, Protocol.constant(24.0)) if len(sims) > 1
             else sims[0].replace(protocol=Protocol.constant(24.0)))
    t0 = time.perf_counter()
    batch = advance(batch, duration_s=total)
    out("steady_ours_wall_s", f"{time.perf_counter() - t0:.1f}")
    s = series_si(batch)
    t_o = s["t_s"] if s["t_s"].ndim == 1 else s["t_s"][:, 0]
    u_o = s["u_top_m_s"] if s["u_top_m_s"].ndim == 2 else s["u_top_m_s"][:, None]
    ours = [(t_o, u_o[:, i]) for i in range(len(sims))]
    for i in range(len(sims)):
        series[f"ours_{i}_t"], series[f"ours_{i}_u"] = ours[i]
    if a.save:
        np.savez_compressed(a.save, **series)
    res = {}
    for name, runs in (("ours", ours), ("lammps", lmp)):
        for i, (t, u) in enumerate(runs):
            w = t > a.transient * (1 + 1e-12)
            for b in sorted({a.block_s, 0.05, 0.1, 0.2, 0.3, 0.5}):
                m, se, n = _blocks(t[w], u[w], b)
                out(f"u_top_24_{name}_{i}_block_{b:g}s_m_s", f"{m:.4f} +- {se:.4f} ({n} blocks)")
            res[name, i] = _blocks(t[w], u[w], a.block_s)[:2]
            out(f"u_top_24_{name}_{i}_m_s", f"{res[name, i][0]:.4f} +- {res[name, i][1]:.4f}")
    for i in range(len(sims)):
        _compare(f"steady_long_{i}_ours_vs_lammps", res["ours", i], res["lammps", i])
    mo = [np.mean([res["ours", i][0] for i in range(len(sims))]),
          np.sqrt(np.sum([res["ours", i][1] ** 2 for i in range(len(sims))])) / len(sims)]
    ml = [np.mean([res["lammps", i][0] for i in range(len(sims))]),
          np.sqrt(np.sum([res["lammps", i][1] ** 2 for i in range(len(sims))])) / len(sims)]
    out("u_top_24_ours_mean_m_s", f"{mo[0]:.4f} +- {mo[1]:.4f}")
    out("u_top_24_lammps_mean_m_s", f"{ml[0]:.4f} +- {ml[1]:.4f}")
    _compare("steady_long_ours_vs_lammps", mo, ml)


def case_stop(a):
    """A stop ramp at 10 deg/s from the steady flow at 24 deg (the studies/dem_stiffness state
    100_float32_s24: steady at 24 deg already, so no pre-flow), u_stop = 7e-4 m/s, detection on
    the trailing DETECT_WINDOW_S mean of u_top (protocol.first_detection), both engines on the
    same state (ours with its springs, LAMMPS with fresh ones)."""
    import numpy as np

    from granular_jax.dem import lammps as L
    from granular_jax.dem.batch import batch_sims
    from granular_jax.dem.ramps import ramp
    from granular_jax.protocol import STOP_U_DEM, Protocol

    sims = f64_members("100_float32_s24")[: a.packings]
    prot = Protocol.stop(10.0, STOP_U_DEM, 24.0)
    out("stop_u_stop_m_s", STOP_U_DEM)
    lmp = []
    for i, sim in enumerate(sims):
        d, wall, _ = lammps_run(sim, prot, 2.4, preflow_s=0.0)
        lmp.append(L.import_run(d, os.path.join(d, "imported"))["theta_stop_deg"])
        out(f"stop_lammps_{i}_wall_s", f"{wall:.1f}")
    batch = batch_sims(sims, prot) if len(sims) > 1 else sims[0].replace(protocol=prot)
    t0 = time.perf_counter()
    batch, r = ramp(batch, max_duration_s=2.4)
    out("stop_ours_wall_s", f"{time.perf_counter() - t0:.1f}")
    diffs = []
    for i in range(len(sims)):
        th_o = float(np.asarray(r["theta_detect_deg"]).reshape(-1)[i])
        th_l = float("nan") if lmp[i] is None else lmp[i]
        out(f"theta_stop_ours_{i}_deg", f"{th_o:.3f}")
        out(f"theta_stop_lammps_{i}_deg", f"{th_l:.3f}")
        out(f"theta_stop_diff_{i}_deg", f"{th_l - th_o:+.3f}")
        diffs.append(th_l - th_o)
    out("theta_stop_max_abs_diff_deg", f"{np.max(np.abs(diffs)):.3f}")


def _spring_stats(tag, sim):
    """How loaded the packing's springs are: nonzero springs, the largest |s| [d], and the
    mobilised friction k_t |s| / (mu* k_n delta) over touching pairs (median, fraction >= 0.99;
    no mean: a grazing pair keeps the spring capped at its last, larger overlap)."""
    import numpy as np

    c, law = sim.state.contacts, sim.law
    hs, bs = np.asarray(c.hshear).ravel(), np.asarray(c.bshear).ravel()
    s = np.concatenate([hs[hs != 0], bs[bs != 0]])
    out(f"{tag}_nonzero_springs", len(s))
    out(f"{tag}_max_abs_spring_d", f"{np.max(np.abs(s)) if len(s) else 0.0:.3g}")
    n = sim.chute.n
    pos, rad = np.asarray(sim.state.pos), np.asarray(sim.chute.radius)
    h = np.asarray(c.hidx)
    ii = np.broadcast_to(np.arange(n), h.shape)
    ok = h < n
    i, j, sh = ii[ok], h[ok], np.asarray(c.hshear)[ok]
    bi, bk, bsh = np.asarray(c.bi), np.asarray(c.bk), np.asarray(c.bshear)
    bok = bi < n
    i, j, sh = np.concatenate([i, bi[bok]]), np.concatenate([j, bk[bok]]), np.concatenate([sh, bsh[bok]])
    dx = pos[j, 0] - pos[i, 0]
    dx -= float(sim.chute.lx) * np.round(dx / float(sim.chute.lx))
    delta = rad[i] + rad[j] - np.hypot(dx, pos[j, 1] - pos[i, 1])
    touch = delta > 0
    mob = float(law.k_t) * np.abs(sh[touch]) / (float(law.mu_p) * float(law.k_n) * delta[touch])
    out(f"{tag}_touching_pairs", int(touch.sum()))
    out(f"{tag}_mobilised_friction_median", f"{np.median(mob):.3g}")
    out(f"{tag}_mobilised_friction_ge_0.99", f"{np.mean(mob >= 0.99):.3g}")


def case_fresh(a):
    """``fresh``: what starting with fresh springs (the LAMMPS export) costs, in our engine
    only (same engine both ways: the springs are the only difference). From packing 0 of the
    packings the LAMMPS checks use, one batch each of: springs kept (as ``dem run``), every
    tangential spring zeroed at t = 0 (``fresh``: what LAMMPS starts from), and springs kept
    with the mobile grains' positions perturbed by --perturb d (--realisations of them: the
    chaotic realisation scatter that judges the difference); --fresh-realisations: start ramps
    with the springs zeroed and the same perturbed positions (paired with the kept ones).

    (a) start ramp at 10 deg/s from rest at 8 deg (state 100_float32_settle, u_t = 0.1 m/s);
    (b) unless --fresh-no-steady, steady 24 deg from the steady flow (100_float32_s24):
    u_top over (--fresh-transient, --fresh-transient + --fresh-window] s, SE from 0.1 s blocks."""
    import numpy as np

    from granular_jax.dem.batch import batch_sims
    from granular_jax.dem.driver import advance
    from granular_jax.dem.ramps import ramp
    from granular_jax.dem.series import series_si
    from granular_jax.protocol import Protocol

    def members(sim, fresh_realisations=0):
        names = ["kept", "fresh"] + [f"perturbed_{k}" for k in range(a.realisations)]
        sims = [variant(sim), variant(sim, springs=False)]
        sims += [variant(sim, perturb=a.perturb, seed=k + 1) for k in range(a.realisations)]
        names += [f"fresh_perturbed_{k}" for k in range(fresh_realisations)]  # the same perturbations
        sims += [variant(sim, springs=False, perturb=a.perturb, seed=k + 1) for k in range(fresh_realisations)]
        return names, sims

    out("fresh_perturb_d", f"{a.perturb:g}")
    sim0 = f64_members("100_float32_settle")[0]
    _spring_stats("start_packing", sim0)
    prot = Protocol.start(10.0, u_t=0.1, theta0_deg=8.0)
    names, sims = members(sim0, a.fresh_realisations)
    batch = batch_sims(sims, prot)
    t0, c0 = time.perf_counter(), time.process_time()
    batch, r = ramp(batch, max_duration_s=8.0)
    out("fresh_start_wall_s", f"{time.perf_counter() - t0:.1f}")
    out("fresh_start_cpu_s", f"{time.process_time() - c0:.1f}")
    th = dict(zip(names, np.asarray(r["theta_detect_deg"], float).reshape(-1)))
    for k, v in th.items():
        out(f"theta_start_{k}_deg", f"{v:.3f}")
    out("theta_start_fresh_minus_kept_deg", f"{th['fresh'] - th['kept']:+.3f}")
    pert = [k for k in names if k.startswith("perturbed_")]
    kept = [th["kept"]] + [th[k] for k in pert]
    fr = [th["fresh"]] + [th[k] for k in names if k.startswith("fresh_perturbed_")]
    for k in pert:
        out(f"theta_start_{k}_minus_kept_deg", f"{th[k] - th['kept']:+.3f}")
        if "fresh_" + k in th:  # paired: the same perturbed positions, springs zeroed
            out(f"theta_start_fresh_{k}_minus_{k}_deg", f"{th['fresh_' + k] - th[k]:+.3f}")
    if len(kept) > 1:
        sd = float(np.std(kept, ddof=1))
        out("theta_start_kept_realisations", len(kept))
        out("theta_start_kept_realisations_mean_deg", f"{np.mean(kept):.3f}")
        out("theta_start_kept_realisations_std_deg", f"{sd:.3f}")
        out("theta_start_fresh_minus_kept_mean_over_std", f"{(th['fresh'] - np.mean(kept)) / sd:+.3g}")
    if len(fr) > 1 and len(kept) > 1:
        sf = float(np.std(fr, ddof=1))
        se = float(np.hypot(np.std(kept, ddof=1) / np.sqrt(len(kept)), sf / np.sqrt(len(fr))))
        out("theta_start_fresh_realisations", len(fr))
        out("theta_start_fresh_realisations_mean_deg", f"{np.mean(fr):.3f}")
        out("theta_start_fresh_realisations_std_deg", f"{sf:.3f}")
        out("theta_start_fresh_minus_kept_means_deg", f"{np.mean(fr) - np.mean(kept):+.3f} +- {se:.3f}")
    if a.fresh_no_steady:
        return
    sim0 = f64_members("100_float32_s24")[0]
    _spring_stats("steady_state", sim0)
    names, sims = members(sim0)
    batch = batch_sims(sims, Protocol.constant(24.0))
    total = a.fresh_transient + a.fresh_window
    t0, c0 = time.perf_counter(), time.process_time()
    batch = advance(batch, duration_s=total)
    out("fresh_steady_wall_s", f"{time.perf_counter() - t0:.1f}")
    out("fresh_steady_cpu_s", f"{time.process_time() - c0:.1f}")
    s = series_si(batch)
    t = s["t_s"][:, 0]
    w = t > a.fresh_transient * (1 + 1e-12)
    res = {}
    for i, k in enumerate(names):
        m, se, nb = _blocks(t[w], s["u_top_m_s"][w, i], 0.1)
        res[k] = (m, se)
        out(f"u_top_24_{k}_m_s", f"{m:.4f} +- {se:.4f} ({nb} blocks)")
        early = t <= 0.05
        out(f"u_top_24_{k}_first_0.05s_m_s", f"{np.mean(s['u_top_m_s'][early, i]):.4f}")
    _compare("steady_fresh_vs_kept", res["fresh"], res["kept"])
    for k in names[2:]:
        _compare(f"steady_{k}_vs_kept", res[k], res["kept"])
    kept = [res["kept"][0]] + [res[k][0] for k in names if k.startswith("perturbed_")]
    if len(kept) > 1:
        out("u_top_24_kept_realisations_std_m_s", f"{np.std(kept, ddof=1):.4f}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--case", default="speed,steady,fresh,mpi,start")
    ap.add_argument("--duration", type=float, default=2.0, help="steady runs [s]")
    ap.add_argument("--mpi-duration", type=float, default=0.03, help="mpi: steady runs [s]")
    ap.add_argument("--packings", type=int, default=2, help="start: packings (1 or 2)")
    ap.add_argument("--packing", default=None, help="start, mpi: this packing file (.npz) instead of the "
                    "studies/dem_stiffness stage states")
    ap.add_argument("--steps", type=int, default=4000, help="speed: steps at N400 (N4000: a quarter)")
    ap.add_argument("--steady", action="store_true",
                    help="the long same-statistics check only (--transient, --window, --block-s, --save)")
    ap.add_argument("--transient", type=float, default=0.5, help="--steady: discarded first [s]")
    ap.add_argument("--window", type=float, default=3.0, help="--steady: measured window [s]")
    ap.add_argument("--block-s", type=float, default=0.1, help="--steady: block length of the standard errors [s]")
    ap.add_argument("--perturb", type=float, default=1e-9, help="fresh: position perturbation of the realisations [d]")
    ap.add_argument("--realisations", type=int, default=1, help="fresh: perturbed runs with the springs kept")
    ap.add_argument("--fresh-realisations", type=int, default=0,
                    help="fresh: start ramps with the springs zeroed and the same perturbations as --realisations")
    ap.add_argument("--fresh-transient", type=float, default=0.25, help="fresh: steady, discarded first [s]")
    ap.add_argument("--fresh-window", type=float, default=0.5, help="fresh: steady, measured window [s]")
    ap.add_argument("--fresh-no-steady", action="store_true", help="fresh: the start ramps only")
    ap.add_argument("--save", default=None, help="--steady: save the u_top series here (.npz)")
    a = ap.parse_args(argv)
    import jax
    jax.config.update("jax_enable_x64", True)
    if a.steady:
        return steady_long(a)
    cases = a.case.split(",")
    if "speed" in cases:
        case_speed(a)
    if "steady" in cases:
        case_steady(a)
    if "fresh" in cases:
        case_fresh(a)
    if "mpi" in cases:
        case_mpi(a)
    if "start" in cases:
        case_start(a)
    if "stop" in cases:
        case_stop(a)


if __name__ == "__main__":
    main()
