"""Contact law (paper eqs A3-A5) against analytic results."""

import jax.numpy as jnp
import numpy as np
import pytest

from granular_jax.dem.contact import contact_forces
from granular_jax.dem.system import Law


LAW = Law(k_n=1.0e6, k_t=5.0e5, gamma_n=0.0, gamma_t=0.0, mu_p=0.5, dt=1e-5)


def _one(dx, dz, dux, duz, w_sum, shear, law=LAW, r_sum=1.0, m_eff=0.25):
    a = [jnp.asarray([v], jnp.float64) for v in (dx, dz, dux, duz, w_sum, r_sum, m_eff, shear)]
    return contact_forces(*a, jnp.asarray([True]), law)


def test_normal_force_repulsive_along_minus_n():
    fx, fz, ft, s, touch, sl = _one(0.999, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert bool(touch[0]) and not bool(sl[0])
    np.testing.assert_allclose(fx[0], -LAW.k_n * 1e-3, rtol=1e-10)  # pushes i away from j
    assert float(fz[0]) == 0.0 and float(ft[0]) == 0.0


def test_no_force_when_separated_and_history_reset():
    fx, fz, ft, s, touch, _ = _one(1.001, 0.0, 0.0, 0.1, 0.0, 0.3)
    assert not bool(touch[0]) and float(fx[0]) == 0.0 and float(s[0]) == 0.0


def test_sticking_contact_obeys_kt_then_slides_at_coulomb():
    """j at +x of i moves in -z (tangent tau = (0, -1)): s grows by v dt per step, f_t = k_t s
    exactly while below mu |f_n|; beyond it f_t = mu |f_n| and the spring is reset to it."""
    delta, v = 1e-3, 1.0
    fn = LAW.k_n * delta
    s = 0.0
    fts, ss = [], []
    for _ in range(400):
        fx, fz, ft, snew, _, sl = _one(1 - delta, 0.0, 0.0, -v, 0.0, s)
        s = float(snew[0])
        fts.append(float(ft[0]))
        ss.append((s, bool(sl[0]), float(fz[0])))
    n_stick = int(LAW.mu_p * fn / (LAW.k_t * v * LAW.dt))  # steps before the limit
    for k in range(n_stick - 1):
        np.testing.assert_allclose(fts[k], LAW.k_t * v * LAW.dt * (k + 1), rtol=1e-9)
        assert not ss[k][1]
        np.testing.assert_allclose(ss[k][2], -fts[k], rtol=1e-12)  # f on i is along tau = -z
    for k in range(n_stick + 2, 400):
        assert ss[k][1]
        np.testing.assert_allclose(fts[k], LAW.mu_p * fn, rtol=1e-12)
        np.testing.assert_allclose(ss[k][0], LAW.mu_p * fn / LAW.k_t, rtol=1e-12)


def test_rolling_without_slip_has_no_tangential_velocity():
    """A grain i rolling on j at rest: contact-point velocity zero means no spring growth.
    i at origin, j at +z below? take j at -z (n = (0,-1), tau = (-1, 0)); i moves +x with
    omega such that its bottom point is at rest: u = -R w tau... checked via v_t = 0."""
    r = 0.5
    u = 0.3
    w = u / r  # rolling in +x over a floor below: omega about +y is positive for +x motion? see below
    # y x (-z) = -(y x z) = -x, so tau = (-1, 0). Contact point of i: u_i + w_i y x (R n) = u + w R tau.
    # It is at rest when u_x - w R = 0 -> w = u / R.
    fx, fz, ft, s, touch, _ = _one(0.0, -0.999, -u, 0.0, r * w, 0.0)
    assert bool(touch[0])
    assert abs(float(s[0])) < 1e-15


def test_torque_sign_and_antisymmetry():
    """Swapping i and j negates the force, keeps s and the tangential scalar force."""
    args = (0.6, 0.79, 0.1, -0.3, 0.05, 1e-4)
    fx1, fz1, ft1, s1, _, _ = _one(*args)
    dx, dz, dux, duz, w, sh = args
    fx2, fz2, ft2, s2, _, _ = _one(-dx, -dz, -dux, -duz, w, sh)
    assert float(fx1[0]) == -float(fx2[0]) and float(fz1[0]) == -float(fz2[0])
    assert float(s1[0]) == float(s2[0]) and float(ft1[0]) == float(ft2[0])


@pytest.mark.parametrize("gamma", [0.0, 2000.0])
def test_damping_force_opposes_approach(gamma):
    law = Law(k_n=1e6, k_t=5e5, gamma_n=gamma, gamma_t=0.0, mu_p=0.5, dt=1e-5)
    fx, *_ = _one(0.999, 0.0, -1.0, 0.0, 0.0, 0.0, law=law)
    np.testing.assert_allclose(fx[0], -(law.k_n * 1e-3 + gamma * 0.25 * 1.0), rtol=1e-12)
