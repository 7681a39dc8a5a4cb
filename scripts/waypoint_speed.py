"""The velocity network alone on recordings with waypoints: how much of each interval's length its velocities cover.

For each recording the network's velocities (windows every 20 samples, the runtime's spacing; the phone's
orientation takes them to its world frame) are summed over each interval between two waypoints and compared in
length with the interval's displacement; dense recordings give the mean predicted and reference speed. No filter:
this separates the network's reading of the speed from the filter's.

    python scripts/waypoint_speed.py MODEL.onnx SEQ.h5...

Prints the mean over recordings of (sum of the intervals' predicted lengths / sum of their lengths - 1), and the
mean predicted speed against the mean target speed of the windows.
"""

from __future__ import annotations

import dataclasses
import sys

import numpy as np
import onnxruntime as ort

from pdr_core.config import mode_defaults
from pdr_core.io.sequence import REPAIR_MAX_S, read_sequence
from pdr_learn.velocity_train import VelocityTrainConfig, gyro_bias_removed, recording_examples, waypoint_windows


def main() -> None:
    if len(sys.argv) < 3:
        raise SystemExit(__doc__)
    sess = ort.InferenceSession(sys.argv[1])
    vcfg = dataclasses.replace(VelocityTrainConfig(), wp_train_every=20, train_every=20)
    cfg = mode_defaults("velocity")
    ratios, sp_pred, sp_tgt = [], [], []
    for f in sys.argv[2:]:
        s = gyro_bias_removed(read_sequence(f, repair_max_s=REPAIR_MAX_S), cfg, lambda m: None)
        if s.gt is None:
            continue
        if s.gt.is_dense:
            x, y = recording_examples(s, vcfg, 1.0)
            p = sess.run(None, {"imu_local": x})[0]
            sp_pred.append(np.linalg.norm(p[:, :2], axis=1).mean())
            sp_tgt.append(np.linalg.norm(y, axis=1).mean())
            continue
        imu, R_wl, u_map, seg = waypoint_windows(s, vcfg, 1.0)
        if len(seg) == 0:
            continue
        p = sess.run(None, {"imu_local": imu})[0]
        v_w = (R_wl[:, :2, :2] @ p[:, :2, None].astype(float))[:, :, 0]  # lengths: the map's yaw does not matter
        k = int(seg.max()) + 1
        est, ref, n = np.zeros((k, 2)), np.zeros((k, 2)), np.zeros(k)
        np.add.at(est, seg, v_w)
        np.add.at(ref, seg, u_map)
        np.add.at(n, seg, 1)
        ok = n > 0
        ratios.append(np.linalg.norm(est[ok], axis=1).sum() / np.linalg.norm(ref[ok], axis=1).sum() - 1)
        sp_pred.append(np.linalg.norm(p[:, :2], axis=1).mean())
        sp_tgt.append(np.linalg.norm(u_map, axis=1).mean())
    if ratios:
        print(f"{len(ratios)} recordings with waypoints: the network's length of the intervals {np.mean(ratios):+.3f} (mean of sum predicted / sum reference - 1)")
    if sp_pred:
        print(f"mean predicted speed {np.mean(sp_pred):.3f} m/s, mean target speed {np.mean(sp_tgt):.3f} m/s ({len(sp_pred)} recordings)")


if __name__ == "__main__":
    main()
