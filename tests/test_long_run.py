"""A long simulated walk through the filter (the paper mode, an update at every sample): P stays symmetric positive
semi-definite, estimates stay finite. 20 minutes (240 000 steps) with the raw acceleration; the linear acceleration
mode, whose propagation differs from the raw one by the gravity term only, over 10 minutes. (An hour, 720 000 steps,
took two minutes of a cold test run.)"""

from __future__ import annotations

import numpy as np
import pytest

from pdr_core.config import FilterConfig
from pdr_core.filter.loop import run_filter
from pdr_core.filter.iekf import make_state
from pdr_core.filter.measurements import BodyVelocityPseudo
from pdr_core.evaluation.reference import reference_initial_state
from pdr_core.sim import SimConfig, simulate_walk


@pytest.mark.slow
@pytest.mark.parametrize("acc_mode,duration_s", [("linear", 600.0), ("raw", 1200.0)])
def test_a_long_simulated_walk(acc_mode, duration_s):
    seq, _ = simulate_walk(SimConfig(duration_s=duration_s, placement="pocket", n_turns=round(duration_s / 30), n_stops=round(duration_s / 120), seed=5))
    cfg = FilterConfig(acc_mode=acc_mode)
    init = reference_initial_state(seq)
    k = init.index
    acc = seq.acc_m_s2 if acc_mode == "raw" else seq.acc_lin_m_s2
    state0 = make_state(init.R_wi[None], init.v_w[None], init.p_w[None], R_bi=init.R_bi[None])
    n = len(seq) - k
    out = run_filter(
        seq.gyro_rad_s[None, k:], acc[None, k:], seq.t_s[k:], np.broadcast_to(cfg.N0, (1, n, 3)).copy(), state0,
        cfg.P0[None].copy(), cfg, model=BodyVelocityPseudo(cfg, v_fw0_m_s=np.array([np.hypot(*init.v_w[:2])])),
    )
    assert n >= 0.999 * duration_s * 200
    assert np.all(np.isfinite(out.p_w)) and np.all(np.isfinite(out.P_diag))
    assert out.P_diag[:, 1:].min() > 0  # every variance stays positive after the first step
    P = out.P[0]
    assert np.abs(P - P.T).max() <= 1e-12 * np.abs(P).max()
    assert np.linalg.eigvalsh(P).min() >= -1e-12 * np.abs(P).max()
    # bounded: the velocity uncertainty does not run away (the pseudo-measurements bound it)
    assert out.P_diag[0, -1, 3:6].max() < 10.0
