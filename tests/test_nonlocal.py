"""The nonlocal granular fluidity (NGF) rheology in the depth-resolved solver (issue 13): its local
limit, its exact rest, the closed-form stopping height against the discrete stability threshold and
the solver, steady flows against eq 6, convergence and gradients (float64).

``benchmarks/bench_continuum.py --nonlocal`` runs the longer cases too and prints their numbers.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from granular_jax import Material, Protocol, Rheology
from granular_jax.continuum import relax, surface_velocity, threshold_angle
from granular_jax.continuum.model import (
    _block_bands,
    _interleave,
    _nonlocal_residual,
    block_tridiagonal_solve,
    nonlocal_step,
    nonlocal_steady_state,
    static_stress,
)
from granular_jax.continuum.ramps import chute_args
from granular_jax.rheology import Nonlocal, h_stop, steady_surface_velocity, steady_velocity
from granular_jax.sweep import sweep

D = Material().d
MAT = Material()
steady = jax.jit(nonlocal_steady_state, static_argnums=2)
step = jax.jit(nonlocal_step)  # one compile for every step test (same shapes)


def _theta_at_h_stop(h_over_d, rheology=Nonlocal()):
    """The angle [deg] at which h = h_stop(theta): tan = mu_s + (pi A / (2 h/d))^2 (inverse of h_stop)."""
    return float(np.rad2deg(np.arctan(rheology.mu_s + (0.5 * np.pi * rheology.A / h_over_d) ** 2)))


def _args(h_over_d, theta_deg, rheology=Nonlocal()):
    return chute_args(h_over_d * D, Protocol.constant(theta_deg), rheology, MAT)


# ------------------------------------------------------------------ the model, without time stepping


def test_h_stop_closed_form():
    """h_stop = pi A d / (2 sqrt(tan theta - mu_s)); inf at or below arctan mu_s; 0 for A = 0;
    independent of t0 and beta; inverse of _theta_at_h_stop."""
    r = Nonlocal()
    theta = 20.0
    expected = 0.5 * np.pi * 0.48 * D / np.sqrt(np.tan(np.deg2rad(theta)) - 0.274)
    assert float(h_stop(theta, r)) == pytest.approx(expected, rel=1e-12)
    assert float(h_stop(theta, Nonlocal(t0=0.5, beta=3.0))) == pytest.approx(expected, rel=1e-12)
    assert float(h_stop(15.0, r)) == np.inf and float(h_stop(-5.0, r)) == np.inf
    assert float(h_stop(theta, Nonlocal(A=0.0))) == 0.0
    assert float(h_stop(_theta_at_h_stop(37.0), r)) / D == pytest.approx(37.0, rel=1e-12)
    with pytest.raises(ValueError, match="theta"):
        h_stop(95.0, r)
    with pytest.raises(ValueError, match="A must be >= 0"):
        h_stop(20.0, Nonlocal(A=-0.1))


@pytest.mark.parametrize("h_over_d", [8.0, 30.0])
def test_h_stop_is_the_discrete_linear_stability_threshold(h_over_d):
    """The linearised discrete fluidity operator at g = 0 (the solver's own residual, autodiff) has
    its top eigenvalue cross zero at h_stop to within the grid's pi^2 / (48 n^2) = 5e-5."""
    theta = _theta_at_h_stop(h_over_d)
    n = 64

    def top_eigenvalue(H):
        args = _args(H, theta, Nonlocal(g_min=0.0))
        tau = static_stress(args.theta0, args, n)
        P = args.phi * jnp.cos(args.theta0) * (args.H - (jnp.arange(n, dtype=float) + 0.5) * args.H / n)

        def rhs(g):  # A^2 g'' + (mu - mu_s) g - beta mu g^2 / sqrt(P): via the step's residual at T0 = 0
            k2 = args.A**2 / (args.H / n) ** 2
            lap = jnp.concatenate([g[1:2] - 3 * g[:1], g[2:] - 2 * g[1:-1] + g[:-2], g[-2:-1] - g[-1:]])
            mu = jnp.abs(tau) / P
            return k2 * lap + (mu - args.mu_s) * g - args.beta * mu * g**2 / jnp.sqrt(P)

        J = jax.jit(jax.jacfwd(rhs))(jnp.zeros(n))
        return float(np.max(np.linalg.eigvals(np.asarray(J)).real))

    assert top_eigenvalue(h_over_d * 1.001) > 0 > top_eigenvalue(h_over_d * 0.999)
    # the same threshold from the steady solver: the flowing branch exists just above, not below
    for f, flows in ((1.01, True), (0.99, False)):
        args = _args(h_over_d * f, theta, Nonlocal(g_min=0.0))
        u, g, _ = steady(args.theta0, args, n)
        if flows:
            assert float(jnp.min(g[1:])) > 1e-6 and float(u[-1]) > 0
        else:
            assert float(jnp.max(jnp.abs(g))) < 1e-12 and float(jnp.max(jnp.abs(u))) < 1e-12


def test_steady_flow_far_above_h_stop_is_bagnold():
    """At 24 deg (h_stop = 1.8 d) the steady NGF flow tends to eq 6 as h grows: the deficit is the
    base layer (g = 0 there) of a few d, so it falls like 1/h; at h = 400 d u_top and the profile
    are within 1 % of eq 6 (measured with 512 cells, resolving the base layer: 0.55 %)."""
    theta = np.deg2rad(24.0)
    deficits = {}
    for H in (200.0, 400.0):
        args = _args(H, 24.0)
        u, _, _ = steady(args.theta0, args, 512)
        u = np.asarray(u) * float(MAT.velocity_scale)
        eq6 = float(steady_surface_velocity(theta, H * D))
        deficits[H] = 1.0 - u[-1] / eq6
    z = np.arange(1, 513) / 512 * 400.0 * D
    shape = np.asarray(steady_velocity(z, theta, 400.0 * D)) / eq6
    assert abs(deficits[400.0]) < 0.01
    np.testing.assert_allclose(u / u[-1], shape, atol=0.01)
    assert deficits[200.0] / deficits[400.0] == pytest.approx(2.0, rel=0.1)


def test_steady_start_angle():
    """The NGF quasi-static start angle (u_top = u_t on the steady branch) is eq 7 for A = 0 (to the
    grid's 3e-4 deg at h = 20 d) and later with A = 0.48 (the base layer slows the flow)."""
    from granular_jax.continuum.ramps import steady_start_angle
    from granular_jax.rheology import theta_start_qs

    f = jax.jit(steady_start_angle)
    eq7 = float(np.rad2deg(theta_start_qs(20 * D, 0.1)))
    assert float(f(20 * D, 0.1, Nonlocal(A=0.0))) == pytest.approx(eq7, abs=1e-3)
    assert float(f(20 * D, 0.1, Nonlocal())) > eq7 + 0.3


def test_zero_fluidity_layer_is_exactly_rigid_and_g_stays_nonnegative():
    """g = 0 (no floor) at 30 deg, far above every threshold: one huge step leaves the layer exactly
    at rest (du/dz = g mu = 0 whatever the stress) and g exactly 0. From a seed below threshold g
    decays, stays >= 0, and never falls below the floor g_min."""
    n = 64
    args = _args(20.0, 30.0, Nonlocal(g_min=0.0))
    x = _interleave(static_stress(args.theta0, args, n), jnp.zeros(n))
    dt = 1e4
    u1, g1, _, ok = step(jnp.zeros(n), jnp.zeros(n), x, dt, args.theta0, args)
    # zero to round-off of the free-fall gain dt sin(theta) (as the local model's rest test)
    assert bool(ok) and float(jnp.max(jnp.abs(u1))) < 64 * np.finfo(float).eps * dt * np.sin(args.theta0)
    assert float(jnp.max(jnp.abs(g1))) == 0.0
    for g_min in (0.0, 1e-6):
        args = _args(20.0, 12.0, Nonlocal(g_min=g_min))
        g0 = jnp.full(n, 1e-3)
        x = _interleave(static_stress(args.theta0, args, n), g0)
        u1, g1, _, ok = step(jnp.zeros(n), g0, x, 1.0, args.theta0, args)
        assert bool(ok) and float(jnp.min(g1)) >= float(args.g_min) and float(jnp.max(g1)) < 1e-3


def test_block_tridiagonal_newton_pieces():
    """The six-probe block extraction and the block Thomas solve against a dense Jacobian and solve."""
    n = 16
    args = _args(20.0, 18.0)
    key = jax.random.PRNGKey(0)
    u0 = jax.random.uniform(key, (n,)) * 0.1
    g0 = jax.random.uniform(jax.random.PRNGKey(1), (n,)) * 0.3
    x = _interleave(static_stress(args.theta0, args, n) * 1.1, g0 * 0.9)

    b = jax.random.normal(jax.random.PRNGKey(2), (2 * n,))

    @jax.jit
    def pieces(x, b):
        def f(y):
            return _nonlocal_residual(y, u0, g0, 0.7, args.theta0, args, n)

        _, lin = jax.linearize(f, x)
        L, Dg, U = _block_bands(lin, x)
        return jax.jacfwd(f)(x), L, Dg, U, block_tridiagonal_solve(L, Dg, U, b)

    J, L, Dg, U, sol = (np.asarray(v) for v in pieces(x, b))
    dense = np.zeros((2 * n, 2 * n))
    for k in range(n):
        dense[2 * k:2 * k + 2, 2 * k:2 * k + 2] = Dg[k]
        if k:
            dense[2 * k:2 * k + 2, 2 * k - 2:2 * k] = L[k]
        if k < n - 1:
            dense[2 * k:2 * k + 2, 2 * k + 2:2 * k + 4] = U[k]
    np.testing.assert_allclose(dense, J, atol=1e-12 * np.abs(J).max())
    np.testing.assert_allclose(sol, np.linalg.solve(J, np.asarray(b)), rtol=1e-10, atol=1e-12)


def test_checks():
    """Bad NGF parameters and a stop ramp to u_stop = 0 fail with one message naming them."""
    for kw, name in ((dict(A=-1.0), "A"), (dict(t0=-1e-3), "t0"), (dict(g_min=-1.0), "g_min"),
                     (dict(mu_s=0.0), "mu_s")):
        with pytest.raises(ValueError, match=f"^{name} must"):
            Nonlocal(**kw).validate()
    with pytest.raises(ValueError, match="u_stop must be > 0 m/s with the nonlocal rheology"):
        threshold_angle(20 * D, Protocol.make("stop", 1.0), Nonlocal())
    with pytest.raises(ValueError, match="u_stop must be > 0"):
        sweep([20], [1.0], nonlocal_rheology=Nonlocal(), progress=False)
    assert isinstance(Nonlocal(), Rheology)


# ------------------------------------------------------------------ transient solves


def test_local_limit_step_is_the_local_step():
    """A = 0, t0 = 0: one NGF step is the local model's exact step (decelerating flow, a layer
    starting from rest, a sub-critical layer at rest) to round-off."""
    from granular_jax.continuum import implicit_step, steady_state

    n = 64
    for H, theta_from, theta_to, dt in ((40.0, 23.0, 21.0, 3.0), (30.0, None, 17.0, 2.0), (30.0, None, 14.0, 50.0)):
        args = _args(H, theta_to, Nonlocal(A=0.0, t0=0.0, g_min=0.0))
        if theta_from is None:
            u0 = jnp.zeros(n)
        else:
            u0, _ = steady_state(np.deg2rad(theta_from), args, n)
        tau0 = static_stress(args.theta0, args, n)
        u_loc, _, ok_loc = implicit_step(u0, tau0, dt, args.theta0, args)
        u_ngf, _, _, ok = step(u0, jnp.zeros(n), _interleave(tau0, jnp.zeros(n)), dt, args.theta0, args)
        assert bool(ok) and bool(ok_loc)
        np.testing.assert_allclose(u_ngf, u_loc, rtol=1e-12, atol=1e-13)


def test_local_limit_is_the_local_model():
    """A = 0, t0 = 0 (g = g_loc, algebraic): start and stop angles equal the local model's to 1e-6 deg
    (measured: 6e-12 deg start, 1.4e-7 deg stop) on thin and thick layers, slow and fast ramps."""
    kw = dict(h_over_d=[10.0, 60.0], rate_deg_s=[1.0, 10.0], u_t=[0.1], u_stop=7e-4, progress=False)
    local = sweep(**kw)
    nl = sweep(**kw, nonlocal_rheology=Nonlocal(A=0.0, t0=0.0, g_min=0.0))
    for v in ("theta_start", "theta_stop"):
        assert bool(np.all(nl[f"{v.split('_')[1]}_detected"].values))
        np.testing.assert_allclose(nl[v].values, local[v].values, rtol=0, atol=1e-6)


def _batch(rows, **common):
    """solve_batch columns for NGF ramps: rows of dicts with h_over_d, protocol, rate, threshold,
    theta0 and any Nonlocal field; ``common`` fills the rest."""
    from granular_jax.sweep import protocol_columns

    rows = [{**common, **r} for r in rows]
    r0 = Nonlocal()
    p = Protocol.from_columns([r["protocol"] for r in rows], [r["rate"] for r in rows],
                              [r["threshold"] for r in rows], [r["theta0"] for r in rows])
    cols = dict(h=np.array([r["h_over_d"] for r in rows]) * D, **protocol_columns(p))
    for k in ("mu_s", "beta", "A", "t0", "g_min"):
        cols[k] = np.array([r.get(k, getattr(r0, k)) for r in rows], dtype=float)
    return cols


def test_slow_stop_ramp_arrests_where_h_is_h_stop():
    """h = 10 d from 17 deg, u_stop = 1e-5 m/s: theta_stop -> the angle where h = h_stop(theta) as the
    ramp slows (inertia is negligible this thin). The lag behind it depends on t0 |theta_dot| only
    (the fluidity's relaxation near its bifurcation), about (t0 theta_dot)^0.6 (a square root with a
    logarithmic correction): measured 0.0115 deg (t0 = 1e-4 s, 0.01 deg/s), 0.050 / 0.052 deg (1e-3 s
    and 0.01 deg/s / 1e-4 s and 0.1 deg/s), 0.19 deg (1e-3 s, 0.1 deg/s). benchmarks/bench_continuum.py
    --nonlocal runs the same case."""
    from granular_jax.sweep import solve_batch

    cases = [(1e-4, 0.01), (1e-3, 0.01), (1e-4, 0.1), (1e-3, 0.1)]
    cols = _batch([dict(t0=t0, rate=r) for t0, r in cases], h_over_d=10.0, protocol="stop", threshold=1e-5,
                  theta0=17.0)
    res = solve_batch(cols, progress=False)
    lag = dict(zip(cases, _theta_at_h_stop(10.0) - res["theta_deg"]))
    assert abs(lag[(1e-4, 0.01)]) < 0.05
    assert all(v > 0 for v in lag.values())
    assert lag[(1e-3, 0.01)] == pytest.approx(lag[(1e-4, 0.1)], rel=0.1)
    exponent = np.log(lag[(1e-3, 0.1)] / lag[(1e-4, 0.01)]) / np.log(100.0)
    assert 0.5 < exponent < 0.7


def test_layer_held_just_above_h_stop_flows_and_just_below_stays():
    """Held at the angle where h_stop = 10 d, from rest at the seed: h = 10.5 d grows to its steady
    NGF flow (u_top within 1 % of the steady solver's), h = 9.5 d keeps only the floor's creep."""
    theta = _theta_at_h_stop(10.0)
    r = Nonlocal(t0=1e-4)
    _, u_above = relax(10.5 * D, theta, 30.0, r)
    _, u_below = relax(9.5 * D, theta, 30.0, r)
    args = _args(10.5, theta, r)
    u_steady, _, _ = steady(args.theta0, args, 64)
    assert float(u_above[-1]) == pytest.approx(float(u_steady[-1] * MAT.velocity_scale), rel=0.01)
    assert float(u_above[-1]) > 1e-4 and abs(float(u_below[-1])) < 1e-6


def test_start_angle_depends_only_weakly_on_the_seed():
    """The floor g_min seeds start ramps (a layer at g = 0 never starts). theta_start (h = 20 d,
    u_t = 0.1 m/s, t0 = 1e-3 s) is later for a smaller seed, but only logarithmically: from
    g_min = 1e-4 to 1e-8 1/s it moves 0.082 deg at 1 deg/s (17.502, 17.536, 17.584: the seed's
    decades are crossed in a few t0 each while the threshold needs the whole layer's acceleration)
    and 1.2e-7 deg at 0.1 deg/s. The default 1e-6 1/s creeps at about 1e-8 m/s."""
    from granular_jax.sweep import solve_batch

    cases = [(g, rate) for rate in (1.0, 0.1) for g in (1e-4, 1e-6, 1e-8)]
    cols = _batch([dict(g_min=g, rate=r) for g, r in cases], h_over_d=20.0, protocol="start", threshold=0.1,
                  theta0=8.0)
    th = solve_batch(cols, progress=False)["theta_deg"].reshape(2, 3)
    assert np.all(np.diff(th[0]) > 0)
    assert np.ptp(th[0]) < 0.1 and np.max(np.diff(th[0])) < 0.06  # per two decades of g_min
    assert np.ptp(th[1]) < 1e-5


def test_local_limit_surface_velocity():
    """A = 0, t0 = 0: u_top(t) of a start and a stop ramp equals the local model's (to 1e-9 m/s)."""
    ts = np.linspace(0.5, 12.0, 24)
    for prot in (Protocol.make("start", 1.0), Protocol.make("stop", 1.0)):
        local = surface_velocity(ts, 30 * D, prot, Rheology())
        nl = surface_velocity(ts, 30 * D, prot, Nonlocal(A=0.0, t0=0.0, g_min=0.0))
        np.testing.assert_allclose(nl, local, rtol=0, atol=1e-9)


def test_grid_and_step_convergence():
    """h = 20, 60 d at 1, 10 deg/s, start and stop: doubling the cells and a tenfold tighter step
    control move the NGF angles by less than 0.02 deg (measured: 0.0094 deg for 128 cells, 0.0062 for
    rtol 1e-6, 0.0038 for both; benchmarks/bench_continuum.py --nonlocal prints them)."""
    from granular_jax.continuum import SolverOptions

    out = []
    for opt in (SolverOptions(), SolverOptions(n_cells=128, rtol=1e-6, atol=1e-8)):
        ds = sweep([20.0, 60.0], [1.0, 10.0], u_stop=7e-4, options=opt, progress=False, nonlocal_rheology=Nonlocal())
        out.append(np.concatenate([ds.theta_start.values.ravel(), ds.theta_stop.values.ravel()]))
    np.testing.assert_allclose(out[0], out[1], rtol=0, atol=0.02)


@pytest.mark.parametrize("protocol", ["start", "stop"])
def test_gradients_match_finite_differences(protocol):
    """d theta / d (mu_s, beta, A) by reverse mode through the NGF solve (implicit function theorem
    on each step, the diffrax event) against central differences, h = 20 d, 1 deg/s, within 2 %."""
    from granular_jax.continuum import SolverOptions

    opts = SolverOptions(rtol=1e-6, atol=1e-8, max_steps=65536)
    prot = Protocol.make(protocol, 1.0, 0.1 if protocol == "start" else 7e-4)

    def angle(p):
        return threshold_angle(20 * D, prot, Nonlocal(mu_s=p[0], beta=p[1], A=p[2]), options=opts).theta_deg

    p0 = jnp.array([0.274, 0.93, 0.48])
    grad = np.asarray(jax.jit(jax.grad(angle))(p0))
    f = jax.jit(angle)
    fd = [(float(f(p0.at[i].add(1e-4))) - float(f(p0.at[i].add(-1e-4)))) / 2e-4 for i in range(3)]
    np.testing.assert_allclose(grad, fd, rtol=0.02)


# ------------------------------------------------------------------ command line


@pytest.mark.parametrize("argv,message", [
    (["sweep", "--rheology", "nonlocal", "--u-stop", "0"], "u_stop must be > 0 m/s with --rheology nonlocal"),
    (["sweep", "--rheology", "nonlocal", "--A", "-0.1"], "A must be >= 0"),
    (["sweep", "--rheology", "nonlocal", "--t0", "-1"], "t0 must be >= 0"),
    (["sweep", "--rheology", "viscous"], "invalid choice"),
])
def test_cli_bad_nonlocal_input_exits_2_and_writes_nothing(argv, message, tmp_path, capsys):
    from granular_jax.cli import main

    out = tmp_path / "out"
    assert main(argv + ["--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err, err
    assert not out.exists()


def test_cli_quasi_static_prints_the_h_stop_angle(capsys):
    """`quasi-static --rheology nonlocal`: the angle where h = h_stop beside arctan mu_s and eq 7."""
    from granular_jax.cli import main

    assert main(["quasi-static", "--rheology", "nonlocal", "--h", "10,20"]) == 0
    lines = capsys.readouterr().out.splitlines()
    rows = [line.split() for line in lines[lines.index(next(x for x in lines if "theta(h = h_stop)" in x)) + 1:]]
    assert [float(r[0]) for r in rows] == [10.0, 20.0]
    for r in rows:
        assert float(r[1]) == pytest.approx(_theta_at_h_stop(float(r[0])), abs=1e-3)
        assert float(r[2]) == pytest.approx(np.rad2deg(np.arctan(0.274)), abs=1e-3)


def _ngf_angles(rheology, hs=(10.0, 20.0, 40.0), rate=1.0):
    """Start (u_t = 0.1 m/s) and stop (u_stop = 7e-4 m/s) angles made by the NGF model itself."""
    from granular_jax.continuum import SolverOptions
    from granular_jax.sweep import solve_batch

    rows = [dict(protocol=p, h_over_d=h, rate=rate, threshold=0.1 if p == "start" else 7e-4,
                 theta0=8.0 if p == "start" else 24.0) for p in ("start", "stop") for h in hs]
    cols = _batch(rows, mu_s=rheology.mu_s, beta=rheology.beta, A=rheology.A, t0=rheology.t0, g_min=rheology.g_min)
    th = solve_batch(cols, MAT, SolverOptions(n_cells=32), progress=False)["theta_deg"]
    return dict(h_over_d=np.array([r["h_over_d"] for r in rows]), d_m=np.full(len(rows), D),
                rate_deg_s=np.full(len(rows), rate), protocol=np.array([r["protocol"] for r in rows], dtype=object),
                theta_deg=th, u_t_m_s=np.array([r["threshold"] for r in rows]), theta_std_deg=np.full(len(rows), 0.05))


def test_debias_nonlocal_recovers_A_and_bic_prefers_it():
    """Angles made by the NGF model (A = 0.48; h = 10, 20, 40 d, 1 deg/s, start and stop, sigma =
    0.05 deg): the nonlocal fit from A = 0.3 recovers mu_s, beta and A, and its BIC is far below the
    local fit's (benchmarks/bench_continuum.py --nonlocal runs the same case)."""
    from granular_jax.continuum import SolverOptions
    from granular_jax.debias import debias

    data = _ngf_angles(Nonlocal())
    opt = SolverOptions(n_cells=32)
    ngf = debias(data, options=opt, model="nonlocal", x0=dict(A=0.3))
    loc = debias(data, options=opt, model="local")
    assert ngf.fit.values["A"] == pytest.approx(0.48, rel=0.02)
    assert ngf.mu_s == pytest.approx(0.274, rel=0.01) and ngf.beta == pytest.approx(0.93, rel=0.05)
    assert ngf.bic < loc.bic - 10
    with pytest.raises(ValueError, match="stop rows must be > 0"):
        debias(dict(data, u_t_m_s=np.where(data["protocol"] == "stop", 0.0, 0.1)), model="nonlocal")


def test_cli_debias_nonlocal_needs_a_stop_threshold(tmp_path, capsys):
    from granular_jax.cli import main

    data = tmp_path / "angles.csv"
    data.write_text("h_over_d,d_m,rate_deg_s,protocol,theta_deg,u_t_m_s\n20,0.00075,1,start,17.5,0.1\n"
                    "20,0.00075,1,stop,14.9,\n40,0.00075,1,start,17.0,0.1\n")
    out = tmp_path / "out"
    assert main(["debias", "--data", str(data), "--out", str(out), "--model", "both"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "u_t_m_s of stop rows must be > 0" in err, err
    assert not out.exists()
