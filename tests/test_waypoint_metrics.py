"""Metrics at waypoints (sparse references) and the baselines of waypoint recordings, on analytic cases."""

from __future__ import annotations

import numpy as np
import pytest

from pdr_core.evaluation import baselines as B
from pdr_core.evaluation.metrics import WP_SPAN_TOL_S, aggregate_waypoint_metrics, fit_yaw_2d, waypoint_metrics, waypoints_in_span
from pdr_core.io.sequence import Sequence
from pdr_core.sim import SimConfig, simulate_walk


def _rot(yaw, v):
    c, s = np.cos(yaw), np.sin(yaw)
    v = np.atleast_2d(v)
    return np.stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1]], axis=1)


def _dense(t_wp, e_wp, rate=50.0, pad_s=1.0, z=0.7):
    """A dense estimate (N, 3) on a clock from ``t_wp[0] - pad_s`` to ``t_wp[-1] + pad_s`` at ``rate`` plus the
    waypoint times, linear between the knots ``e_wp`` at ``t_wp`` (interpolated at the waypoint times, it gives
    ``e_wp`` exactly)."""
    t = np.union1d(np.arange(t_wp[0] - pad_s, t_wp[-1] + pad_s, 1.0 / rate), t_wp)
    p = np.stack([np.interp(t, t_wp, e_wp[:, 0]), np.interp(t, t_wp, e_wp[:, 1]), np.full(len(t), z)], axis=1)
    return t, p


def _walk(k=9, seed=0):
    """Waypoint times (K,) s on no particular grid and positions (K, 3), z unknown (NaN)."""
    rng = np.random.default_rng(seed)
    t = 100.0 + np.cumsum(rng.uniform(2.0, 6.0, k))
    p = np.column_stack([np.cumsum(rng.normal(0, 4, k)), np.cumsum(rng.normal(0, 4, k)), np.full(k, np.nan)])
    p[:, :2] += [210.0, -35.0]
    return t, p


# --- the metrics -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("phi", [0.0, 0.4, -2.5, np.pi])
def test_rotated_and_translated_estimate(phi):
    # the estimate is the waypoint path rotated by phi about w_0 and moved by 17 m: the fit undoes the yaw exactly
    t_wp, w = _walk()
    b = w[:, :2] - w[0, :2]
    e = np.array([-5.0, 12.0]) + _rot(phi, b)
    t, p = _dense(t_wp, e)
    m = waypoint_metrics(t, p, t_wp, w)
    assert m["n_wp"] == len(t_wp)
    np.testing.assert_array_equal(m["wp_index"], np.arange(len(t_wp)))
    assert m["wp_rmse_aligned"] < 1e-9
    np.testing.assert_allclose(m["err_aligned_m"], 0.0, atol=1e-9)
    assert abs(np.angle(np.exp(1j * (m["yaw_rad"] + phi)))) < 1e-12
    # translated only: |R(phi) b - b| = 2 |sin(phi / 2)| |b|
    want = 2 * abs(np.sin(phi / 2)) * np.linalg.norm(b[1:], axis=1)
    np.testing.assert_allclose(m["err_abs_m"], want, rtol=0, atol=1e-9)
    assert m["wp_rmse_abs"] == pytest.approx(np.sqrt(np.mean(want**2)), abs=1e-9)
    assert abs(m["dist_err"]) < 1e-12
    assert m["seg_vel_rmse"] < 1e-9
    assert m["dist_ref_m"] == pytest.approx(np.sum(np.linalg.norm(np.diff(b, axis=0), axis=1)), rel=1e-12)
    assert m["duration_s"] == pytest.approx(t_wp[-1] - t_wp[0])


def test_scaled_estimate():
    # 1.2 times the waypoint path, rotated: distance error exactly 0.2, aligned error 0.2 |b_k|
    t_wp, w = _walk(seed=1)
    b = w[:, :2] - w[0, :2]
    e = w[0, :2] + 1.2 * _rot(0.9, b)
    t, p = _dense(t_wp, e)
    m = waypoint_metrics(t, p, t_wp, w)
    assert m["dist_err"] == pytest.approx(0.2, abs=1e-12)
    assert m["yaw_rad"] == pytest.approx(-0.9, abs=1e-12)
    np.testing.assert_allclose(m["err_aligned_m"], 0.2 * np.linalg.norm(b[1:], axis=1), atol=1e-9)
    # per segment the velocity error is 0.2 |w_k - w_{k-1}| / (t_k - t_{k-1})
    v = 0.2 * np.linalg.norm(np.diff(b, axis=0), axis=1) / np.diff(t_wp)
    assert m["seg_vel_rmse"] == pytest.approx(np.sqrt(np.mean(v**2)), abs=1e-12)


