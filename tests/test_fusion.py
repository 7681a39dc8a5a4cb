"""The velocity mode's fusion (pdr_core.model.steps, aids, fusion): the step measurement on simulated walks at every
rate, its Jacobian by finite differences, the consistency test and the network's speed set aside, the
magnetic-disturbance test, the verdict; and what the fusion is for, on a walk whose network reads the speed short."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from pdr_core.config import mode_defaults
from pdr_core.filter.iekf import retract
from pdr_core.filter.lie import rot_to_quat, so3_exp
from pdr_core.model import fusion
from pdr_core.model.aids import StepSpeed
from pdr_core.model.steps import step_windows
from pdr_core.sim import SimConfig, simulate_walk
from tests.test_velocity import _random_state


def _resampled(seq, rate_hz: float):
    """The accelerometer of a 200 Hz walk at ``rate_hz`` (every k-th sample)."""
    k = int(round(seq.rate_hz / rate_hz))
    return seq.acc_m_s2[::k]


@pytest.mark.parametrize("placement", ["hand", "pocket", "swinging"])
def test_steps_give_the_cadence_at_every_rate(placement):
    """The simulated walker steps at 1.8 steps/s: the windows that see walking give that cadence within 5%, at 25,
    50, 100 and 200 Hz alike, and the walk's start at rest gives zero velocity."""
    seq, truth = simulate_walk(SimConfig(duration_s=40.0, n_turns=2, placement=placement, seed=3))
    cfg = mode_defaults("velocity")
    cad = {}
    for rate in (25.0, 50.0, 100.0, 200.0):
        acc = _resampled(seq, rate)
        ends = np.arange(int(rate), len(acc), max(1, int(rate // 10)))
        st = step_windows(acc, ends, rate, cfg)
        assert st.walking.mean() > 0.6, (placement, rate, st.walking.mean())
        cad[rate] = float(np.median(st.cadence_hz[st.walking]))
        assert cad[rate] == pytest.approx(1.8, rel=0.05), (placement, rate, cad[rate])
        assert np.all(st.speed_m_s[st.walking] > 0) and np.all(np.isfinite(st.std_m_s[st.walking | st.still]))
    assert max(cad.values()) - min(cad.values()) < 0.1


def _step_windows_reference(acc_m_s2, ends, rate_hz, cfg):
    """step_windows as it was before its windows were cut from a sliding view and Weinberg's root taken at the steps
    only (2026-12-24): the reference its numbers must equal bit for bit."""
    from scipy.ndimage import convolve1d, maximum_filter1d, minimum_filter1d

    from pdr_core.model import steps as S

    acc = np.asarray(acc_m_s2, dtype=float)
    ends = np.asarray(ends, dtype=np.int64)
    rate = float(rate_hz)
    W = max(8, int(round(cfg.step_window_s * rate)))
    mag = np.linalg.norm(acc, axis=1)
    kern = S._hann(rate, S.STEP_LOWPASS_S)
    gap = max(1, int(round(S.STEP_MIN_INTERVAL_S * rate)))
    trough = max(2, int(round(S.TROUGH_S * rate)))
    edge = max(1, int(round(S.EDGE_S * rate)))
    idx = np.clip(ends[:, None] - (W - 1) + np.arange(W)[None, :], 0, None)
    x = mag[idx]
    sd = x.std(axis=1)
    x = x - x.mean(axis=1, keepdims=True)
    sm = convolve1d(x, kern, axis=1, mode="nearest")
    peak = (sm >= maximum_filter1d(sm, size=2 * gap + 1, axis=1, mode="nearest")) & (sm >= S.STEP_MIN_PEAK_M_S2)
    peak[:, 1:] &= sm[:, 1:] > sm[:, :-1]
    peak[:, W - edge :] = False
    peak[:, 0] = False
    low = minimum_filter1d(sm, size=trough, axis=1, mode="nearest", origin=(trough - 1) // 2)
    swing = sm - low
    peak &= swing >= S.STEP_MIN_SWING_M_S2
    n = peak.sum(axis=1)
    first = np.where(n > 0, np.argmax(peak, axis=1), 0)
    last = np.where(n > 0, W - 1 - np.argmax(peak[:, ::-1], axis=1), 0)
    span_s = (last - first) / rate
    with np.errstate(invalid="ignore", divide="ignore"):
        cad = np.where(n >= 2, (n - 1) / np.where(span_s > 0, span_s, np.nan), np.nan)
        quart = np.where(peak, np.maximum(swing, 0.0) ** 0.25, 0.0).sum(axis=1) / np.maximum(n, 1)
    length = cfg.step_weinberg_k * quart
    walk = (n >= 2) & (cad >= S.CADENCE_HZ[0]) & (cad <= S.CADENCE_HZ[1])
    st = (n == 0) & (sd < S.STILL_STD_M_S2)
    sp = np.where(walk, cad * length, np.where(st, 0.0, np.nan))
    std = np.where(walk, cfg.step_speed_std_m_s + cfg.step_speed_rel_std * np.nan_to_num(sp), np.where(st, cfg.step_still_std_m_s, np.nan))
    return S.StepWindows(sp, std, n, cad, walk, st)


@pytest.mark.parametrize("placement, rate", [("hand", 200.0), ("pocket", 200.0), ("swinging", 100.0), ("texting", 50.0), ("phoning", 25.0)])
def test_step_windows_equal_their_reference_bit_for_bit(placement, rate):
    """The step measurement on simulated walks (every carry, four rates; windows that reach before the first sample;
    more windows than one chunk) is the reference's (the code before its windows were cut from a sliding view)
    bit for bit."""
    from pdr_core.model import steps as S

    seq, _ = simulate_walk(SimConfig(duration_s=150.0, n_turns=3, n_stops=2, placement=placement, seed=8))
    acc = _resampled(seq, rate)
    ends = np.arange(3, len(acc), max(1, int(rate // 10)))
    assert len(ends) > S._CHUNK  # several chunks
    cfg = mode_defaults("velocity")
    got, want = step_windows(acc, ends, rate, cfg), _step_windows_reference(acc, ends, rate, cfg)
    for name in want.__dataclass_fields__:
        assert np.array_equal(getattr(got, name), getattr(want, name), equal_nan=True), name
    assert want.walking.any() and want.still.any()


def test_a_phone_at_rest_gives_zero_velocity_and_no_steps():
    rng = np.random.default_rng(0)
    acc = np.array([0.0, 0.0, 9.81]) + 0.02 * rng.normal(size=(2000, 3))
    st = step_windows(acc, np.arange(400, 2000, 20), 200.0, mode_defaults("velocity"))
    assert st.still.all() and not st.walking.any() and np.all(st.speed_m_s == 0.0) and st.n_steps.max() == 0


@pytest.mark.parametrize("still", [False, True])
def test_step_speed_jacobian_by_finite_differences(still):
    rng = np.random.default_rng(5)
    B = 4
    state = _random_state(B, rng)
    aid = StepSpeed(np.full((B, 1), 1.2), np.full((B, 1), 0.2), np.full((B, 1), not still), np.full((B, 1), still), 4.0)
    for j in range(aid.rows if still else 1):
        h, innovation, H, var = aid.predict(state.R_wi, state.v_w, 0, j)
        assert np.all(np.isfinite(innovation)) and np.all(var == pytest.approx(0.04))
        eps = 1e-6
        for i in range(18):
            dx = np.zeros((B, 18))
            dx[:, i] = eps
            sp, sm = retract(state, dx), retract(state, -dx)
            fd = (aid.predict(sp.R_wi, sp.v_w, 0, j)[0] - aid.predict(sm.R_wi, sm.v_w, 0, j)[0]) / (2 * eps)
            # h of the perturbed state, along the direction fixed at the estimate (what the linearisation assumes)
            if not still:
                a = np.stack([state.v_w[:, 0], state.v_w[:, 1], 0 * state.v_w[:, 0]], 1) / np.hypot(state.v_w[:, 0], state.v_w[:, 1])[:, None]
                fd = (np.einsum("bi,bi->b", a, sp.v_w) - np.einsum("bi,bi->b", a, sm.v_w)) / (2 * eps)
            np.testing.assert_allclose(fd, H[:, i], atol=1e-7, err_msg=f"row {j} column {i}")
        if not still:  # the norm's own derivative equals the fixed direction's at the estimate
            np.testing.assert_allclose(h, np.hypot(state.v_w[:, 0], state.v_w[:, 1]), rtol=1e-12)


def test_speed_set_aside_keeps_the_measured_vector_and_raises_only_its_speed_variance():
    rng = np.random.default_rng(2)
    E_ = 6
    y = np.zeros((E_, 3))
    y[:, :2] = rng.normal(size=(E_, 2))
    noise = np.abs(rng.normal(size=(E_, 3))) * 0.1
    R_il = so3_exp(rng.normal(size=(E_, 3)))
    lost = np.array([True, False, True, False, True, True])
    y2, n2, R2 = fusion.set_speed_aside(y, noise, R_il, lost, 100.0)
    np.testing.assert_allclose((R2 @ y2[:, :, None])[..., 0], (R_il @ y[:, :, None])[..., 0], atol=1e-12)  # the same vector
    np.testing.assert_array_equal(y2[~lost], y[~lost])
    assert np.all(n2[lost, 0] == 100.0) and np.all(y2[lost, 1] == 0.0)
    psi = np.arctan2(y[lost, 1], y[lost, 0])  # the lateral variance: the network's turned into its velocity's frame
    np.testing.assert_allclose(n2[lost, 1], np.sin(psi) ** 2 * noise[lost, 0] + np.cos(psi) ** 2 * noise[lost, 1], rtol=1e-12)
    np.testing.assert_array_equal(n2[lost, 2], noise[lost, 2])


def test_consistency_test_marks_a_persistently_short_network_and_pieces_agree():
    cfg = mode_defaults("velocity")
    E_ = 400  # 40 s at 10 Hz
    step = np.full(E_, 1.2)
    net = np.full(E_, 1.15)
    net[200:] = 0.7  # from 20 s the network reads 42% short
    walking = np.ones(E_, bool)
    lost, _ = fusion.lost_updates(net, step, walking, cfg, 0.1)
    assert not lost[:200].any()
    first = int(np.argmax(lost))
    assert 200 < first < 260 and lost[first:].all()
    # in pieces with the history carried: the same flags
    parts, h = [], None
    for a, b in ((0, 37), (37, 190), (190, 400)):
        part, h = fusion.lost_updates(net[a:b], step[a:b], walking[a:b], cfg, 0.1, h)
        parts.append(part)
    np.testing.assert_array_equal(np.concatenate(parts), lost)
    # not walking: never lost
    assert not fusion.lost_updates(net, step, np.zeros(E_, bool), cfg, 0.1)[0].any()


def test_disturbance_test_finds_a_heading_that_leaves_the_gyro():
    """A phone orientation that follows the gyro except for 10 s where its world frame turns by 60 deg (a magnet,
    12 deg per 2 s against the test's 8): the updates there are refused, the others not."""
    rate = 100.0
    n = 4000
    rng = np.random.default_rng(1)
    gyro = np.zeros((n, 3))
    gyro[:, 2] = 0.3 * np.sin(np.arange(n) / rate)
    gyro[:, :2] = 0.05 * rng.normal(size=(n, 2))
    R = np.empty((n, 3, 3))
    R[0] = np.eye(3)
    steps = so3_exp(gyro / rate)
    for k in range(n - 1):
        R[k + 1] = R[k] @ steps[k]
    turn = np.clip((np.arange(n) - 1500) / 1000.0, 0.0, 1.0) * np.radians(60.0)  # 6 deg/s between 15 and 25 s
    R_dev = so3_exp(np.stack([0 * turn, 0 * turn, turn], 1)) @ R
    ends = np.arange(20, n, 20)
    cfg = mode_defaults("velocity")
    bad = fusion.heading_disturbed(gyro, rot_to_quat(R_dev), ends, rate, np.zeros(3), cfg)
    t_e = ends / rate
    assert bad[(t_e > 17.5) & (t_e < 25)].all()
    assert not bad[(t_e < 14.5) | (t_e > 27.5)].any()
    # an orientation's own slow correction (2 deg/s for 10 s, 4 deg per 2 s: as undisturbed phones move about half
    # the time, docs/results.md) is not a disturbance
    slow = so3_exp(np.stack([0 * turn, 0 * turn, turn / 3.0], 1)) @ R
    assert not fusion.heading_disturbed(gyro, rot_to_quat(slow), ends, rate, np.zeros(3), cfg).any()
    # in pieces (each with the window's samples in front): the same
    piece = fusion.heading_disturbed(gyro[1000:], rot_to_quat(R_dev[1000:]), ends[ends >= 1200] - 1000, rate, np.zeros(3), cfg)
    np.testing.assert_array_equal(piece, bad[ends >= 1200])


def test_verdict_names_its_reasons():
    ok = {"speed_source": "fused", "duration_s": 60.0, "walking_fraction": 0.9, "network_set_aside_fraction": 0.05, "heading_fused": True, "heading_updates": 50,
          "heading_disturbed_fraction": 0.1, "heading_gated_fraction": 0.05, "clipped_fraction": 0.0, "median_speed_m_s": 1.2}
    assert fusion.verdict(ok, "ok") == ("ok", [])
    q, why = fusion.verdict({**ok, "walking_fraction": 0.02}, "ok")
    assert q == "suspect" and "no walking cadence" in why[0]
    q, why = fusion.verdict({**ok, "network_set_aside_fraction": 0.6, "heading_disturbed_fraction": 0.8, "clipped_fraction": 0.03, "median_speed_m_s": 9.0}, "ok")
    assert q == "suspect" and len(why) == 4 and any("vehicle" in w for w in why) and any("disagree" in w for w in why) and any("clipped" in w for w in why)
    assert any("heading was mostly rejected (85%" in w for w in why)
    # half the heading refused by the disturbance test, as on undisturbed phones (docs/results.md): not suspect
    assert fusion.verdict({**ok, "heading_disturbed_fraction": 0.6}, "ok") == ("ok", [])
    assert fusion.verdict(ok, "diverged at sample 3")[0] == "suspect"


class _ShortNetwork:
    """A velocity 'model' that reads the true velocity in L times ``scale`` (a phone it never saw)."""

    mode = "velocity"

    def __init__(self, truth, scale: float) -> None:
        self.truth, self.scale = truth, scale

    def describe(self) -> dict:
        return {"adapter": "scaled truth"}

    def velocity_measurements(self, gyro_rad_s, acc_m_s2, gravity_i, cfg, rate_hz=None, ends=None):
        from pdr_core.model.velocity import recording_windows

        e, _, R_il = recording_windows(gyro_rad_s, acc_m_s2, rate_hz, 400, 20, gravity_i=gravity_i, ends=ends)
        n0 = len(self.truth.R_wi) - len(gyro_rad_s)
        R_wl = self.truth.R_wi[n0 + e] @ R_il
        v_l = (R_wl.mT @ self.truth.v_w[n0 + e][:, :, None])[:, :, 0]
        y = np.zeros((len(e), 3))
        y[:, :2] = self.scale * v_l[:, :2]
        noise = np.zeros((len(e), 3))
        noise[:, :2] = 0.05**2
        noise[:, 2] = cfg.N0[2]
        return e, y, noise, R_il


def test_fusion_leans_on_the_steps_where_the_network_reads_short():
    """The network reads the speed 40% short (confidently): alone, the distance is 40% short; fused, the consistency
    test sets its speed aside and the steps (Weinberg's constant fitted to this walk) carry the distance; the result
    says for how long, and its verdict is 'suspect' for it."""
    from pdr_core.pipeline.run import run_sequences

    seq, truth = simulate_walk(SimConfig(duration_s=60.0, n_turns=2, placement="hand", seed=4))
    base = replace(mode_defaults("velocity"), device_gyro_bias_min_z=np.inf)
    # K for this walker: the pooled step distance right (as scripts/fit_step_length.py fits it on training walks)
    st = step_windows(seq.acc_m_s2, np.arange(20, len(seq), 20), seq.rate_hz, base.replace(step_weinberg_k=1.0))
    v_true = np.hypot(truth.v_w[np.arange(20, len(seq), 20), 0], truth.v_w[np.arange(20, len(seq), 20), 1])
    cfg = base.replace(step_weinberg_k=float(v_true[st.walking].sum() / st.speed_m_s[st.walking].sum()))
    dist = {}
    for src in ("network", "fused", "steps"):
        r = run_sequences([seq], _ShortNetwork(truth, 0.6), cfg.replace(speed_source=src), init_mode="gt")[0]
        p = r.est["p_w"]
        dist[src] = float(np.hypot(*np.diff(p[:, :2], axis=0).T).sum())
        if src == "fused":
            fused = r
    p_true = truth.p_w[fused.init.index :]
    d_true = float(np.hypot(*np.diff(p_true[:, :2], axis=0).T).sum())
    assert dist["network"] / d_true == pytest.approx(0.6, abs=0.06)
    assert dist["fused"] / d_true == pytest.approx(1.0, abs=0.12), dist["fused"] / d_true
    assert dist["steps"] / d_true == pytest.approx(1.0, abs=0.12)
    assert fused.fusion["network_set_aside_fraction"] > 0.5 and fused.quality == "suspect"
    assert any("disagree" in w for w in fused.quality_reasons)


def test_step_speed_along_the_networks_direction_jacobian_by_finite_differences():
    """Row 0 along the network's walking direction: h = (R_wi R_dir x)^T v_w, H[V] = a^T and H[R] = 0 exactly."""
    rng = np.random.default_rng(6)
    B = 4
    state = _random_state(B, rng)
    R_dir = so3_exp(rng.normal(size=(B, 1, 3)))
    aid = StepSpeed(np.full((B, 1), 1.2), np.full((B, 1), 0.2), np.ones((B, 1), bool), np.zeros((B, 1), bool), 4.0, R_dir, np.ones((B, 1), bool))
    h, innovation, H, _ = aid.predict(state.R_wi, state.v_w, 0, 0)
    np.testing.assert_allclose(h, np.einsum("bi,bi->b", (state.R_wi @ R_dir[:, 0])[:, :, 0], state.v_w), rtol=1e-12)
    assert np.all(H[:, :3] == 0.0) and np.abs(H[:, 3:6]).max() > 0.1
    eps = 1e-6
    for i in range(18):
        dx = np.zeros((B, 18))
        dx[:, i] = eps
        sp, sm = retract(state, dx), retract(state, -dx)
        fd = (aid.predict(sp.R_wi, sp.v_w, 0, 0)[0] - aid.predict(sm.R_wi, sm.v_w, 0, 0)[0]) / (2 * eps)
        np.testing.assert_allclose(fd, H[:, i], atol=1e-7, err_msg=f"column {i}")


def test_summary_distance_and_mean_speed_from_the_updates():
    """The distance a run reports is its horizontal speed integrated over the updates, whole or in pieces."""
    c = fusion.FusionCounts("magnetic north", True, "fused", 0.1)
    v = np.zeros((30, 3))
    v[:10, 0], v[10:, 1] = 1.2, -0.6  # 10 updates at 1.2 m/s east, 20 at 0.6 m/s south
    c.add_speeds(v[:7])
    c.add_speeds(v[7:])
    s = c.summary()
    assert s["distance_m"] == pytest.approx(0.1 * (10 * 1.2 + 20 * 0.6), rel=1e-12)
    assert s["mean_speed_m_s"] == pytest.approx((12 + 12) / 30, rel=1e-12)
    lines = dict(fusion.describe(s, "ok", []))
    assert lines["verdict"] == "ok" and lines["walked"].startswith("2 m in ")
    assert "mean speed 0.80 m/s" in lines["walked"]
    assert dict(fusion.describe({}, "suspect", ["x"])) == {"verdict": "suspect (x)"}
