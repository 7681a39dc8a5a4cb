"""The velocity mode's preintegrated blocks (pdr_core.filter.preintegration) against the step-by-step recursion:
the block's end, the per-step covariance recovered afterwards, whole runs, and runs in pieces that cut blocks."""

from __future__ import annotations

import numpy as np
import pytest

from pdr_core.config import mode_defaults
from pdr_core.filter import fast as fastfilter
from pdr_core.filter import preintegration as pi
from pdr_core.filter.fast import FastFilter, run_filter_fast_checked
from pdr_core.filter.loop import run_filter
from pdr_core.model.velocity import LearnedVelocity, dense_noise
from tests.test_fastfilter import assert_same, walks
from tests.test_stream import _velocity_inputs, concat, cut_points


def _start(B: int, mode: str, seed: int):
    """A work state of B walks with a full (random, positive definite) P and non-zero biases, the inputs of 60 steps
    and a jittered clock (dt 5 ms +- 0.1 ms)."""
    cfg = mode_defaults("velocity").replace(acc_mode=mode)
    gyro, acc, _, s0 = walks(["hand", "pocket", "swinging"][:B], mode, seed0=seed)
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(B, 18, 18)) * 3e-3
    P0 = np.tile(cfg.P0, (B, 1, 1)) + A @ A.mT
    w = fastfilter._FilterArrays(s0, P0, cfg)
    w.bias[:] = rng.normal(size=(B, 6)) * 1e-2
    w.X = w.X.copy()
    w.X[:, :, 4] += rng.normal(size=(B, 3)) * 300.0  # far from the origin: the skew(p) R terms of G are large
    n = 60
    g = np.ascontiguousarray(np.moveaxis(gyro[:, 500 : 500 + n], 1, 0))
    a = np.ascontiguousarray(np.moveaxis(acc[:, 500 : 500 + n], 1, 0))
    dt = 0.005 + rng.uniform(-1e-4, 1e-4, (n, B))
    return w, g, a, dt


def _step_by_step(w, g, a, dt):
    """States (n, B, 3, 5), P diagonals (n, B, 18) and the last P of fast._propagate, one step at a time."""
    X, d = [], []
    for k in range(len(g)):
        fastfilter._propagate(w, g[k], a[k], dt[k][:, None])
        X.append(w.X.copy())
        d.append(w.P_diag.copy())
    return np.stack(X), np.stack(d), w.P.copy()


def _rel(a, b):
    return float(np.max(np.abs(a - b) / np.maximum(1.0, np.abs(b))))


@pytest.mark.parametrize("mode", ["raw", "linear"])
@pytest.mark.parametrize("B", [1, 3])
@pytest.mark.parametrize("n", [1, 2, 7, 20, 33])
def test_block_end_equals_step_by_step(mode, B, n):
    """One block of n steps (with gravity or gravity-free, a full P, biases, positions 300 m out, a jittered
    clock): the states after every step and the covariance at the end are those of the step recursion."""
    w, g, a, dt = _start(B, mode, seed=3)
    X0, bias, P0 = w.X.copy(), w.bias.copy(), w.P.copy()
    X_ref, _, P_ref = _step_by_step(w, g[:n], a[:n], dt[:n])
    cst = pi.block_constants(dt[None, :n], w.g_w, w.q6.ravel(), w.q_walk.ravel()).at(0)
    Z, P_end = pi.propagate_to_end(X0, bias, P0, g[:n], a[:n], cst, pi.PreintWork(n, B, w.g_w))
    assert _rel(Z[0, :, :, :5], X0) == 0.0
    assert _rel(Z[1:, :, :, :5], X_ref) < 1e-13
    assert _rel(P_end, P_ref) < 1e-12
    assert np.all(Z[:, :, :, 5] == (0.0 if w.g_w is None else w.g_w))


