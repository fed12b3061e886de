"""The protocol: theta(t) of every kind of run, detection, the angle limit, table columns."""

import jax
import numpy as np
import pytest

from granular_jax.protocol import (
    STOP_U_DEM,
    THETA_LIMIT_DEG,
    Protocol,
    default_threshold,
    first_detection,
    past_limit,
    running_mean,
)


def test_theta_of_each_kind():
    t = np.array([0.0, 1.0, 2.5])
    np.testing.assert_allclose(np.rad2deg(Protocol.start(2.0).theta(t)), [8.0, 10.0, 13.0], rtol=1e-12)
    np.testing.assert_allclose(np.rad2deg(Protocol.stop(2.0).theta(t)), [24.0, 22.0, 19.0], rtol=1e-12)
    np.testing.assert_allclose(np.rad2deg(Protocol.constant(21.0).theta(t)), [21.0] * 3, rtol=1e-12)
    held = Protocol.start(2.0, hold=True)
    # holds theta(t_detect) = 8 + 2 * 1.5 = 11 deg after detection; a plain ramp ignores t_detect
    np.testing.assert_allclose(np.rad2deg(held.theta(t, 1.5)), [8.0, 10.0, 11.0], rtol=1e-12)
    np.testing.assert_allclose(np.rad2deg(Protocol.start(2.0).theta(t, 1.5)), [8.0, 10.0, 13.0], rtol=1e-12)
    assert float(Protocol.start(2.0).time_at(np.deg2rad(12.0))) == pytest.approx(2.0)
    assert float(Protocol.start(2.0).limit_time()) == pytest.approx((THETA_LIMIT_DEG - 8.0) / 2.0)
    assert float(Protocol.stop(2.0).limit_time()) == pytest.approx((24.0 + THETA_LIMIT_DEG) / 2.0)


def test_detection_function_signs():
    start, stop = Protocol.start(1.0, 0.1), Protocol.stop(1.0, 7e-4)
    assert float(start.crossing(0.05)) < 0 < float(start.crossing(0.2))
    assert float(stop.crossing(0.01)) < 0 < float(stop.crossing(-1e-3))  # a reversing layer is stopped
    assert bool(stop.detected(7e-4)) and bool(start.detected(0.1))
    assert not bool(Protocol.constant(24.0).detected(1e3))  # a fixed angle never detects
    assert default_threshold("stop", dem=True) == STOP_U_DEM and default_threshold("stop") == 0.0
    assert past_limit(-80.5) and not past_limit(79.0)


def test_columns_round_trip_and_batch():
    p = Protocol.from_columns(["start", "stop"], [1.0, 10.0], [0.1, 0.0], [8.0, 24.0])
    np.testing.assert_allclose(np.rad2deg(np.asarray(p.theta_dot)), [1.0, -10.0])
    one = jax.tree_util.tree_map(lambda a: a[1], p)
    assert one.columns() == dict(protocol="stop", rate_deg_s=pytest.approx(10.0), u_t_m_s=0.0,
                                 theta0_deg=pytest.approx(24.0))
    assert Protocol.constant(22.0).columns()["protocol"] == "steady"
    q = Protocol.of({k: getattr(Protocol.make("start", 3.0), k) for k in ("theta0", "theta_dot", "u_threshold",
                                                                          "is_stop")})
    assert float(q.theta_dot) == pytest.approx(np.deg2rad(3.0))
    with pytest.raises(ValueError, match="protocol must be one of"):
        Protocol.from_columns(["start", "slide"], [1.0, 1.0], [0.1, 0.1], [8.0, 8.0])
    with pytest.raises(ValueError, match="rate must be > 0"):
        Protocol.start(-1.0)


def test_first_detection_on_sampled_series():
    t = np.linspace(0.0, 1.0, 101)  # dt = 0.01 s
    u = np.where(t >= 0.5, 0.2, 0.0)  # steps to 0.2 m/s at t = 0.5 s
    # trailing mean over 0.03 s (3 samples): crosses 0.1 at the second sample of the plateau
    first, uw = first_detection(Protocol.start(1.0, 0.1), t, u, window_s=0.03)
    assert first.tolist() == [51] and uw[51] == pytest.approx(0.2 * 2 / 3)
    np.testing.assert_allclose(running_mean(u, t, 1e-9), u)  # a window shorter than a step: the samples
    # start: only samples from there on are tested; a tail with the window's history gives the same
    assert first_detection(Protocol.start(1.0, 0.1), t, u, window_s=0.03, start=60)[0].tolist() == [60]
    assert first_detection(Protocol.start(1.0, 0.1), t, u, window_s=0.03, start=30)[0].tolist() == [51]
    assert first_detection(Protocol.start(1.0, 0.1), t[45:], u[45:], window_s=0.03, start=5)[0].tolist() == [6]
    assert first_detection(Protocol.start(1.0, 0.1), t, u, window_s=0.03, start=len(t))[0].tolist() == [-1]
    # a batch of a start and a stop member, one never detected
    prot = Protocol.from_columns(["start", "stop"], [1.0, 1.0], [0.5, 1e-3], [8.0, 24.0])
    first, _ = first_detection(prot, t, np.stack([u, 0.3 - 0.3 * t], 1), window_s=0.0)
    assert first.tolist() == [-1, 100]


def test_at_start_holds_the_initial_angle():
    p = Protocol.stop(5.0, 7e-4, 25.0).at_start()
    np.testing.assert_allclose(np.rad2deg(np.asarray(p.theta(np.array([0.0, 3.0])))), [25.0, 25.0], rtol=1e-12)
    assert p.columns()["protocol"] == "steady" and not bool(p.detected(-1.0))


def test_every_kind_has_the_same_leaf_types_so_a_stage_change_does_not_retrace():
    """A jitted DEM chunk is keyed on its inputs' dtypes and weak types: start and stop
    protocols once had weakly typed angles (from Python floats) where constant ones were
    strong, so a ramp after a preflow of the same shapes compiled its chunk again."""
    kinds = (Protocol.start(1.0), Protocol.stop(10.0, STOP_U_DEM), Protocol.constant(24.0),
             Protocol.make("start", 2.0, 0.1, 8.0, hold=True))
    sigs = [jax.tree_util.tree_map(lambda a: (a.dtype, a.shape, a.weak_type), p) for p in kinds]
    assert all(s == sigs[0] for s in sigs[1:]), sigs
    assert not any(jax.tree_util.tree_leaves(jax.tree_util.tree_map(lambda a: a.weak_type, kinds[0])))
    f = jax.jit(lambda p: p.theta(0.5))
    for p in kinds:
        f(p)
    assert f._cache_size() == 1  # one trace for all four
