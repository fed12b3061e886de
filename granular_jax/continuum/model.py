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


# ----------------------------------------------------------------------------------------------
# The nonlocal granular fluidity (NGF) layer: velocity and fluidity stepped together.
#
# Dimensionless as above (g in units of sqrt(g/d), T0 = t0 / sqrt(d/g)). The fluidity g lives at
# the faces beside tau; the constitutive law du/dz = g tau / P replaces S(tau), and
#
#     T0 dg/dt = A^2 d2g/dz2 + (mu - mu_s) g - beta mu g^2 / sqrt(P),   mu = |tau| / P,
#
# with g = 0 at z = 0 (ghost g_{-1} = -g_0) and dg/dz = 0 at z = H (ghost g_n = g_{n-1}). A
# backward-Euler step solves, for x = (tau_0, g_0, tau_1, g_1, ...) (shape (2n,)),
#
#     F_u,k = (u1_{k+1} - u1_k) / dz - G_k tau_k / P_k = 0,
#     F_g,k = g_k - G_k = 0,        G_k = max(Q_k, g_min),
#
# where Q_k is the non-negative root of the face's own quadratic with its neighbours' values fixed,
# c g^2 + a g - s = 0 (c = beta mu / sqrt(P) > 0, a = T0/dt + w_k A^2/dz^2 + mu_s - mu, w_k the
# ghost-corrected diagonal weight 3, 2, ..., 2, 1, s = T0 g0 / dt + A^2 (g_{k-1} + g_{k+1}) / dz^2
# >= 0). That root is unique when s > 0 and is the stable branch when s = 0 (g = 0 for a > 0,
# -a / c for a < 0), so g >= 0 by construction. Where g = 0 the face is rigid exactly (du/dz = 0
# whatever tau is: tau is then the reaction the momentum balance needs), so a layer at g = 0
# stays exactly at rest. G (not g) enters the flow rule: with A = 0 and T0 = 0, Q = g_loc =
# sqrt(P) max(mu - mu_s, 0) / (beta mu), G tau / P = S(tau), and F_u is the local residual above
# (piecewise linear in tau, where semismooth Newton converges; the bilinear g tau form cycles).
# The Jacobian is block tridiagonal (2x2 blocks per face, faces couple to their neighbours only);
# Newton solves it by block Thomas elimination and is differentiated implicitly
# (``jax.lax.custom_root``).
# ----------------------------------------------------------------------------------------------


class NonlocalArgs(ChuteArgs):
    """:class:`ChuteArgs` plus the NGF parameters: A (nonlocal amplitude), T0 = t0 / sqrt(d/g) and
    g_min (the fluidity floor, in units of sqrt(g/d))."""

    A: jax.Array
    T0: jax.Array
    g_min: jax.Array


def face_pressure(theta, args: ChuteArgs, n: int):
    """P = phi cos(theta) (H - z) at the faces; shape (n,)."""
    return args.phi * jnp.cos(theta) * face_depths(args, n)


def _neighbour_sum(g):
    zero = jnp.zeros_like(g[:1])
    return jnp.concatenate([zero, g[:-1]]) + jnp.concatenate([g[1:], zero])


def fluidity_root(tau, g, g0, rate, theta, args: NonlocalArgs, n: int):
    """max(Q, g_min): the face-wise fluidity update (see the block comment); rate = T0 / dt (0: the
    fluidity equation without its time derivative, i.e. steady or quasi-static). Shape (n,)."""
    P = face_pressure(theta, args, n)
    dz = args.H / n
    mu = jnp.abs(tau) / P
    k2 = args.A**2 / dz**2
    w = jnp.full((n,), 2.0, dtype=jnp.result_type(dz)).at[0].set(3.0).at[-1].set(1.0)
    a = rate + w * k2 + args.mu_s - mu
    s = rate * g0 + k2 * _neighbour_sum(g)
    c = args.beta * mu / jnp.sqrt(P)
    tiny = jnp.finfo(jnp.result_type(dz)).tiny
    disc = jnp.sqrt(a * a + 4.0 * c * s + tiny)
    pos = a > 0
    root = jnp.where(pos, 2.0 * s / jnp.where(pos, a + disc, 1.0), (disc - a) / (2.0 * jnp.where(pos, 1.0, c)))
    return jnp.maximum(root, args.g_min)


def _interleave(tau, g):
    return jnp.stack([tau, g], axis=-1).reshape(-1)


def _nonlocal_residual(x, u0, g0, dt, theta1, args: NonlocalArgs, n: int):
    tau, g = x[0::2], x[1::2]
    u1 = _velocity_update(tau, u0, dt, theta1, args, n)
    grad_u = jnp.diff(u1, prepend=jnp.zeros_like(u1[:1])) / (args.H / n)
    G = fluidity_root(tau, g, g0, args.T0 / dt, theta1, args, n)
    F_u = grad_u - G * tau / face_pressure(theta1, args, n)
    F_g = g - G
    return _interleave(F_u, F_g)


