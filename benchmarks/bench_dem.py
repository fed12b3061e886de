"""DEM speed: particle-steps per second (mobile grains x steps / wall time, after compile)
of a 24 deg chute flow, single systems of about 400, 4000 and 20000 grains (h = 20 d, L_x = 20,
200 and 1000 d) in float32 and float64, and a vmapped batch of 8 packings of 400; peak memory.
Prints `key: value` lines.

    python benchmarks/bench_dem.py [--quick] [--steps 2000] [--schedule-study] [--split]
        [--hlo-dump DIR] [--hlo-count FILE_OR_DIR]

Start configuration: a jittered lattice (no overlaps) over the rough base at the
stiffness used by the CLI (k / 100), moving with the steady 24 deg Bagnold profile
u(z) = u_top (1 - (1 - z/h)^{3/2}) (u_top = 0.76 m/s, studies/dem_steady/dem_steady.py at h = 20 d),
so that the grains move as far per step as in the flow (that, through the skin, sets how
often the tables are rebuilt); warmed up for --warmup steps (default 30000, 43 ms: the
lattice has compacted into a dense sheared layer, whose contact tables are those of a
chute flow; figures before 2026-12-17 used 3000 steps, a still lattice-like layer with
fewer near pairs per grain; tables reallocated as needed), then timed.
--schedule-study also times the "cond" rebuild schedule (rebuild inside the step when the
motion bound is exceeded) single and vmapped. --only LABEL[,LABEL] runs just those cases.
--split prints, for each single case, the time per step of the neighbour rebuild (amortised
over the block), the grain-grain pair forces, the base forces and the rest of the step
(integration, gravity, sums), each timed in its own jitted loop. --hlo-dump DIR dumps the
optimised HLO of the jitted chunk (XLA_FLAGS=--xla_dump_to=DIR) and prints its op counts
(fusions, gathers, scatters, while loops); --hlo-count prints those counts of a dump already made.
--profile (with --split) times each compiled operation of one step (XLA's thunks, through the
JAX profiler) and prints the costliest as `profile_<label>_<op>_us` (names as in the HLO dump:
`--hlo-dump` shows what each fusion computes).
--state NPZ (repeatable) also times a campaign stage's end state as it was saved (its batch,
tables and block length: what the campaigns run), after min(--warmup, 7000) steps.
--order also times N = 20 000 numbered at random and then in row order (granular_jax.dem.order).
--devices 2 runs on two host devices (one per core, one XLA thread each) and spreads the batch
case over them by member (``granular_jax.dem.sim.new_sim``): the figure for a whole 2-core CPU;
then it checks that the spread batch runs its members bit for bit as one device does.
The lattice, case and timing helpers are shared with benchmarks/gpu_check.py.
"""

from __future__ import annotations

import argparse
import glob
import os
import re
import resource

import jax

from granular_jax.dem.timing import batch_sim, loop_time, make_case, single_sim, timed


def order_cases(steps, warmup, kw, out=print):
    """N = 20 000 (h = 20 d, L_x = 1000 d) float32 with its mobile grains numbered at random, then
    the same state renumbered in row order (``granular_jax.dem.order``), each timed as the other
    cases; prints both rates, their ratio and the partners' mean index distance over N."""
    import jax.numpy as jnp
    import numpy as np

    from granular_jax.dem.driver import advance
    from granular_jax.dem.order import locality, renumber, spatial_order

    sim, n = single_sim(20, 1000, jnp.float32, **kw)
    nb = sim.chute.n_base
    sim = renumber(sim, np.concatenate([np.arange(nb), nb + np.random.default_rng(0).permutation(sim.chute.n - nb)]))
    sim = advance(sim, 1)
    rates = {}
    for label, s in (("N20000_f32_shuffled", sim), ("N20000_f32_row_order", spatial_order(sim))):
        out(f"locality_{label}: {locality(s.state.contacts.nbrs.idx, s.chute.n):.4f}")
        rates[label] = timed(s, n, label, steps=steps, warmup=warmup, out=out)
    out(f"row_order_over_shuffled: {rates['N20000_f32_row_order'] / rates['N20000_f32_shuffled']:.3f}")


