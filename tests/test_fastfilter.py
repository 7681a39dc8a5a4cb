"""The fast filter path against the per-step reference: every output equal to 1e-9 on simulated walks."""

from __future__ import annotations

import numpy as np
import pytest

from pdr_core.filter import fast_kernels
from pdr_core.config import FilterConfig
from pdr_core.filter.fast import run_filter_fast
from pdr_core.filter.loop import FilterOutput, run_filter
from pdr_core.filter.iekf import State, make_state
from pdr_core.pipeline.init import initial_state
from pdr_core.filter.lie import so3_exp_left_jacobian
from pdr_core.filter.measurements import BodyVelocityPseudo
from pdr_core.sim import SimConfig, simulate_walk

N_STEPS = 4200  # more than four speed windows of 1000 samples
TOL = 1e-9


def walks(placements, mode, seed0=0):
    """Simulated walks (one per placement, different paths and sensor errors), cut to a common length.

    Returns gyro, acc (B, N, 3), t (N,), the reference initial state (State) and the initial speeds (B,).
    """
    recs = []
    for k, placement in enumerate(placements):
        seq, _ = simulate_walk(SimConfig(duration_s=N_STEPS / 200.0 + 1.0, n_turns=1, placement=placement, seed=seed0 + k))
        recs.append((seq, initial_state(seq, "gt")))
    n = min(len(s) - ini.index for s, ini in recs)
    acc = [s.acc_lin_m_s2 if mode == "linear" else s.acc_m_s2 for s, _ in recs]
    gyro = np.stack([s.gyro_rad_s[i.index : i.index + n] for s, i in recs])
    acc = np.stack([a[i.index : i.index + n] for a, (_, i) in zip(acc, recs)])
    t = recs[0][0].t_s[:n] - recs[0][0].t_s[0]
    state0 = make_state(
        R_wi=np.stack([i.R_wi for _, i in recs]), v_w=np.stack([i.v_w for _, i in recs]),
        p_w=np.stack([i.p_w for _, i in recs]), R_bi=np.stack([i.R_bi for _, i in recs]),
    )
    return gyro, acc, t, state0


def varying_noise(cfg, B, n, seed):
    """Measurement variances that change at every sample (as an adapter's), spanning 1/30 to 30 times N0."""
    rng = np.random.default_rng(seed)
    return cfg.N0 * 10.0 ** rng.uniform(-1.5, 1.5, size=(B, n, 3))


def assert_same(fast: FilterOutput, ref: FilterOutput, tol=TOL):
    for name in FilterOutput._fields[:-2]:
        a, b = getattr(fast, name), getattr(ref, name)
        assert a.shape == b.shape, name
        assert np.array_equal(np.isnan(a), np.isnan(b)), name
        finite = ~np.isnan(b)
        err = float(np.max(np.abs(a - b)[finite] / np.maximum(1.0, np.abs(b[finite])), initial=0.0))
        assert err <= tol, f"{name}: {err:.3g}"
    for name, a, b in zip(State._fields, fast.state, ref.state):
        np.testing.assert_allclose(a, b, rtol=0, atol=tol, err_msg=name)
    np.testing.assert_allclose(fast.P, ref.P, rtol=0, atol=tol)


CASES = [
    ("linear", ("pocket",), None),
    ("raw", ("swinging",), 0.7),
    ("linear", ("hand", "texting", "swinging", "pocket", "phoning"), np.array([0.0, 0.5, 1.0, 1.5, 2.5])),
    ("raw", ("phoning", "pocket", "hand", "texting", "swinging"), None),
]


@pytest.mark.parametrize("backend", ["numpy", "numba"])
@pytest.mark.parametrize("mode, placements, v_fw0", CASES)
def test_fast_path_equals_reference(mode, placements, v_fw0, backend):
    """The fast loop (NumPy; and compiled, where numba is installed) against the per-step reference."""
    if backend == "numba":
        pytest.importorskip("numba", reason="the compiled backend needs numba (the fast extra)")
    cfg = FilterConfig(acc_mode=mode, backend=backend)
    gyro, acc, t, state0 = walks(placements, mode, seed0=len(placements))
    B, n = gyro.shape[:2]
    assert n >= N_STEPS
    noise = varying_noise(cfg, B, n, seed=B)
    P0 = np.tile(cfg.P0, (B, 1, 1))
    v0 = None if v_fw0 is None else np.broadcast_to(v_fw0, (B,)).astype(float)
    ref = run_filter(gyro, acc, t, noise, state0, P0, cfg, model=BodyVelocityPseudo(cfg, v0), fast=False)
    fast = run_filter_fast(gyro, acc, t, noise, state0, P0, cfg, v_fw0_m_s=v0)
    assert_same(fast, ref)
    # the comparison is not vacuous: the estimates moved, the speed measurement switched from v_fw0 to the window
    assert np.all(np.linalg.norm(np.diff(ref.p_w, axis=1), axis=-1).sum(-1) > 2.0)
    if v0 is not None:
        np.testing.assert_allclose(fast.y_meas[:, 1, 0], np.minimum(v0, cfg.speed_cap_m_s), rtol=0, atol=0)
    assert np.all(np.ptp(fast.y_meas[:, 1500:, 0], axis=1) > 0.01)


