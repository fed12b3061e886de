"""The discretised depth-resolved mu(I) model (paper eqs 1-5) and its exact implicit step.

Dimensionless variables: lengths in d, time in sqrt(d/g), velocity in sqrt(g d), stress in
rho g d. With H = h/d and P the normal stress, eqs 1-5 become

    phi du/dt = d tau/dz + phi sin(theta),   P = phi cos(theta) (H - z),
    tau = mu_s P sgn(du/dz) + beta sqrt(P) du/dz           (so I = |du/dz| / sqrt(P)),

with u(0) = 0 and tau(H) = 0. The yield term is set-valued at du/dz = 0; it is never
regularised. Instead its inverse is used, which is single-valued:

    du/dz = S(tau) = sign(tau) max(|tau| - mu_s P, 0) / (beta sqrt(P)).

Grid: n cells of width dz = H/n, velocities at the nodes z_i = i dz (i = 1..n; u_0 = 0),
stresses at the faces z_{k+1/2} (k = 0..n-1). The node masses are phi dz (phi dz / 2 at the
free surface). A backward-Euler step over dt is, for the face stresses tau (shape (n,)),

    u1_i = u0_i + dt sin(theta1) + dt / m_i (tau_i - tau_{i-1})       (tau_n = 0)
    F_k(tau) = (u1_{k+1} - u1_k) / dz - S_k(tau_k) = 0.

F is piecewise linear with a symmetric negative-definite tridiagonal Jacobian A - diag(S'),
so semismooth Newton (policy iteration) is exact once the set of yielded faces is right:
it stops when that set no longer changes, typically after 1-2 iterations. A layer whose
driving stress is below mu_s P everywhere has S = 0 and stays exactly at rest. The step is
differentiated implicitly (``jax.lax.custom_root``), never through its iterations.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.lax.linalg import tridiagonal_solve

from ..protocol import Protocol


class ChuteArgs(eqx.Module):
    """Dimensionless inputs of one solve (all traced, so they vmap and differentiate).

    H: layer thickness h/d; mu_s, beta: rheology; phi: solid fraction; protocol: the
    :class:`~granular_jax.protocol.Protocol` with time in units of sqrt(d/g) (theta0 [rad],
    theta_dot [rad per sqrt(d/g)]): ``args.protocol.theta(t)`` is the inclination.
    """

    H: jax.Array
    mu_s: jax.Array
    beta: jax.Array
    phi: jax.Array
    protocol: Protocol

    @property
    def theta0(self):
        return self.protocol.theta0

    @property
    def theta_dot(self):
        return self.protocol.theta_dot


def node_masses(args: ChuteArgs, n: int):
    """Node masses phi dz, with phi dz / 2 at the free surface; shape (n,)."""
    dz = args.H / n
    m = jnp.full((n,), 1.0, dtype=jnp.result_type(dz)) * args.phi * dz
    return m.at[-1].multiply(0.5)


def face_depths(args: ChuteArgs, n: int):
    """Depth below the surface H - z_{k+1/2} of the faces; shape (n,)."""
    dz = args.H / n
    return args.H - (jnp.arange(n, dtype=jnp.result_type(dz)) + 0.5) * dz


def node_heights(H, n: int):
    """Node heights z_i = i H / n for i = 1..n; shape (n,)."""
    return H * jnp.arange(1, n + 1, dtype=jnp.result_type(H, 1.0)) / n


def static_stress(theta, args: ChuteArgs, n: int):
    """Shear stress carrying the weight above each face at rest: tau_k = sin(theta) * mass above."""
    m = node_masses(args, n)
    above = jnp.cumsum(m[::-1])[::-1]  # mass of nodes k+1..n for face k
    return jnp.sin(theta) * above


def shear_rate_of_stress(tau, theta, args: ChuteArgs, n: int):
    """S(tau) = sign(tau) max(|tau| - mu_s P, 0) / (beta sqrt(P)) at the faces, and dS/dtau."""
    P = args.phi * jnp.cos(theta) * face_depths(args, n)
    nu = args.beta * jnp.sqrt(P)
    excess = jnp.abs(tau) - args.mu_s * P
    yielded = excess > 0
    rate = jnp.where(yielded, jnp.sign(tau) * excess / nu, 0.0)
    return rate, jnp.where(yielded, 1.0 / nu, 0.0)


def steady_state(theta, args: ChuteArgs, n: int):
    """Exact discrete steady state on a fixed slope: (u (n,), tau (n,)).

    At steady state the stress is the static one, and u = cumsum(S(tau) dz) (the discrete
    counterpart of eq 6).
    """
    tau = static_stress(theta, args, n)
    rate, _ = shear_rate_of_stress(tau, theta, args, n)
    return jnp.cumsum(rate) * (args.H / n), tau


def _velocity_update(tau, u0, dt, theta1, args: ChuteArgs, n: int):
    m = node_masses(args, n)
    tau_above = jnp.concatenate([tau[1:], jnp.zeros_like(tau[:1])])
    return u0 + dt * jnp.sin(theta1) + dt / m * (tau_above - tau)


def _residual(tau, u0, dt, theta1, args: ChuteArgs, n: int):
    u1 = _velocity_update(tau, u0, dt, theta1, args, n)
    grad_u = jnp.diff(u1, prepend=jnp.zeros_like(u1[:1])) / (args.H / n)
    rate, _ = shear_rate_of_stress(tau, theta1, args, n)
    return grad_u - rate


def _linear_part(dt, args: ChuteArgs, n: int):
    """Tridiagonal d(grad u1)/d tau: (lower, diag, upper), each (n,), lower[0] = upper[-1] = 0."""
    m = node_masses(args, n)
    dz = args.H / n
    c = dt / (m * dz)  # c_k = dt / (m_k dz), node index k = face k's upper node minus one
    upper = jnp.concatenate([c[:-1], jnp.zeros_like(c[:1])])
    lower = jnp.concatenate([jnp.zeros_like(c[:1]), c[:-1]])
    diag = -c - jnp.concatenate([jnp.zeros_like(c[:1]), c[:-1]])
    return lower, diag, upper


def _tri_solve(lower, diag, upper, b):
    return tridiagonal_solve(lower, diag, upper, b[:, None])[:, 0]


def _yield_pattern(tau, theta1, args, n):
    P = args.phi * jnp.cos(theta1) * face_depths(args, n)
    return jnp.where(jnp.abs(tau) > args.mu_s * P, jnp.sign(tau), 0.0).astype(jnp.int8)


def _newton(u0, dt, theta1, args: ChuteArgs, n: int, tau_guess, max_iter: int):
    """Semismooth Newton (policy iteration) for F(tau) = 0; returns (tau, converged).

    Converged when the yield pattern stops changing (the last Newton step was then exact
    for its linear piece) or when the residual is at round-off level (faces sitting on the
    yield surface can flip pattern by round-off alone).
    """
    lower, diag, upper = _linear_part(dt, args, n)
    eps = jnp.finfo(jnp.result_type(u0)).eps

    def residual_small(tau):
        F = _residual(tau, u0, dt, theta1, args, n)
        scale = jnp.max(jnp.abs(diag)) * jnp.max(jnp.abs(tau)) + jnp.max(jnp.abs(u0)) / (args.H / n) + 1.0
        return jnp.max(jnp.abs(F)) <= 64 * eps * scale

    def cond(carry):
        _, _, it, done = carry
        return (~done) & (it < max_iter)

    def body(carry):
        tau, pattern, it, _ = carry
        F = _residual(tau, u0, dt, theta1, args, n)
        _, dS = shear_rate_of_stress(tau, theta1, args, n)
        new = tau + _tri_solve(lower, diag - dS, upper, -F)
        new_pattern = _yield_pattern(new, theta1, args, n)
        done = jnp.all(new_pattern == pattern) | residual_small(new)
        return new, new_pattern, it + 1, done

    init = (tau_guess, _yield_pattern(tau_guess, theta1, args, n), jnp.array(0), jnp.array(False))
    tau, _, _, done = jax.lax.while_loop(cond, body, init)
    ok = done & jnp.all(jnp.isfinite(tau))
    return tau, ok


def implicit_step(u0, tau_guess, dt, theta1, args: ChuteArgs):
    """Exact backward-Euler step of the viscoplastic layer.

    u0: node velocities at the start of the step, shape (n,); tau_guess: face stresses to
    start Newton from (the previous step's); dt: step; theta1: angle at the end [rad].
    Returns (u1, tau1, converged). Derivatives of u1 and tau1 with respect to u0, dt,
    theta1 and args come from the implicit function theorem on F(tau) = 0.
    """
    n = u0.shape[-1]
    max_iter = n + 8  # policy iteration on an M-matrix needs at most n pattern changes

    def f(tau):
        return _residual(tau, u0, dt, theta1, args, n)

    def solve(_f, guess):
        tau, ok = _newton(u0, dt, theta1, args, n, guess, max_iter)
        return tau, ok.astype(guess.dtype)  # a float aux: custom_root mishandles bool aux

    def tangent_solve(g, y):
        # The linearised residual is tridiagonal and symmetric: read its three diagonals off
        # three probes and solve (custom_linear_solve makes it transposable for reverse mode).
        k = jnp.arange(n)
        cols = [g((k % 3 == r).astype(y.dtype)) for r in range(3)]
        stack = jnp.stack(cols)  # (3, n)
        diag = stack[k % 3, k]
        upper = jnp.where(k < n - 1, stack[(k + 1) % 3, k], 0.0)
        lower = jnp.where(k > 0, stack[(k - 1) % 3, k], 0.0)
        return jax.lax.custom_linear_solve(
            g, y, solve=lambda _g, b: _tri_solve(lower, diag, upper, b), symmetric=True
        )

    tau1, ok = jax.lax.custom_root(f, tau_guess, solve, tangent_solve, has_aux=True)
    u1 = _velocity_update(tau1, u0, dt, theta1, args, n)
    return u1, tau1, ok > 0.5
