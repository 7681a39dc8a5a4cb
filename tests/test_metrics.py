"""Metrics: analytic cases and a cross-check against evo's APE/RPE."""

from __future__ import annotations

import numpy as np
import pytest

from pdr_core.evaluation import metrics as M
from pdr_core.io.sequence import Reference

RATE = 50.0


def _clock(duration_s: float, rate_hz: float = RATE) -> np.ndarray:
    return np.arange(int(round(duration_s * rate_hz)) + 1) / rate_hz


def _rot2(th: float) -> np.ndarray:
    return np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])


def _smooth_path(rng: np.random.Generator, t: np.ndarray) -> np.ndarray:
    """A random smooth horizontal path (N, 3) m: a sum of a few sinusoids per axis, z = 0."""
    p = np.zeros((len(t), 3))
    for ax in range(2):
        for _ in range(4):
            a, f, ph = rng.uniform(0.3, 2.0), rng.uniform(0.005, 0.2), rng.uniform(0, 2 * np.pi)
            p[:, ax] += a * np.sin(2 * np.pi * f * t + ph)
    return p


def _straight(t: np.ndarray, speed: float = 1.2) -> np.ndarray:
    p = np.zeros((len(t), 3))
    p[:, 0] = 3.0 + speed * t
    p[:, 1] = -1.0
    p[:, 2] = 1.5
    return p


def test_constant_offset_gives_ate_one_and_rte_zero():
    t = _clock(150.0)
    ref = _straight(t)
    est = ref + np.array([0.6, 0.8, 5.0])  # horizontal offset 1 m, vertical ignored
    ok = np.ones(len(t), bool)
    assert M.ate(t, est, ref, ok) == pytest.approx(1.0, abs=1e-12)
    assert M.rte(t, est, ref, ok) == pytest.approx(0.0, abs=1e-12)
    assert M.rte(t, est, ref, ok, window_s=10.0) == pytest.approx(0.0, abs=1e-12)


def test_trajectory_rotated_about_its_start():
    t = _clock(120.0)
    speed, th = 1.2, np.deg2rad(10.0)
    ref = _straight(t, speed)
    est = ref.copy()
    est[:, :2] = (ref[:, :2] - ref[0, :2]) @ _rot2(th).T + ref[0, :2]
    ok = np.ones(len(t), bool)
    chord = 2 * np.sin(th / 2)
    # error at t is chord * speed * t
    assert M.ate(t, est, ref, ok) == pytest.approx(chord * speed * np.sqrt(np.mean(t**2)), rel=1e-12)
    # every 60 s window displaces by speed * 60, rotated by th
    assert M.rte(t, est, ref, ok, 60.0) == pytest.approx(chord * speed * 60.0, rel=1e-12)
    assert M.rte(t, est, ref, ok, 10.0) == pytest.approx(chord * speed * 10.0, rel=1e-12)


def test_alignment_recovers_a_known_rigid_motion():
    rng = np.random.default_rng(3)
    t = _clock(80.0)
    ref = _smooth_path(rng, t)
    th, tr = 0.7, np.array([2.5, -4.0])
    # est is ref seen in another frame: ref = R est + tr
    est = ref.copy()
    est[:, :2] = (ref[:, :2] - tr) @ _rot2(th)
    ok = np.ones(len(t), bool)
    ok[1000:1500] = False
    ref_nan = ref.copy()
    ref_nan[~ok] = np.nan  # the reference holds NaN where not valid
    R2, t2 = M.align_2d(est, ref_nan, ok)
    np.testing.assert_allclose(R2, _rot2(th), atol=1e-12)
    np.testing.assert_allclose(t2, tr, atol=1e-10)
    assert M.ate(t, M.apply_2d(R2, t2, est), ref_nan, ok) < 1e-10
    # a plain rotation-about-z fit cannot do better than the truth: residual of a perturbed fit is larger
    est_noisy = est + rng.normal(scale=0.05, size=est.shape)
    R2n, t2n = M.align_2d(est_noisy, ref, np.ones(len(t), bool))
    best = M.ate(t, M.apply_2d(R2n, t2n, est_noisy), ref, np.ones(len(t), bool))
    for dth in (-0.01, 0.01):
        R_alt = R2n @ _rot2(dth)
        assert M.ate(t, M.apply_2d(R_alt, t2n, est_noisy), ref, np.ones(len(t), bool)) > best


def test_short_sequence_rte_is_scaled_to_the_window():
    t = _clock(30.0)
    ref = _straight(t)
    est = ref.copy()
    est[:, 0] += 0.01 * t  # 0.3 m of extra displacement over the 30 s
    ok = np.ones(len(t), bool)
    assert M.rte(t, est, ref, ok, 60.0) == pytest.approx(0.3 * 60.0 / 30.0, rel=1e-9)
    # the window runs from the first to the last valid sample
    ok[: int(5 * RATE)] = False
    assert M.rte(t, est, ref, ok, 60.0) == pytest.approx(0.25 * 60.0 / 25.0, rel=1e-9)


