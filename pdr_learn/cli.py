"""``pdr-train``: train the noise adapter through the differentiable filter and export it to ONNX."""

from __future__ import annotations

import dataclasses
import sys
import tempfile
from pathlib import Path

import click
import numpy as np

from pdr_core.clikit import CLUSTER_OPTIONS, Command, guarded, progress_factory, stderr_line, version_option, with_options
from pdr_core.errors import EXIT_BAD_INPUT, InputError
from pdr_core.io.sequence import check_preconditions
from pdr_core.model.modes import VelocityMode
from pdr_core.pipeline.inputs import Inputs, check_output_file, expand_inputs, load_config, read_config, read_inputs


def _bar(items, desc):
    from tqdm import tqdm

    return tqdm(items, desc=desc, unit="batch", file=sys.stderr, leave=False, disable=None)


@click.command(name="pdr-train", cls=Command, context_settings={"help_option_names": ["-h", "--help"]})
@version_option("pdr-train")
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
@click.option("--mode", type=click.Choice(["velocity", "paper"]), default="velocity", show_default=True, help="velocity (the default, as for pdr-run and pdr-eval): the velocity-measurement network ([velocity] table of --config); paper: the noise adapter through the differentiable filter.")
@with_options(CLUSTER_OPTIONS)
@guarded("pdr-train")
def train_cmd(data, out, config, val, epochs, max_minutes, seed, acc_mode, resume, force, mode, workers, scheduler) -> None:
    """Train the velocity network (the default; with --mode paper the noise adapter) on recordings with a
    reference and write an ONNX model. Training runs in this process; --workers / --scheduler send the NumPy filter's runs on
    the whole validation recordings (the table at the end) to a Dask cluster."""
    from pdr_core.pipeline.cluster import InProcess, open_executor
    from pdr_learn.train import TrainConfig, train

    if out.suffix.lower() != ".onnx":
        raise InputError(out, "the model file name must end in .onnx")
    if mode == "velocity":
        return _train_velocity(data, out, config, val, epochs, max_minutes, seed, acc_mode, resume, force, workers, scheduler)
    check_output_file(out, force or resume is not None)
    tcfg = _settings(TrainConfig, config, epochs, max_minutes, seed, val)
    cfg = load_config(config, acc_mode, echo=stderr_line)
    if resume is not None:
        check_checkpoint(resume, tcfg, cfg)
    _make_parent(out)
    with tempfile.TemporaryDirectory(prefix="pdr-train-") as tmp, open_executor(workers, scheduler) as ex:
        paths, refused = training_files(data, cfg, tcfg.acc_input, Path(tmp))
        report = train(paths, out, tcfg, cfg, resume=resume, progress=_bar, echo=lambda m: click.echo(m, err=True), executor=None if isinstance(ex, InProcess) else ex)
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
    if refused:
        click.echo(f"pdr-train: error: {refused} input recording(s) refused (see above); trained on the others", err=True)
    if refused or (report.skipped_batches and report.skipped_batches == report.epochs_run):
        sys.exit(EXIT_BAD_INPUT)


def _make_parent(out: Path) -> None:
    """Create the model's folder when it does not exist (an InputError naming it when that fails)."""
    if out.parent and not out.parent.exists():
        try:
            out.parent.mkdir(parents=True)
        except OSError as e:
            raise InputError(out.parent, f"cannot create the output folder ({e.strerror})") from None


def _settings(cls, config, epochs, max_minutes, seed, val):
    """The training settings ``cls`` from the ``--config`` file (or defaults) with the command-line overrides."""
    base = read_config(cls.from_toml, config) if config is not None else cls()
    over = {k: v for k, v in {"epochs": epochs, "max_minutes": max_minutes, "seed": seed, "val_patterns": tuple(val) or None}.items() if v is not None}
    try:
        return dataclasses.replace(base, **over)
    except ValueError as e:
        raise InputError(None, str(e)) from None


def _train_velocity(data, out, config, val, epochs, max_minutes, seed, acc_mode, resume, force, workers=None, scheduler=None) -> None:
    """``pdr-train --mode velocity``: supervised training of the velocity network, then a validation table (the
    NumPy filter's runs on the validation recordings by :func:`pdr_core.pipeline.tasks.evaluate_files`, on a cluster with
    ``workers`` / ``scheduler``)."""
    import numpy as np

    from pdr_core.pipeline.cluster import open_executor
    from pdr_learn.velocity_train import VelocityTrainConfig, train_velocity

    if resume is not None:
        raise InputError(resume, "--resume is not available with --mode velocity (training takes minutes: run it again)")
    check_output_file(out, force)
    vcfg = _settings(VelocityTrainConfig, config, epochs, max_minutes, seed, val)
    cfg = load_config(config, acc_mode, "velocity", echo=stderr_line)
    _make_parent(out)
    with tempfile.TemporaryDirectory(prefix="pdr-train-") as tmp, open_executor(workers, scheduler) as ex:
        paths, refused = training_files(data, cfg, "raw", Path(tmp), waypoints_ok=True)
        report = train_velocity(paths, out, vcfg, cfg, progress=_bar, echo=lambda m: click.echo(m, err=True))
        if report.val_names:
            from pdr_core.model.adapter import load_adapter
            from pdr_core.pipeline.tasks import evaluate_files

            files = Inputs()
            files.extend(Path(p) for p in report.val_paths)
            done = evaluate_files(files, load_adapter(out), cfg, ex, quiet=True, methods=("iekf", "still", "pdr"), prog="pdr-train", progress=progress_factory(), echo=stderr_line)
            rows = done.rows
            click.echo("\nValidation recordings, velocity mode against standing still and PDR (ATE m / horizontal velocity RMSE m/s):\n")
            click.echo("| recording | velocity mode | standing still | PDR |")
            click.echo("|---|---:|---:|---:|")
            by: dict[str, dict] = {}
            for r in rows:
                by.setdefault(r["recording"], {})[r["method"]] = r
            for name, d in by.items():
                click.echo(f"| {name} | " + " | ".join(f"{d[m]['ate']:.2f} / {d[m]['vel_rmse']:.2f}" for m in ("iekf", "still", "pdr")) + " |")
            means = {m: np.mean([[r["ate"], r["vel_rmse"]] for r in rows if r["method"] == m], axis=0) for m in ("iekf", "still", "pdr")}
            click.echo(f"| mean ({len(by)}) | " + " | ".join(f"{means[m][0]:.2f} / {means[m][1]:.2f}" for m in ("iekf", "still", "pdr")) + " |")
    click.echo(f"\nmodel {report.model_path}, log {report.log_path}, {report.epochs_run} epochs (kept {report.best_epoch}), {report.n_train_windows} windows, {report.minutes:.1f} min", err=True)
    if refused:
        click.echo(f"pdr-train: error: {refused} input recording(s) refused (see above); trained on the others", err=True)
        sys.exit(EXIT_BAD_INPUT)


