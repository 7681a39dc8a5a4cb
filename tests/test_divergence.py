"""Numerical safety: a diverging recording stops cleanly (status, sample, NaN after, the batch goes on), the gate
rejects outliers, the floor keeps P positive definite, and the defaults change nothing. Fast and reference loops
agree on all of it."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.yardstick import yardstick_filter
from pdr_core.config import FilterConfig, mode_defaults
from pdr_core.filter.loop import FilterOutput, run_filter_checked
from pdr_core.filter.iekf import State, make_state
from pdr_core.pipeline.init import initial_state
from pdr_core.sim import SimConfig, simulate_walk
from pdr_core.filter.measurements import BodyVelocityPseudo
from pdr_core.model.velocity import LearnedVelocity, dense_noise, recording_windows
from tests.test_fastfilter import assert_same, varying_noise, walks

N = 1500


@pytest.fixture(scope="module")
def walk2():
    gyro, acc, t, s0 = walks(("hand", "pocket"), "linear", seed0=70)
    return gyro[:, :N], acc[:, :N], t[:N], s0


def both(gyro, acc, t, noise, s0, cfg, model=None, P0=None):
    """The fast and the reference loop on the same input; their outputs agree, and so does their health."""
    B = gyro.shape[0]
    P0 = np.tile(cfg.P0, (B, 1, 1)) if P0 is None else P0
    fast, hf = run_filter_checked(gyro, acc, t, noise, s0, P0, cfg, model=model, fast=True)
    ref, hr = run_filter_checked(gyro, acc, t, noise, s0, P0, cfg, model=model, fast=False)
    assert_same(fast, ref)
    for a, b in zip(hf, hr):
        assert np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True) if not isinstance(a, tuple) else a == b
    return fast, hf


def pick(out: FilterOutput, rec: slice) -> FilterOutput:
    """The recordings ``rec`` of a batch's outputs (per-sample fields; state and P as they are)."""
    return FilterOutput(*(x[rec] if name not in ("state", "P") else x for name, x in zip(FilterOutput._fields, out)))


def assert_rows_equal(a: FilterOutput, b: FilterOutput, rows: slice, tol=1e-11):
    for name in FilterOutput._fields[1:-2]:
        np.testing.assert_allclose(getattr(a, name)[:, rows], getattr(b, name)[:, rows], rtol=0, atol=tol, err_msg=name)


def test_defaults_change_nothing(walk2):
    """The default floor and gate do not act on a simulated walk: the numbers are those of the filter without
    them and of the dense yardstick (the filter before the safety checks), and nothing is counted."""
    gyro, acc, t, s0 = walk2
    cfg = FilterConfig()
    noise = varying_noise(cfg, 2, N, seed=1)
    out, h = both(gyro, acc, t, noise, s0, cfg)
    bare, _ = run_filter_checked(gyro, acc, t, noise, s0, np.tile(cfg.P0, (2, 1, 1)), cfg.replace(p_floor=0.0))
    for name in FilterOutput._fields[:-2]:
        assert np.array_equal(getattr(out, name), getattr(bare, name), equal_nan=True), name
    assert h.stop_sample.tolist() == [-1, -1] and h.n_gated.tolist() == [0, 0] and h.n_floored.tolist() == [0, 0]
    assert h.status(0) == h.status(1) == "ok"
    yard = yardstick_filter(gyro[0], acc[0], t, noise[0], s0.R_wi[0], s0.v_w[0], s0.p_w[0], s0.R_bi[0], cfg)
    np.testing.assert_allclose(out.p_w[0], yard["p_w"], rtol=0, atol=1e-8)
    np.testing.assert_allclose(out.P_diag[0], yard["P_diag"], rtol=0, atol=1e-10)


