"""Filter consistency on simulated walks: NEES against the chi-square bounds, P stays a covariance.

A consistent setting needs a measurement whose model is true: here the phone-frame velocity
``R_wi^T v_w`` (the filter's h with R_bi fixed at identity: P0 and Q of R_bi set to zero) measured with the
noise the filter is told, and an IMU whose noise and bias walks have exactly the densities of Q.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from pdr_core.config import ErrorState, FilterConfig
from pdr_core.filter.loop import StreamingFilter
from pdr_core.filter.iekf import local_error, make_state, retract
from pdr_core.filter.measurements import BodyVelocityPseudo
from pdr_core.sim import SimConfig, simulate_walk

pytestmark = pytest.mark.slow  # trainings, browsers or long filter runs: make test-fast leaves this module out

RUNS = 24
DURATION_S = 40.0
CHECKS_S = (5.0, 15.0, 25.0, 39.0)
N_MEAS = np.array([0.05, 0.05, 0.02])  # (m/s)^2, the noise of the true measurement


class PhoneVelocity(BodyVelocityPseudo):
    """A true measurement for the test: y = R_true^T v_true + noise, fed sample by sample."""

    def __init__(self, cfg, y_bn3):
        super().__init__(cfg)
        self.y = y_bn3

    def init_memory(self, state0, t0_s):
        return 0

    def measure(self, state, memory, t_s):
        return self.y[:, memory + 1]

    def remember(self, state, memory, t_s):
        return memory + 1


@pytest.mark.parametrize("acc_mode", ["linear", "raw"])
def test_nees_is_consistent_on_simulated_walks(acc_mode):
    cfg = FilterConfig(p0_rbi_rad2=(0, 0, 0), q_rbi_walk=(0, 0, 0), p0_pos_m2=(1e-4,) * 3, acc_mode=acc_mode)
    dens = {k: float(np.sqrt(getattr(cfg, k)[0])) for k in ("q_gyro", "q_acc", "q_bg_walk", "q_ba_walk")}
    rng = np.random.default_rng(7)
    seqs, truths = [], []
    for r in range(RUNS):
        sc = SimConfig(
            duration_s=DURATION_S, placement=("hand", "pocket", "swinging", "texting")[r % 4], n_turns=2, n_stops=1,
            gyro_noise_rad_s_rthz=dens["q_gyro"], acc_noise_m_s2_rthz=dens["q_acc"],
            gyro_bias_walk_rad_s2_rthz=dens["q_bg_walk"], acc_bias_walk_m_s3_rthz=dens["q_ba_walk"],
            gyro_bias_init_rad_s=float(np.sqrt(cfg.p0_bg_rad2_s2[0])), acc_bias_init_m_s2=float(np.sqrt(cfg.p0_ba_m2_s4[0])),
            seed=100 + r,
        )
        s, tr = simulate_walk(sc)
        seqs.append(s)
        truths.append(tr)
    n = min(len(s) for s in seqs)
    B = RUNS
    truth = lambda k: make_state(  # noqa: E731
        np.stack([t.R_wi[k] for t in truths]), np.stack([t.v_w[k] for t in truths]), np.stack([t.p_w[k] for t in truths]),
        np.stack([t.gyro_bias_rad_s[k] for t in truths]), np.stack([t.acc_bias_m_s2[k] for t in truths]),
    )
    v_phone = np.stack([np.einsum("nji,nj->ni", t.R_wi[:n], t.v_w[:n]) for t in truths])
    y = v_phone + rng.normal(size=v_phone.shape) * np.sqrt(N_MEAS)
    P0 = np.broadcast_to(cfg.P0, (B, 18, 18)).copy()
    dx0 = rng.normal(size=(B, 18)) * np.sqrt(np.diag(cfg.P0))
    est0 = retract(truth(0), dx0)
    f = StreamingFilter(est0, P0, cfg, model=PhoneVelocity(cfg, y))
    keep = np.r_[0:15]  # R_bi is fixed: its block of P is zero
    nees_at = {}
    checks = {int(round(c * cfg.rate_hz)) for c in CHECKS_S}
    for k in range(n):
        acc = np.stack([(s.acc_m_s2 if acc_mode == "raw" else s.acc_lin_m_s2)[k] for s in seqs])
        f.push(seqs[0].t_s[k], np.stack([s.gyro_rad_s[k] for s in seqs]), acc, N_MEAS)
        if k in checks:
            e = local_error(truth(k), f.state)[:, keep]
            P = f.P[:, keep][:, :, keep]
            nees_at[k] = np.einsum("bi,bi->b", e, np.linalg.solve(P, e[:, :, None])[:, :, 0])
            assert np.allclose(f.P, f.P.transpose(0, 2, 1), atol=1e-15)
            assert np.linalg.eigvalsh(P).min() > 0
    dof = len(keep)
    lo, hi = chi2.ppf([0.0005, 0.9995], RUNS * dof) / RUNS
    for k, v in nees_at.items():
        assert lo < v.mean() < hi, (k / cfg.rate_hz, v.mean(), (lo, hi))
    # and per block: orientation+velocity+position errors are not hidden behind the bias blocks
    e = local_error(truth(n - 1), f.state)
    sd = np.sqrt(np.diagonal(f.P, axis1=1, axis2=2))
    z = e[:, ErrorState.V] / sd[:, ErrorState.V]
    assert 0.3 < np.sqrt(np.mean(z**2)) < 2.0