def test_rte_skips_windows_with_invalid_ends():
    t = _clock(200.0)
    rng = np.random.default_rng(5)
    ref = _smooth_path(rng, t)
    est = ref + np.array([1.0, 0.0, 0.0])
    ok = np.ones(len(t), bool)
    ok[3000:3500] = False
    est[3000:3500] = 1e6  # garbage where the reference is not valid must not count
    ref_nan = ref.copy()
    ref_nan[~ok] = np.nan
    assert M.rte(t, est, ref_nan, ok) == pytest.approx(0.0, abs=1e-9)
    assert M.ate(t, est, ref_nan, ok) == pytest.approx(1.0, abs=1e-12)


def test_velocity_of_a_uniform_circle():
    r, w = 2.0, 0.8  # m, rad/s
    t = _clock(40.0)
    p = np.stack([r * np.cos(w * t), r * np.sin(w * t), np.zeros_like(t)], axis=1)
    v, ok = M.velocity_h(t, p)
    h = 0.5
    k = int(h * RATE)
    assert not ok[:k].any() and not ok[-k:].any() and ok[k:-k].all()
    # the central difference of a circle is the tangent scaled by the chord ratio sin(w h) / (w h)
    speed = r * np.sin(w * h) / h
    tang = np.stack([-np.sin(w * t), np.cos(w * t)], axis=1)
    np.testing.assert_allclose(v[ok], speed * tang[ok], atol=1e-9)
    assert np.isnan(v[~ok]).all()
    # an estimate on a circle twice as fast has a known velocity error
    p2 = np.stack([r * np.cos(2 * w * t), r * np.sin(2 * w * t), np.zeros_like(t)], axis=1)
    v2, _ = M.velocity_h(t, p2)
    allv = np.ones(len(t), bool)
    want = np.sqrt(np.mean(np.sum((v2[ok] - v[ok]) ** 2, axis=1)))
    assert M.velocity_rmse(t, p2, p, allv) == pytest.approx(want, rel=1e-12)
    assert M.velocity_rmse(t, p, p, allv) == pytest.approx(0.0, abs=1e-12)


def test_distance_of_a_circle():
    r, w = 3.0, 2 * np.pi / 20.0  # one turn in 20 s
    t = _clock(60.0)
    p = np.stack([r * np.cos(w * t), r * np.sin(w * t), 0.1 * t], axis=1)
    ok = np.ones(len(t), bool)
    chord = 2 * r * np.sin(w * 1.0 / 2)
    assert M.distance_travelled(t, p, ok) == pytest.approx(60 * chord, rel=1e-12)
    # close to the circumference (3 turns) as it should be
    assert M.distance_travelled(t, p, ok) == pytest.approx(3 * 2 * np.pi * r, rel=0.01)
    # an estimate on a circle of radius 1.1 r overestimates the distance by 10 %
    p_big = p.copy()
    p_big[:, :2] *= 1.1
    assert M.distance_error(t, p_big, p, ok) == pytest.approx(0.1, rel=1e-9)
    # a segment with an invalid end is dropped: second 10 to 11 excluded
    ok[int(10 * RATE)] = False
    assert M.distance_travelled(t, p, ok) == pytest.approx(58 * chord, rel=1e-12)


def _evo_pair(t, p_ref, p_est):
    from evo.core.trajectory import PoseTrajectory3D

    q = np.tile([1.0, 0.0, 0.0, 0.0], (len(t), 1))
    z = lambda p: np.column_stack([p[:, 0], p[:, 1], np.zeros(len(p))])  # noqa: E731
    return (
        PoseTrajectory3D(positions_xyz=z(p_ref), orientations_quat_wxyz=q, timestamps=t),
        PoseTrajectory3D(positions_xyz=z(p_est), orientations_quat_wxyz=q, timestamps=t),
    )


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ate_and_rte_match_evo(seed):
    from evo.core import metrics as em
    from evo.core import sync

    rng = np.random.default_rng(seed)
    t = _clock(130.0, rate_hz=20.0)
    ref = _smooth_path(rng, t)
    est = _smooth_path(rng, t) * 0.3 + ref
    est[:, 2] = rng.normal(size=len(t))  # z differs: ours is horizontal, evo's gets z = 0
    traj_ref, traj_est = _evo_pair(t, ref, est)
    traj_ref, traj_est = sync.associate_trajectories(traj_ref, traj_est)
    ok = np.ones(len(t), bool)

    ape = em.APE(em.PoseRelation.translation_part)
    ape.process_data((traj_ref, traj_est))
    assert M.ate(t, est, ref, ok) == pytest.approx(ape.get_statistic(em.StatisticsType.rmse), abs=1e-9)

    for window_s in (60.0, 10.0):
        delta = int(round(window_s * 20.0))
        rpe = em.RPE(em.PoseRelation.translation_part, delta=delta, delta_unit=em.Unit.frames, all_pairs=True)
        rpe.process_data((traj_ref, traj_est))
        assert len(rpe.error) == len(t) - delta
        ours = M.rte(t, est, ref, ok, window_s)
        assert ours == pytest.approx(rpe.get_statistic(em.StatisticsType.rmse), abs=1e-9)
        assert ours > 0.1  # the comparison is not between two zeros