@pytest.mark.parametrize("extra_yaw", [0.0, 1.1])
def test_segment_velocity_by_hand(extra_yaw):
    # w = (0,0), (4,0), (8,0) at t = 0, 2, 6; e = (0,0), (5,2), (8,-1): the cross sums cancel, so the fitted yaw is
    # 0 and the segment errors are |(1,2)| / 2 and |(-1,-3)| / 4: RMS sqrt((5/4 + 10/16) / 2) = sqrt(0.9375).
    # The estimate turned about e_0 by extra_yaw changes the fitted yaw only.
    t_wp = np.array([0.0, 2.0, 6.0])
    w = np.array([[0.0, 0.0], [4.0, 0.0], [8.0, 0.0]]) + [3.0, -1.0]
    e = _rot(extra_yaw, np.array([[0.0, 0.0], [5.0, 2.0], [8.0, -1.0]])) + [40.0, 2.0]
    t, p = _dense(t_wp, e, rate=100.0)
    m = waypoint_metrics(t, p[:, :2], t_wp, w)
    assert m["yaw_rad"] == pytest.approx(-extra_yaw, abs=1e-12)
    assert m["seg_vel_rmse"] == pytest.approx(np.sqrt(0.9375), abs=1e-12)
    np.testing.assert_allclose(m["err_aligned_m"], [np.sqrt(5.0), 1.0], atol=1e-12)
    assert m["wp_rmse_aligned"] == pytest.approx(np.sqrt(3.0), abs=1e-12)
    assert m["dist_err"] == pytest.approx((np.sqrt(29.0) + np.sqrt(18.0)) / 8.0 - 1.0, abs=1e-12)
    if extra_yaw == 0.0:
        assert m["wp_rmse_abs"] == pytest.approx(m["wp_rmse_aligned"], abs=1e-12)


def test_closed_form_yaw_is_the_minimiser():
    rng = np.random.default_rng(5)
    a = rng.normal(0, 5, (12, 2))
    b = _rot(2.2, a) + rng.normal(0, 3, (12, 2))  # far from a perfect rotation
    c = rng.uniform(0.1, 3.0, 12)
    grid = np.linspace(-np.pi, np.pi, 400_001)
    cg, sg = np.cos(grid)[:, None], np.sin(grid)[:, None]
    cost = np.sum(c * ((cg * a[:, 0] - sg * a[:, 1] - b[:, 0]) ** 2 + (sg * a[:, 0] + cg * a[:, 1] - b[:, 1]) ** 2), axis=1)
    yaw = fit_yaw_2d(a, b, c)
    step = grid[1] - grid[0]
    assert abs(np.angle(np.exp(1j * (yaw - grid[np.argmin(cost)])))) <= step
    r = _rot(yaw, a) - b
    assert np.sum(c * np.sum(r**2, axis=1)) <= cost.min() + 1e-9
    # an estimate that never moves: every yaw is as good, 0 by convention
    assert fit_yaw_2d(np.zeros((3, 2)), b[:3]) == 0.0


