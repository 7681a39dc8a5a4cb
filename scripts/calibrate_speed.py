"""Speed calibration of an existing velocity model: the factor that makes the network's reading of the waypoint
intervals of some recordings as long as the intervals (``pdr_learn.examples.speed_scale``, what ``pdr-train``
does at the end of a training with ``calibrate_speed = true``), written into a copy of the model as its
``speed_scale`` metadata. Use it on the model's own training recordings only.

    python scripts/calibrate_speed.py MODEL.onnx OUT.onnx SEQ_DIR_OR_FILE... [--exclude GLOB ...]
"""

from __future__ import annotations

import argparse
import dataclasses
import fnmatch
from pathlib import Path

import onnx

from pdr_core.config import mode_defaults
from pdr_core.io.sequence import REPAIR_MAX_S, read_sequence, sequence_files
from pdr_core.model.adapter import load_adapter
from pdr_learn.examples import gyro_bias_removed, is_sparse, speed_scale
from pdr_learn.velocity_train import VelocityTrainConfig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("seqs", nargs="+", type=Path)
    ap.add_argument("--exclude", action="append", default=[], metavar="GLOB", help="recording names to leave out (a held-out fold)")
    a = ap.parse_args()
    ad = load_adapter(a.model)
    cfg = mode_defaults("velocity")
    vcfg = dataclasses.replace(VelocityTrainConfig(), window=ad.contract.window_samples, update_every=ad.contract.update_every)
    seqs = []
    for p in sequence_files(tuple(a.seqs)):
        if any(fnmatch.fnmatch(p.stem, g) for g in a.exclude):
            continue
        s = read_sequence(p, repair_max_s=REPAIR_MAX_S)
        if is_sparse(s):
            seqs.append(gyro_bias_removed(s, cfg, lambda m: None))
    scale, n = speed_scale(ad.velocity_outputs, seqs, vcfg)
    m = onnx.load(str(a.model))
    old = [p for p in m.metadata_props if p.key == "speed_scale"]
    (old[0] if old else m.metadata_props.add(key="speed_scale")).value = repr(scale)
    onnx.save(m, str(a.out))
    print(f"{a.out}: speed_scale {scale:.4f} from {n} recordings with waypoints")


if __name__ == "__main__":
    main()
