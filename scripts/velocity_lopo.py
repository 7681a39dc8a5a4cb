"""Leave-one-person-out evaluation of the velocity mode on the development recordings.

For each person (Guillaume, Thibaud, OxIOD user1, OxIOD user2), train the velocity network on the others
(fixed epochs, no model selection on the held-out person), run the filter in velocity mode on the held-out
person's recordings, and compare with standing still, PDR and double integration from the same initial state.
Writes OUT/rows.csv (one row per recording and method) and OUT/models/FOLD.onnx; prints the summary.

    python scripts/velocity_lopo.py SEQS_DIR OUT [--epochs 25]
"""

from __future__ import annotations

import argparse
import csv
import fnmatch
import sys
import time
from pathlib import Path

import numpy as np

from pdr_core.adapter import load_adapter
from pdr_core.config import mode_defaults
from pdr_core.evaluation import evaluate_sequences
from pdr_core.sequence import read_sequence, sequence_files
from pdr_learn.velocity_train import VelocityTrainConfig, train_velocity

FOLDS = {"Guillaume": "Guillaume_*", "Thibaud": "Thibaud_*", "oxiod_user1": "oxiod_handheld_*", "oxiod_user2": "oxiod_multi_users_user2_*"}
METHODS = ("iekf", "inter", "still", "pdr", "ndi")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("seqs", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--epochs", type=int, default=25)
    ap.add_argument("--folds", nargs="*", default=list(FOLDS))
    ap.add_argument("--reuse", action="store_true", help="evaluate the models already in OUT/models (no training)")
    a = ap.parse_args()
    import torch

    torch.set_num_threads(2)
    paths = sequence_files((a.seqs,))
    (a.out / "models").mkdir(parents=True, exist_ok=True)
    cfg = mode_defaults("velocity")
    rows = []
    for fold in a.folds:
        pat = FOLDS[fold]
        t0 = time.time()
        vcfg = VelocityTrainConfig(val_patterns=(pat,), epochs=a.epochs, max_minutes=60.0, early_stopping=False)
        model = a.out / "models" / f"{fold}.onnx"
        if not (a.reuse and model.exists()):
            train_velocity(paths, model, vcfg, cfg, echo=lambda m, f=fold: print(f"[{f}] {m}", file=sys.stderr, flush=True))
        seqs = [read_sequence(p) for p in paths if fnmatch.fnmatch(p.stem, pat)]
        for r in evaluate_sequences(seqs, load_adapter(model), cfg, methods=METHODS):
            r["fold"] = fold
            r["person"] = fold
            rows.append(r)
        print(f"[{fold}] trained and evaluated in {(time.time() - t0) / 60:.1f} min", file=sys.stderr, flush=True)
    keys = ["fold", "recording", "dataset", "placement", "method", "ate", "rte", "rte_10s", "vel_rmse", "dist_err"]
    with open(a.out / "rows.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    for fold in a.folds:
        print(f"\n{fold}")
        for m in METHODS:
            sel = [r for r in rows if r["fold"] == fold and r["method"] == m]
            if sel:
                v = np.array([[r["ate"], r["rte"], r["rte_10s"], r["vel_rmse"], abs(r["dist_err"])] for r in sel])
                print(f"  {m:6s} ATE {v[:, 0].mean():6.2f}  RTE {v[:, 1].mean():6.2f}  RTE10 {v[:, 2].mean():6.2f}  vel {v[:, 3].mean():5.2f}  |dist| {v[:, 4].mean():5.2f}  (n={len(sel)})")


if __name__ == "__main__":
    main()
