"""Leave-one-person-out evaluation of the velocity mode on the development recordings.

For each person (Guillaume, Thibaud, OxIOD user1, OxIOD user2), train the velocity network on the others
(fixed epochs, no model selection on the held-out person), run the filter in velocity mode on the held-out
person's recordings, and compare with standing still, PDR and double integration from the same initial state.
Writes OUT/rows.csv (one row per recording, method and training seed) and OUT/models/FOLD.onnx (seed 0;
FOLD_seedS.onnx for the others); prints the summary. With several ``--seeds`` each fold is trained once per seed
and the velocity-mode figures are means over the seeds (two trainings of one configuration differ by 0.1-0.4 m of
ATE per fold, docs/velocity.md).

    python scripts/velocity_lopo.py SEQS_DIR OUT [--epochs 25] [--folds Thibaud ...] [--seeds 0 1] [--reuse]
        [--train KEY=VALUE ...] [--filter KEY=VALUE ...]

``--train`` and ``--filter`` override fields of VelocityTrainConfig and of the velocity mode's FilterConfig
(values in JSON: ``--train dropout=0.5 --train 'tempos=[0.6, 1.0, 1.5]' --filter velocity_noise_scale=2``).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import fnmatch
import sys
import time
from pathlib import Path

import numpy as np

from pdr_core.model.adapter import load_adapter
from pdr_core.config import FilterConfig, mode_defaults
from pdr_core.pipeline.evaluate import evaluate_sequences
from pdr_core.io.sequence import read_sequence, sequence_files
from pdr_learn.velocity_train import VelocityTrainConfig, train_velocity

FOLDS = {"Guillaume": "Guillaume_*", "Thibaud": "Thibaud_*", "oxiod_user1": "oxiod_handheld_*", "oxiod_user2": "oxiod_multi_users_user2_*"}
METHODS = ("iekf", "inter", "still", "pdr", "ndi")
ALL_METHODS = METHODS + ("paper_constant", "paper_learned")
LABELS = {"iekf": "velocity mode (IEKF p)", "inter": "velocity mode (Inter)", "still": "standing still", "pdr": "PDR",
          "ndi": "double integration", "paper_constant": "paper mode, N = N0", "paper_learned": "paper mode, models/paper.onnx"}
PAPER_MODEL = Path(__file__).resolve().parents[1] / "models" / "paper.onnx"
KEYS = ("ate", "rte", "rte_10s", "vel_rmse", "dist_err")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("seqs", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--epochs", type=int, default=25)
    ap.add_argument("--folds", nargs="*", default=list(FOLDS))
    ap.add_argument("--seeds", nargs="+", type=int, default=[0], help="training seeds (figures: their mean)")
    ap.add_argument("--reuse", action="store_true", help="evaluate the models already in OUT/models (no training)")
    ap.add_argument("--train", action="append", default=[], metavar="KEY=VALUE", help="a VelocityTrainConfig field (JSON value)")
    ap.add_argument("--filter", action="append", default=[], metavar="KEY=VALUE", help="a FilterConfig field of the velocity mode (JSON value)")
    a = ap.parse_args()
    train_over, filter_over = _overrides(a.train), _overrides(a.filter)
    if "seed" in train_over:
        raise SystemExit("give the training seeds with --seeds, not --train seed=...")
    import torch

    torch.set_num_threads(int(os.environ.get("PDR_TORCH_THREADS", "1")))
    paths = sequence_files((a.seqs,))
    (a.out / "models").mkdir(parents=True, exist_ok=True)
    cfg = dataclasses.replace(mode_defaults("velocity"), **filter_over)
    rows = []
    for fold in a.folds:
        pat = FOLDS[fold]
        t0 = time.time()
        seqs = [read_sequence(p) for p in paths if fnmatch.fnmatch(p.stem, pat)]
        for k, seed in enumerate(a.seeds):
            vcfg = VelocityTrainConfig(val_patterns=(pat,), epochs=a.epochs, max_minutes=60.0, early_stopping=False, seed=seed, **train_over)
            model = a.out / "models" / (f"{fold}.onnx" if seed == 0 else f"{fold}_seed{seed}.onnx")
            if not (a.reuse and model.exists()):
                train_velocity(paths, model, vcfg, cfg, echo=lambda m, f=fold, s=seed: print(f"[{f} seed {s}] {m}", file=sys.stderr, flush=True))
            # the baselines do not depend on the model: once per fold
            for r in evaluate_sequences(seqs, load_adapter(model), cfg, methods=METHODS if k == 0 else ("iekf", "inter")):
                r["fold"], r["seed"] = fold, seed
                rows.append(r)
        # the paper mode on the same recordings: constant noise, and the shipped paper model
        for label, adapter in (("paper_constant", load_adapter(None)), ("paper_learned", load_adapter(PAPER_MODEL))):
            for r in evaluate_sequences(seqs, adapter, FilterConfig(), methods=("iekf",)):
                r["fold"], r["method"], r["seed"] = fold, label, ""
                rows.append(r)
        print(f"[{fold}] trained and evaluated in {(time.time() - t0) / 60:.1f} min", file=sys.stderr, flush=True)
    keys = ["fold", "seed", "recording", "dataset", "placement", "method", "ate", "rte", "rte_10s", "vel_rmse", "dist_err"]
    with open(a.out / "rows.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    print(summary(rows, a.folds))


def _overrides(items: list[str]) -> dict:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"expected KEY=VALUE, not {item!r}")
        v = json.loads(value)
        out[key] = tuple(v) if isinstance(v, list) else v
    return out


def _means(sel: list[dict]) -> list[float]:
    v = np.array([[r[k] if k != "dist_err" else abs(r[k]) for k in KEYS] for r in sel])
    return list(v.mean(axis=0))


def summary(rows: list[dict], folds: list[str]) -> str:
    """Markdown tables: per held-out person, every method; per placement, velocity mode against the baselines."""
    out = ["| held-out person (recordings) | method | ATE (m) | RTE (m) | RTE 10 s (m) | vel RMSE (m/s) | abs dist err |", "|---|---|---:|---:|---:|---:|---:|"]
    for fold in folds:
        for m in ALL_METHODS:
            sel = [r for r in rows if r["fold"] == fold and r["method"] == m]
            if sel:
                n = len({r["recording"] for r in sel})
                out.append(f"| {fold} ({n}) | {LABELS[m]} | " + " | ".join(f"{x:.2f}" for x in _means(sel)) + " |")
    out += ["", "| placement (recordings) | velocity mode ATE / vel RMSE / abs dist err | standing still | PDR |", "|---|---|---|---|"]
    for pl in sorted({r["placement"] for r in rows}):
        cells = []
        for m in ("iekf", "still", "pdr"):
            sel = [r for r in rows if r["placement"] == pl and r["method"] == m]
            v = _means(sel)
            cells.append(f"{v[0]:.2f} / {v[3]:.2f} / {v[4]:.2f}")
        n = len({r["recording"] for r in rows if r["placement"] == pl and r["method"] == "iekf"})
        out.append(f"| {pl} ({n}) | " + " | ".join(cells) + " |")
    # the targets are per dataset of held-out people
    out += ["", "| dataset (recordings) | method | ATE (m) | vel RMSE (m/s) | vel RMSE / standing still's | abs dist err |", "|---|---|---:|---:|---:|---:|"]
    for ds in sorted({r["dataset"] for r in rows}):
        still = _means([r for r in rows if r["dataset"] == ds and r["method"] == "still"])
        for m in ("iekf", "still", "pdr"):
            sel = [r for r in rows if r["dataset"] == ds and r["method"] == m]
            v = _means(sel)
            out.append(f"| {ds} ({len({r['recording'] for r in sel})}) | {LABELS[m]} | {v[0]:.2f} | {v[3]:.2f} | {v[3] / still[3]:.2f} | {v[4]:.2f} |")
    return "\n".join(out)


if __name__ == "__main__":
    main()
