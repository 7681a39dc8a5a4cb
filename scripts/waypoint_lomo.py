"""Validation by place on the waypoint recordings: leave one mall out, and the museum with models that never saw it.

For each fold (``site1``, ``site2``: the indoor-location-competition malls; ``museum``: the IPIN 2023 museum walks)
the velocity network is trained on every other recording (the motion-capture ones included; fixed epochs, no model
selection on the held-out place), then the filter runs in velocity mode on the held-out recordings and is compared
at the waypoints (docs/metrics.md) with standing still and step-and-heading PDR, whose step length is fitted on
the fold's training recordings with waypoints only. Writes OUT/rows.json and OUT/models/FOLD.onnx; prints the
tables.

    python scripts/waypoint_lomo.py SEQ_DIR... --out OUT [--folds site1 site2 museum] [--epochs 8] [--reuse]
        [--train KEY=VALUE ...] [--filter KEY=VALUE ...] [--variant NAME:KEY=VALUE,...]

``--variant yaw10:yaw_aid_std_deg=10`` also runs the held-out recordings with that filter setting (one more row).
"""

from __future__ import annotations

import argparse
import dataclasses
import fnmatch
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from pdr_core.config import mode_defaults
from pdr_core.evaluation.baselines import fit_step_length
from pdr_core.io.sequence import read_sequence, sequence_files
from pdr_core.model.adapter import load_adapter
from pdr_core.pipeline.evaluate import averages, evaluate_sequences
from pdr_learn.velocity_train import VelocityTrainConfig, train_velocity
from velocity_lopo import _overrides  # the same KEY=VALUE overrides (scripts/ is on the path when run)

FOLDS = {"site1": "xyz10_site1_*", "site2": "xyz10_site2_*", "museum": "IPIN2023_*"}
KEYS = ("wp_rmse_aligned", "wp_rmse_abs", "dist_err", "seg_vel_rmse", "wp_p75_aligned", "wp_p75_abs")


def _sparse_training(paths: list[Path]):
    """``(seq, t_wp, p_wp)`` of the training recordings with waypoints (for PDR's step length)."""
    for p in paths:
        s = read_sequence(p)
        if s.gt is not None and not s.gt.is_dense and s.q_device_wxyz is not None:
            v = s.gt.valid
            yield s, s.gt.t_s[v], s.gt.p_m[v]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("seqs", nargs="+", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--folds", nargs="*", default=list(FOLDS))
    ap.add_argument("--epochs", type=int, default=8)
    ap.add_argument("--reuse", action="store_true", help="evaluate the models already in OUT/models (no training)")
    ap.add_argument("--train", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--filter", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--variant", action="append", default=[], metavar="NAME:KEY=VALUE,...")
    a = ap.parse_args()
    import torch

    torch.set_num_threads(int(os.environ.get("PDR_TORCH_THREADS", "1")))
    paths = sequence_files(tuple(a.seqs))
    (a.out / "models").mkdir(parents=True, exist_ok=True)
    cfg = dataclasses.replace(mode_defaults("velocity"), **_overrides(a.filter))
    variants = {}
    for v in a.variant:
        name, _, kv = v.partition(":")
        variants[name] = dataclasses.replace(cfg, **_overrides(kv.split(",")))
    rows = []
    for fold in a.folds:
        pat = FOLDS[fold]
        t0 = time.time()
        held = [p for p in paths if fnmatch.fnmatch(p.stem, pat)]
        train = [p for p in paths if not fnmatch.fnmatch(p.stem, pat)]
        model = a.out / "models" / f"{fold}.onnx"
        if not (a.reuse and model.exists()):
            vcfg = VelocityTrainConfig(epochs=a.epochs, max_minutes=120.0, early_stopping=False, **_overrides(a.train))
            train_velocity(train, model, vcfg, cfg, echo=lambda m, f=fold: print(f"[{f}] {m}", file=sys.stderr, flush=True))
        k_pdr = fit_step_length(_sparse_training(train))
        print(f"[{fold}] PDR step constant fitted on the training recordings: {k_pdr:.4f}", file=sys.stderr, flush=True)
        seqs = [read_sequence(p) for p in held]
        adapter = load_adapter(model)
        for r in evaluate_sequences(seqs, adapter, cfg, methods=("iekf", "inter", "still", "pdr"), pdr_step_length=k_pdr):
            rows.append({**r, "fold": fold})
        for name, vc in variants.items():
            for r in evaluate_sequences(seqs, adapter, vc, methods=("iekf",)):
                rows.append({**r, "fold": fold, "method": f"iekf_{name}"})
        print(f"[{fold}] {len(held)} held-out recordings, {len(train)} training; {(time.time() - t0) / 60:.1f} min", file=sys.stderr, flush=True)
        with open(a.out / "rows.json", "w") as fh:
            json.dump(rows, fh, default=float)
    print(summary(rows))


def summary(rows: list[dict]) -> str:
    out = ["| held-out place (recordings) | method | wp RMSE aligned (m) | wp RMSE abs (m) | mean abs dist err | seg vel RMSE (m/s) | p75 aligned (m) | p75 abs (m) |",
           "|---|---|---:|---:|---:|---:|---:|---:|"]
    for fold in dict.fromkeys(r["fold"] for r in rows):
        sel = [{**r, "dataset": fold} for r in rows if r["fold"] == fold]
        for avg in averages(sel):
            cells = [f"{avg.get(k, float('nan')):.2f}" if np.isfinite(avg.get(k, float("nan"))) else "n/a" for k in KEYS]
            out.append(f"| {fold} ({avg['n']}) | {avg['method']} | " + " | ".join(cells) + " |")
    return "\n".join(out)


if __name__ == "__main__":
    main()