def test_weights():
    t_wp, w = _walk(k=10, seed=2)
    b = w[:, :2] - w[0, :2]
    rng = np.random.default_rng(3)
    e = w[0, :2] + _rot(0.3, b) + rng.normal(0, 1.0, b.shape) * (np.arange(10) > 0)[:, None]
    e_out = e.copy()
    e_out[6] += [60.0, -45.0]  # a wild fix at waypoint 6
    t, p = _dense(t_wp, e_out)
    c = np.ones(10)
    c[6] = 1e-14
    m = waypoint_metrics(t, p, t_wp, w, weights=c)
    keep = np.arange(10) != 6
    # without the wild fix (its neighbours' segments change, so compare the fit and the RMS at waypoints)
    t2, p2 = _dense(t_wp[keep], e[keep])
    ref = waypoint_metrics(t2, p2, t_wp[keep], w[keep])
    assert m["yaw_rad"] == pytest.approx(ref["yaw_rad"], abs=1e-9)
    assert m["wp_rmse_aligned"] == pytest.approx(ref["wp_rmse_aligned"], abs=1e-9)
    assert m["wp_rmse_abs"] == pytest.approx(ref["wp_rmse_abs"], abs=1e-9)
    # unweighted, the wild fix moves both
    plain = waypoint_metrics(t, p, t_wp, w)
    assert abs(plain["yaw_rad"] - ref["yaw_rad"]) > 0.05 and plain["wp_rmse_aligned"] > 5 * ref["wp_rmse_aligned"]
    # the per-waypoint errors are not weighted; the weights act through their ratios only
    assert m["err_aligned_m"][5] > 50.0
    c2 = rng.uniform(0.5, 2.0, 10)
    m1, m2 = waypoint_metrics(t, p, t_wp, w, weights=c2), waypoint_metrics(t, p, t_wp, w, weights=1e4 * c2)
    for k in ("yaw_rad", "wp_rmse_aligned", "wp_rmse_abs", "seg_vel_rmse"):
        assert m1[k] == pytest.approx(m2[k], rel=1e-12)
    # a weighted RMS by hand: sqrt(sum c e^2 / sum c) over k >= 1
    assert m1["wp_rmse_abs"] == pytest.approx(np.sqrt(np.sum(c2[1:] * m1["err_abs_m"] ** 2) / np.sum(c2[1:])), rel=1e-12)
    # the segment weights c_{k-1} c_k / (c_{k-1} + c_k)
    de, dw = np.diff(e_out, axis=0), np.diff(w[:, :2], axis=0)
    v = np.linalg.norm(_rot(m1["yaw_rad"], de) - dw, axis=1) / np.diff(t_wp)
    cs = c2[:-1] * c2[1:] / (c2[:-1] + c2[1:])
    assert m1["seg_vel_rmse"] == pytest.approx(np.sqrt(np.sum(cs * v**2) / np.sum(cs)), rel=1e-12)
    with pytest.raises(ValueError, match="weights"):
        waypoint_metrics(t, p, t_wp, w, weights=np.ones(9))
    with pytest.raises(ValueError, match="non-negative"):
        waypoint_metrics(t, p, t_wp, w, weights=-c2)


def test_waypoints_outside_the_span_or_unknown_are_dropped():
    t_wp, w = _walk(k=8, seed=4)
    b = w[:, :2] - w[0, :2]
    e = w[0, :2] + _rot(0.5, b)
    t = np.union1d(np.linspace(t_wp[1], t_wp[6], 3001), t_wp[1:7])  # the estimate covers waypoints 1 to 6 exactly
    p = np.stack([np.interp(t, t_wp, e[:, 0]), np.interp(t, t_wp, e[:, 1])], axis=1)
    w_bad = w.copy()
    w_bad[3, 1] = np.nan
    for tol in (0.0, WP_SPAN_TOL_S):
        m = waypoint_metrics(t, p, t_wp, w_bad, span_tol_s=tol)
        np.testing.assert_array_equal(m["wp_index"], [1, 2, 4, 5, 6])
        assert m["wp_rmse_aligned"] < 1e-9  # the anchor is waypoint 1 now
        assert len(m["err_aligned_m"]) == 4
    # a tap 0.3 s before the first sample counts by default (the estimate held at its start), not strictly
    t_wp2 = t_wp.copy()
    t_wp2[0] = t[0] - 0.3
    np.testing.assert_array_equal(waypoint_metrics(t, p, t_wp2, w)["wp_index"], [0, 1, 2, 3, 4, 5, 6])
    np.testing.assert_array_equal(waypoints_in_span(t, p, t_wp2, w, span_tol_s=0.0), [False] + [True] * 6 + [False])
    m = waypoint_metrics(t, p, t_wp2, w)
    # held: e_0 = e_1 = the first sample, so the error at waypoint 1 is |w_1 - w_0|
    assert m["err_abs_m"][0] == pytest.approx(np.linalg.norm(w[1, :2] - w[0, :2]), abs=1e-12)
    assert m["err_aligned_m"][0] == pytest.approx(np.linalg.norm(w[1, :2] - w[0, :2]), abs=1e-12)
    # a run that stopped: NaN rows from the middle of segment 4-5 on drop waypoints 5 and 6
    p_stop = p.copy()
    p_stop[t > 0.5 * (t_wp[4] + t_wp[5])] = np.nan
    np.testing.assert_array_equal(waypoint_metrics(t, p_stop, t_wp, w)["wp_index"], [1, 2, 3, 4])


