"""The compiled loop (``backend = "numba"``, :mod:`pdr_core.filter.compiled`) against the NumPy loop (``backend =
"numpy"``, the reference), both modes: every output to 1e-12 over whole recordings, simulated and real, whole and
streamed, one recording and batches, with the velocity mode's aids (the heading, the steps) and through the failure
paths (a stop, the floor, the gate, measured values that are not finite). Without numba these tests skip and say
why; the backend's configuration is tested either way."""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from pdr_core.config import FilterConfig, mode_defaults
from pdr_core.errors import InputError
from pdr_core.filter import fast as fastfilter
from pdr_core.filter.fast import FastFilter, run_filter_fast_checked
from pdr_core.filter.iekf import State
from pdr_core.filter.loop import run_filter_checked
from pdr_core.io.results import EST_FIELDS
from pdr_core.io.sequence import read_sequence, write_sequence
from pdr_core.model.adapter import load_adapter
from pdr_core.model.aids import DeviceYaw, StepSpeed
from pdr_core.model.velocity import LearnedVelocity, dense_noise
from pdr_core.pipeline.run import run_sequences
from pdr_core.pipeline.stream import stream_run
from pdr_core.sim import SimConfig, simulate_walk
from tests.test_fastfilter import assert_same, varying_noise, walks
from tests.test_stream import concat, cut_points
from tests.test_velocity import _velocity_inputs
from tests.test_yaw_aid import _three_walks

PARITY = 1e-12
REPO = Path(__file__).resolve().parents[1]
MODEL = REPO / "models" / "velocity.onnx"
EXAMPLE = REPO / "examples" / "inria_Thibaud_Nexus5_NoDist_FrontPocket.h5"
# imported development recordings (pdr-import auto RAW seqs/ beside the checkout), or $PDR_SEQS
SEQS = Path(os.environ.get("PDR_SEQS", REPO.parent / "seqs"))
HAVE_NUMBA = importlib.util.find_spec("numba") is not None
needs_numba = pytest.mark.skipif(not HAVE_NUMBA, reason="numba is not installed (the fast extra: pip install 'pdr-iekf[fast]'): the compiled backend is not tested")


def _both(fn, cfg):
    """``fn(cfg)`` with the NumPy and the compiled backend."""
    return fn(cfg.replace(backend="numpy")), fn(cfg.replace(backend="numba"))


def _assert_health(h_a, h_b):
    assert h_a.stop_sample.tolist() == h_b.stop_sample.tolist()
    assert h_a.reason == h_b.reason
    assert h_a.n_gated.tolist() == h_b.n_gated.tolist()
    assert h_a.n_floored.tolist() == h_b.n_floored.tolist()


# --- the configuration (with or without numba) ---------------------------------------------------------------------
def test_backend_is_configuration(monkeypatch, tmp_path):
    assert FilterConfig().backend == "auto" and mode_defaults("velocity").backend == "auto"
    with pytest.raises(ValueError, match="backend must be one of"):
        FilterConfig(backend="cuda")
    for bad in ({"numpy_block_max_b": -1}, {"numpy_block_max_b": 1.5}, {"numpy_preintegrate": "yes"}):
        with pytest.raises(ValueError, match="numpy_"):
            FilterConfig(**bad)
    toml = tmp_path / "c.toml"
    toml.write_text('[filter]\nbackend = "numpy"\nnumpy_block_max_b = 0\nnumpy_preintegrate = false\n')
    c = FilterConfig.from_toml(toml)
    assert (c.backend, c.numpy_block_max_b, c.numpy_preintegrate) == ("numpy", 0, False)
    assert fastfilter.compiled_module(FilterConfig(backend="numpy")) is None
    # without numba: "auto" runs the NumPy loop, "numba" is refused with the way to get it
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "numba" else find_spec(name, *a))
    toml.write_text('[filter]\nbackend = "numba"\n')
    with pytest.raises(InputError, match=r"needs numba.*pdr-iekf\[fast\]"):
        FilterConfig.from_toml(toml)
    monkeypatch.setitem(sys.modules, "pdr_core.filter.compiled", None)  # its import fails as without numba
    import pdr_core.filter

    monkeypatch.delattr(pdr_core.filter, "compiled", raising=False)  # (a test before may have imported it)
    assert fastfilter.compiled_module(FilterConfig(backend="auto")) is None


