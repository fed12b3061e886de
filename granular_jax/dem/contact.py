"""The contact law of paper Appendix A (eqs A3-A5) for one slot (i, j) of the neighbour table.

Conventions (2D, x-z plane, rotation omega about +y):
- r_ij = r_j - r_i, n = r_ij/|r_ij| (from i to j), overlap delta = R_i + R_j - |r_ij|;
  a contact exists while delta > 0 (geometric: it ends when the grains separate).
- tangent tau = y x n = (n_z, -n_x). omega y x n = omega tau, and the torque about y of a
  force F applied at R_i n is R_i tau.F (eq A2).
- relative velocity of j's contact point seen from i:
  v_c = u_j - u_i - (R_i omega_i + R_j omega_j) tau;  v_n = v_c.n,  v_t = v_c.tau.
  (The paper's u_ij^t writes "+ 0.5 (d_i w_i + d_j w_j) x r_ij/r_ij"; with eq A2's torque
  n x F that sign would make friction inject energy into rolling, so we use the sign
  that follows from rigid-body kinematics, the one consistent with A2.)
- eq A5 in 2D: t_ij stays in the tangent plane, so t_ij = s tau with a scalar s, and A5 is
  exactly ds/dt = v_t (the correction term of A5 is the rotation of tau with the pair).
  s is symmetric (s_ji = s_ij) and t_ji = -t_ij, so the full (i, j) + (j, i) table keeps
  Newton's third law; both copies are updated from bit-identical inputs.
- force on i from j (eqs A3, A4): F = -f_n n + f_t tau with
  f_n = k_n delta - gamma_n m_eff v_n   (repulsive positive; may turn slightly attractive
        at the end of a collision, as in eq A3 and LAMMPS gran/hooke/history: no clipping),
  f_t = k_t s + gamma_t m_eff v_t, capped: |f_t| <= mu* |f_n|. On sliding the spring is
  reset to the limit, s = (sign(f_t) mu*|f_n| - gamma_t m_eff v_t)/k_t (LAMMPS convention).
- m_eff = 1/(1/m_i + 1/m_j) (a base grain has 1/m = 0, so m_eff = m_i against the base).
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import lax


def contact_forces(dx, dz, dux, duz, w_sum, r_sum, m_eff, shear, valid, law):
    """Forces of every slot of the table, vectorised over any leading shape.

    dx, dz: r_j - r_i (x minimum image); dux, duz: u_j - u_i; w_sum: R_i w_i + R_j w_j;
    r_sum: R_i + R_j; m_eff; shear: s before this step; valid: slot holds a real pair.
    Returns (fx, fz, ft, s_new, touch, sliding): force on i, tangential force (torque on i is
    R_i f_t), the updated history (0 where not touching), and boolean masks.
    """
    r2 = dx * dx + dz * dz
    touch0 = valid & (r2 < r_sum * r_sum)
    r = jnp.sqrt(jnp.where(touch0, r2, 1.0))
    delta = r_sum - r
    touch = touch0 & (delta > 0)
    nx = dx / r
    nz = dz / r
    vn = dux * nx + duz * nz
    vt = (dux * nz - duz * nx) - w_sum
    fn = jnp.where(touch, law.k_n * delta - law.gamma_n * m_eff * vn, 0.0)
    # materialised once (XLA on CPU has no multi-output fusion: each of ft, s, fx, fz would
    # recompute the chain); ft = clip(ft_trial) and the sliding test ft != ft_trial are exact
    fn = lax.optimization_barrier(fn)
    s = jnp.where(touch, shear + vt * law.dt, 0.0)
    damp_t = law.gamma_t * m_eff * vt
    ft_trial = law.k_t * s + damp_t
    fmax = law.mu_p * jnp.abs(fn)
    ft = jnp.where(touch, jnp.clip(ft_trial, -fmax, fmax), 0.0)
    sliding = touch & (ft != ft_trial)
    s = jnp.where(sliding, (ft - damp_t) / law.k_t, s)
    fx = -fn * nx + ft * nz
    fz = -fn * nz - ft * nx
    return fx, fz, ft, s, touch, sliding


def elastic_energy(dx, dz, r_sum, shear, valid, law):
    """Energy stored in the springs of each slot, 0.5 k_n delta^2 + 0.5 k_t s^2 (each pair
    appears twice in a full table: halve the sum)."""
    r = jnp.sqrt(dx * dx + dz * dz)
    delta = jnp.where(valid, jnp.maximum(r_sum - r, 0.0), 0.0)
    return 0.5 * law.k_n * delta**2 + 0.5 * law.k_t * jnp.where(valid, shear, 0.0) ** 2