@pytest.mark.parametrize("k_inside", [0, 1])
def test_too_few_waypoints_give_nan(k_inside):
    t = np.arange(0.0, 10.0, 0.02)
    p = np.zeros((len(t), 3))
    t_wp = np.array([-5.0, 5.0, 20.0])[: 2 + k_inside] if k_inside else np.array([-5.0, 20.0])
    w = np.ones((len(t_wp), 2))
    m = waypoint_metrics(t, p, t_wp, w)
    assert m["n_wp"] == k_inside
    for k in ("wp_rmse_aligned", "wp_rmse_abs", "dist_err", "seg_vel_rmse", "yaw_rad", "dist_ref_m", "duration_s"):
        assert np.isnan(m[k]), k
    assert len(m["err_aligned_m"]) == 0 and len(m["err_abs_m"]) == 0
    empty = waypoint_metrics(t, p, np.zeros(0), np.zeros((0, 2)))
    assert empty["n_wp"] == 0 and np.isnan(empty["wp_rmse_aligned"])
    # the aggregate of such recordings is NaN too
    agg = aggregate_waypoint_metrics([m, empty])
    assert agg["n_recordings"] == 2 and agg["n_evaluated"] == 0 and agg["n_wp_errors"] == 0
    assert np.isnan(agg["wp_rmse_aligned"]) and np.isnan(agg["wp_p75_abs"])


def test_one_interval_is_not_a_score():
    """Two waypoints give one interval, which the yaw fit matches exactly: no score; a third gives one."""
    t_wp = np.array([1.0, 4.0, 8.0])
    w = np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 4.0]])
    e = np.array([[0.0, 0.0], [0.0, 3.0], [-4.0, 3.0]])  # the walk turned by 90 degrees: the fit undoes it
    t, p = _dense(t_wp, e)
    one = waypoint_metrics(t, p, t_wp[:2], w[:2])
    assert one["n_wp"] == 2 and np.isnan(one["wp_rmse_aligned"]) and np.isnan(one["dist_err"]) and len(one["err_abs_m"]) == 0
    two = waypoint_metrics(t, p, t_wp, w)
    assert two["wp_rmse_aligned"] == pytest.approx(0.0, abs=1e-9) and two["wp_rmse_abs"] > 3.0
    assert two["dist_err"] == pytest.approx(0.0, abs=1e-12)


def test_bad_input():
    t = np.arange(0.0, 10.0, 0.1)
    p = np.zeros((len(t), 2))
    with pytest.raises(ValueError, match="strictly increasing"):
        waypoint_metrics(t[::-1], p, np.array([1.0, 2.0]), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="waypoint times"):
        waypoint_metrics(t, p, np.array([1.0, 2.0, 2.0]), np.zeros((3, 2)))
    with pytest.raises(ValueError, match="shape"):
        waypoint_metrics(t, p, np.array([1.0, 2.0]), np.zeros((2, 4)))
    with pytest.raises(ValueError, match="t_wp_s"):
        waypoint_metrics(t, p, np.array([1.0, 2.0, 3.0]), np.zeros((2, 2)))


