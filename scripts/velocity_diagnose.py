"""Where the velocity mode loses, per recording: the network's own speed and direction, the filter's heading and tilt.

    python scripts/velocity_diagnose.py MODEL.onnx SEQ_DIR [--pattern GLOB]

For each recording with a reference (filter in ``mode_defaults("velocity")``, reference initial state):
- the network alone, at its window ends where the reference moves faster than 0.4 m/s, in the local frame L:
  ratio of mean predicted to mean reference speed, mean component of the prediction along the reference
  direction over the mean reference speed, median angle between them (deg), RMSE (m/s);
- the filter: RMS yaw and tilt error of its orientation against the reference (deg), and the ratio of its mean
  horizontal speed to the reference's while moving.
A speed ratio well below 1 with a small angle says the network under-reads the speed; a good network with a
large yaw error says the heading (the gyro bias about the vertical, which nothing here observes) is what fails.

``--oracle-speed`` adds, per recording, the filter's ATE, velocity RMSE and |distance error| as run and with the
network's velocities scaled by the recording's true ratio of mean reference speed to mean predicted speed (while
moving; an oracle, not a method): what a right speed alone would give.
"""

from __future__ import annotations

import argparse
import fnmatch
from pathlib import Path

import numpy as np

from pdr_core.model.adapter import load_adapter
from pdr_core.config import mode_defaults
from pdr_core.filter.lie import quat_to_rot
from pdr_core.evaluation.reference import gt_on_clock, velocity_w
from pdr_core.pipeline.run import run_sequences
from pdr_core.io.sequence import read_sequence, sequence_files
from pdr_core.model.velocity import wrap_angle, yaw_of_rotation

MOVING_M_S = 0.4


def network_figures(adapter, seq, cfg) -> tuple[float, float, float, float]:
    ends, y, _, R_il = adapter.velocity_measurements(seq.gyro_rad_s, seq.acc_m_s2, seq.acc_m_s2 - seq.acc_lin_m_s2, cfg, rate_hz=seq.rate_hz)
    t = seq.t_s[ends]
    v, okv = velocity_w(seq.gt, t)
    _, q, ok = gt_on_clock(seq.gt, t)
    R = quat_to_rot(np.where(ok[:, None], q, np.array([1.0, 0, 0, 0])))
    v_l = np.einsum("nji,nj->ni", R @ R_il, np.nan_to_num(v))[:, :2]
    m = ok & okv & (np.linalg.norm(v_l, axis=1) > MOVING_M_S)
    if not np.any(m):
        return (np.nan,) * 4
    yp, vr = y[m, :2], v_l[m]
    speed = np.linalg.norm(vr, axis=1)
    angle = np.degrees(np.abs(wrap_angle(np.arctan2(yp[:, 1], yp[:, 0]) - np.arctan2(vr[:, 1], vr[:, 0]))))
    along = np.mean(np.sum(yp * vr, axis=1) / speed) / speed.mean()
    rmse = np.sqrt(np.mean(np.sum((yp - vr) ** 2, axis=1)))
    return np.linalg.norm(yp, axis=1).mean() / speed.mean(), along, float(np.median(angle)), rmse


def filter_figures(seq, res) -> tuple[float, float, float]:
    t = res.t_s
    _, q, ok = gt_on_clock(seq.gt, t)
    R_ref = quat_to_rot(np.where(ok[:, None], q, np.array([1.0, 0, 0, 0])))
    R_est = quat_to_rot(res.est["q_wi"])
    yaw = yaw_of_rotation(np.einsum("nij,nkj->nik", R_ref, R_est))[ok]
    tilt = np.arccos(np.clip(np.sum(R_ref[:, 2, :] * R_est[:, 2, :], axis=1), -1, 1))[ok]
    v_ref, okv = velocity_w(seq.gt, t)
    moving = ok & okv & (np.linalg.norm(np.nan_to_num(v_ref[:, :2]), axis=1) > MOVING_M_S)
    ratio = np.linalg.norm(res.est["v_w"][moving, :2], axis=1).mean() / np.linalg.norm(v_ref[moving, :2], axis=1).mean()
    rms = lambda a: float(np.degrees(np.sqrt(np.mean(a**2))))  # noqa: E731
    return rms(wrap_angle(yaw)), rms(tilt), ratio