def test_scan_prefix_does_not_depend_on_the_block_length():
    """The state after step k of a block is the same number whatever the block's length (what lets a block cut
    by the end of a piece be recomputed whole in the next one with the numbers of one run)."""
    w, g, a, dt = _start(1, "raw", seed=4)
    csts = {n: pi.block_constants(dt[None, :n], w.g_w, w.q6.ravel(), w.q_walk.ravel()).at(0) for n in (5, 20, 33)}
    Zs = {n: pi.propagate_to_end(w.X, w.bias, w.P, g[:n], a[:n], csts[n], pi.PreintWork(n, 1, w.g_w))[0].copy() for n in csts}
    assert np.array_equal(Zs[5], Zs[20][:6]) and np.array_equal(Zs[20], Zs[33][:21])


@pytest.mark.parametrize("mode", ["raw", "linear"])
def test_inner_diagonals_equal_step_by_step(mode, monkeypatch):
    """The covariance diagonals inside blocks, recovered for several blocks at once (in chunks) from each block's
    start covariance and states, are those of the step recursion."""
    monkeypatch.setattr(pi, "_CHUNK_BLOCKS", 2)  # three blocks: two chunks
    B, n = 2, 20
    w, g, a, dt = _start(B, mode, seed=5)
    P_starts, X_priors, diags = [], [], []
    for blk in range(3):
        sl = slice(blk * n, (blk + 1) * n)
        P_starts.append(w.P.copy())
        X_start = w.X.copy()
        X_ref, d_ref, _ = _step_by_step(w, g[sl], a[sl], dt[sl])
        X_priors.append(np.concatenate([X_start[None], X_ref[:-1]]))
        diags.append(d_ref)
    d = pi.inner_diagonals(np.stack(P_starts), np.stack(X_priors), dt.reshape(3, n, B), w.g_w, w.q6.ravel(), w.q_walk.ravel())
    assert d.shape == (3, n, B, 18)
    assert _rel(d, np.stack(diags)) < 1e-13


@pytest.mark.parametrize("B", [1, 2])
def test_recovered_per_sample_estimates_equal_the_reference(B):
    """A whole run by blocks on a jittered clock: every per-sample output (the states and covariance inside the
    blocks included) equals the step-by-step reference loop to 1e-9."""
    cfg = mode_defaults("velocity").replace(backend="numpy")  # the NumPy loop's preintegrated blocks
    gyro, acc, t, s0 = walks(["swinging", "hand"][:B], "raw", seed0=21)
    t = t + np.random.default_rng(1).uniform(-1e-4, 1e-4, t.shape) * (np.arange(len(t)) > 0)
    model, noise_e = _velocity_inputs(gyro, acc, B, 4)
    nd = dense_noise(gyro.shape[1], model.ends, noise_e, cfg.N0)
    P0 = np.tile(cfg.P0, (B, 1, 1))
    fast = run_filter(gyro, acc, t, nd, s0, P0, cfg, model=model, fast=True)
    ref = run_filter(gyro, acc, t, nd, s0, P0, cfg, model=model, fast=False)
    assert_same(fast, ref)


def test_pieces_that_cut_blocks_equal_one_run():
    """Pieces of 1 to 45 samples (shorter than a block, ending inside blocks at every offset and on update samples):
    the open block is carried and recomputed whole, every output equals the one-piece run bit for bit."""
    cfg = mode_defaults("velocity").replace(backend="numpy")  # the NumPy loop's preintegrated blocks
    gyro, acc, t, s0 = walks(["pocket"], "raw", seed0=23)
    gyro, acc, t = gyro[:, :1400], acc[:, :1400], t[:1400]
    model, noise_e = _velocity_inputs(gyro, acc, 1, 5)
    n = gyro.shape[1]
    nd = dense_noise(n, model.ends, noise_e, cfg.N0)
    P0 = cfg.P0[None]
    whole, _ = run_filter_fast_checked(gyro, acc, t, nd, s0, P0, cfg, velocity=model)
    ff = FastFilter(s0, P0, cfg, velocity=True)
    sizes = [1, 2, 19, 20, 21, 7, 40, 13, 45, 3, 20, 20, 1] * 10
    outs, a, carried = [], 0, 0
    for size in sizes:
        b = min(n, a + size)
        sel = (model.ends >= a) & (model.ends < b)
        outs.append(ff.advance(gyro[:, a:b], acc[:, a:b], t[a:b], nd[:, a:b], velocity=LearnedVelocity(model.ends[sel], model.y_l[:, sel], model.R_il[:, sel])))
        carried += ff._open is not None and (b - 1) % 20 != 0
        a = b
        if a == n:
            break
    ff_last = ff.advance(gyro[:, a:], acc[:, a:], t[a:], nd[:, a:], velocity=LearnedVelocity(model.ends[model.ends >= a], model.y_l[:, model.ends >= a], model.R_il[:, model.ends >= a])) if a < n else None
    if ff_last is not None:
        outs.append(ff_last)
    assert carried > 20  # pieces did end inside blocks
    assert not ff._stepwise
    assert_same(concat(outs), whole, tol=0.0)