@pytest.mark.parametrize("B", [1, 2, 3])
def test_absurd_input_stops_that_recording_only(walk2, B):
    """An absurd acceleration sample in recording 0 makes its covariance overflow: it stops two steps later
    (the velocity explodes at k + 1, P at k + 2) with the sample, time and reason; its outputs before are those
    of the clean run, NaN after; the other recordings (vectorised path for B = 3) are untouched."""
    gyro, acc, t, s0 = walk2
    if B == 3:
        gyro, acc = np.concatenate([gyro, gyro[:1]]), np.concatenate([acc, acc[:1]])
        s0 = State(*(np.concatenate([x, x[:1]]) for x in s0))
    gyro, acc, s0 = gyro[:B], acc[:B], State(*(x[:B] for x in s0))
    cfg = FilterConfig()
    noise = varying_noise(cfg, B, N, seed=2)
    clean, _ = run_filter_checked(gyro, acc, t, noise, s0, np.tile(cfg.P0, (B, 1, 1)), cfg)
    k = 700
    bad = acc.copy()
    bad[0, k] = 1e200
    out, h = both(gyro, bad, t, noise, s0, cfg)
    assert h.stop_sample[0] == k + 1 and h.reason[0] == "non-finite state or covariance"
    assert h.status(0) == f"diverged at sample {k + 1} (t = {t[k + 1]:.2f} s): non-finite state or covariance"
    assert_rows_equal(pick(out, slice(0, 1)), pick(clean, slice(0, 1)), slice(0, k + 1))
    for name in FilterOutput._fields[1:-2]:
        assert np.all(np.isnan(getattr(out, name)[0, k + 1 :])), name
    assert np.all(np.isnan(out.P[0]))
    if B > 1:
        assert h.stop_sample[1:].tolist() == [-1] * (B - 1)
        assert_rows_equal(pick(out, slice(1, None)), pick(clean, slice(1, None)), slice(None))


def test_innovation_covariance_not_positive_definite(walk2):
    """A negative measurement variance makes S indefinite: the update is refused and the run stops there."""
    gyro, acc, t, s0 = walk2
    cfg = FilterConfig()
    noise = varying_noise(cfg, 2, N, seed=3)
    noise[1, 900] = -50.0
    out, h = both(gyro, acc, t, noise, s0, cfg)
    assert h.stop_sample.tolist() == [-1, 900]
    assert h.status(1) == f"diverged at sample 900 (t = {t[900]:.2f} s): covariance not positive definite"
    assert np.all(np.isfinite(out.p_w[1, :900])) and np.all(np.isnan(out.p_w[1, 900:]))
    assert np.all(np.isfinite(out.p_w[0]))


class NaNAt(BodyVelocityPseudo):
    """The paper's pseudo-measurement with a NaN measured value at one step (the reference loop runs it)."""

    def __init__(self, cfg, step):
        super().__init__(cfg)
        self.step = step

    def init_memory(self, state0, t0_s):
        return (super().init_memory(state0, t0_s), 0)

    def measure(self, state, memory, t_s):
        y = super().measure(state, memory[0], t_s)
        if memory[1] + 1 == self.step:
            y[0, 0] = np.nan
        return y

    def predict(self, state, memory=None):
        return super().predict(state)

    def remember(self, state, memory, t_s):
        return (super().remember(state, memory[0], t_s), memory[1] + 1)


def test_nan_measurement_stops_the_recording(walk2):
    gyro, acc, t, s0 = walk2
    cfg = FilterConfig()
    noise = varying_noise(cfg, 2, N, seed=4)
    P0 = np.tile(cfg.P0, (2, 1, 1))
    out, h = run_filter_checked(gyro, acc, t, noise, s0, P0, cfg, model=NaNAt(cfg, 321))
    clean, _ = run_filter_checked(gyro, acc, t, noise, s0, P0, cfg, model=BodyVelocityPseudo(cfg), fast=False)
    assert h.status(0) == f"diverged at sample 321 (t = {t[321]:.2f} s): non-finite innovation"
    # the NaN went into recording 0 only (y[0]); recording 1 is the clean run
    assert h.stop_sample[1] == -1
    np.testing.assert_array_equal(out.p_w[:, :321], clean.p_w[:, :321])
    np.testing.assert_array_equal(out.p_w[1], clean.p_w[1])
    assert np.all(np.isnan(out.p_w[0, 321:])) and np.all(np.isnan(out.q_wi_wxyz[0, 321:]))