find_spec = importlib.util.find_spec


@needs_numba
def test_auto_picks_the_compiled_loop_where_numba_is_installed():
    from pdr_core.filter import compiled

    assert fastfilter.compiled_module(FilterConfig()) is compiled
    assert FastFilter(*_single_start(), FilterConfig(), velocity=True)._compiled is compiled
    assert FastFilter(*_single_start(), FilterConfig(), velocity=False)._compiled is compiled
    assert FastFilter(*_single_start(), FilterConfig(backend="numpy"), velocity=True)._compiled is None


def _single_start():
    cfg = FilterConfig()
    _, _, _, s0 = walks(("hand",), "raw", seed0=3)
    return s0, cfg.P0[None]


# --- the filter: whole recordings, batches, pieces --------------------------------------------------------------------
@needs_numba
@pytest.mark.parametrize("mode", ["raw", "linear"])
def test_compiled_equals_numpy_with_an_aid_and_its_gate(mode):
    """Three simulated walks (gravity in the input or not) with random velocity measurements and the heading aid
    (gated updates included, one recording without it): batch and each recording alone, to 1e-12."""
    cfg = FilterConfig(acc_mode=mode)
    gyro, acc, t, s0, nd, P0, _, model = _three_walks(cfg, 1, every=3, std_deg=5.0, gate=3.0, jump_rad=1.0)
    (a, h_a), (b, h_b) = _both(lambda c: run_filter_checked(gyro, acc, t, nd, s0, P0, c, model, True), cfg)
    assert_same(b, a, tol=PARITY)
    _assert_health(h_a, h_b)
    assert h_a.n_gated[2] > h_a.n_gated[0] > 0  # the aid's gate was exercised
    # one recording alone: the compiled loop computes recordings one after the other, so its numbers are the batch's
    k = 2
    one = LearnedVelocity(model.ends, model.y_l[k : k + 1], model.R_il[k : k + 1], _aid_rows(model.aids[0], k))
    s0_k = State(*(x[k : k + 1] for x in s0))
    (a1, _), (b1, _) = _both(lambda c: run_filter_checked(gyro[k : k + 1], acc[k : k + 1], t, nd[k : k + 1], s0_k, P0[k : k + 1], c, one, True), cfg)
    assert_same(b1, a1, tol=PARITY)
    for name in b._fields[:-2]:
        np.testing.assert_allclose(getattr(b1, name)[0], getattr(b, name)[k], rtol=0, atol=1e-13, err_msg=name)


def _aid_rows(aid, k):
    """The heading aid of recording k alone."""
    from pdr_core.model.velocity import DeviceYaw

    return DeviceYaw(aid.at[k : k + 1, :, 0], aid.R_di[k : k + 1], aid.yaw0_rad[k : k + 1], aid.var_rad2, aid.gate)


# --- the shipped aids' predictions, compiled -----------------------------------------------------------------------
def _aid_state(B, rng):
    """States (X (B, 3, 5) and the State) whose velocities reach the step aid's edge cases: zero, under its minimum
    speed, exactly at it, not finite."""
    from tests.test_velocity import _random_state

    state = _random_state(B, rng)
    v = state.v_w.copy()
    v[0] = 0.0  # no horizontal direction (0 / 0)
    v[1, :2] = [0.1, 0.05]  # under MIN_DIRECTION_M_S
    v[2, :2] = [StepSpeed.MIN_DIRECTION_M_S, 0.0]  # at it
    v[3, 1] = np.inf  # not finite (nan_to_num's largest number)
    state = state._replace(v_w=v)
    X = np.ascontiguousarray(np.concatenate([state.R_wi, v[:, :, None], state.p_w[:, :, None]], axis=-1))
    return X, state