def devices_check(n_dev, dtype, chunks=3, out=print):
    """The members of a batch spread over ``n_dev`` devices against the same members on one
    device: a batch of m = n_dev + 1 members (24, 25, 26, ... deg; m is not a multiple of
    n_dev, so it stays on one device) and the same m repeated n_dev times, spread (m per
    device: the same local shape, so the same compiled program); prints the largest
    difference of positions and velocities after ``chunks`` chunks (0: bit for bit) and
    raises unless it is 0. tests/dem/test_batch_devices.py (slow) checks the same against a
    one-device process."""
    import jax.numpy as jnp
    import numpy as np

    from granular_jax.dem.batch import stack_members
    from granular_jax.dem.driver import advance
    from granular_jax.dem.sim import new_sim
    from granular_jax.dem.system import Units
    from granular_jax.params import Material
    from granular_jax.protocol import Protocol

    chute, pos, vel, law = make_case(20, 20, 0, dtype)
    m = n_dev + 1
    res = {}
    for label, reps, where in (("one", 1, 1), ("spread", n_dev, n_dev)):
        b = m * reps
        sim = new_sim(stack_members([pos] * b), stack_members([vel] * b), jnp.zeros((b, chute.n), dtype),
                      stack_members([chute] * b), stack_members([law] * b),
                      stack_members([Protocol.constant(24.0 + k) for k in range(m)] * reps), Units.of(Material()))
        held = len(sim.state.pos.sharding.device_set)
        if held != where:
            raise SystemExit(f"devices check: the {label} batch of {b} is on {held} devices, not {where}")
        sim = advance(sim.replace(blocks_per_chunk=2, max_block_steps=sim.block_steps), chunks)
        res[label] = np.concatenate([np.asarray(sim.state.pos), np.asarray(sim.state.vel)], axis=-1)
    diff = max(float(np.max(np.abs(res["spread"][m * k:m * (k + 1)] - res["one"]))) for k in range(n_dev))
    out(f"devices_check_max_abs_diff: {diff:.3g} ({n_dev} devices against one, {chunks} chunks, 0 = bit for bit)")
    if diff != 0.0:
        raise SystemExit("devices check: the spread batch differs from the one-device batch")


def state_case(path, steps, warmup, out=print):
    """Particle-steps/s of a campaign stage's end state (its own batch, capacities and block
    length: the campaigns' case), after ``warmup`` steps on from it."""
    import numpy as np

    from granular_jax.dem.stages import read_stage

    sim = read_stage(path)[0]
    n = int(np.sum(np.asarray(sim.chute.inv_mass) > 0))
    label = "campaign_" + os.path.basename(path).removesuffix(".npz")
    return timed(sim, n, label, steps=steps, warmup=warmup, out=out)


def step_profile(fn, carry, label, reps=200, top=15):
    """The ``top`` costliest compiled operations of ``carry = fn(carry)`` (µs per call), from a
    JAX profiler trace of a jitted loop of ``reps`` calls (needs
    XLA_FLAGS=--xla_cpu_enable_xprof_traceme=true, set by --profile)."""
    import collections
    import glob
    import tempfile

    from jax import lax
    from jax._src.lib import _profile_data

    run = jax.jit(lambda c, n: lax.fori_loop(0, n, lambda i, x: fn(x), c))
    jax.block_until_ready(run(carry, 2))
    with tempfile.TemporaryDirectory() as d:
        jax.profiler.start_trace(d)
        jax.block_until_ready(run(carry, reps))
        jax.profiler.stop_trace()
        data = _profile_data.ProfileData.from_file(glob.glob(f"{d}/**/*.xplane.pb", recursive=True)[0])
    tot = collections.Counter()
    for plane in data.planes:
        for line in plane.lines:
            for ev in line.events:
                if not ev.name.startswith(("Thunk", "while", "$", "Pjit", "Common")):
                    tot[ev.name] += ev.duration_ns
    for name, t in tot.most_common(top):
        print(f"profile_{label}_{name}_us: {t / 1e3 / reps:.2f}")


