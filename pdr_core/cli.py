"""Command-line entry points (thin): parse, call the pipeline (:mod:`pdr_core.pipeline.tasks`,
:mod:`pdr_core.pipeline.inputs`, :mod:`pdr_core.io.importing`), print.

Bad input -> one line on stderr naming the file and the problem, exit code 2; an internal error -> one
line with a hint to report it, exit code 1 (``PDR_DEBUG=1`` shows the traceback; :mod:`pdr_core.clikit`).
"""

from __future__ import annotations

import sys
from pathlib import Path

import click
import numpy as np

from pdr_core.clikit import CLUSTER_OPTIONS, Command, guarded, progress_bar, progress_factory, stderr_line, version_option, with_options
from pdr_core.config import DEFAULT_RATE_HZ
from pdr_core.errors import EXIT_BAD_INPUT, InputError
from pdr_core.io.exports import require_gpxpy
from pdr_core.io.importing import import_recordings
from pdr_core.io.report import require_plotly
from pdr_core.io.sequence import atomic_output
from pdr_core.model.fusion import describe
from pdr_core.model.modes import mode_of
from pdr_core.pipeline.cluster import InProcess, open_executor
from pdr_core.pipeline.evaluate import METHODS, EvalReport, format_report
from pdr_core.pipeline.inputs import default_model  # noqa: F401 - the shipped model, as the commands' help names it
from pdr_core.pipeline.inputs import check_output_dir, check_output_file, expand_inputs, load_config as _load_config, notice_line, pick_adapter as _pick_adapter, remove_if_left_empty
from pdr_core.pipeline.tasks import evaluate_files, run_files


def load_config(config: Path | None, acc_mode: str | None, mode="paper"):
    """:func:`pdr_core.pipeline.inputs.load_config`, its notice on stderr."""
    return _load_config(config, acc_mode, mode, echo=stderr_line)


def pick_adapter(model: Path | None, no_model: bool, quiet: bool, mode: str | None = None):
    """:func:`pdr_core.pipeline.inputs.pick_adapter`, its notice on stderr."""
    return _pick_adapter(model, no_model, quiet, mode, echo=stderr_line)


# --- pdr-import ------------------------------------------------------------------------------------------


@click.command(name="pdr-import", cls=Command, context_settings={"help_option_names": ["-h", "--help"]})
@version_option("pdr-import")
@click.argument("fmt", metavar="FORMAT")
@click.argument("src", type=click.Path(path_type=Path))
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--rate", "rate_hz", type=float, default=DEFAULT_RATE_HZ, show_default=True, help="Output IMU rate (Hz).")
@click.option("--force", is_flag=True, help="Overwrite existing output files.")
@click.option("--quiet", "-q", is_flag=True, help="Print only errors.")
@with_options(CLUSTER_OPTIONS)
@guarded("pdr-import")
def import_cmd(fmt: str, src: Path, out: Path, rate_hz: float, force: bool, quiet: bool, workers: int | None, scheduler: str | None) -> None:
    """Import raw recordings of FORMAT from SRC into the sequence format.

    FORMAT is inria, oxiod, ridi, ronin, xyz10 (indoor-location-competition path files), gsd (GetSensorData
    logs), sensorlogger (a Sensor Logger export: its folder or its zip), or auto (every dataset of a known layout
    found in SRC or in the folders directly inside it). SRC is one recording or a dataset root. OUT is a folder that receives one NAME.h5 per recording, or a
    file name ending in .h5 when SRC is one recording. Existing outputs are kept unless --force.
    """
    with open_executor(workers, scheduler) as ex:
        summary = import_recordings(fmt, src, out, rate_hz=rate_hz, force=force, progress=lambda it: progress_bar(it, "importing"), executor=None if isinstance(ex, InProcess) else ex)
    if not quiet:
        for n in summary.notices:
            click.echo(notice_line("pdr-import", n), err=True)
        click.echo(summary.table())
    for r in summary.failed:
        click.echo(f"pdr-import: error: {r.error}", err=True)
    ok = len(summary.rows) - len(summary.failed)
    if not quiet:
        click.echo(f"\n{ok} of {len(summary.rows)} recording(s) imported into {out}", err=True)
    if summary.failed:
        sys.exit(EXIT_BAD_INPUT)


