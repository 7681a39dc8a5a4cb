"""``pdr-train``: train the noise adapter through the differentiable filter and export it to ONNX."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import click

from pdr_core.cli import guarded, load_config
from pdr_core.errors import EXIT_BAD_INPUT, InputError


def _bar(items, desc):
    from tqdm import tqdm

    return tqdm(items, desc=desc, unit="batch", file=sys.stderr, leave=False, disable=None)


@click.command(name="pdr-train", context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--data", "data", multiple=True, required=True, type=click.Path(path_type=Path), help="Sequence files or folders of them (repeatable).")
@click.option("--out", "out", required=True, type=click.Path(path_type=Path), help="The model to write (.onnx); OUT.ckpt and OUT.csv go beside it.")
@click.option("--config", type=click.Path(path_type=Path), default=None, help="TOML with a [train] table (pdr_learn.train.TrainConfig) and a [filter] table (FilterConfig).")
@click.option("--val", "val", multiple=True, help="Glob of recording names that validate (repeatable); default: every fifth recording by name.")
@click.option("--epochs", type=int, default=None, help="Override [train] epochs.")
@click.option("--max-minutes", type=float, default=None, help="Override [train] max_minutes (stop cleanly with the best model).")
@click.option("--seed", type=int, default=None, help="Override [train] seed.")
@click.option("--acc-mode", type=click.Choice(["linear", "raw"]), default=None, help="Filter acceleration mode (overrides [filter]).")
@click.option("--resume", type=click.Path(path_type=Path), default=None, help="Continue from a checkpoint (OUT.ckpt of an earlier run).")
@click.option("--force", is_flag=True, help="Overwrite an existing model file.")
@guarded("pdr-train")
def train_cmd(data, out, config, val, epochs, max_minutes, seed, acc_mode, resume, force) -> None:
    """Train the noise adapter on recordings with a reference and write an ONNX model."""
    from pdr_learn.train import TrainConfig, train

    if out.suffix.lower() != ".onnx":
        raise InputError(out, "the model file name must end in .onnx")
    if out.exists() and not force and resume is None:
        raise InputError(out, "exists (use --force to overwrite)")
    if out.parent and not out.parent.exists():
        try:
            out.parent.mkdir(parents=True)
        except OSError as e:
            raise InputError(out.parent, f"cannot create the output folder ({e.strerror})") from None
    tcfg = TrainConfig.from_toml(config) if config is not None else TrainConfig()
    over = {k: v for k, v in {"epochs": epochs, "max_minutes": max_minutes, "seed": seed, "val_patterns": tuple(val) or None}.items() if v is not None}
    try:
        tcfg = dataclasses.replace(tcfg, **over)
    except ValueError as e:
        raise InputError(None, str(e)) from None
    cfg = load_config(config, acc_mode)
    report = train(data, out, tcfg, cfg, resume=resume, progress=_bar, echo=lambda m: click.echo(m, err=True))
    click.echo(f"\nValidation recordings, learned adapter against the constant adapter (N = N0), {cfg.acc_mode} mode:\n")
    click.echo("| recording | ATE learned (m) | ATE constant (m) | RTE learned (m) | RTE constant (m) | vel RMSE learned (m/s) | vel RMSE constant (m/s) |")
    click.echo("|---|---:|---:|---:|---:|---:|---:|")
    for r in report.table:
        click.echo(f"| {r['recording']} | {r['learned_ate']:.2f} | {r['constant_ate']:.2f} | {r['learned_rte']:.2f} | {r['constant_rte']:.2f} | {r['learned_vel_rmse']:.2f} | {r['constant_vel_rmse']:.2f} |")
    if report.table:
        import numpy as np

        la = np.mean([r["learned_ate"] for r in report.table])
        ca = np.mean([r["constant_ate"] for r in report.table])
        click.echo(f"| mean ({len(report.table)}) | {la:.2f} | {ca:.2f} | | | | |")
    click.echo(f"\nmodel {report.model_path}, log {report.log_path}, best epoch {report.best_epoch}, {report.skipped_batches} batch(es) skipped, {report.minutes:.1f} min", err=True)
    if report.skipped_batches and report.skipped_batches == report.epochs_run:
        sys.exit(EXIT_BAD_INPUT)