def test_evaluate_on_a_reference():
    t = _clock(100.0)
    rng = np.random.default_rng(9)
    ref = _smooth_path(rng, t)
    # the reference at 100 Hz with a long gap in the middle, on the same phone clock
    t_gt = np.arange(0, 100.0 + 1e-9, 0.01)
    p_gt = np.stack([np.interp(t_gt, t, ref[:, j]) for j in range(3)], axis=1)
    valid = np.ones(len(t_gt), bool)
    valid[4000:5000] = False  # 10 s without tracking
    p_gt[~valid] = np.nan
    q_gt = np.tile([1.0, 0.0, 0.0, 0.0], (len(t_gt), 1))
    q_gt[~valid] = np.nan
    gt = Reference(t_gt, p_gt, q_gt, valid)

    est = ref + np.array([0.0, 1.0, 0.0])
    out = M.evaluate(t, est, gt)
    assert set(out) == {
        "ate", "rte", "ate_aligned", "rte_aligned", "rte_10s", "vel_rmse",
        "dist_err", "dist_ref_m", "duration_s", "valid_fraction", "fit_yaw_rad", "fit_tx_m", "fit_ty_m",
    }  # fmt: skip
    assert out["ate"] == pytest.approx(1.0, abs=1e-9)
    assert out["rte"] == pytest.approx(0.0, abs=1e-9)
    assert out["rte_10s"] == pytest.approx(0.0, abs=1e-9)
    assert out["ate_aligned"] == pytest.approx(0.0, abs=1e-9)
    # the fit the aligned figures apply: the estimate moved 1 m back along y, not turned
    assert (out["fit_yaw_rad"], out["fit_tx_m"], out["fit_ty_m"]) == pytest.approx((0.0, 0.0, -1.0), abs=1e-9)
    assert out["vel_rmse"] == pytest.approx(0.0, abs=1e-9)
    assert out["dist_err"] == pytest.approx(0.0, abs=1e-9)
    assert out["duration_s"] == pytest.approx(100.0)
    assert out["valid_fraction"] == pytest.approx(0.9, abs=0.005)
    assert out["dist_ref_m"] > 5.0

    # a rotated estimate is penalised plainly but not after alignment
    est_rot = ref.copy()
    est_rot[:, :2] = ref[:, :2] @ _rot2(0.3).T + 2.0
    out = M.evaluate(t, est_rot, gt)
    assert out["ate"] > 1.0 and out["rte_10s"] > 0.1
    assert out["ate_aligned"] < 1e-9 and out["rte_aligned"] < 1e-9


def test_evaluate_aligned_figures_are_those_of_apply_2d_bit_for_bit():
    """evaluate's aligned figures (the horizontal part of the alignment, computed in place) are those of the
    aligned estimate apply_2d gives, bit for bit, on a turned, shifted and noisy estimate with NaN rows."""
    t = _clock(100.0)
    rng = np.random.default_rng(4)
    ref = _smooth_path(rng, t)
    gt = Reference(t.copy(), ref.copy(), np.tile([1.0, 0.0, 0.0, 0.0], (len(t), 1)), np.ones(len(t), bool))
    est = ref.copy()
    est[:, :2] = ref[:, :2] @ _rot2(0.4).T + np.array([3.0, -1.5]) + 0.2 * rng.normal(size=(len(t), 2))
    est[500:520] = np.nan
    out = M.evaluate(t, est, gt)
    p_ref, _, valid = M.gt_on_clock(gt, t, orientations=False)
    valid &= M._finite_rows(est)
    R2, t2 = M.align_2d(est, p_ref, valid)
    p_al = M.apply_2d(R2, t2, est)
    assert out["ate_aligned"] == M.ate(t, p_al, p_ref, valid) and out["rte_aligned"] == M.rte(t, p_al, p_ref, valid, M.RTE_WINDOW_S)
    assert np.array_equal(M._apply_2d_h(R2, t2, est), p_al[:, :2], equal_nan=True)
    assert out["ate_aligned"] > 0.1


def test_nothing_valid_gives_nan():
    t = _clock(20.0)
    p = _straight(t)
    none = np.zeros(len(t), bool)
    assert np.isnan(M.ate(t, p, p, none))
    assert np.isnan(M.rte(t, p, p, none))
    assert np.isnan(M.velocity_rmse(t, p, p, none))
    assert np.isnan(M.distance_error(t, p, p, none))
