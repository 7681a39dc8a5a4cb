"""The benchmarks' yardstick (the plain dense per-step filter) computes what the filter computes, in both modes:
the speed-ups of benchmarks/README.md compare equal work."""

from __future__ import annotations

import numpy as np

from benchmarks.bench_filter import make_batch
from benchmarks.yardstick import check_parity, check_parity_velocity, yardstick_filter
from pdr_core.config import FilterConfig, mode_defaults
from pdr_core.filter.lie import so3_exp
from pdr_core.model.velocity import dense_noise, window_ends


def test_paper_yardstick_equals_run_filter():
    cfg = FilterConfig()
    gyro, acc, t, noise, state0 = make_batch(1, 1500, cfg)
    assert check_parity(gyro, acc, t, noise, state0, cfg) < 1e-10


def test_velocity_yardstick_equals_run_filter():
    cfg = mode_defaults("velocity")
    n = 1500
    gyro, acc, t, _, state0 = make_batch(1, n, cfg, seed0=200, raw=True)
    rng = np.random.default_rng(3)
    ends = window_ends(n, 20)
    y = np.concatenate([rng.normal(0, 1, (1, len(ends), 2)), np.zeros((1, len(ends), 1))], axis=-1)
    R_il = np.stack([so3_exp(rng.normal(0, 1, 3)) for _ in ends])[None]
    noise = dense_noise(n, ends, 10 ** rng.uniform(-2, 0, (1, len(ends), 3)), cfg.N0)
    assert check_parity_velocity(gyro, acc, t, noise, state0, cfg, (ends, y, R_il)) < 1e-10
    # the parity is not trivial: the yardstick applies the updates (another value at one of them moves the end)
    s0 = [state0.R_wi[0], state0.v_w[0], state0.p_w[0], state0.R_bi[0]]
    y2 = y.copy()
    y2[0, 10, 0] += 0.5
    p_a = yardstick_filter(gyro[0], acc[0], t, noise[0], *s0, cfg, velocity=(ends, y[0], R_il[0]))["p_w"][-1]
    p_b = yardstick_filter(gyro[0], acc[0], t, noise[0], *s0, cfg, velocity=(ends, y2[0], R_il[0]))["p_w"][-1]
    assert np.linalg.norm(p_a - p_b) > 1e-3