def _same_rows(got, want, what):
    for name, x, y in zip(("innovation", "H", "var", "gate"), got, want):
        y = np.broadcast_to(np.asarray(y, dtype=float), np.shape(x))
        assert np.array_equal(np.isnan(x), np.isnan(y)), f"{what}: {name} NaN where the aid's is not"
        ok = np.isfinite(y)
        assert np.array_equal(x[~ok], y[~ok], equal_nan=True), f"{what}: {name}"
        err = np.max(np.abs(x[ok] - y[ok]) / np.maximum(1.0, np.abs(y[ok])), initial=0.0)
        assert err <= PARITY, f"{what}: {name} {err:.3g}"


@needs_numba
def test_compiled_aid_predictions_equal_the_aids():
    """The compiled predictions of the shipped aids (pdr_core.filter.compiled._yaw_predict, _steps_predict) against
    their own predict (the NumPy path) row by row: the innovation (NaN where it is), H, the variance and the gate, to
    1e-12, through the step aid's branches (walking along the network's direction or along the estimate's velocity,
    at rest, no direction, under the minimum speed, a velocity that is not finite) and the heading aid's recovery;
    and the counts (DeviceYaw.count's recovery count) over a long sequence of taken and gated rows."""
    from pdr_core.filter import compiled as C
    from pdr_core.filter.lie import so3_exp

    rng = np.random.default_rng(11)
    B, E_ = 8, 5
    X, state = _aid_state(B, rng)
    walking = rng.random((B, E_)) < 0.6
    still = ~walking & (rng.random((B, E_)) < 0.7)
    walking[4:6, 2], still[4:6, 2] = False, [True, False]
    dir_ok = rng.random((B, E_)) < 0.5
    steps = StepSpeed(rng.uniform(0.5, 2.0, (B, E_)), rng.uniform(0.1, 0.4, (B, E_)), walking, still, 3.5, so3_exp(rng.normal(size=(B, E_, 3))), dir_ok)
    R_di = so3_exp(rng.normal(size=(B, E_, 3)))
    yaw = DeviceYaw(rng.random((B, E_)) < 0.8, R_di, rng.uniform(-3, 3, B), 0.02, 2.5, recover_after=2, gated_run=[0, 1, 2, 3, 0, 2, 1, 3])
    packed_y, packed_s = fastfilter._yaw_arrays(yaw), fastfilter._steps_arrays(steps)
    branches = set()
    for e in range(E_):
        for j in range(2):
            got = [np.empty(B), np.empty((B, 18)), np.empty(B), np.empty(B)]
            C._steps_predict(X, e, j, packed_s, got[1], got[0], got[2], got[3])
            with np.errstate(invalid="ignore"):  # (inf times 0 in H of the infinite velocity)
                _, inn, H, var = steps.predict(state.R_wi, state.v_w, e, j)
            _same_rows(got, (inn, H, var, steps.gate_sigmas), f"steps row {j} update {e}")
            branches |= {(j, "still" if still[b, e] else "net" if dir_ok[b, e] else "own") for b in range(B)}
        got = [np.empty(B), np.empty((B, 18)), np.empty(B), np.empty(B)]
        C._yaw_predict(X, e, packed_y, got[1], got[0], got[2], got[3])
        _, inn, H, var = yaw.predict(state.R_wi, state.v_w, e)
        _same_rows(got, (inn, H, var, yaw.gate_sigmas), f"heading update {e}")
    assert {(0, "still"), (0, "net"), (0, "own"), (1, "still")} <= branches
    assert np.isinf(yaw.gate_sigmas).any() and np.isfinite(yaw.gate_sigmas).any()  # both gates exercised
    # the counts: the compiled count on a copy of the aid against DeviceYaw.count
    twin = DeviceYaw(yaw.at[:, :, 0], R_di, yaw.yaw0_rad, 0.02, 2.5, recover_after=2, gated_run=yaw.gated_run)
    packed_t = fastfilter._yaw_arrays(twin)
    for _ in range(60):
        u = rng.random(B)
        take, gated = u < 0.4, (u >= 0.4) & (u < 0.8)
        yaw.count(0, take, gated)
        C._yaw_count(packed_t, take, gated)
        assert twin.gated_run.tolist() == yaw.gated_run.tolist()
    assert twin.n_used.tolist() == yaw.n_used.tolist() and twin.n_gated.tolist() == yaw.n_gated.tolist()


