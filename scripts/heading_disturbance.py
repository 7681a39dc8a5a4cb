"""How often the magnetic-disturbance test would refuse the phone's heading, per group of recordings.

    python scripts/heading_disturbance.py "NAME=GLOB" ["NAME=GLOB" ...] [--every 20]

For every ``--every``-th sample of each recording, the phone's own orientation's turn about the vertical away from
its gyro over the 2 s before (:func:`pdr_core.model.fusion.heading_drift_rad`, the drift the disturbance test
thresholds, without the run's gyro bias), and the share of samples beyond 3 (the test's threshold), 5, 8, 12 and 20 deg, averaged over the group's
recordings; with a motion-capture reference, the standard deviation of the phone's heading against it (median over
the recordings). Table in docs/results.md, "The verdict's heading rule".
"""

from __future__ import annotations

import argparse
import glob

import numpy as np

from pdr_core.evaluation.reference import gt_on_clock
from pdr_core.filter.lie import quat_to_rot
from pdr_core.io.sequence import read_sequence
from pdr_core.model.fusion import heading_drift_rad
from pdr_core.model.velocity import yaw_of_rotation

THRESHOLDS_DEG = (3, 5, 8, 12, 20)
WINDOW_S = 2.0


def drift_deg(seq, every: int) -> np.ndarray:
    """|turn of the phone's heading away from its gyro| over the WINDOW_S before every ``every``-th sample, deg
    (:func:`pdr_core.model.fusion.heading_drift_rad`, the disturbance test's own drift, without a gyro bias)."""
    ends = np.arange(int(round(WINDOW_S * seq.rate_hz)), len(seq), every)
    return np.abs(np.degrees(heading_drift_rad(seq.gyro_rad_s, seq.q_device_wxyz, ends, seq.rate_hz, np.zeros(3), WINDOW_S)))


def heading_error_std_deg(seq) -> float | None:
    """Std of the phone's heading against a motion-capture reference (deg), or None without one."""
    if seq.gt is None or not seq.gt.is_dense:
        return None
    _, q, ok = gt_on_clock(seq.gt, seq.t_s)
    d = np.unwrap(yaw_of_rotation(quat_to_rot(np.asarray(seq.q_device_wxyz)[ok]) @ quat_to_rot(q[ok]).mT))
    return float(np.degrees(d.std()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("groups", nargs="+", help="NAME=GLOB of sequence files")
    ap.add_argument("--every", type=int, default=20)
    a = ap.parse_args()
    print("| recordings | " + " | ".join(f"> {t} deg" for t in THRESHOLDS_DEG) + " | heading against motion capture, std (median) |")
    print("|---|" + "---:|" * (len(THRESHOLDS_DEG) + 1))
    for g in a.groups:
        name, pattern = g.split("=", 1)
        shares, errs = [], []
        for f in sorted(glob.glob(pattern)):
            s = read_sequence(f)
            if s.q_device_wxyz is None:
                continue
            d = drift_deg(s, a.every)
            shares.append([np.mean(d > t) for t in THRESHOLDS_DEG])
            e = heading_error_std_deg(s)
            if e is not None:
                errs.append(e)
        m = np.mean(shares, axis=0) if shares else np.full(len(THRESHOLDS_DEG), np.nan)
        err = f"{np.median(errs):.1f} deg" if errs else ""
        print(f"| {name} ({len(shares)}) | " + " | ".join(f"{100 * x:.0f}%" for x in m) + f" | {err} |")


if __name__ == "__main__":
    main()
