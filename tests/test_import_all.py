"""The whole development set imported by one command: count, clocks, frames and plausibility of each file."""

from __future__ import annotations

import numpy as np
import pytest

from checks import gyro_vs_reference

from pdr_core.evaluation.reference import velocity_w
from pdr_core.io.sequence import read_sequence


@pytest.fixture(scope="module")
def dev(dev_import):
    out, log = dev_import
    return {p.stem: read_sequence(p) for p in sorted(out.glob("*.h5"))}, log


def test_count_and_names(dev):
    seqs, log = dev
    assert len(seqs) == 89
    assert sum(s.attrs["source_format"] == "inria" for s in seqs.values()) == 84
    assert sum(s.attrs["source_format"] == "oxiod" for s in seqs.values()) == 5
    assert "Thibaud_Nexus5_NoDist_AR" in seqs and "oxiod_handheld_data1_2" in seqs
    assert "static calibration log" in log  # the calib logs are skipped with a notice
    assert "89 of 89 recording(s) imported" in log


def test_every_recording_is_sound(dev):
    seqs, _ = dev
    bad = []
    for name, s in seqs.items():
        dt = np.diff(s.t_s)
        running = s.attrs.get("motion") == "running"
        v, ok = velocity_w(s.gt, s.t_s)
        speed = np.hypot(v[ok, 0], v[ok, 1])
        med = float(np.median(speed))
        # in AR the walker mostly stands and turns (0.09-0.25 m/s); the slowest other walk: Guillaume_iPhone5_Dist_Texting, 0.30
        lo = 0.05 if s.attrs.get("placement") == "AR" else 0.25
        corr, lag = gyro_vs_reference(s, smooth_s=0.09 if s.attrs["source_format"] == "oxiod" else 0.03)
        checks = {
            "uniform 200 Hz": np.allclose(dt, 1 / 200, rtol=1e-6) and s.rate_hz == 200.0,
            "finite IMU": np.all(np.isfinite(s.gyro_rad_s)) and np.all(np.isfinite(s.acc_lin_m_s2)),
            "speed human": lo < med < (4.0 if running else 2.0) and np.percentile(speed, 99) < 6.0,
            "gyro corr > 0.9": corr > 0.9,
            "lag < 50 ms": abs(lag) < 0.05,
        }
        failed = [k for k, v in checks.items() if not v]
        if failed:
            bad.append((name, failed, round(med, 2), round(corr, 3), lag))
    assert not bad, bad