class _PythonStepSpeed(StepSpeed):
    """The step aid as any other aid: its predict and count in Python (the compiled loop hands over to them)."""


def _both_aids(model, s0, step_cls=StepSpeed):
    """``model`` (a LearnedVelocity with the heading aid of _three_walks) with a fresh copy of its heading aid (its
    recovery on) and a step aid: walking at most updates (along the network's direction at some), at rest at some,
    speeds that its gate refuses now and then."""
    from pdr_core.filter.lie import so3_exp

    rng = np.random.default_rng(5)
    B, E_ = model.y_l.shape[:2]
    yaw = model.aids[0]
    walking = rng.random((B, E_)) < 0.7
    still = ~walking & (rng.random((B, E_)) < 0.5)
    speed = np.where(rng.random((B, E_)) < 0.1, 6.0, rng.uniform(0.8, 1.6, (B, E_)))
    steps = step_cls(speed, np.full((B, E_), 0.15), walking, still, 3.0, so3_exp(0.3 * rng.normal(size=(B, E_, 3))), rng.random((B, E_)) < 0.5)
    heading = DeviceYaw(yaw.at[:, :, 0], yaw.R_di, yaw.yaw0_rad, yaw.var_rad2, yaw.gate, recover_after=2)
    return LearnedVelocity(model.ends, model.y_l, model.R_il, [heading, steps])


def _assert_same_relative(b, a, tol=PARITY):
    """assert_same with the state and P after the run compared as the outputs are, relative above 1 (these walks'
    random velocities take a recording some 300 m out, where the absolute rounding is some 1e-13 m)."""
    for name, x, y in [(n, getattr(b, n), getattr(a, n)) for n in b._fields[:-2]] + list(zip(State._fields, b.state, a.state)) + [("P", b.P, a.P)]:
        assert x.shape == y.shape and np.array_equal(np.isnan(x), np.isnan(y)), name
        ok = ~np.isnan(y)
        err = float(np.max(np.abs(x - y)[ok] / np.maximum(1.0, np.abs(y[ok])), initial=0.0))
        assert err <= tol, f"{name}: {err:.3g}"


def _counts(model):
    return [(a.n_used.tolist(), a.n_gated.tolist(), getattr(a, "gated_run", np.zeros(0)).tolist()) for a in model.aids]


@needs_numba
@pytest.mark.parametrize("gate_chi2", [float("inf"), 400.0])
def test_compiled_shipped_aids_equal_numpy(gate_chi2, monkeypatch):
    """The heading and step aids together (gates, the heading's recovery, rest, the network's direction) on three
    walks: the compiled loop updating them itself against the NumPy loop, every output to 1e-12, the same counts, the
    same health; without a velocity gate the compiled loop never hands an update over to Python (the aids are
    compiled), with one it hands over the gated updates only. A subclass of the step aid (its predict in Python, as
    any other aid) gives the same numbers."""
    cfg = FilterConfig(acc_mode="raw", gate_chi2=gate_chi2)
    gyro, acc, t, s0, nd, P0, _, base = _three_walks(cfg, 1, every=3, std_deg=5.0, gate=3.0, jump_rad=1.0)
    calls = []
    real = fastfilter._aid_updates
    monkeypatch.setattr(fastfilter, "_aid_updates", lambda *a: calls.append(a[2]) or real(*a))
    runs = {}
    for name, backend, cls in (("numpy", "numpy", StepSpeed), ("numba", "numba", StepSpeed), ("python aid", "numba", _PythonStepSpeed)):
        model = _both_aids(base, s0, cls)
        calls.clear()
        out, health = run_filter_checked(gyro, acc, t, nd, s0, P0, cfg.replace(backend=backend), model, True)
        runs[name] = (out, health, _counts(model), len(calls))
    (a, h_a, c_a, n_a) = runs["numpy"]
    for name in ("numba", "python aid"):
        b, h_b, c_b, _ = runs[name]
        _assert_same_relative(b, a)
        _assert_health(h_a, h_b)
        assert c_b == c_a, name
    (used_y, gated_y, _), (used_s, gated_s, _) = c_a
    assert min(np.sum(used_y), np.sum(gated_y), np.sum(used_s), np.sum(gated_s)) > 0  # every path was taken
    assert np.sum(np.array(used_s)[:, 1]) > 0  # the second row (at rest)
    n_events = runs["numba"][3]
    assert n_events == 0 if np.isinf(gate_chi2) else 0 < n_events < n_a // 2
    assert runs["python aid"][3] >= len(base.ends) // 2


