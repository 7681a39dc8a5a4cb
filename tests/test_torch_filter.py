"""The torch replica as a differentiable filter: gradients against central differences, no NaN at a still
start, float32 against float64, the "train" outputs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pdr_core.config import FilterConfig
from pdr_core.evaluation.reference import body_velocity_target, reference_initial_state
from pdr_core.sim import SimConfig, simulate_walk
from pdr_learn import filter as tf

F64 = torch.float64
START = 400


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def walk_inputs(n: int, B: int, acc_mode: str = "linear", dtype=F64):
    """B simulated recordings, n samples from 2 s into the walk: inputs, reference start state, P0, target v_body."""
    gyro, acc, state, target = [], [], [], []
    for b in range(B):
        seq, truth = simulate_walk(SimConfig(duration_s=14.0, placement=("hand", "pocket", "texting")[b % 3], seed=20 + b,
                                             n_turns=1, n_stops=0, rest_start_s=0.5, rest_end_s=0.5))
        sl = slice(START, START + n)
        gyro.append(seq.gyro_rad_s[sl])
        acc.append(seq.acc_lin_m_s2[sl] if acc_mode == "linear" else seq.acc_m_s2[sl])
        init = reference_initial_state(seq, START)
        state.append((init.R_wi, init.v_w, init.p_w - init.p_w, init.R_bi))  # positions relative to the start
        target.append(body_velocity_target(truth.v_w[sl]))
        t = seq.t_s[sl]
    T = lambda x: torch.as_tensor(np.asarray(x), dtype=dtype)  # noqa: E731
    R_wi, v_w, p_w, R_bi = (T(np.stack(x)) for x in zip(*state))
    cfg = FilterConfig(acc_mode=acc_mode)
    return {
        "gyro": T(np.stack(gyro)), "acc": T(np.stack(acc)), "t": torch.as_tensor(t, dtype=F64),
        "R_wi": R_wi, "v_w": v_w, "p_w": p_w, "R_bi": R_bi,
        "P0": T(np.repeat(cfg.P0[None], B, axis=0)), "target": T(np.stack(target)), "cfg": cfg,
    }


def smooth_noise(cfg: FilterConfig, B: int, n: int, seed: int, dtype=F64) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    u = np.arange(n)[None, :, None] / 200.0
    z = 1.5 * np.tanh(rng.normal(size=(B, 1, 3)) * np.sin(2 * np.pi * rng.uniform(0.2, 2.0, (B, 1, 3)) * u + rng.uniform(0, 6, (B, 1, 3))))
    return torch.as_tensor(cfg.N0 * 10.0**z, dtype=dtype)


def loss_fn(w, cfg, noise, v0=None, outputs="train"):
    state0 = tf.make_state(w["R_wi"], w["v_w"] if v0 is None else v0, w["p_w"], R_bi=w["R_bi"])
    out = tf.run_filter(w["gyro"], w["acc"], w["t"], noise, state0, w["P0"], cfg, outputs=outputs)
    return ((out.v_body - w["target"]) ** 2).sum(-1).mean()


# the default window (speed from the initial velocity over 50 steps) and a 0.1 s window (ring buffer full at step 20)
WINDOWS = (5.0, 0.1)


@pytest.fixture(scope="module")
def short_walk():
    return walk_inputs(50, 2)


@pytest.mark.parametrize("window_s", WINDOWS)
def test_noise_gradient_matches_central_differences(short_walk, window_s):
    w = short_walk
    cfg = w["cfg"].replace(speed_window_s=window_s)
    noise = smooth_noise(cfg, 2, 50, seed=1).requires_grad_()
    loss = loss_fn(w, cfg, noise)
    (grad,) = torch.autograd.grad(loss, noise)
    assert torch.all(grad[:, 0] == 0)  # the variances of sample 0 are never used
    assert torch.all(grad[:, 1:].abs().sum(-1) > 0)  # every later sample's variances matter
    rng = np.random.default_rng(2)
    eps = 1e-6
    with torch.no_grad():
        # random directions over the whole sequence, relative to each variance (they span 1e-2..1e2)
        for _ in range(3):
            u = torch.as_tensor(rng.normal(size=noise.shape), dtype=F64) * noise
            fd = (loss_fn(w, cfg, noise + eps * u) - loss_fn(w, cfg, noise - eps * u)) / (2 * eps)
            an = (grad * u).sum()
            assert abs(float(fd - an)) <= 1e-6 * abs(float(an)) + 1e-12, (float(fd), float(an))
        # single entries: early, in the middle, last step; each channel
        for b, n, k in ((0, 1, 0), (1, 25, 1), (0, 49, 2), (1, 30, 0)):
            e = torch.zeros_like(noise)
            e[b, n, k] = 1e-4 * noise[b, n, k]  # one entry moves the loss little: a larger step against rounding
            fd = (loss_fn(w, cfg, noise + e) - loss_fn(w, cfg, noise - e)) / (2 * e[b, n, k])
            assert abs(float(fd - grad[b, n, k])) <= 1e-6 * abs(float(grad[b, n, k])) + 1e-12, (b, n, k)


@pytest.mark.parametrize("window_s", WINDOWS)
def test_initial_velocity_gradient_passes_gradcheck(short_walk, window_s):
    w = short_walk
    cfg = w["cfg"].replace(speed_window_s=window_s)
    noise = smooth_noise(cfg, 2, 50, seed=3)
    v0 = w["v_w"].clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda v: loss_fn(w, cfg, noise, v0=v), (v0,), eps=1e-6, atol=1e-9, rtol=1e-6)
    (grad,) = torch.autograd.grad(loss_fn(w, cfg, noise, v0=v0), v0)
    assert float(grad.abs().max()) > 1e-3  # the initial velocity really matters to the loss


@pytest.mark.parametrize("acc_mode", ("linear", "raw"))
@pytest.mark.parametrize("window_s", WINDOWS)
def test_gradients_are_finite_from_a_still_phone_at_zero_rotation(acc_mode, window_s):
    """Zero rotation, zero velocity, zero position, zero input: every norm and angle is exactly zero."""
    cfg = FilterConfig(acc_mode=acc_mode, speed_window_s=window_s)
    B, n = 2, 60
    eye = torch.eye(3, dtype=F64).expand(B, 3, 3)
    R_wi = eye.clone().requires_grad_()
    v0 = torch.zeros(B, 3, dtype=F64, requires_grad=True)
    noise = torch.as_tensor(np.tile(cfg.N0, (B, n, 1)), dtype=F64).requires_grad_()
    gyro = torch.zeros(B, n, 3, dtype=F64, requires_grad=True)
    acc = torch.as_tensor(np.tile(-cfg.gravity_w, (B, n, 1)), dtype=F64).requires_grad_()  # specific force at rest
    state0 = tf.make_state(R_wi, v0, torch.zeros(B, 3, dtype=F64), R_bi=eye)
    P0 = torch.as_tensor(np.tile(cfg.P0, (B, 1, 1)), dtype=F64)
    t = torch.arange(n, dtype=F64) / cfg.rate_hz
    out = tf.run_filter(gyro, acc, t, noise, state0, P0, cfg)
    assert torch.all(out.v_w == 0) and torch.all(out.p_w == 0)  # the phone stays exactly still
    target = torch.tensor([0.5, 0.0, 0.0], dtype=F64)
    loss = ((out.v_body - target) ** 2).sum(-1).mean()
    grads = torch.autograd.grad(loss, (noise, v0, R_wi, gyro, acc))
    for name, g in zip(("noise", "v0", "R_wi", "gyro", "acc"), grads):
        assert torch.all(torch.isfinite(g)), name
    # real gradients, not zeros: the loss moves with the initial velocity and the acceleration input
    assert float(grads[1].abs().max()) > 1e-3 and float(grads[4].abs().max()) > 1e-5
    if acc_mode == "raw":  # a rotation error turns gravity into a horizontal acceleration
        assert float(grads[3].abs().max()) > 1e-5


@pytest.mark.parametrize("acc_mode", ("linear", "raw"))
def test_float32_stays_close_to_float64_over_2000_steps(acc_mode):
    n, B = 2000, 3
    w64 = walk_inputs(n, B, acc_mode)
    w32 = walk_inputs(n, B, acc_mode, dtype=torch.float32)
    cfg = w64["cfg"]
    out = {}
    for dt, w in ((F64, w64), (torch.float32, w32)):
        state0 = tf.make_state(w["R_wi"], w["v_w"], w["p_w"], R_bi=w["R_bi"])
        with torch.no_grad():
            out[dt] = tf.run_filter(w["gyro"], w["acc"], w["t"], smooth_noise(cfg, B, n, 4, dtype=dt), state0, w["P0"], cfg)
    assert out[torch.float32].v_body.dtype == torch.float32
    for name in ("v_body", "v_w", "p_w", "p_inter_w", "q_wi_wxyz", "q_bi_wxyz", "y_meas"):
        a, b = getattr(out[F64], name)[:, 1:], getattr(out[torch.float32], name)[:, 1:].double()
        assert float((a - b).abs().max()) < 1e-3, name
    assert float(out[F64].p_w[:, -1].norm(dim=-1).min()) > 2.0  # it walked


def test_train_outputs_equal_all_outputs_and_refuse_bad_arguments(short_walk):
    w = short_walk
    cfg = w["cfg"]
    noise = smooth_noise(cfg, 2, 50, seed=5)
    state0 = tf.make_state(w["R_wi"], w["v_w"], w["p_w"], R_bi=w["R_bi"])
    args = (w["gyro"], w["acc"], w["t"], noise, state0, w["P0"], cfg)
    full, train = tf.run_filter(*args), tf.run_filter(*args, outputs="train")
    for name in ("t_s", "p_w", "v_w", "v_body", "P"):
        assert torch.equal(getattr(full, name), getattr(train, name)), name
    assert train.q_wi_wxyz is None and train.P_diag is None and train.y_meas is None
    with pytest.raises(ValueError, match="outputs"):
        tf.run_filter(*args, outputs="loss")
    with pytest.raises(ValueError, match="noise_diag"):
        tf.run_filter(w["gyro"], w["acc"], w["t"], noise[:, :10], state0, w["P0"], cfg)
    with pytest.raises(ValueError, match="rate_hz"):
        tf.run_filter(w["gyro"], w["acc"], 2 * w["t"], noise, state0, w["P0"], cfg)


def test_checkpointed_run_gives_the_same_values_and_gradients(short_walk):
    w = short_walk
    cfg = w["cfg"].replace(speed_window_s=0.1)
    base = smooth_noise(cfg, 2, 50, seed=6)
    grads = []
    for steps in (None, 7):
        noise = base.clone().requires_grad_()
        state0 = tf.make_state(w["R_wi"], w["v_w"], w["p_w"], R_bi=w["R_bi"])
        out = tf.run_filter(w["gyro"], w["acc"], w["t"], noise, state0, w["P0"], cfg, outputs="train", checkpoint_steps=steps)
        loss = ((out.v_body - w["target"]) ** 2).sum(-1).mean()
        grads.append((out.v_body.detach(), torch.autograd.grad(loss, noise)[0]))
    assert torch.equal(grads[0][0], grads[1][0])
    assert float((grads[0][1] - grads[1][1]).abs().max()) <= 1e-15 * float(grads[0][1].abs().max())
    assert float(grads[0][1].abs().max()) > 0
    with pytest.raises(ValueError, match="checkpoint_steps"):
        tf.run_filter(w["gyro"], w["acc"], w["t"], base, tf.make_state(w["R_wi"], w["v_w"], w["p_w"]), w["P0"], cfg, checkpoint_steps=0)