# --- shared options -------------------------------------------------------------------------------------

model_options = [
    click.option("--model", type=click.Path(path_type=Path), default=None, help="ONNX model: a velocity model (velocity mode) or a noise adapter (paper mode). Default: the shipped velocity model, models/velocity.onnx, which runs the velocity mode (models/paper.onnx with --mode paper; $PDR_MODEL_DIR instead of models/)."),
    click.option("--no-model", is_flag=True, help="Constant noise N = N0 (no model; paper mode)."),
    click.option("--mode", type=click.Choice(["paper", "velocity"]), default=None, help="Filter mode: the paper's pseudo-measurements (paper) or the learned velocity measurement (velocity). Default: the model's; picks the shipped model of that mode when --model is not given."),
    click.option("--config", type=click.Path(path_type=Path), default=None, help="Filter configuration (TOML; keys of FilterConfig)."),
    click.option("--acc-mode", type=click.Choice(["linear", "raw"]), default=None, help="Acceleration input: gravity-free (linear, the paper) or with gravity (raw). Overrides the configuration."),
]

BATCH_OPTION = click.option(
    "--batch",
    type=click.IntRange(min=1),
    default=64,
    show_default=True,
    help="Short recordings run together in lockstep, sorted by length (the unit of work on a cluster): at most this many, and a batch is closed before it would pad to more than 200 000 samples (about 500 MB). The same --batch gives the same numbers bit for bit, in this process or on a cluster; another changes them by rounding only.",
)

# --- pdr-run --------------------------------------------------------------------------------------------


