"""Reference-derived quantities on synthetic references with known answers."""

from __future__ import annotations

import numpy as np

from pdr_core.filter.lie import quat_to_rot, rot_to_quat
from pdr_core.evaluation.reference import (
    body_frame,
    body_velocity_target,
    gt_on_clock,
    reference_initial_state,
    rot_z,
    velocity_w,
)
from pdr_core.io.sequence import Reference, Sequence


def circle_reference(rate=60.0, T=30.0, r=2.0, w=0.5, jitter_m=0.0, seed=0):
    t = np.arange(0, T, 1 / rate)
    p = np.stack([r * np.cos(w * t), r * np.sin(w * t), 0.1 * np.sin(2 * t)], axis=1)
    p += np.random.default_rng(seed).normal(scale=jitter_m, size=p.shape)
    q = rot_to_quat(rot_z(w * t + np.pi / 2))
    return Reference(t, p, q, np.ones(len(t), bool))


def test_velocity_of_a_circle_with_jitter_and_gaps():
    gt = circle_reference(jitter_m=0.001)
    gt.valid[300:306] = False  # 0.1 s hole: bridged
    gt.valid[900:960] = False  # 1 s hole: left invalid
    gt.p_m[~gt.valid] = np.nan
    t = np.arange(1.0, 29.0, 1 / 200)
    v, ok = velocity_w(gt, t)
    w, r = 0.5, 2.0
    v_true = np.stack([-r * w * np.sin(w * t), r * w * np.cos(w * t), 0.2 * np.cos(2 * t)], axis=1)
    assert ok.mean() > 0.9
    bad_span = (t > 900 / 60 - 0.099) & (t < 959 / 60 + 0.099)  # invalid samples within +-h
    assert not ok[(t > 15.2) & (t < 15.8)].any()
    assert ok[(t > 300 / 60 - 0.05) & (t < 306 / 60 + 0.05)].all()
    err = np.linalg.norm(v[ok] - v_true[ok], axis=1)
    # centred difference over +-0.1 s: curvature error ~ r w^3 h^2 / 6 ~ 1e-4; jitter 1 mm -> ~7 mm/s
    assert np.sqrt(np.mean(err**2)) < 0.015
    assert not bad_span[ok].any()


def test_gt_on_clock_interpolates_and_masks():
    gt = circle_reference()
    gt.valid[600:700] = False
    gt.p_m[~gt.valid] = np.nan
    t = np.array([-1.0, 0.5, 600 / 60 + 0.5, 29.0, 40.0])
    p, q, ok = gt_on_clock(gt, t)
    np.testing.assert_array_equal(ok, [False, True, False, True, False])
    np.testing.assert_allclose(p[1, :2], [2 * np.cos(0.25), 2 * np.sin(0.25)], atol=2e-3)
    np.testing.assert_allclose(quat_to_rot(q[1]), rot_z(0.25 + np.pi / 2), atol=1e-6)
    assert np.isnan(p[2]).all() and np.isnan(q[4]).all()


def test_body_frame_and_target():
    v = np.array([[3.0, 4.0, -0.5], [0.0, -2.0, 0.0]])
    np.testing.assert_allclose(body_velocity_target(v), [[5.0, 0, -0.5], [2.0, 0, 0]])
    R = body_frame(v)
    np.testing.assert_allclose(R[0].T @ v[0], [5.0, 0, -0.5], atol=1e-12)
    np.testing.assert_allclose(R[1].T @ v[1], [2.0, 0, 0], atol=1e-12)


def test_reference_initial_state_skips_invalid_start():
    gt = circle_reference(rate=100.0)
    gt.valid[:150] = False
    gt.p_m[:150] = np.nan
    t = np.arange(0, 29.0, 1 / 200)
    seq = Sequence(t, np.zeros((len(t), 3)), np.zeros((len(t), 3)), gt=gt, attrs={"rate_hz": 200.0}, name="c")
    init = reference_initial_state(seq)
    assert 1.5 <= init.t_s <= 1.8
    np.testing.assert_allclose(init.R_wi @ init.R_bi, init.R_wb, atol=1e-12)
    # body x axis along the velocity, and the velocity has no lateral body component
    vb = init.R_wb.T @ init.v_w
    assert vb[0] > 0.9 and abs(vb[1]) < 1e-9