def training_files(data, cfg, acc_input: str, tmp: Path, waypoints_ok: bool = False) -> tuple[list[Path], int]:
    """The sequence files of ``data`` that training can use, and how many were refused (each reported).
    ``waypoints_ok`` (the velocity mode): recordings with a sparse reference are used too (they need the phone's
    orientation, :func:`pdr_learn.examples.waypoint_windows`).

    Every file is read as the other commands read it: short runs of non-finite samples are repaired (with a
    notice) and such a file is handed to training as a repaired copy under ``tmp``; a file that cannot be
    read, has no reference, or does not fit the configuration is reported and left out.
    """
    from pdr_core.io.sequence import write_sequence
    from pdr_learn.data import prepare

    files = expand_inputs(tuple(Path(d) for d in data))
    seqs, errors = read_inputs(files, "pdr-train", echo=stderr_line)
    refused = len(errors)
    paths: list[Path] = []
    for i, s in enumerate(seqs):
        src = Path(s.attrs["_path"])
        try:
            if waypoints_ok and s.gt is not None and not s.gt.is_dense:
                check_waypoint_recording(s, cfg)
            else:
                prepare(s, cfg, acc_input)
        except InputError as e:
            click.echo(f"pdr-train: error: {src}: {e.problem}", err=True)
            refused += 1
            continue
        if s.repairs:
            s.attrs.pop("_path", None)
            dest = tmp / str(i) / src.name
            write_sequence(s, dest)
            paths.append(dest)
        else:
            paths.append(src)
    if not paths:
        raise InputError(None, f"no usable training recording ({refused} refused)")
    return paths, refused


def check_waypoint_recording(seq, cfg) -> None:
    """What velocity training needs of a recording with waypoints: the rate, the accelerometer with gravity, the
    phone's orientation and two valid waypoints (:class:`InputError` otherwise)."""
    path = seq.attrs.get("_path", seq.name)
    check_preconditions(seq, cfg.rate_hz, VelocityMode, path=path)
    if seq.q_device_wxyz is None:
        raise InputError(path, f"has a {seq.gt.kind} reference but no phone orientation (/imu/q_device): its targets cannot be brought into the phone's frame")
    if int(np.sum(seq.gt.valid)) < 2:
        raise InputError(path, f"has fewer than 2 valid {seq.gt.kind} positions: no interval to learn from")


CHECKPOINT_KEYS = ("net", "opt", "epoch", "rng", "torch_rng", "best", "best_epoch", "skipped", "history", "best_state")


def check_checkpoint(path: Path, tcfg, cfg) -> None:
    """A checkpoint that ``--resume`` can continue from: readable, complete, the same network, the same rate
    and acceleration mode. Raises :class:`InputError` naming the checkpoint and the mismatch."""
    import torch

    from pdr_learn.net import NoiseAdapterNet

    path = Path(path)
    if not path.exists():
        raise InputError(path, "no such checkpoint file")
    if path.is_dir():
        raise InputError(path, "is a folder, not a checkpoint")
    try:
        ck = torch.load(path, weights_only=False)
    except Exception as e:  # noqa: BLE001 - torch.load raises pickle, zip and runtime errors alike
        raise InputError(path, f"cannot be read as a checkpoint ({type(e).__name__})") from None
    if not isinstance(ck, dict) or any(k not in ck for k in CHECKPOINT_KEYS):
        missing = [k for k in CHECKPOINT_KEYS if not isinstance(ck, dict) or k not in ck]
        raise InputError(path, f"is not a pdr-train checkpoint (lacks {', '.join(missing[:3])})")
    try:
        NoiseAdapterNet(dropout=tcfg.dropout, inputs=tcfg.inputs).load_state_dict(ck["net"])
    except Exception as e:  # noqa: BLE001 - a state dict of another shape or of something else
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise InputError(path, f"holds another network than this version trains ({first[:160]})") from None
    fc = ck.get("filter_config") or {}
    for key, want in (("rate_hz", cfg.rate_hz), ("acc_mode", cfg.acc_mode)):
        if key in fc and fc[key] != want:
            raise InputError(path, f"was trained with {key} = {fc[key]!r}, this run has {want!r}")