@needs_numba
@pytest.mark.parametrize("B", [1, 5])
def test_compiled_pieces_equal_one_run(B):
    """Pieces of 1, 2, 999 ... samples cutting the 20-sample update grid anywhere: the compiled loop's pieces give
    its one run bit for bit, and that run the NumPy loop's to 1e-12 (B = 5: beyond the NumPy loop's block paths);
    with the covariance at the updates only, too."""
    cfg = FilterConfig(acc_mode="raw")
    places = ("hand", "pocket", "swinging", "texting", "phoning")[:B]
    gyro, acc, t, s0 = walks(places, "raw", seed0=70)
    n = gyro.shape[1]
    model, noise_e = _velocity_inputs(gyro, acc, B, 4)
    nd = dense_noise(n, model.ends, noise_e, cfg.N0)
    P0 = np.tile(cfg.P0, (B, 1, 1))
    (ref, h_ref), (whole, h_whole) = _both(lambda c: run_filter_fast_checked(gyro, acc, t, nd, s0, P0, c, velocity=model), cfg)
    assert_same(whole, ref, tol=PARITY)
    _assert_health(h_ref, h_whole)
    ff = FastFilter(s0, P0, cfg.replace(backend="numba"), velocity=True)
    outs = []
    for a, b in zip(*(lambda p: (p[:-1], p[1:]))(cut_points(n, [1, 2, 999, 1000, 1001, 17, 333]))):
        sel = (model.ends >= a) & (model.ends < b)
        outs.append(ff.advance(gyro[:, a:b], acc[:, a:b], t[a:b], nd[:, a:b], velocity=LearnedVelocity(model.ends[sel], model.y_l[:, sel], model.R_il[:, sel])))
    assert_same(concat(outs), whole, tol=0.0)
    assert np.all(np.linalg.norm(np.diff(whole.p_w, axis=1), axis=-1).sum(-1) > 2.0)  # the estimates moved
    # the covariance at the updates only (p_diag_every_sample false): the same held rows in both loops
    held = cfg.replace(p_diag_every_sample=False)
    (ref_h, _), (comp_h, _) = _both(lambda c: run_filter_fast_checked(gyro, acc, t, nd, s0, P0, c, velocity=model), held)
    assert_same(comp_h, ref_h, tol=PARITY)
    assert np.array_equal(comp_h.P_diag[:, model.ends], whole.P_diag[:, model.ends]) and np.all(comp_h.P_diag[:, model.ends[0] + 1] == comp_h.P_diag[:, model.ends[0]])


@needs_numba
def test_compiled_failure_paths_equal_numpy():
    """A recording that diverges (an absurd acceleration), a floor that acts, measured values that are not finite at
    one update and a finite gate: the same stops, reasons, counts and outputs as the NumPy loop."""
    base = mode_defaults("velocity").replace(yaw_aid_std_deg=float("inf"))
    gyro, acc, t, s0 = walks(["hand", "pocket", "swinging"], "raw")
    B, N = gyro.shape[:2]
    model, noise_e = _velocity_inputs(gyro, acc, B, 2)
    acc = acc.copy()
    acc[1, 1005:1010] = 1e200  # recording 1 diverges there
    y = model.y_l.copy()
    y[2, 70, 0] = np.nan  # recording 2 stops at its 71st update
    bad = LearnedVelocity(model.ends, y, model.R_il)
    nd = dense_noise(N, model.ends, noise_e, base.N0)
    P0 = np.broadcast_to(base.P0, (B, 18, 18)).copy()
    for cfg in (base.replace(p_floor=1e-5), base.replace(gate_chi2=2.0)):
        (a, h_a), (b, h_b) = _both(lambda c: run_filter_checked(gyro, acc, t, nd, s0, P0, c, bad, True), cfg)
        assert_same(b, a, tol=PARITY)
        _assert_health(h_a, h_b)
        assert h_a.stop_sample.tolist() == [-1, 1007, int(model.ends[70])]
        assert (h_a.n_floored.max() > 0) if cfg.p_floor > 1e-6 else (h_a.n_gated.max() > 0)


