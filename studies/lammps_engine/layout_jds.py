"""The grain-pair kernel in a jagged-diagonal (JDS) layout against the slot-major half table
(issue 10, section 1: a measurement, not a layout the package uses). Prints ``key: value``.

    python studies/lammps_engine/layout_jds.py [--lx 200] [--reps 300]

The half table (W, N) is ``fill`` full. JDS: grains relabelled by owned-pair count
(descending), so that slot q of the first C_q grains holds a pair: owner fields are static
slices, S = sum_q C_q slots in all; the partner side is the reverse table into the flat slots
(ELL, as in the package). Forces are compared with ``integrate.grain_forces`` (bit for bit
here), then both kernels are timed in a jitted loop (the positions nudged by the forces, the
springs carried), alternating.
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np



def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--lx", type=float, default=200.0, help="chute length [d] (h = 20 d)")
    ap.add_argument("--reps", type=int, default=300)
    a = ap.parse_args(argv)
    import equinox as eqx

    from granular_jax.dem.timing import loop_time, single_sim
    from granular_jax.dem import integrate as ig
    from granular_jax.dem.contact import contact_forces
    from granular_jax.dem.system import wrap_x

    sim, _ = single_sim(20.0, a.lx, jnp.float32)
    st, ch, law = sim.state, sim.chute, sim.law
    c, n = st.contacts, ch.n
    hidx = np.asarray(c.hidx)
    w = hidx.shape[0]
    cnt = (hidx < n).sum(0)
    perm = np.argsort(-cnt, kind="stable")
    inv = np.argsort(perm)
    cap = [int((cnt > q).sum()) for q in range(w)]
    off = np.concatenate([[0], np.cumsum(cap)])
    hp = hidx[:, perm]
    hp = np.where(hp < n, inv[np.minimum(hp, n - 1)], n)
    pj = jnp.asarray(np.concatenate([hp[q, :cap[q]] for q in range(w)]).astype(np.int32))

    def flat(x):  # (W, N) in the old numbering -> the S flat slots
        x = np.asarray(x)[:, perm]
        return jnp.asarray(np.concatenate([x[q, :cap[q]] for q in range(w)]))

    shear, r_sum, m_eff, r_j = flat(c.hshear), flat(c.hr_sum), flat(c.hm_eff), flat(c.hr_j)
    # the package's reverse table (flat half slots q N + owner, pad W N) renumbered: slot (q, i)
    # is flat slot off[q] + inv[i], its rows (partners) relabelled; pad S
    rev0 = np.asarray(c.rev)
    q0, i0 = rev0 // n, rev0 % n
    rev = np.where(rev0 < w * n, off[np.minimum(q0, w - 1)] + inv[i0], int(off[-1]))[:, perm]
    rev = jnp.asarray(rev.astype(np.int32))
    pos_p, vel_p, om_p, rad_p = st.pos[perm], st.vel[perm], st.omega[perm], ch.radius[perm]

    def grain_jds(pos, vel, omega, shear):
        def owner(x):  # (N,) -> the owner's value in each flat slot: static slices
            return jnp.concatenate([x[:cap[q]] for q in range(w)])

        ox, oz, oux, ouz, ow = jax.lax.optimization_barrier(
            (owner(pos[:, 0]), owner(pos[:, 1]), owner(vel[:, 0]), owner(vel[:, 1]), owner(rad_p * omega)))
        dx = wrap_x(ig.take_rows(pos[:, 0], pj) - ox, ch.lx)
        dz = ig.take_rows(pos[:, 1], pj) - oz
        dux = ig.take_rows(vel[:, 0], pj) - oux
        duz = ig.take_rows(vel[:, 1], pj) - ouz
        ws = ow + r_j * ig.take_rows(omega, pj)
        fx, fz, ft, s, _, sl = contact_forces(dx, dz, dux, duz, ws, r_sum, m_eff, shear, pj < n, law)
        # stacked and materialised: else XLA fuses the slot chain into every pad and gather below
        fx, fz, ft = jax.lax.optimization_barrier(jnp.stack([fx, fz, ft]))

        def own_sum(f):
            return sum(jnp.pad(f[off[q]:off[q] + cap[q]], (0, n - cap[q])) for q in range(w))

        def partner(f):
            return jnp.sum(ig.take_or_zero(f, rev), axis=0)

        return own_sum(fx) - partner(fx), own_sum(fz) - partner(fz), own_sum(ft) + partner(ft), s, sl

    ref = ig.grain_forces(st.pos, st.vel, st.omega, c, ch, law)
    got = jax.jit(grain_jds)(pos_p, vel_p, om_p, shear)
    diff = max(float(np.abs(np.asarray(ref[k]) - np.asarray(got[k])[inv]).max()) for k in range(3))

    def k_ref(carry):
        cc, pos, acc = carry
        fx, fz, ft, s, sl = ig.grain_forces(pos, st.vel, st.omega, cc, ch, law)
        return eqx.tree_at(lambda q: q.hshear, cc, s), pos + 1e-12 * jnp.stack([fx, fz], 1), acc + ft + jnp.sum(sl)

    def k_jds(carry):
        sh, pos, acc = carry
        fx, fz, ft, s, sl = grain_jds(pos, vel_p, om_p, sh)
        return s, pos + 1e-12 * jnp.stack([fx, fz], 1), acc + ft + jnp.sum(sl)

    zero = jnp.zeros((n,), st.pos.dtype)
    print(f"grains: {n}")
    print(f"half_width_W: {w}")
    print(f"half_table_fill: {cnt.sum() / (w * n):.3f}")
    print(f"slots_half_table: {w * n}")
    print(f"slots_jds: {int(off[-1])}")
    print(f"forces_max_abs_diff: {diff:.3g}")
    for r in range(2):
        t_ref = loop_time(k_ref, (c, st.pos, zero), a.reps)
        t_jds = loop_time(k_jds, (shear, pos_p, zero), a.reps)
        print(f"grain_pairs_half_table_us_{r}: {1e6 * t_ref:.1f}")
        print(f"grain_pairs_jds_us_{r}: {1e6 * t_jds:.1f}", flush=True)


if __name__ == "__main__":
    main()