def _held(P_diag: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """P_diag (B, N, 18) with every row but the first and the updates' replaced by the last update's before it."""
    out = P_diag.copy()
    anchors = {0, *np.asarray(ends).tolist()}
    for k in range(1, P_diag.shape[1]):
        if k not in anchors:
            out[:, k] = out[:, k - 1]
    return out


@pytest.mark.parametrize("B", [1, 2, 6])
def test_covariance_at_the_updates_only(B):
    """``p_diag_every_sample = False`` (B = 1, 2: the preintegrated blocks, which then skip the covariance inside
    them; B = 6: the per-step path, which computes it and holds it the same way): every estimate, the state and the
    last P are those of the default run bit for bit, P_diag equals the default's at the first sample and at the
    updates, and between them holds the last update's."""
    cfg = mode_defaults("velocity").replace(backend="numpy")  # the NumPy loop's preintegrated blocks
    kinds = ["swinging", "hand", "pocket"] * 2
    gyro, acc, t, s0 = walks(kinds[:B], "raw", seed0=31)
    model, noise_e = _velocity_inputs(gyro, acc, B, 6)
    nd = dense_noise(gyro.shape[1], model.ends, noise_e, cfg.N0)
    P0 = np.tile(cfg.P0, (B, 1, 1))
    every, _ = run_filter_fast_checked(gyro, acc, t, nd, s0, P0, cfg, velocity=model)
    held, _ = run_filter_fast_checked(gyro, acc, t, nd, s0, P0, cfg.replace(p_diag_every_sample=False), velocity=model)
    for name in every._fields[:-2]:
        if name != "P_diag":
            assert np.array_equal(getattr(held, name), getattr(every, name), equal_nan=True), name
    np.testing.assert_array_equal(held.P, every.P)
    want = _held(every.P_diag, model.ends)
    assert not np.array_equal(want, every.P_diag)  # the covariance does move between the updates
    np.testing.assert_array_equal(held.P_diag, want)


def test_covariance_at_the_updates_only_in_pieces():
    """The same in pieces that cut blocks and hold no update (1 to 45 samples): the rows before a piece's first
    update take the last update of an earlier piece; the pieces give the one-piece run bit for bit."""
    cfg = mode_defaults("velocity").replace(p_diag_every_sample=False, backend="numpy")
    gyro, acc, t, s0 = walks(["pocket"], "raw", seed0=23)
    gyro, acc, t = gyro[:, :900], acc[:, :900], t[:900]
    model, noise_e = _velocity_inputs(gyro, acc, 1, 5)
    n = gyro.shape[1]
    nd = dense_noise(n, model.ends, noise_e, cfg.N0)
    whole, _ = run_filter_fast_checked(gyro, acc, t, nd, s0, cfg.P0[None], cfg, velocity=model)
    ff = FastFilter(s0, cfg.P0[None], cfg, velocity=True)
    outs, pts = [], cut_points(n, [1, 2, 19, 20, 21, 7, 40, 13, 45, 3] * 10)
    for a, b in zip(pts, pts[1:]):
        sel = (model.ends >= a) & (model.ends < b)
        outs.append(ff.advance(gyro[:, a:b], acc[:, a:b], t[a:b], nd[:, a:b], velocity=LearnedVelocity(model.ends[sel], model.y_l[:, sel], model.R_il[:, sel])))
    assert_same(concat(outs), whole, tol=0.0)