@needs_numba
@pytest.mark.parametrize("mode, placements, v_fw0", [
    ("linear", ("pocket",), None),
    ("raw", ("phoning", "pocket", "hand", "texting", "swinging"), np.array([0.0, 0.5, 1.0, 1.5, 2.5])),
])
def test_compiled_paper_mode_equals_numpy(mode, placements, v_fw0):
    """The paper mode (an update at every sample by the body-velocity pseudo-measurement, the speed from the positions
    a window back): one recording and a batch of five, whole and in pieces that cut the 1000-sample window."""
    cfg = FilterConfig(acc_mode=mode)
    gyro, acc, t, s0 = walks(placements, mode, seed0=len(placements) + 40)
    B, n = gyro.shape[:2]
    noise = varying_noise(cfg, B, n, seed=B)
    P0 = np.tile(cfg.P0, (B, 1, 1))
    (a, h_a), (b, h_b) = _both(lambda c: run_filter_fast_checked(gyro, acc, t, noise, s0, P0, c, v_fw0_m_s=v_fw0), cfg)
    assert_same(b, a, tol=PARITY)
    _assert_health(h_a, h_b)
    assert np.all(np.ptp(b.y_meas[:, 1500:, 0], axis=1) > 0.01)  # the speed measurement moved
    ff = FastFilter(s0, P0, cfg.replace(backend="numba"), v_fw0_m_s=v_fw0)
    pts = cut_points(n, [1, 2, 999, 1000, 1001, 17])
    outs = [ff.advance(gyro[:, p:q], acc[:, p:q], t[p:q], noise[:, p:q]) for p, q in zip(pts[:-1], pts[1:])]
    assert_same(concat(outs), b, tol=0.0)


@needs_numba
def test_compiled_paper_mode_stops_and_gates_as_numpy():
    """An update whose S is not positive definite stops that recording, a finite gate skips updates: as the NumPy loop."""
    cfg = FilterConfig(gate_chi2=1.0)
    gyro, acc, t, s0 = walks(("hand", "pocket", "texting"), "linear", seed0=91)
    gyro, acc, t = gyro[:, :3000], acc[:, :3000], t[:3000]
    noise = varying_noise(cfg, 3, 3000, seed=1)
    noise[1, 2100] = -100.0
    P0 = np.tile(cfg.P0, (3, 1, 1))
    (a, h_a), (b, h_b) = _both(lambda c: run_filter_fast_checked(gyro, acc, t, noise, s0, P0, c), cfg)
    assert_same(b, a, tol=PARITY)
    _assert_health(h_a, h_b)
    assert h_a.stop_sample.tolist() == [-1, 2100, -1] and h_a.n_gated.min() > 0


# --- whole runs through the pipeline: the shipped model, the fusion's aids, whole and streamed ------------------------
def _assert_runs_equal(ra, rb, tol=PARITY):
    for k in EST_FIELDS:
        x, y = ra.est[k], rb.est[k]
        assert x.shape == y.shape and np.array_equal(np.isnan(x), np.isnan(y)), k
        ok = ~np.isnan(x)
        err = float(np.max(np.abs(x - y)[ok] / np.maximum(1.0, np.abs(x[ok])), initial=0.0))
        assert err <= tol, f"{k}: {err:.3g}"
    assert (ra.status, ra.n_gated, ra.n_floored, ra.quality) == (rb.status, rb.n_gated, rb.n_floored, rb.quality)
    assert ra.quality_reasons == rb.quality_reasons and (ra.metrics is None) == (rb.metrics is None)
    for summary_a, summary_b in ((ra.fusion, rb.fusion), (ra.metrics or {}, rb.metrics or {})):
        assert summary_a.keys() == summary_b.keys()
        for k, v in summary_a.items():  # counts and words equal; figures from the estimates to rounding
            if isinstance(v, (float, list)):
                np.testing.assert_allclose(summary_b[k], v, rtol=1e-9, atol=1e-12, err_msg=k)
            else:
                assert summary_b[k] == v, k