@click.command(name="pdr-run", cls=Command, context_settings={"help_option_names": ["-h", "--help"]})
@version_option("pdr-run")
@click.argument("inputs", nargs=-1, required=True, type=click.Path(path_type=Path))
@with_options(model_options)
@click.option("--out-dir", type=click.Path(path_type=Path), default=Path("out"), show_default=True, help="Folder for the outputs.")
@click.option("--tum", is_flag=True, help="Also write NAME.tum (IEKF) and NAME.inter.tum (Inter) trajectories.")
@click.option("--plot", is_flag=True, help="Also write NAME.png (trajectory and speed).")
@click.option("--report", is_flag=True, help="Also write NAME.html: an interactive page (trajectory, speed, heading, uncertainty, metrics), self-contained and offline (needs plotly: the report extra).")
@click.option("--geojson", is_flag=True, help="Also write NAME.geojson: the track as an RFC 7946 LineString (longitude, latitude where the recording has a geographic origin and the run is in its frame, else local metres, said in its properties), about 10 points a second.")
@click.option("--gpx", is_flag=True, help="Also write NAME.gpx: a GPX 1.1 track with times (needs gpxpy: the export extra), where the recording has a geographic origin (GPS fixes, surveyed landmarks) and the run is in its frame; otherwise a notice and no file.")
@click.option("--csv", "csv_out", is_flag=True, help="Also write NAME.csv: one row per sample, time_s, x_m, y_m, z_m, speed_m_s, heading_deg and their 1-sigma columns.")
@click.option("--floor-plans", type=click.Path(path_type=Path, file_okay=False), default=None, help="Dataset root where the recordings' floor plans lie (indoor-location files: data/SITE/FLOOR/floor_image.png), for --report on sequence files; raw recordings find theirs.")
@click.option("--init", "init_mode", type=click.Choice(["auto", "gt", "device"]), default="auto", show_default=True, help="Initial state: from the reference (gt; a waypoint reference gives the position, the phone the orientation), from the phone alone (device), or gt when a reference exists (auto).")
@click.option("--compress", is_flag=True, help="Compress the result files (HDF5 shuffle + gzip 1: about half the size, about 3 s more per hour of 200 Hz data).")
@click.option("--force", is_flag=True, help="Overwrite existing outputs.")
@click.option("--quiet", "-q", is_flag=True, help="Print only errors.")
@BATCH_OPTION
@with_options(CLUSTER_OPTIONS)
@guarded("pdr-run")
def run_cmd(inputs, model, no_model, mode, config, acc_mode, out_dir, tum, plot, report, geojson, gpx, csv_out, floor_plans, init_mode, compress, force, quiet, batch, workers, scheduler) -> None:
    """Track the walker in each INPUT: sequence files, folders of them, or raw recordings that pdr-import
    recognises (imported in memory with its defaults).

    Writes OUT_DIR/NAME.h5 per input (estimates, configuration, model), prints ATE/RTE where a reference exists.
    Without --model, the shipped velocity model (models/velocity.onnx) runs the velocity mode.
    """
    if report:
        require_plotly()
    exports = tuple(fmt for fmt, on in (("geojson", geojson), ("gpx", gpx), ("csv", csv_out)) if on)
    if gpx:
        require_gpxpy()
    adapter = pick_adapter(model, no_model, quiet, mode)
    cfg = load_config(config, acc_mode, mode_of(adapter))
    files = expand_inputs(inputs)
    if not quiet:
        for n in files.notices:
            click.echo(f"pdr-run: notice: {n}", err=True)
    check_output_dir(out_dir)
    with remove_if_left_empty(out_dir), open_executor(workers, scheduler) as ex:
        rows, failures = run_files(files, adapter, cfg, ex, out_dir=out_dir, force=force, init_mode=init_mode, tum=tum, plot=plot, report=report, exports=exports, floor_plans=floor_plans, compress=compress, quiet=quiet, batch=batch, progress=progress_factory(), echo=stderr_line)
    if not quiet and rows:
        # Inter: the integral of the filter's velocity; the last column against waypoints, landmarks or GPS fixes
        click.echo("| recording | duration (s) | init | ATE (m) | RTE over 60 s (m) | Inter ATE (m) | output | at the reference points: RMSE yaw fitted (m) / distance error |")
        click.echo("|---|---:|---|---:|---:|---:|---|---:|")
        for r in rows:
            m, mi = r.metrics or {}, r.metrics_inter or {}
            f = lambda d, k: f"{d[k]:.2f}" if k in d and np.isfinite(d[k]) else "n/a"  # noqa: E731
            wp = f"{f(m, 'wp_rmse_aligned')} / {100 * m['dist_err']:+.0f}%" if np.isfinite(m.get("wp_rmse_aligned", np.nan)) else "n/a"
            click.echo(f"| {r.name} | {r.t_s[-1] - r.t_s[0]:.1f} | {r.init.method} | {f(m, 'ate')} | {f(m, 'rte')} | {f(mi, 'ate')} | {out_dir / (files.stem(Path(r.input_path)) + '.h5')} | {wp} |")
        for r in rows:
            click.echo(verdict_line(r))
    if failures:
        sys.exit(EXIT_BAD_INPUT)


def verdict_line(r) -> str:
    """One line: the run's verdict and its summary (:func:`pdr_core.model.fusion.describe`)."""
    parts = describe(getattr(r, "fusion", None) or {}, getattr(r, "quality", "ok"), list(getattr(r, "quality_reasons", []) or []))
    return f"verdict: {r.name}: {parts[0][1]}" + "".join(f" | {k} {v}" for k, v in parts[1:])


# --- pdr-eval -------------------------------------------------------------------------------------------