def test_aggregate():
    def rec(err_al, err_abs, **kw):
        r = {"wp_rmse_aligned": 1.0, "wp_rmse_abs": 2.0, "dist_err": 0.0, "seg_vel_rmse": 0.5}
        r.update(kw, err_aligned_m=np.asarray(err_al, float), err_abs_m=np.asarray(err_abs, float))
        return r

    res = [
        rec([1.0, 2.0, 3.0], [10.0, 20.0, 30.0], wp_rmse_aligned=1.0, dist_err=-0.2, seg_vel_rmse=0.3),
        rec([8.0, 4.0], [80.0, 40.0], wp_rmse_aligned=3.0, dist_err=0.1, seg_vel_rmse=0.5),
        rec([], [], wp_rmse_aligned=np.nan, wp_rmse_abs=np.nan, dist_err=np.nan, seg_vel_rmse=np.nan),
    ]
    a = aggregate_waypoint_metrics(res)
    assert a["n_recordings"] == 3 and a["n_evaluated"] == 2 and a["n_wp_errors"] == 5
    assert a["wp_rmse_aligned"] == pytest.approx(2.0)
    assert a["wp_rmse_abs"] == pytest.approx(2.0)
    assert a["dist_err"] == pytest.approx(-0.05)
    assert a["mean_abs_dist_err"] == pytest.approx(0.15)
    assert a["seg_vel_rmse"] == pytest.approx(0.4)
    # the 75th percentile of the pooled {1, 2, 3, 4, 8}: the 4th smallest (per recording 2.5 and 7: not their mean)
    assert a["wp_p75_aligned"] == pytest.approx(4.0, abs=1e-12)
    assert a["wp_p75_abs"] == pytest.approx(40.0, abs=1e-12)
    # linear interpolation between order statistics: {1, 2, 3, 4} gives 3 + 0.25 (4 - 3)
    assert aggregate_waypoint_metrics([rec([1.0, 2.0], [1.0]), rec([3.0, 4.0], [2.0])])["wp_p75_aligned"] == pytest.approx(3.25, abs=1e-12)
    # the same from real per-recording results: pooled, not averaged per recording
    t_wp, w = _walk(k=5, seed=6)
    t, p = _dense(t_wp, w[:, :2] + [[0, 0], [1, 0], [0, 2], [3, 0], [0, 4]])
    m = waypoint_metrics(t, p, t_wp, w)
    b = aggregate_waypoint_metrics([m, m])
    assert b["wp_p75_abs"] == pytest.approx(np.percentile(np.tile([1.0, 2.0, 3.0, 4.0], 2), 75), abs=1e-9)


# --- baselines of waypoint recordings ---------------------------------------------------------------------


def test_standing_still_at_the_first_waypoint():
    t_wp, w = _walk(k=7, seed=7)
    t = np.arange(t_wp[0] - 0.2, t_wp[-1] + 3.0, 0.02)  # the first tap just before the first sample
    p = B.standing_still_waypoints(t, t_wp, w)
    assert p.shape == (len(t), 3)
    np.testing.assert_array_equal(p, np.tile([w[0, 0], w[0, 1], 0.0], (len(t), 1)))  # z unknown: 0
    w3 = w.copy()
    w3[:, 2] = 4.5
    np.testing.assert_array_equal(B.standing_still_waypoints(t, t_wp, w3)[:, 2], 4.5)
    m = waypoint_metrics(t, p, t_wp, w)
    b = w[:, :2] - w[0, :2]
    r = np.sqrt(np.mean(np.sum(b[1:] ** 2, axis=1)))
    assert m["wp_rmse_aligned"] == pytest.approx(r, abs=1e-12)
    assert m["wp_rmse_abs"] == pytest.approx(r, abs=1e-12)
    assert m["dist_err"] == -1.0 and m["yaw_rad"] == 0.0
    v = np.linalg.norm(np.diff(b, axis=0), axis=1) / np.diff(t_wp)
    assert m["seg_vel_rmse"] == pytest.approx(np.sqrt(np.mean(v**2)), abs=1e-12)
    # a waypoint long before the first sample is not w_0: the next one is
    t_early = np.concatenate([[t[0] - 10.0], t_wp])
    np.testing.assert_array_equal(B.standing_still_waypoints(t, t_early, np.vstack([[-50.0, 7.0, 0.0], w]))[0], [w[0, 0], w[0, 1], 0.0])
    # no waypoint inside the span: no w_0 to stand at
    with pytest.raises(ValueError, match="no waypoint"):
        B.standing_still_waypoints(t, t_wp + 1e3, w)