def _assert_files_equal(path_a, path_b, tol=PARITY):
    with h5py.File(path_a) as fa, h5py.File(path_b) as fb:
        for k in EST_FIELDS:
            x, y = fa[f"est/{k}"][()], fb[f"est/{k}"][()]
            assert x.shape == y.shape and np.array_equal(np.isnan(x), np.isnan(y)), k
            ok = ~np.isnan(x)
            err = float(np.max(np.abs(x - y)[ok] / np.maximum(1.0, np.abs(x[ok])), initial=0.0))
            assert err <= tol, f"{k}: {err:.3g}"
        for k in ("status", "gated_updates", "floor_events", "stop_sample"):
            assert fa.attrs[k] == fb.attrs[k], k


@pytest.fixture(scope="module")
def sim_files(tmp_path_factory):
    """Two simulated walks with the phone's orientation, as sequence files."""
    d = tmp_path_factory.mktemp("compiled")
    paths = []
    for k, placement in enumerate(("pocket", "hand")):
        seq, _ = simulate_walk(SimConfig(duration_s=40.0, n_turns=2, placement=placement, seed=31 + k))
        paths.append(d / f"walk{k}.h5")
        write_sequence(seq, paths[-1])
    return paths


def _pipeline_parity(paths, tmp_path, cfg, piece_s=3.333, stream_first=True):
    """run_sequences (one batch of all ``paths``) and, for the first, stream_run in pieces: NumPy against compiled
    (a streamed run differs from the whole one by the network's pieces, ~1e-8 m here, in either backend; the backends
    agree on each to 1e-12)."""
    adapter = load_adapter(MODEL)
    seqs = [read_sequence(p) for p in paths]
    ra, rb = _both(lambda c: run_sequences(seqs, adapter, c, init_mode="auto"), cfg)
    for x, y in zip(ra, rb):
        _assert_runs_equal(x, y)
    if stream_first:
        for c, name in ((cfg.replace(backend="numpy"), "np.h5"), (cfg.replace(backend="numba"), "nb.h5")):
            stream_run(paths[0], adapter, c, tmp_path / name, init_mode="auto", piece_s=piece_s)
        _assert_files_equal(tmp_path / "np.h5", tmp_path / "nb.h5")
    return ra


@needs_numba
def test_pipeline_simulated_batch_and_stream(sim_files, tmp_path):
    """The shipped model and the fused default (the steps; the heading aid with the simulated phone's orientation) on
    a batch of two simulated walks, and the first streamed in pieces that cut the windows and the update grid."""
    cfg = mode_defaults("velocity").replace(yaw_aid_needs_north=False)  # the simulated phone's frame is not said to be north
    ra = _pipeline_parity(sim_files, tmp_path, cfg)
    assert ra[0].fusion["steps"] > 0 and ra[0].fusion.get("heading", 1) != 0  # the aids ran


@needs_numba
def test_pipeline_real_example_recording(tmp_path):
    """The bundled real walk (Inria, Nexus 5 in a front pocket, motion-capture reference), whole and streamed."""
    ra = _pipeline_parity([EXAMPLE], tmp_path, mode_defaults("velocity"), piece_s=7.7)
    assert ra[0].metrics is not None and ra[0].fusion["steps"] > 0


REAL = ("Guillaume_Nexus5_Dist_FrontPocket.h5", "xyz10_site2_B1_5dd511d5d48f840006f148e0.h5")


@needs_numba
@pytest.mark.parametrize("name", REAL)
def test_pipeline_development_recordings(name, tmp_path):
    """Imported development recordings (a motion-capture walk with a disturbed magnetometer; a mall walk with its
    waypoints), whole and streamed."""
    path = SEQS / name
    if not path.exists():
        pytest.skip(f"development recording {path} not found (import the development set into {SEQS}, or set PDR_SEQS)")
    _pipeline_parity([path], tmp_path, mode_defaults("velocity"), piece_s=9.1)