def _block_bands(lin, x):
    """The 2x2 blocks (L, D, U), each (n, 2, 2), of a linear map on interleaved face vectors
    (tau_k, g_k) whose rows of face k involve faces k-1, k, k+1 only: six probes (faces coloured
    k mod 3, one component at a time), so no two faces a row sees share a probe."""
    n = x.shape[-1] // 2
    face = jnp.arange(n)
    on = (face[None, :] % 3 == jnp.arange(3)[:, None]).astype(x.dtype)  # (3, n): faces k = c (mod 3)
    zero = jnp.zeros_like(on)
    probes = jnp.concatenate([jax.vmap(_interleave)(on, zero), jax.vmap(_interleave)(zero, on)])  # (6, 2n)
    resp = jax.vmap(lin)(probes).reshape(2, 3, n, 2)  # [component b, colour c, face k, row a]

    def block(shift):  # B_k[a, b] = d row (k, a) / d var (k + shift, b)
        src = (face + shift) % 3
        inside = ((face + shift) >= 0) & ((face + shift) < n)
        B = resp[:, src, face, :]  # (2, n, 2): [b, k, a]
        return jnp.where(inside[:, None, None], jnp.transpose(B, (1, 2, 0)), 0.0)

    return block(-1), block(0), block(1)


def _inv2(M):
    det = M[..., 0, 0] * M[..., 1, 1] - M[..., 0, 1] * M[..., 1, 0]
    adj = jnp.stack([jnp.stack([M[..., 1, 1], -M[..., 0, 1]], -1), jnp.stack([-M[..., 1, 0], M[..., 0, 0]], -1)], -2)
    return adj / det[..., None, None]


def block_tridiagonal_solve(L, D, U, b):
    """Solve L_k x_{k-1} + D_k x_k + U_k x_{k+1} = b_k (2x2 blocks, block Thomas elimination);
    L, D, U: (n, 2, 2) (L[0], U[-1] unused); b: interleaved (2n,). Returns x interleaved (2n,)."""
    r = b.reshape(-1, 2)
    inv0 = _inv2(D[0])

    def forward(carry, xs):
        inv_prev, r_prev = carry
        L_k, D_k, U_prev, r_k = xs
        W = L_k @ inv_prev
        inv_k = _inv2(D_k - W @ U_prev)
        r_k = r_k - W @ r_prev
        return (inv_k, r_k), (inv_k, r_k)

    _, (invs, rs) = jax.lax.scan(forward, (inv0, r[0]), (L[1:], D[1:], U[:-1], r[1:]))
    invs = jnp.concatenate([inv0[None], invs])
    rs = jnp.concatenate([r[:1], rs])
    x_last = invs[-1] @ rs[-1]

    def backward(x_next, xs):
        inv_k, r_k, U_k = xs
        x_k = inv_k @ (r_k - U_k @ x_next)
        return x_k, x_k

    _, xs = jax.lax.scan(backward, x_last, (invs[:-1], rs[:-1], U[:-1]), reverse=True)
    return jnp.concatenate([xs, x_last[None]]).reshape(-1)


def _block_transpose(L, D, U):
    T = lambda M: jnp.swapaxes(M, -1, -2)  # noqa: E731
    zero = jnp.zeros_like(D[:1])
    return jnp.concatenate([zero, T(U[:-1])]), T(D), jnp.concatenate([T(L[1:]), zero])


def _banded_tangent_solve(lin, y):
    L, D, U = _block_bands(lin, y)
    Lt, Dt, Ut = _block_transpose(L, D, U)
    return jax.lax.custom_linear_solve(
        lin, y, solve=lambda _f, b: block_tridiagonal_solve(L, D, U, b),
        transpose_solve=lambda _f, b: block_tridiagonal_solve(Lt, Dt, Ut, b),
    )


def _nonlocal_newton(f, x0, g_unit, max_iter: int):
    """Newton on the interleaved (tau, g) system; converged when the update is at round-off
    relative to the solution (tau) or to g's natural scale g_unit + max |g| (g_unit = sqrt(phi H),
    the fluidity unit sqrt(P) at the base: round-off in g is relative to it, not to g, which may be
    at its floor); quadratic convergence makes the error then far smaller."""
    eps = jnp.finfo(x0.dtype).eps

    def cond(carry):
        _, it, done = carry
        return (~done) & (it < max_iter)

    def body(carry):
        x, it, _ = carry
        F, lin = jax.linearize(f, x)
        L, D, U = _block_bands(lin, x)
        dx = block_tridiagonal_solve(L, D, U, -F)
        new = x + dx
        dtau, dg = jnp.abs(dx[0::2]), jnp.abs(dx[1::2])
        scale_tau = jnp.max(jnp.abs(new[0::2])) + eps
        scale_g = jnp.max(jnp.abs(new[1::2])) + g_unit
        done = (jnp.max(dtau) <= 1e3 * eps * scale_tau) & (jnp.max(dg) <= 1e3 * eps * scale_g)
        return new, it + 1, done

    x, _, done = jax.lax.while_loop(cond, body, (x0, jnp.array(0), jnp.array(False)))
    return x, done & jnp.all(jnp.isfinite(x))