@pytest.fixture(scope="module")
def truth_walk2():
    """Two simulated walks with their truth, from their reference initial state (raw acceleration)."""
    recs = [simulate_walk(SimConfig(duration_s=9.0, n_turns=0, n_stops=0, placement=pl, seed=80 + k)) for k, pl in enumerate(("hand", "pocket"))]
    inis = [initial_state(seq, "gt") for seq, _ in recs]
    i0 = [i.index for i in inis]
    n = min(len(seq) - i for (seq, _), i in zip(recs, i0))
    cut = lambda a, i: a[i : i + n]  # noqa: E731
    gyro = np.stack([cut(seq.gyro_rad_s, i) for (seq, _), i in zip(recs, i0)])
    acc = np.stack([cut(seq.acc_m_s2, i) for (seq, _), i in zip(recs, i0)])
    grav = np.stack([cut(seq.acc_m_s2 - seq.acc_lin_m_s2, i) for (seq, _), i in zip(recs, i0)])
    R_true = np.stack([cut(tr.R_wi, i) for (_, tr), i in zip(recs, i0)])
    v_true = np.stack([cut(tr.v_w, i) for (_, tr), i in zip(recs, i0)])
    s0 = make_state(
        R_wi=np.stack([i.R_wi for i in inis]), v_w=np.stack([i.v_w for i in inis]),
        p_w=np.zeros((2, 3)), R_bi=np.stack([i.R_bi for i in inis]),
    )
    return gyro, acc, grav, R_true, v_true, np.arange(n) / 200.0, s0


def _velocity_run(w, cfg, y_out=None, drop=None):
    """Velocity-mode inputs: the true velocity in L (variance 0.05^2), with an outlier of ``y_out`` m/s at update 30
    of recording 0, or that update dropped (``drop``)."""
    gyro, acc, grav, R_true, v_true, t, _ = w
    B, n = gyro.shape[:2]
    rw = [recording_windows(gyro[b], acc[b], 200.0, 400, 20, gravity_i=grav[b]) for b in range(B)]
    ends, R_il = rw[0][0], np.stack([r[2] for r in rw])
    R_wl = R_true[:, ends] @ R_il
    y = (R_wl.mT @ v_true[:, ends][..., None])[..., 0]
    y[..., 2] = 0.0
    noise_e = np.full((B, len(ends), 3), 0.05**2)
    noise_e[..., 2] = cfg.N0[2]
    if y_out is not None:
        y[0, 30, :2] = y_out
    if drop is not None:
        keep = np.arange(len(ends)) != drop
        ends, y, R_il, noise_e = ends[keep], y[:, keep], R_il[:, keep], noise_e[:, keep]
    return LearnedVelocity(ends, y, R_il), dense_noise(n, ends, noise_e, cfg.N0)


def test_gate_rejects_an_outlier(truth_walk2):
    """With a finite gate an outlier velocity (50 m/s) is skipped: the state equals that of a run without that
    update (propagation alone); without the gate it moves the estimate far. Both loops agree and count it."""
    gyro, acc, _, _, _, t, s0 = truth_walk2
    cfg = mode_defaults("velocity").replace(gate_chi2=16.27)  # chi-square, 3 degrees of freedom, 99.9 %
    model, noise = _velocity_run(truth_walk2, cfg, y_out=50.0)
    out, h = both(gyro, acc, t, noise, s0, cfg, model=model)
    assert h.n_gated.tolist() == [1, 0] and h.stop_sample.tolist() == [-1, -1]
    model_d, noise_d = _velocity_run(truth_walk2, cfg, drop=30)
    without, _ = run_filter_checked(gyro, acc, t, noise_d, s0, np.tile(cfg.P0, (2, 1, 1)), cfg, model=model_d)
    for name in ("p_w", "v_w", "q_wi_wxyz", "bg", "ba", "P_diag"):
        np.testing.assert_allclose(getattr(out, name)[0], getattr(without, name)[0], rtol=0, atol=1e-12, err_msg=name)
    ungated, hu = run_filter_checked(gyro, acc, t, noise, s0, np.tile(cfg.P0, (2, 1, 1)), cfg.replace(gate_chi2=np.inf), model=model)
    assert hu.n_gated.tolist() == [0, 0]
    n30 = int(model.ends[30])
    assert np.linalg.norm(ungated.v_w[0, n30] - without.v_w[0, n30]) > 2.0  # the outlier pulls the velocity by metres a second
    np.testing.assert_array_equal(ungated.p_w[1], out.p_w[1])  # recording 1 had no outlier: the gate did not act
    # paper mode with a tight gate: both loops skip the same updates (some, not all, in each recording)
    paper = FilterConfig(acc_mode="raw", gate_chi2=0.5)
    _, hp = both(gyro, acc, t, varying_noise(paper, 2, len(t), seed=5), s0, paper)
    assert np.all(hp.n_gated > 0) and np.all(hp.n_gated < len(t) - 1), hp.n_gated