def _sim_waypoints(seed, every_s=4.0, rate=50.0, first_s=5.0):
    """A simulated walk and waypoints from its reference every ``every_s`` from ``first_s`` (already walking)."""
    seq, _ = simulate_walk(SimConfig(placement="texting", seed=seed, rate_hz=rate, duration_s=120.0))
    k = np.arange(int(first_s * rate), len(seq), int(every_s * rate))
    w = seq.gt.p_m[k].copy()
    w[:, 2] = np.nan  # a floor plan: no height
    return seq, seq.t_s[k] + 0.0, w


def test_pdr_step_length_fitted_on_training_walks():
    # the simulated walker steps 1.3 m/s / 1.8 Hz = 0.722 m; the waypoints' chords (every 4 s) cut the corners
    # of the turns and the stop shortens a few steps: the fitted length lands 0.1% short (1% allowed)
    train = [_sim_waypoints(s) for s in (0, 1)]
    test = _sim_waypoints(3)
    step = SimConfig().speed_m_s / SimConfig().step_freq_hz
    L = B.fit_step_length(train, "constant")
    assert abs(L / step - 1.0) < 0.01
    # the fit makes the pooled training distance error zero (the track is linear in the constant)
    ms = [waypoint_metrics(s.t_s, B.step_heading_pdr_waypoints(s, tw, w, L, "constant"), tw, w) for s, tw, w in train]
    assert sum(m["dist_est_m"] for m in ms) / sum(m["dist_ref_m"] for m in ms) == pytest.approx(1.0, abs=1e-12)
    # held out: the distance within 2%, and far better than standing still once the map's yaw is fitted
    seq, tw, w = test
    for model, constant in (("constant", L), ("weinberg", B.fit_step_length(train))):
        p = B.step_heading_pdr_waypoints(seq, tw, w, constant, model)
        m = waypoint_metrics(seq.t_s, p, tw, w)
        assert abs(m["dist_err"]) < 0.02, model
        assert m["wp_rmse_aligned"] < 1.5, model
        assert m["seg_vel_rmse"] < 0.2, model
        # the track passes through w_0 at its time (5 s into the walk: not the track's start), z 0 (unknown)
        np.testing.assert_allclose([np.interp(tw[0], seq.t_s, p[:, j]) for j in range(2)], w[0, :2], atol=1e-9)
        assert np.linalg.norm(p[0, :2] - w[0, :2]) > 1.0
        np.testing.assert_array_equal(p[:, 2], 0.0)
    still = waypoint_metrics(seq.t_s, B.standing_still_waypoints(seq.t_s, tw, w), tw, w)
    assert still["wp_rmse_aligned"] > 10 * m["wp_rmse_aligned"]


def test_pdr_fit_needs_steps_and_the_phone_orientation():
    n = 3000
    t = np.arange(n) / 50.0
    q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    still = Sequence(t_s=t, gyro_rad_s=np.zeros((n, 3)), acc_lin_m_s2=np.zeros((n, 3)), q_device_wxyz=q, attrs={"rate_hz": 50.0}, name="still")
    tw, w = np.array([1.0, 20.0, 40.0]), np.array([[0.0, 0.0], [5.0, 0.0], [5.0, 5.0]])
    with pytest.raises(ValueError, match="no step"):
        B.fit_step_length([(still, tw, w)])
    # a recording with fewer than 2 waypoints in its span is skipped, not an error
    seq, tw2, w2 = _sim_waypoints(0)
    L = B.fit_step_length([(seq, tw2, w2), (still, np.array([500.0]), np.zeros((1, 2)))])
    assert L == pytest.approx(B.fit_step_length([(seq, tw2, w2)]), rel=1e-12)
    no_q = Sequence(t_s=t, gyro_rad_s=np.zeros((n, 3)), acc_lin_m_s2=np.zeros((n, 3)), attrs={"rate_hz": 50.0}, name="no-q")
    with pytest.raises(ValueError, match="q_device"):
        B.step_heading_pdr_waypoints(no_q, tw, w)
    with pytest.raises(ValueError, match="no waypoint"):
        B.step_heading_pdr_waypoints(still, tw + 1e3, w)
    with pytest.raises(ValueError, match="step_model"):
        B.step_heading_pdr_waypoints(still, tw, w, 0.7, "fixed")