def nonlocal_step(u0, g0, x_guess, dt, theta1, args: NonlocalArgs):
    """Backward-Euler step of the NGF layer for (u, g) together.

    u0, g0: node velocities and face fluidities at the start, shape (n,); x_guess: interleaved
    (tau, g) to start Newton from (the previous step's), (2n,); dt; theta1 [rad] at the end.
    Returns (u1, g1, x1, converged); derivatives by the implicit function theorem.
    """
    n = u0.shape[-1]

    def f(x):
        return _nonlocal_residual(x, u0, g0, dt, theta1, args, n)

    def solve(_f, guess):
        x, ok = _nonlocal_newton(f, guess, jnp.sqrt(args.phi * args.H), 40)
        return x, ok.astype(guess.dtype)

    x1, ok = jax.lax.custom_root(f, x_guess, solve, _banded_tangent_solve, has_aux=True)
    u1 = _velocity_update(x1[0::2], u0, dt, theta1, args, n)
    return u1, x1[1::2], x1, ok > 0.5


def _tri_bands(lin, n: int, dtype):
    """(lower, diag, upper) of a linear map on face vectors whose row k involves faces k-1, k, k+1
    only: three probes (faces coloured k mod 3), lower[0] = upper[-1] = 0."""
    face = jnp.arange(n)
    on = (face[None, :] % 3 == jnp.arange(3)[:, None]).astype(dtype)  # (3, n)
    resp = jax.vmap(lin)(on)  # resp[c, k] = J[k, j] for the j in {k-1, k, k+1} with j = c (mod 3)
    diag = resp[face % 3, face]
    lower = jnp.where(face > 0, resp[(face - 1) % 3, face], 0.0)
    upper = jnp.where(face < n - 1, resp[(face + 1) % 3, face], 0.0)
    return lower, diag, upper


def nonlocal_steady_state(theta, args: NonlocalArgs, n: int):
    """The discrete steady NGF flow on a fixed slope: (u (n,), g (n,), tau (n,)).

    At steady state tau is static (mu = tan theta at every face), g solves the steady fluidity
    equation A^2 g'' + (mu - mu_s) g - beta mu g^2 / sqrt(P) = 0 with its boundary conditions
    (Newton from g_loc, so the flowing branch is found wherever it exists, h > h_stop), and
    u = cumsum(g tau / P dz). The Jacobian is tridiagonal (faces couple to their neighbours only):
    three probes and a tridiagonal solve per Newton iteration. Differentiable (implicit function
    theorem).
    """
    tau = static_stress(theta, args, n)
    P = face_pressure(theta, args, n)
    zero = jnp.zeros_like(tau)
    g_loc = jnp.sqrt(P) * jnp.maximum(jnp.abs(tau) / P - args.mu_s, 0.0) / (args.beta * jnp.abs(tau) / P)

    def f(g):
        return g - fluidity_root(tau, g, zero, 0.0, theta, args, n)

    def solve(_f, guess):
        def body(carry):
            g, it, _ = carry
            F, lin = jax.linearize(f, g)
            new = g - _tri_solve(*_tri_bands(lin, n, g.dtype), F)
            done = jnp.max(jnp.abs(new - g)) <= 1e3 * jnp.finfo(g.dtype).eps * (jnp.max(jnp.abs(new)) + 1e-300)
            return new, it + 1, done

        g, _, _ = jax.lax.while_loop(lambda c: (~c[2]) & (c[1] < 60), body, (guess, jnp.array(0), jnp.array(False)))
        return g

    def tangent_solve(lin, y):
        lower, diag, upper = _tri_bands(lin, n, y.dtype)
        zero1 = jnp.zeros_like(diag[:1])
        lower_t = jnp.concatenate([zero1, upper[:-1]])  # J^T[k, k-1] = J[k-1, k]
        upper_t = jnp.concatenate([lower[1:], zero1])  # J^T[k, k+1] = J[k+1, k]
        return jax.lax.custom_linear_solve(lin, y, solve=lambda _f, b: _tri_solve(lower, diag, upper, b),
                                           transpose_solve=lambda _f, b: _tri_solve(lower_t, diag, upper_t, b))

    g = jax.lax.custom_root(f, jnp.maximum(g_loc, args.g_min), solve, tangent_solve)
    u = jnp.cumsum(g * tau / P) * (args.H / n)
    return u, g, tau