@click.command(name="pdr-eval", cls=Command, context_settings={"help_option_names": ["-h", "--help"]})
@version_option("pdr-eval")
@click.argument("inputs", nargs=-1, required=True, type=click.Path(path_type=Path))
@with_options(model_options)
@click.option("--format", "fmt", type=click.Choice(["markdown", "csv", "json"]), default="markdown", show_default=True, help="The report's format: markdown (a table per recording and method, then the means per dataset), csv (one row per recording and method, then the means), or json (an object with 'recordings' and 'averages'; strict JSON, a missing figure null).")
@click.option("--output", "-o", type=click.Path(path_type=Path), default=None, help="Write the report to this file (default: stdout).")
@click.option("--report", "report_dir", type=click.Path(path_type=Path), default=None, help="Also write an HTML report into this folder: index.html (a sortable row per recording, the means per dataset) and a page per recording (needs plotly: the report extra).")
@click.option("--force", is_flag=True, help="Overwrite an existing report file (and report pages).")
@click.option("--pdr-step-length", type=float, default=None, help="PDR's Weinberg step constant on recordings with waypoints (fit it on training recordings: pdr_core.evaluation.baselines.fit_step_length); default the generic 0.5 (pdr_core.evaluation.baselines.WEINBERG_K).")
@click.option("--quiet", "-q", is_flag=True, help="Print only errors and the report.")
@BATCH_OPTION
@with_options(CLUSTER_OPTIONS)
@guarded("pdr-eval")
def eval_cmd(inputs, model, no_model, mode, config, acc_mode, fmt, output, report_dir, force, pdr_step_length, quiet, batch, workers, scheduler) -> None:
    """Evaluate the filter and the baselines (standing still, PDR, double integration) on each INPUT
    with a reference; print a table per recording and the averages per dataset."""
    pages = None
    if report_dir is not None:
        pages = EvalReport(report_dir, force)
    adapter = pick_adapter(model, no_model, quiet, mode)
    cfg = load_config(config, acc_mode, mode_of(adapter))
    files = expand_inputs(inputs)
    if report_dir is not None:
        check_output_dir(report_dir)
    if output is not None:
        check_output_file(output, force)
        if any(output.resolve() == f.resolve() for f in files):
            raise InputError(output, "is one of the inputs; give another report file")
    if pdr_step_length is not None and not (np.isfinite(pdr_step_length) and pdr_step_length > 0):
        raise InputError(None, f"--pdr-step-length must be a positive number, not {pdr_step_length}")
    if pages is not None:
        pages.check((f, files.stem(f)) for f in files)
    with remove_if_left_empty(report_dir), open_executor(workers, scheduler) as ex:
        done = evaluate_files(files, adapter, cfg, ex, batch=batch, pdr_step_length=pdr_step_length, quiet=quiet, methods=METHODS, pages=pages, progress=progress_factory(), echo=stderr_line)
    if not done.rows and done.failures:  # no input was usable (each reported on its line): nothing is written
        sys.exit(EXIT_BAD_INPUT)
    if pages is not None and done.rows:
        index = pages.write_index(done.rows, done.pages)
        if not quiet:
            click.echo(f"HTML report written to {index}", err=True)
    report = eval_report_text(done.rows, fmt)
    if output is not None:
        try:
            with remove_if_left_empty(output.parent), atomic_output(output) as tmp:
                tmp.write_text(report)
        except OSError as e:
            raise InputError(output, f"cannot write the report ({e.strerror or e})") from None
        if not quiet:
            click.echo(f"report written to {output}", err=True)
    else:
        click.echo(report)
    if done.failures:
        sys.exit(EXIT_BAD_INPUT)


def eval_report_text(rows: list[dict], fmt: str) -> str:
    """pdr-eval's report: :func:`pdr_core.pipeline.evaluate.format_report` (Markdown, CSV, or strict JSON, its
    missing figures null, an object ``{"recordings": rows, "averages": means}``)."""
    return format_report(rows, fmt)