def test_floor_keeps_P_positive_definite(walk2):
    """A covariance handed in with a negative variance (an accelerometer-bias axis): without the floor the run
    stops at the first step (not positive definite); with the default floor that entry is raised, counted once,
    and the run goes on with P positive definite to the end."""
    gyro, acc, t, s0 = walk2
    cfg = FilterConfig()
    noise = varying_noise(cfg, 2, N, seed=6)
    P0 = np.tile(cfg.P0, (2, 1, 1))
    P0[0, 13, 13] = -1e-3
    _, h0 = both(gyro, acc, t, noise, s0, cfg.replace(p_floor=0.0), P0=P0)
    assert h0.status(0) == f"diverged at sample 1 (t = {t[1]:.2f} s): covariance not positive definite"
    out, h = both(gyro, acc, t, noise, s0, cfg, P0=P0)
    assert h.stop_sample.tolist() == [-1, -1] and h.n_floored.tolist() == [1, 0]
    assert out.P_diag[0, 1, 13] == cfg.p_floor
    assert np.all(np.linalg.eigvalsh(out.P) > 0)
    assert np.all(np.isfinite(out.p_w))


def test_config_fields_are_checked():
    with pytest.raises(ValueError, match="p_floor"):
        FilterConfig(p_floor=-1.0)
    with pytest.raises(ValueError, match="gate_chi2"):
        FilterConfig(gate_chi2=0.0)
    with pytest.raises(ValueError, match="gate_chi2"):
        FilterConfig(gate_chi2=float("nan"))
    assert FilterConfig.from_dict({"gate_chi2": 16.0, "p_floor": 0}).gate_chi2 == 16.0


def test_pdr_run_reports_a_diverged_recording(tmp_path):
    """pdr-run: the diverged recording on one error line, exit 2, its result file written with the stop and the
    counts; the other recording of the batch is processed as usual."""
    import h5py

    from pdr_core.io.sequence import write_sequence
    from tests.cli_helpers import assert_clean_error, run_cli

    good, _ = simulate_walk(SimConfig(duration_s=25.0, n_turns=1, placement="hand", seed=90))
    bad, _ = simulate_walk(SimConfig(duration_s=25.0, n_turns=1, placement="pocket", seed=91))
    bad.acc_lin_m_s2 = bad.acc_lin_m_s2.copy()
    bad.acc_lin_m_s2[3000] = 1e200  # finite: the reader takes it; the filter cannot
    write_sequence(good, tmp_path / "good.h5")
    write_sequence(bad, tmp_path / "bad.h5")
    res = run_cli("pdr-run", tmp_path / "good.h5", tmp_path / "bad.h5", "--no-model", "--out-dir", tmp_path / "out")
    line = assert_clean_error(res, "diverged at sample")
    assert line.startswith(f"pdr-run: error: {tmp_path / 'bad.h5'}: diverged at sample ") and line.endswith("non-finite state or covariance")
    assert len([ln for ln in res.stderr.splitlines() if "error:" in ln]) == 1
    with h5py.File(tmp_path / "out" / "bad.h5") as f:
        stop = int(f.attrs["stop_sample"])
        index = __import__("json").loads(f.attrs["init"])["index"]
        assert stop == 3001 - index and line.endswith(": " + f.attrs["status"])
        p = f["est/p_w"][()]
        assert np.all(np.isfinite(p[:stop])) and np.all(np.isnan(p[stop:]))
        assert f.attrs["gated_updates"] == 0 and f.attrs["floor_events"] == 0
    with h5py.File(tmp_path / "out" / "good.h5") as f:
        assert f.attrs["status"] == "ok" and np.all(np.isfinite(f["est/p_w"][()]))
    assert "good.h5 |" in res.stdout and "| 24.9 | gt | n/a | n/a | n/a | " + str(tmp_path / "out" / "bad.h5") in res.stdout