def test_recordings_of_a_batch_are_independent():
    """Recording b of a batch of five gives the numbers of its own run (the vectorised and the per-recording
    Python-float algebra agree)."""
    cfg = FilterConfig(backend="numpy")
    gyro, acc, t, state0 = walks(("hand", "pocket", "texting", "swinging", "phoning"), "linear", seed0=20)
    gyro, acc, t = gyro[:, :1500], acc[:, :1500], t[:1500]
    noise = varying_noise(cfg, 5, 1500, seed=3)
    batch = run_filter_fast(gyro, acc, t, noise, state0, np.tile(cfg.P0, (5, 1, 1)), cfg)
    for b in (0, 3):
        s0 = State(*(x[b : b + 1] for x in state0))
        single = run_filter_fast(gyro[b : b + 1], acc[b : b + 1], t, noise[b : b + 1], s0, cfg.P0[None], cfg)
        for name in FilterOutput._fields[:-2]:
            np.testing.assert_allclose(getattr(batch, name)[b : b + 1], getattr(single, name), rtol=0, atol=1e-11, err_msg=name)


def test_uneven_clock_and_short_recordings():
    """Per-step dt from the timestamps (a jittered clock, per-recording times); recordings shorter than the window."""
    cfg = FilterConfig()
    gyro, acc, t, state0 = walks(("hand", "pocket", "phoning"), "linear", seed0=40)
    rng = np.random.default_rng(5)
    n = 1400
    t_b = t[:n] + rng.uniform(-1e-5, 1e-5, size=(3, n)) + np.array([[0.0], [10.0], [100.0]])
    noise = varying_noise(cfg, 3, n, seed=6)
    P0 = np.tile(cfg.P0, (3, 1, 1))
    for m in (1, 2, 600, n):
        args = (gyro[:, :m], acc[:, :m], t_b[:, :m], noise[:, :m], state0, P0, cfg)
        assert_same(run_filter_fast(*args), run_filter(*args, fast=False))


def test_run_filter_dispatch():
    cfg = FilterConfig()
    gyro, acc, t, state0 = walks(("texting",), "linear", seed0=50)
    args = (gyro[:, :300], acc[:, :300], t[:300], varying_noise(cfg, 1, 300, 1), state0, cfg.P0[None], cfg)
    model = BodyVelocityPseudo(cfg, v_fw0_m_s=np.array([1.1]))
    fast = run_filter_fast(*args, v_fw0_m_s=np.array([1.1]))
    by_default = run_filter(*args, model=model)
    for name in FilterOutput._fields[:-2]:
        np.testing.assert_array_equal(getattr(by_default, name), getattr(fast, name), err_msg=name)

    class Subclass(BodyVelocityPseudo):  # another model (even a derived one) runs the per-step reference
        pass

    ref = run_filter(*args, model=model, fast=False)
    other = run_filter(*args, model=Subclass(cfg, v_fw0_m_s=np.array([1.1])))
    for name in FilterOutput._fields[:-2]:
        np.testing.assert_array_equal(getattr(other, name), getattr(ref, name), err_msg=name)


def test_bad_input_is_refused():
    cfg = FilterConfig()
    gyro, acc, t, state0 = walks(("hand",), "linear", seed0=60)
    gyro, acc, t = gyro[:, :50], acc[:, :50], t[:50]
    with pytest.raises(ValueError, match="noise_diag"):
        run_filter_fast(gyro, acc, t, np.ones((1, 50, 2)), state0, cfg.P0[None], cfg)
    with pytest.raises(ValueError, match="strictly increasing"):
        run_filter_fast(gyro, acc, t[::-1], np.ones((1, 50, 3)), state0, cfg.P0[None], cfg)
    bad = gyro.copy()
    bad[0, 7, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        run_filter_fast(bad, acc, t, np.ones((1, 50, 3)), state0, cfg.P0[None], cfg)


@pytest.mark.parametrize("scale", [0.0, 1e-12, 1e-6, 1e-3, 0.3, 3.0])
def test_rotation_algebra_matches_lie(scale, monkeypatch):
    """Exponential and left Jacobian, both the vectorised and the Python-float forms, against pdr_core.filter.lie."""
    phi = np.random.default_rng(1).normal(size=(4, 2, 3)) * scale
    Exp_ref, J_ref = so3_exp_left_jacobian(phi)
    for scalar_max_b in (0, 10):
        monkeypatch.setattr(fast_kernels, "_SCALAR_MAX_B", scalar_max_b)
        Exp, J = fast_kernels._so3_exp_jacobian(phi)
        np.testing.assert_allclose(Exp, Exp_ref, rtol=0, atol=4e-16)
        np.testing.assert_allclose(J, J_ref[:, 0], rtol=0, atol=4e-16)


def test_cholesky_inverse(monkeypatch):
    rng = np.random.default_rng(2)
    A = rng.normal(size=(6, 3, 3))
    HPHt = A @ A.mT * rng.uniform(1e-4, 1.0, size=(6, 1, 1))
    noise = rng.uniform(0.01, 3.0, size=(6, 3))
    S = HPHt + noise[:, :, None] * np.eye(3)
    for scalar_max_b in (0, 10):
        monkeypatch.setattr(fast_kernels, "_SCALAR_MAX_B", scalar_max_b)
        L_inv = fast_kernels._cholesky_inverse(HPHt, noise)
        assert np.all(np.triu(L_inv, 1) == 0.0)
        np.testing.assert_allclose(L_inv.mT @ L_inv, np.linalg.inv(S), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(L_inv @ S @ L_inv.mT, np.broadcast_to(np.eye(3), S.shape), rtol=0, atol=1e-12)