def step_split(sim, n_mobile, label, reps=400, profile=False):
    """Per-step split of one (single-system) chunk step: neighbour rebuild (amortised over
    block_steps), grain-grain pair forces, base forces, and the rest (integration, gravity,
    sums); printed as `key: value` lines in microseconds per step."""
    import equinox as eqx
    import jax.numpy as jnp

    from granular_jax.dem import integrate as ig
    from granular_jax.dem.neighbors import rebuild

    st, ch, law, skin = sim.state, sim.chute, sim.law, sim.skin
    tu = sim.units.time

    def k_rebuild(carry):  # positions nudged each time: fixed ones let XLA hoist the build out of the loop
        c, pos = carry  # (measured: 1.8 ms a rebuild at N = 4000 hoisted, 5.4 ms not)
        c = rebuild(c, pos, ch, skin)
        return c, pos + jnp.asarray(1e-9, pos.dtype) * jnp.tanh(jnp.sum(c.hshear)).astype(pos.dtype)

    # the loops carry the history and the positions (nudged by 1e-12 of the force, so that
    # nothing is loop-invariant) and accumulate every output, so that nothing is dead code
    hist = "hshear" if hasattr(st.contacts, "hshear") else "shear"  # the history the kernel carries

    def nudge(pos, fx, fz):
        return pos + 1e-12 * jnp.stack([fx, fz], axis=1).astype(pos.dtype)

    def k_grain(carry):
        c, pos, acc = carry
        fx, fz, ft, shear, slide = ig.grain_forces(pos, st.vel, st.omega, c, ch, law)
        acc = acc + ft + jnp.sum(slide)
        return eqx.tree_at(lambda q: getattr(q, hist), c, shear), nudge(pos, fx, fz), acc

    def k_base(carry):
        c, pos, acc = carry
        bx, bz, bt, bshear, bslide = ig.base_forces(pos, st.vel, st.omega, c, ch, law)
        acc = acc + jnp.sum(bt) + jnp.sum(bslide)
        return eqx.tree_at(lambda q: q.bshear, c, bshear), pos + 1e-12 * jnp.sum(bx + bz).astype(pos.dtype), acc

    def k_forces(carry):
        c, pos, acc = carry
        f, t, shear, bshear, ns = ig.forces(pos, st.vel, st.omega, c, ch, law, jnp.zeros(2, pos.dtype))
        acc = acc + t + ns
        c = eqx.tree_at(lambda q: (getattr(q, hist), q.bshear), c, (shear, bshear))
        return c, nudge(pos, f[:, 0], f[:, 1]), acc

    def k_step(s):
        return ig.verlet_step(s, ch, law, sim.protocol, tu, jnp.asarray(False))  # counted once a block

    t_reb = loop_time(k_rebuild, (st.contacts, st.pos), max(4, reps // 20)) / sim.block_steps
    zero = jnp.zeros(st.pos.shape[:1], st.pos.dtype)
    if hasattr(ig, "grain_forces"):
        t_grain = loop_time(k_grain, (st.contacts, st.pos, zero), reps)
        t_base = loop_time(k_base, (st.contacts, st.pos, zero[0]), reps)
    else:  # the code before the split existed (reference runs)
        t_grain = t_base = float("nan")
    t_forces = loop_time(k_forces, (st.contacts, st.pos, zero), reps)
    t_step = loop_time(k_step, st, reps)
    tot = t_step + t_reb
    for key, val in (("rebuild", t_reb), ("grain_pairs", t_grain), ("base_pairs", t_base),
                     ("forces_all", t_forces), ("integration_rest", t_step - t_forces),
                     ("step_no_rebuild", t_step), ("step_total", tot)):
        print(f"split_{label}_{key}_us: {1e6 * val:.1f}")
    print(f"split_{label}_block_steps: {sim.block_steps}")
    print(f"split_{label}_particle_steps_per_s: {n_mobile / tot:.4g}", flush=True)
    if profile:
        step_profile(k_step, st, label)


_OPS = ("fusion", "gather", "scatter", "while", "sort", "dynamic-slice", "dynamic-update-slice", "reduce",
        "custom-call", "call", "conditional")
_SKIP = ("parameter", "constant", "get-tuple-element", "tuple", "bitcast")


def hlo_counts(path, out=print):
    """Op counts of an optimised HLO module (a file, or the largest *after_optimizations.txt of a
    dump directory): ``_all`` counts every instruction, fused computations included; ``_top``
    those outside fusion bodies (what the CPU runtime dispatches one by one). Also the number
    of dispatched instructions in the body of every while loop (the innermost is one step)."""
    if os.path.isdir(path):
        files = glob.glob(os.path.join(path, "*after_optimizations.txt"))
        files = [f for f in files if "run_blocks" in os.path.basename(f)] or files
        path = max(files, key=os.path.getsize)
    text = open(path).read()
    comps = {}
    name = None
    for line in text.split("\n"):
        head = re.match(r"^(?:ENTRY )?%?([\w.\-]+) [(].*[{]\s*$", line)
        if head:
            name = head.group(1)
            comps[name] = []
        elif line.startswith("}"):
            name = None
        elif name is not None:
            m = re.search(r"[\]})] ([a-z][\w\-]*)\(", line.split(" = ", 1)[-1] if " = " in line else "")
            if m:
                comps[name].append((m.group(1), line))
    fused = set()
    bodies = []
    for instrs in comps.values():
        for op, line in instrs:
            if op == "fusion":
                fused.update(re.findall(r"calls=%?([\w.\-]+)", line))
            if op == "while":
                bodies += re.findall(r"body=%?([\w.\-]+)", line)
    total, top = {k: 0 for k in _OPS}, {k: 0 for k in _OPS}
    for cname, instrs in comps.items():
        for op, _ in instrs:
            if op in total:
                total[op] += 1
                if cname not in fused:
                    top[op] += 1
    out(f"hlo_module: {os.path.basename(path)}")
    for k in _OPS:
        key = k.replace("-", "_")
        out(f"hlo_{key}_all: {total[k]}")
        out(f"hlo_{key}_top: {top[k]}")
    for b in bodies:
        ops = [op for op, _ in comps.get(b, []) if op not in _SKIP]
        summary = ",".join(f"{o}={ops.count(o)}" for o in sorted(set(ops)))
        out(f"hlo_while_body_{b}_dispatched: {len(ops)} ({summary})")
    return total, top


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--warmup", type=int, default=30000)
    ap.add_argument("--schedule-study", action="store_true")
    ap.add_argument("--only", default=None, help="comma-separated labels, e.g. N4000_f32")
    ap.add_argument("--stiffness-scale", type=float, default=100.0)
    ap.add_argument("--skin", type=float, default=0.3, help="neighbour skin [d]")
    ap.add_argument("--u-top", type=float, default=0.76, help="surface velocity of the imposed profile [m/s]")
    ap.add_argument("--split", action="store_true", help="per-step split of each single case")
    ap.add_argument("--profile", action="store_true", help="with --split: the costliest operations of a step")
    ap.add_argument("--hlo-dump", default=None, help="dump the optimised HLO into DIR and print op counts")
    ap.add_argument("--hlo-count", default=None, help="print op counts of a dumped module (file or dir) and exit")
    ap.add_argument("--state", action="append", default=[], metavar="PKL",
                    help="also time a committed campaign stage state (a granular_jax.dem.stages file, e.g. "
                         "studies/dem_fig3/state/h40_100_float32_s24.npz), labelled campaign_<name>; repeatable")
    ap.add_argument("--order", action="store_true",
                    help="also N = 20 000 float32 numbered at random (as a pour leaves a wide box), before and "
                         "after granular_jax.dem.order.spatial_order: N20000_f32_shuffled, N20000_f32_row_order")
    ap.add_argument("--devices", type=int, default=1, help="host devices (CPU: one per core, one XLA thread each); "
                    "the batch case is spread over them by member and labelled _<n>dev")
    a = ap.parse_args(argv)
    if a.devices < 1:
        ap.error(f"devices must be >= 1, got {a.devices}")
    if a.hlo_count:
        hlo_counts(a.hlo_count)
        return
    if a.hlo_dump:  # read when the backend starts, i.e. after this point
        # prepended: XLA stops parsing XLA_FLAGS at a token without "--"
        os.environ["XLA_FLAGS"] = (f"--xla_dump_to={a.hlo_dump} --xla_dump_hlo_module_re=.*run_blocks.* "
                                   + os.environ.get("XLA_FLAGS", "")).strip()
    if a.profile:  # per-thunk trace events (read when the backend starts)
        os.environ["XLA_FLAGS"] = ("--xla_cpu_enable_xprof_traceme=true " + os.environ.get("XLA_FLAGS", "")).strip()
    if a.devices > 1:  # before the backend starts (appended: XLA stops parsing at the token without "--")
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false "
                                   "intra_op_parallelism_threads=1").strip()
        jax.config.update("jax_num_cpu_devices", a.devices)
    jax.config.update("jax_enable_x64", True)  # float32 runs cast their arrays explicitly
    import jax.numpy as jnp

    only = None if a.only is None else set(a.only.split(","))
    kw = dict(skin=a.skin, stiffness_scale=a.stiffness_scale, u_top=a.u_top)

    def emit(line):
        print(line, flush=True)

    def single(h, lx, dtype, label, schedule="fixed"):
        if only is not None and label not in only:
            return None
        sim, n = single_sim(h, lx, dtype, schedule=schedule, **kw)
        rate = timed(sim, n, label, steps=a.steps, warmup=a.warmup, out=emit)
        if a.split and schedule == "fixed":
            step_split(sim, n, label, profile=a.profile)
        return rate

    def batch(b, h, lx, dtype, label, schedule="fixed"):
        if only is not None and label not in only:
            return None
        sim, n = batch_sim(b, h, lx, dtype, schedule=schedule, **kw)
        return timed(sim, n, label, steps=a.steps, warmup=a.warmup, out=emit)

    # one thickness (h = 20 d), longer boxes: the size alone changes, not the flow (a thicker layer
    # flows faster, which shortens the blocks and adds rebuilds)
    sizes = [("N400", 20, 20), ("N4000", 20, 200)] + ([] if a.quick else [("N20000", 20, 1000)])
    for dt_name, dtype in (("f32", jnp.float32), ("f64", jnp.float64)):
        for name, h, lx in sizes:
            single(h, lx, dtype, f"{name}_{dt_name}")
    batch(8, 20, 20, jnp.float32, "batch8x400_f32" + (f"_{a.devices}dev" if a.devices > 1 else ""))
    if a.order:
        order_cases(a.steps, a.warmup, kw, emit)
    for path in a.state:
        state_case(path, a.steps, min(a.warmup, 7000), emit)
    if a.devices > 1:
        devices_check(a.devices, jnp.float32, out=emit)
    if a.schedule_study:
        single(20, 20, jnp.float32, "N400_f32_cond", schedule="cond")
        batch(8, 20, 20, jnp.float32, "batch8x400_f32_cond", schedule="cond")
    print(f"peak_rss_mb: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f}")
    if a.hlo_dump:
        hlo_counts(a.hlo_dump)


if __name__ == "__main__":
    main()