def oracle_speed_figures(adapter, seq, cfg, res) -> tuple[float, ...]:
    """ATE, velocity RMSE, |distance error| as run (``res``) and with the network's speed scaled to the truth."""
    ends, y, _, R_il = adapter.velocity_measurements(seq.gyro_rad_s, seq.acc_m_s2, seq.acc_m_s2 - seq.acc_lin_m_s2, cfg, rate_hz=seq.rate_hz)
    v, okv = velocity_w(seq.gt, seq.t_s[ends])
    speed = np.linalg.norm(np.nan_to_num(v[:, :2]), axis=1)
    m = okv & (speed > MOVING_M_S)
    scale = speed[m].mean() / max(np.linalg.norm(y[m, :2], axis=1).mean(), 1e-9) if np.any(m) else 1.0

    class Scaled:  # the adapter with its velocities scaled
        def __getattr__(self, k):
            return getattr(adapter, k)

        def velocity_measurements(self, *a, **kw):
            e, yy, nz, R = adapter.velocity_measurements(*a, **kw)
            yy = yy.copy()
            yy[:, :2] *= scale
            return e, yy, nz, R

    [r2] = run_sequences([seq], Scaled(), cfg)
    fig = lambda r: (r.metrics["ate"], r.metrics["vel_rmse"], abs(r.metrics["dist_err"]))  # noqa: E731
    return fig(res) + fig(r2) + (scale,)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", type=Path)
    ap.add_argument("seqs", type=Path)
    ap.add_argument("--pattern", default="*")
    ap.add_argument("--oracle-speed", action="store_true", help="also run the filter with the network's speed scaled to the truth")
    a = ap.parse_args()
    adapter = load_adapter(a.model)
    cfg = mode_defaults("velocity")
    seqs = [read_sequence(p) for p in sequence_files((a.seqs,)) if fnmatch.fnmatch(p.stem, a.pattern)]
    seqs = [s for s in seqs if s.gt is not None and s.acc_m_s2 is not None]
    results = run_sequences(seqs, adapter, cfg)
    print("| recording | net speed ratio | net along ratio | net angle (deg, median) | net RMSE (m/s) | filter yaw (deg RMS) | filter tilt (deg RMS) | filter speed ratio |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    rows = []
    for s, r in zip(seqs, results):
        row = network_figures(adapter, s, cfg) + filter_figures(s, r)
        rows.append(row)
        print(f"| {s.name} | " + " | ".join(f"{x:.2f}" if i in (0, 1, 3, 6) else f"{x:.0f}" for i, x in enumerate(row)) + " |")
    m = np.nanmean(np.array(rows), axis=0)
    print(f"| mean ({len(rows)}) | " + " | ".join(f"{x:.2f}" if i in (0, 1, 3, 6) else f"{x:.0f}" for i, x in enumerate(m)) + " |")
    if a.oracle_speed:
        print("\n| recording | ATE (m) | vel RMSE (m/s) | abs dist err | speed x | ATE, oracle speed | vel RMSE, oracle | abs dist err, oracle |")
        print("|---|---:|---:|---:|---:|---:|---:|---:|")
        orows = []
        for s, r in zip(seqs, results):
            o = oracle_speed_figures(adapter, s, cfg, r)
            orows.append(o)
            print(f"| {s.name} | {o[0]:.2f} | {o[1]:.2f} | {o[2]:.2f} | {o[6]:.2f} | {o[3]:.2f} | {o[4]:.2f} | {o[5]:.2f} |")
        o = np.mean(np.array(orows), axis=0)
        print(f"| mean ({len(orows)}) | {o[0]:.2f} | {o[1]:.2f} | {o[2]:.2f} | {o[6]:.2f} | {o[3]:.2f} | {o[4]:.2f} | {o[5]:.2f} |")


if __name__ == "__main__":
    main()
