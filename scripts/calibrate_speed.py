"""Speed calibration of an existing velocity model: the factor that makes the network's reading of the waypoint
intervals of some recordings as long as the intervals (``pdr_learn.velocity_train.speed_scale``, what ``pdr-train``
does at the end of a training with ``calibrate_speed = true``), written into a copy of the model as its
``speed_scale`` metadata. Use it on the model's own training recordings only.

    python scripts/calibrate_speed.py MODEL.onnx OUT.onnx SEQ_DIR_OR_FILE... [--exclude GLOB ...]
"""

from __future__ import annotations

import argparse
import dataclasses
import fnmatch
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort

from pdr_core.config import mode_defaults
from pdr_core.io.sequence import REPAIR_MAX_S, read_sequence, sequence_files
from pdr_core.model.adapter import load_adapter
from pdr_learn.velocity_train import VelocityTrainConfig, gyro_bias_removed, is_sparse, speed_scale


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("seqs", nargs="+", type=Path)
    ap.add_argument("--exclude", action="append", default=[], metavar="GLOB", help="recording names to leave out (a held-out fold)")
    a = ap.parse_args()
    contract = load_adapter(a.model).contract
    sess = ort.InferenceSession(str(a.model))
    cfg = mode_defaults("velocity")
    vcfg = dataclasses.replace(VelocityTrainConfig(), window=contract.window_samples, update_every=contract.update_every)

    def predict(x: np.ndarray) -> np.ndarray:
        return np.concatenate([sess.run(None, {"imu_local": x[k : k + 4096]})[0] for k in range(0, len(x), 4096)]) if len(x) else np.zeros((0, 5))

    seqs = []
    for p in sequence_files(tuple(a.seqs)):
        if any(fnmatch.fnmatch(p.stem, g) for g in a.exclude):
            continue
        s = read_sequence(p, repair_max_s=REPAIR_MAX_S)
        if is_sparse(s):
            seqs.append(gyro_bias_removed(s, cfg, lambda m: None))
    scale, n = speed_scale(predict, seqs, vcfg)
    m = onnx.load(str(a.model))
    props = {p.key: p.value for p in m.metadata_props}
    props["speed_scale"] = repr(scale)
    del m.metadata_props[:]
    for k, v in props.items():
        m.metadata_props.add(key=k, value=v)
    onnx.save(m, str(a.out))
    print(f"{a.out}: speed_scale {scale:.4f} from {n} recordings with waypoints")


if __name__ == "__main__":
    main()
