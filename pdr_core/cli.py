"""Command-line entry points (thin): parse, call one library function, write, report.

(Over 600 lines with a reason: the four commands share their input expansion, output checks and the tasks that
run in this process or on a Dask cluster's workers (``Job``, ``run_task``, ``eval_task``); those tasks print the
commands' own lines, so they live with the commands rather than in ``pipeline``, which never prints.)

Bad input -> one line on stderr naming the file and the problem, exit code 2; an internal error -> one
line with a hint to report it, exit code 1 (``PDR_DEBUG=1`` shows the traceback).
"""

from __future__ import annotations

import contextlib
import functools
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path

import click
import numpy as np

from pdr_core.about import DISTRIBUTION, install_hint
from pdr_core.errors import EXIT_BAD_INPUT, EXIT_INTERNAL, InputError
from pdr_core.model.fusion import describe


def _fail(prog: str, msg: str, code: int) -> None:
    click.echo(f"{prog}: error: {msg}", err=True)
    sys.exit(code)


class Command(click.Command):
    """A click command whose usage errors are one line ``PROG: error: problem (see PROG --help)``, exit 2."""

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        try:
            rv = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except click.exceptions.NoArgsIsHelpError as e:
            click.echo(e.ctx.get_help() if e.ctx is not None else str(e), err=True)
            sys.exit(EXIT_BAD_INPUT)
        except click.UsageError as e:
            _fail(self.name, f"{e.format_message()} (see {self.name} --help)", EXIT_BAD_INPUT)
        except click.ClickException as e:
            _fail(self.name, e.format_message(), e.exit_code)
        except click.exceptions.Abort:
            _fail(self.name, "interrupted", 130)
        if not standalone_mode:
            return rv
        sys.exit(rv if isinstance(rv, int) else 0)


def guarded(prog: str):
    """Turn InputError into one line + exit 2, anything unexpected into one line + exit 1."""

    def deco(fn):
        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            try:
                return fn(*args, **kwargs)
            except InputError as e:
                _fail(prog, str(e), EXIT_BAD_INPUT)
            except (click.exceptions.Exit, click.exceptions.Abort, click.ClickException, SystemExit):
                raise
            except KeyboardInterrupt:
                _fail(prog, "interrupted", 130)
            except BrokenPipeError:  # the reader of stdout went away (e.g. piped into head)
                with contextlib.suppress(OSError):
                    sys.stdout = open(os.devnull, "w")
                sys.exit(EXIT_INTERNAL)
            except MemoryError:
                _fail(prog, "out of memory (try fewer or shorter inputs at once)", EXIT_INTERNAL)
            except Exception as e:  # noqa: BLE001 - the last line of defence
                if os.environ.get("PDR_DEBUG"):
                    raise
                _fail(prog, f"internal error: {type(e).__name__}: {e} (please report it; PDR_DEBUG=1 shows the traceback)", EXIT_INTERNAL)

        return wrapper

    return deco


def progress_bar(items, desc: str):
    """A progress bar on stderr (hidden when stderr is not a terminal)."""
    from tqdm import tqdm

    items = items if hasattr(items, "__len__") else list(items)
    return tqdm(items, desc=desc, unit="file", file=sys.stderr, disable=None if len(items) > 1 else True, leave=False)


def with_options(options):
    def deco(fn):
        for o in reversed(options):
            fn = o(fn)
        return fn

    return deco


# the options that run a command's tasks on a Dask cluster (pdr_core.pipeline.cluster, docs/cluster.md)
CLUSTER_OPTIONS = [
    click.option("--workers", type=click.IntRange(min=0), default=None, metavar="N", help=f"Run on a local Dask cluster of N single-threaded worker processes ({install_hint('dask')}); 0: in this process. Same results as without."),
    click.option("--scheduler", metavar="ADDRESS", default=None, help="Run on an existing Dask cluster (e.g. tcp://host:8786; default $DASK_SCHEDULER_ADDRESS, unless --workers is given). Its workers must see the inputs, the outputs and the model at the same paths."),
]


def version_option(prog: str):
    """``--version``: ``PROG VERSION (DISTRIBUTION)``, the installed distribution's version (importlib.metadata)."""
    return click.version_option(package_name=DISTRIBUTION, prog_name=prog, message="%(prog)s %(version)s (%(package)s)", help="Show the version and exit.")


# --- pdr-import ------------------------------------------------------------------------------------------


@click.command(name="pdr-import", cls=Command, context_settings={"help_option_names": ["-h", "--help"]})
@version_option("pdr-import")
@click.argument("fmt", metavar="FORMAT")
@click.argument("src", type=click.Path(path_type=Path))
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--rate", "rate_hz", type=float, default=200.0, show_default=True, help="Output IMU rate (Hz).")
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
    from pdr_core.io.importing import import_recordings
    from pdr_core.pipeline.cluster import InProcess, open_executor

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


def notice_line(prog: str, text: str) -> str:
    """A notice as every command prints it: ``PROG: notice: TEXT``."""
    return f"{prog}: notice: {text}"


# --- shared options -------------------------------------------------------------------------------------

def default_model(mode: str | None = None) -> Path | None:
    """The shipped model of a filter mode, or the default one (:func:`pdr_core.model.adapter.shipped_model`)."""
    from pdr_core.model.adapter import shipped_model

    return shipped_model(mode)


class Inputs(list):
    """The inputs of a command: sequence files, and raw recordings (``raw[path] = (format, name)``) that an
    importer recognises, imported in memory when read."""

    def __init__(self) -> None:
        super().__init__()
        self.raw: dict[Path, tuple[str, str]] = {}
        self.notices: list[str] = []

    def stem(self, f: Path) -> str:
        """The name the outputs of input ``f`` take."""
        return self.raw[f][1] if f in self.raw else f.stem


def expand_inputs(inputs: tuple[Path, ...]) -> Inputs:
    """Sequence files as given; folders of them -> the ``*.h5`` files inside, sorted; any other file or folder
    that an importer recognises (``pdr-import auto``) -> its raw recordings. Missing paths are an InputError."""
    from pdr_core.io.importing import find_recordings
    from pdr_core.io.sequence import sequence_files

    out = Inputs()
    for p in map(Path, inputs):
        if not p.exists():
            raise InputError(p, "no such file or folder")
        if p.suffix.lower() in (".h5", ".hdf5") or (p.is_dir() and any(x.is_file() for x in p.glob("*.h5"))):
            out.extend(sequence_files([p]))
            continue
        found, notes = find_recordings(p)
        if not found:
            if p.is_dir():
                raise InputError(p, "folder holds no .h5 sequence file and no raw recording of a known format")
            out.append(p)  # read_sequence says what is wrong with it
            continue
        out.notices.extend(n for n in notes if n not in out.notices)
        for fmt, rec, name in found:
            out.append(rec)
            out.raw[rec] = (fmt, name)
    return out


def floor_plan_for(seq, src: Path, plan_root: Path | None = None):
    """``(png_path, width_m, height_m)`` of the recording's floor plan, or None: the importer's attributes
    ``floor_image`` (relative to the dataset root) and ``floor_plan_size_m``; the root is ``plan_root`` when
    given, else found from the raw recording ``src`` and its ``original_files`` entry (a sequence file does not
    know where its dataset lies: give ``--floor-plans DATASET_ROOT``)."""
    image, size = seq.attrs.get("floor_image"), seq.attrs.get("floor_plan_size_m")
    if not image or size is None or len(size) != 2:
        return None
    roots = [plan_root] if plan_root is not None else []
    orig = seq.attrs.get("original_files") or []
    if orig:
        parts = len(Path(orig[0]).parts)
        src = Path(src).resolve()
        if src.suffix.lower() not in (".h5", ".hdf5") and len(src.parents) >= parts:
            roots.append(src.parents[parts - 1])
    for root in roots:
        png = Path(root) / image
        if png.is_file():
            return (png, float(size[0]), float(size[1]))
    return None


def read_config(reader, config: Path):
    """``reader(config)`` (a ``from_toml``), with a file that is not UTF-8 text reported as bad input."""
    try:
        return reader(config)
    except UnicodeDecodeError:
        raise InputError(config, "not valid TOML (not UTF-8 text)") from None


def load_config(config: Path | None, acc_mode: str | None, mode: str = "paper"):
    """The filter configuration: the defaults of the filter ``mode`` (:func:`pdr_core.config.mode_defaults`),
    then the keys of the ``config`` file, then ``acc_mode``."""
    from pdr_core.pipeline.track import filter_config

    cfg = read_config(lambda p: filter_config(p, mode), config) if config is not None else filter_config(None, mode)
    if acc_mode is not None:
        cfg = cfg.replace(acc_mode=acc_mode)
    if mode != "velocity" and np.isfinite(cfg.yaw_aid_std_deg):
        click.echo(f"notice: {config}: yaw_aid_std_deg applies to the velocity mode only; the {mode} mode runs without yaw aiding", err=True)
    return cfg


def pick_adapter(model: Path | None, no_model: bool, quiet: bool, mode: str | None = None):
    """The adapter of ``--model`` / ``--no-model`` / the shipped default, checked against ``--mode``."""
    from pdr_core.model.adapter import load_adapter

    if model is not None and no_model:
        raise InputError(None, "--model and --no-model exclude each other")
    if no_model:
        if mode == "velocity":
            raise InputError(None, "--mode velocity needs a velocity model; --no-model runs the paper mode")
        return load_adapter(None)
    if model is None:
        model = default_model(mode)
        if model is None:
            if mode == "velocity":
                raise InputError(None, "--mode velocity: no shipped velocity model found (give --model)")
            if not quiet:
                click.echo("notice: no shipped model found; running with the constant adapter (N = N0)", err=True)
            return load_adapter(None)
    adapter = load_adapter(model)  # a file onnxruntime cannot load: one plain sentence (OnnxAdapter)
    if mode is not None and adapter.mode != mode:
        raise InputError(model, f"is a {adapter.mode} model but --mode {mode} was asked for")
    return adapter


def _stderr(line: str) -> None:
    click.echo(line, err=True)


def read_inputs(files: list[Path], prog: str, quiet: bool = False, echo=_stderr) -> tuple[list, list[str]]:
    """Read sequence files, and import raw recordings in memory (``files`` from :func:`expand_inputs`, with the
    importers' defaults); bad ones are reported (a line to ``echo``, stderr by default) and skipped.

    Runs of non-finite IMU samples up to :data:`pdr_core.io.sequence.REPAIR_MAX_S` are interpolated, with a
    notice naming the file, the dataset and the samples (unless ``quiet``).
    """
    from pdr_core.io.importing import load_recording, recording_notices
    from pdr_core.io.sequence import REPAIR_MAX_S, read_sequence

    raw = getattr(files, "raw", {})
    seqs, errors = [], []
    for f in files:
        try:
            if f in raw:
                s = load_recording(raw[f][0], f, raw[f][1])
            else:
                s = read_sequence(f, repair_max_s=REPAIR_MAX_S)
            s.attrs["_path"] = str(f)
            seqs.append(s)
        except InputError as e:
            if f not in raw:
                e = _not_a_sequence(f, e)
            errors.append(str(e))
            echo(f"{prog}: error: {e}")
            continue
        if not quiet:
            if f in raw:  # imported in memory: what pdr-import would have said of it
                for n in recording_notices(s):
                    echo(notice_line(prog, n))
            for rep in s.repairs:
                echo(notice_line(prog, f"{f}: {rep.describe()}"))
    return seqs, errors


def _not_a_sequence(f: Path, e: InputError) -> InputError:
    """The error of a file that is neither a sequence file nor a recording an importer recognised: for a file that is
    no HDF5 file at all, the importers' own message where one reads files of its suffix (a ``.zip``: "not a Sensor
    Logger export (...)"), else ``e`` (read_sequence's)."""
    import h5py

    from pdr_core.io.importing import why_not_a_recording

    if f.suffix.lower() in (".h5", ".hdf5") or not f.is_file():
        return e
    try:
        if h5py.is_hdf5(f):
            return e
    except OSError:
        return e
    return why_not_a_recording(f) or e


def _problem(e: InputError, seq) -> str:
    """The problem of an error raised about ``seq`` by name, without the name repeated in front."""
    msg = e.problem
    for pre in (f"{seq.name}: ", f"{seq.attrs.get('_path', '')}: "):
        if pre.strip(": ") and msg.startswith(pre):
            msg = msg[len(pre) :]
    return msg


def check_runnable(seq, adapter, cfg, init_mode: str) -> None:
    """Everything ``run_sequences`` needs of one recording, checked on its own: the rate, the acceleration of
    the mode, the initial state, and the adapter on the first samples. Raises :class:`InputError`: about the
    model (its path) when the adapter refuses the recording, about the recording (no path) otherwise."""
    from pdr_core.pipeline.init import initial_state
    from pdr_core.pipeline.run import _check_rate, filter_acc, velocity_acc

    _check_rate(seq, cfg)
    if adapter.mode == "velocity":
        velocity_acc(seq)
    filter_acc(seq, cfg)
    initial_state(seq, init_mode)
    k = min(len(seq), 256)
    acc = None if seq.acc_m_s2 is None else seq.acc_m_s2[None, :k]
    try:
        if adapter.mode == "velocity":
            k = min(len(seq), 1024)
            adapter.velocity_measurements(seq.gyro_rad_s[:k], seq.acc_m_s2[:k], (seq.acc_m_s2 - seq.acc_lin_m_s2)[:k], cfg, rate_hz=seq.rate_hz)
        else:
            adapter.noise_diag(seq.gyro_rad_s[None, :k], seq.acc_lin_m_s2[None, :k], acc, cfg, rate_hz=seq.rate_hz)
    except InputError:
        raise
    except Exception as e:  # noqa: BLE001 - onnxruntime's own error types: the model cannot run this input
        if not type(e).__module__.startswith("onnxruntime"):
            raise
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise InputError(getattr(adapter, "path", None), f"model fails on this recording's input ({first[:200]})") from None


def select_runnable(seqs: list, adapter, cfg, init_mode: str, prog: str, echo=_stderr) -> tuple[list, int]:
    """The sequences that pass :func:`check_runnable`; the others are reported (one line each to ``echo``) and
    counted."""
    ok, failed = [], 0
    for s in seqs:
        try:
            check_runnable(s, adapter, cfg, init_mode)
            ok.append(s)
        except InputError as e:
            model = getattr(adapter, "path", None)
            if model is not None and e.path == str(model):
                echo(f"{prog}: error: {e} (input {s.attrs['_path']})")
            else:
                echo(f"{prog}: error: {s.attrs['_path']}: {_problem(e, s)}")
            failed += 1
    return ok, failed


def check_output_dir(out_dir: Path) -> None:
    """Make sure files can be written in ``out_dir`` (:class:`InputError` if not) without creating it: the writers
    create it with their first file (:func:`pdr_core.io.sequence.atomic_output`), so a command that writes nothing
    leaves no new folder. A missing ``out_dir`` is checked at its nearest existing ancestor."""
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(out_dir, "exists and is not a folder")
    anc = out_dir
    while not anc.exists() and anc != anc.parent:
        anc = anc.parent
    if anc != out_dir:
        if not anc.is_dir():
            raise InputError(out_dir, f"cannot create the output folder ({anc} is a file, not a folder)")
        if not os.access(anc, os.W_OK | os.X_OK):
            raise InputError(out_dir, f"cannot create the output folder ({anc} is not writable)")
    elif not os.access(out_dir, os.W_OK):
        raise InputError(out_dir, "output folder is not writable")
    import tempfile

    try:  # os.access says yes to root even on a read-only mount: try for real
        with tempfile.TemporaryFile(dir=anc):
            pass
    except OSError as e:
        why = e.strerror or e
        raise InputError(out_dir, f"output folder is not writable ({why})" if anc == out_dir else f"cannot create the output folder ({anc} is not writable: {why})") from None


@contextlib.contextmanager
def remove_if_left_empty(*folders: "Path | None"):
    """The folders a command may create (its output folders and their missing parents, as they are at the start):
    whichever of them it created and leaves empty (nothing written: every input refused, a failed write, Ctrl-C)
    is removed when it ends, deepest first. A folder that existed before is never touched."""
    new: list[Path] = []
    for f in folders:
        p = None if f is None else Path(f).absolute()
        while p is not None and not p.exists() and not p.is_symlink() and p != p.parent:
            new.append(p)
            p = p.parent
    try:
        yield
    finally:
        for p in sorted(set(new), key=lambda q: len(q.parts), reverse=True):
            with contextlib.suppress(OSError):
                p.rmdir()  # an empty folder only


def check_output_file(path: Path, force: bool) -> None:
    """An output file that may be written: not a folder, not existing unless ``force``, in a usable folder."""
    if path.is_dir():
        raise InputError(path, "is a folder; give a file name")
    if path.exists() and not force:
        raise InputError(path, "exists (use --force to overwrite)")
    from pdr_core.io.sequence import check_creatable

    check_creatable(path)


model_options = [
    click.option("--model", type=click.Path(path_type=Path), default=None, help="ONNX model: a velocity model (velocity mode) or a noise adapter (paper mode). Default: the shipped velocity model, models/velocity.onnx, which runs the velocity mode (models/paper.onnx with --mode paper; $PDR_MODEL_DIR instead of models/)."),
    click.option("--no-model", is_flag=True, help="Constant noise N = N0 (no model; paper mode)."),
    click.option("--mode", type=click.Choice(["paper", "velocity"]), default=None, help="Filter mode: the paper's pseudo-measurements (paper) or the learned velocity measurement (velocity). Default: the model's; picks the shipped model of that mode when --model is not given."),
    click.option("--config", type=click.Path(path_type=Path), default=None, help="Filter configuration (TOML; keys of FilterConfig)."),
    click.option("--acc-mode", type=click.Choice(["linear", "raw"]), default=None, help="Acceleration input: gravity-free (linear, the paper) or with gravity (raw). Overrides the configuration."),
]


# --- tasks: what runs in this process or on a cluster's worker (pdr_core.pipeline.cluster) ---------------------

BATCH_OPTION = click.option(
    "--batch",
    type=click.IntRange(min=1),
    default=64,
    show_default=True,
    help="Short recordings run together in lockstep, sorted by length (the unit of work on a cluster). The same --batch gives the same numbers bit for bit, in this process or on a cluster; another changes them by rounding only.",
)


@dataclass
class TaskReport:
    """What a task sends back: never estimates, only what the command prints and counts.

    ``rows``: the table's RunResults without their estimates (pdr-run), or ``(input path, metrics rows)`` per
    recording (pdr-eval); ``lines``: its error and notice lines as printed; ``failures``: recordings reported and
    skipped; ``n``: its recordings (the progress bar)."""

    rows: list
    lines: list[str]
    failures: int
    n: int
    pages: list = field(default_factory=list)  # pdr-eval --report: the pages written, as the rows


class Job:
    """The settings every task of a command shares (small: it travels with each task). ``adapter`` is the loaded
    adapter when the tasks run in this process; a worker loads ``model`` itself, once (``cached_adapter``)."""

    def __init__(self, adapter, executor, **settings) -> None:
        from pdr_core.pipeline.cluster import InProcess, model_of

        model = model_of(adapter)
        self.model = None if model is None else str(executor.where(model))
        self.threads = None if isinstance(executor, InProcess) else 1  # onnxruntime's, on a single-threaded worker
        self._adapter = adapter if isinstance(executor, InProcess) else None
        self.__dict__.update(settings)

    def adapter(self):
        from pdr_core.pipeline.cluster import cached_adapter

        return self._adapter if self._adapter is not None else cached_adapter(self.model, self.threads)

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_adapter": None}


def plan_batches(files: list[Path], raw: dict, batch: int) -> list[list[Path]]:
    """Short inputs in batches of up to ``batch``: sequence files sorted by duration (little padding in the
    lockstep run), raw recordings (length unknown until imported) after them in the order given. The batches depend
    on the inputs only, never on where they run."""
    from pdr_core.pipeline import stream

    dur = {f: (stream.recording_duration_s(f) if f not in raw else None) for f in files}
    order = sorted(range(len(files)), key=lambda i: (dur[files[i]] is None, dur[files[i]] or 0.0, i))
    ranked = [files[i] for i in order]
    return [ranked[k : k + batch] for k in range(0, len(ranked), batch)]


def _task_inputs(files: list[Path], raw: dict) -> Inputs:
    g = Inputs()
    g.extend(files)
    g.raw = {f: raw[f] for f in files if f in raw}
    return g


def run_task(job: Job, kind: str, files: list[Path], raw: dict) -> TaskReport:
    """pdr-run on one long recording (``kind`` "stream") or one batch of short ones ("batch"): read, check, run,
    write the outputs; the table's rows (without estimates) and the error lines come back."""
    from pdr_core.io.sinks import feed, run_outputs
    from pdr_core.pipeline.run import run_sequences

    lines: list[str] = []
    adapter, cfg, out_dir = job.adapter(), job.cfg, Path(job.out_dir)
    if kind == "stream":
        r, failed = _run_streamed(files[0], adapter, cfg, job.init_mode, out_dir, job.tum, job.plot, job.quiet, job.compress, job.report, echo=lines.append, exports=job.exports)
        return TaskReport([] if r is None else [r], lines, failed, 1)
    g = _task_inputs(files, raw)
    seqs, errs = read_inputs(g, "pdr-run", job.quiet, echo=lines.append)
    failures = len(errs)
    ok_seqs, bad = select_runnable(seqs, adapter, cfg, job.init_mode, "pdr-run", echo=lines.append)
    failures += bad
    del seqs
    try:
        results = run_sequences(ok_seqs, adapter, cfg, init_mode=job.init_mode, batch_size=job.batch) if ok_seqs else []
    except InputError as e:
        raise InputError(e.path, e.problem) from None
    rows = []
    for s, r in zip(ok_seqs, results):
        src = Path(s.attrs["_path"])
        r.input_path = src
        stem = g.stem(src)
        try:
            plan = floor_plan_for(s, src, None if job.floor_plans is None else Path(job.floor_plans)) if job.report else None
            said: list[str] = []
            feed(r, run_outputs(out_dir, stem, tum=job.tum, plot=job.plot, report=job.report, gt=s.gt, attrs=s.attrs, notes=[rep.describe() for rep in s.repairs], floor_plan=plan, compress=job.compress, exports=job.exports, notices=said))
        except OSError as e:
            lines.append(f"pdr-run: error: {out_dir / stem}.*: cannot write ({e.strerror or e})")
            failures += 1
            continue
        if not job.quiet:
            lines.extend(f"pdr-run: notice: {src}: {n}" for n in said)
        if r.status != "ok":
            lines.append(f"pdr-run: error: {src}: {r.status}")
            failures += 1
        r.t_s, r.est = r.t_s[[0, -1]], {}  # the table needs the duration only; the estimates are in the files
        rows.append(r)
    return TaskReport(rows, lines, failures, len(files))


def eval_task(job: Job, files: list[Path], raw: dict) -> TaskReport:
    """pdr-eval on one batch: read, check the reference and the model, run every method; the metrics rows per
    recording and the error lines come back."""
    from pdr_core.pipeline.evaluate import evaluate_sequences

    lines: list[str] = []
    adapter, cfg = job.adapter(), job.cfg
    seqs, errors = read_inputs(_task_inputs(files, raw), job.prog, job.quiet, echo=lines.append)
    failures = len(errors)
    with_ref = []
    for s in seqs:
        if s.gt is None or not np.any(s.gt.valid):
            lines.append(f"{job.prog}: error: {s.attrs['_path']}: no reference to evaluate against")
            failures += 1
        else:
            with_ref.append(s)
    del seqs
    usable, bad = select_runnable(with_ref, adapter, cfg, "gt", job.prog, echo=lines.append)
    failures += bad
    pages = job.pages
    rows = evaluate_sequences(usable, adapter, cfg, methods=job.methods, pdr_step_length=job.pdr_step_length, batch_size=job.batch, on_recording=pages) if usable else []
    m = len(job.methods)
    got = [(s.attrs["_path"], rows[k * m : (k + 1) * m]) for k, s in enumerate(usable)]
    return TaskReport(got, lines, failures, len(files), [] if pages is None else [pages.pages.get(str(p)) for p, _ in got])


def _run_tasks(ex, fn, tasks: list[tuple], files_of, bar, prog: str):
    """Run ``tasks`` on the executor ``ex``; echo each task's lines as it completes, advance ``bar`` by its
    recordings. Yields the TaskReports (a task lost with its workers: one error line per recording, counted)."""
    from pdr_core.pipeline.cluster import Lost

    for i, rep in ex.map(fn, tasks):
        if isinstance(rep, Lost):
            files = files_of(tasks[i])
            rep = TaskReport([], [f"{prog}: error: {f}: {rep.reason}; skipped" for f in files], len(files), len(files))
        for line in rep.lines:
            click.echo(line, err=True)
        if bar is not None:
            bar.update(rep.n)
        yield rep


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
    from pdr_core.io.sinks import output_paths
    from pdr_core.pipeline import stream
    from pdr_core.pipeline.cluster import open_executor

    if report:
        from pdr_core.io.report import require_plotly

        require_plotly()
    exports = tuple(fmt for fmt, on in (("geojson", geojson), ("gpx", gpx), ("csv", csv_out)) if on)
    if gpx:
        from pdr_core.io.exports import require_gpxpy

        require_gpxpy()
    adapter = pick_adapter(model, no_model, quiet, mode)
    cfg = load_config(config, acc_mode, adapter.mode)
    files = expand_inputs(inputs)
    if not quiet:
        for n in files.notices:
            click.echo(f"pdr-run: notice: {n}", err=True)
    check_output_dir(out_dir)
    failures = 0
    todo: list[Path] = []
    stems: dict[str, Path] = {}
    for f in files:
        stem = files.stem(f)
        outs = output_paths(out_dir, stem, tum=tum, plot=plot, report=report, exports=exports)
        problem = None
        if stem in stems:
            problem = f"{f}: has the same name as {stems[stem]}; their outputs would overwrite each other (skipped)"
        elif any(o.resolve() == f.resolve() for o in outs if o.exists()):
            problem = f"{outs[0]}: is the input itself; give another --out-dir"
        else:
            clash = next((o for o in outs if o.exists()), None)
            if clash is not None and not force:
                problem = f"{clash}: exists (use --force to overwrite)"
        if problem is not None:
            click.echo(f"pdr-run: error: {problem}", err=True)
            failures += 1
            continue
        stems[stem] = f
        todo.append(f)
    position = {f: i for i, f in enumerate(todo)}  # the table lists the recordings in the order given
    # long recordings: streamed from their file, memory bounded (pdr_core.pipeline.stream), one task each
    long = [f for f in todo if f not in files.raw and (d := stream.recording_duration_s(f)) is not None and d > stream.STREAM_MIN_S]
    short = [f for f in todo if f not in set(long)]
    rows = []
    with remove_if_left_empty(out_dir), open_executor(workers, scheduler) as ex:
        job = Job(adapter, ex, cfg=cfg, init_mode=init_mode, out_dir=str(ex.where(out_dir)), tum=tum, plot=plot, report=report, floor_plans=None if floor_plans is None else str(ex.where(floor_plans)), compress=compress, quiet=quiet, batch=batch, exports=exports)
        back = {ex.where(f): f for f in todo}  # a task's paths as the workers see them -> as given
        tasks = [(job, "stream", [ex.where(f)], {}) for f in long]
        tasks += [(job, "batch", [ex.where(f) for f in g], {ex.where(f): files.raw[f] for f in g if f in files.raw}) for g in plan_batches(short, files.raw, batch)]
        ex.expect_outputs(o for f in todo for o in output_paths(out_dir, files.stem(f), tum=tum, plot=plot, report=report, exports=exports))
        bar = progress_bar(range(len(todo)), "tracking") if len(todo) > 1 else None
        try:
            for rep in _run_tasks(ex, run_task, tasks, lambda t: [back[p] for p in t[2]], bar, "pdr-run"):
                failures += rep.failures
                rows.extend(rep.rows)
        finally:
            if bar is not None:
                bar.close()
    for r in rows:
        r.input_path = back.get(Path(r.input_path), Path(r.input_path))
    rows.sort(key=lambda r: position[Path(r.input_path)])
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


def _run_streamed(f: Path, adapter, cfg, init_mode: str, out_dir: Path, tum: bool, plot: bool, quiet: bool, compress: bool = False, report: bool = False, echo=_stderr, exports=()):
    """``pdr-run`` on one long recording by :func:`pdr_core.pipeline.stream.stream_run`, its pieces fed to every
    output as they are produced; its error and notice lines as for the others (to ``echo``). Returns the RunResult
    (None when it could not run) and the number of failures (0, 1)."""
    from pdr_core.io.sinks import run_outputs
    from pdr_core.pipeline.stream import SequenceReader, stream_run

    notices: list = []
    said: list[str] = []
    try:
        gt, rate_hz, n, attrs = None, None, None, None
        if plot or report or exports:
            with SequenceReader(f) as rd:
                gt, rate_hz, n, attrs = rd.reference(), rd.rate_hz, rd.n, rd.attrs
        sinks = run_outputs(out_dir, f.stem, tum=tum, plot=plot, report=report, gt=gt, attrs=attrs, notes=notices, rate_hz=rate_hz, duration_s=None if n is None else n / rate_hz, compress=compress, exports=exports, notices=said)
        r = stream_run(f, adapter, cfg, sinks, init_mode=init_mode, notices=notices, compress=compress)
    except InputError as e:
        model = getattr(adapter, "path", None)
        if model is not None and e.path == str(model):
            echo(f"pdr-run: error: {e} (input {f})")
        elif e.path is None or e.path == f.stem or not os.path.exists(e.path):
            echo(f"pdr-run: error: {f}: {e.problem}")
        else:
            echo(f"pdr-run: error: {e}")
        return None, 1
    except OSError as e:
        echo(f"pdr-run: error: {out_dir / f.stem}.*: cannot write ({e.strerror or e})")
        return None, 1
    if not quiet:
        for rep in notices:
            echo(f"pdr-run: notice: {f}: {rep.describe()}")
        for line in said:
            echo(f"pdr-run: notice: {f}: {line}")
    if r.status != "ok":
        echo(f"pdr-run: error: {f}: {r.status}")
        return r, 1
    return r, 0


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
    from pdr_core.io.sequence import atomic_output
    from pdr_core.pipeline.cluster import open_executor
    from pdr_core.pipeline.evaluate import METHODS

    pages = None
    if report_dir is not None:
        from pdr_core.pipeline.evaluate import EvalReport

        pages = EvalReport(report_dir, force)
    adapter = pick_adapter(model, no_model, quiet, mode)
    cfg = load_config(config, acc_mode, adapter.mode)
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
        done = evaluate_files(files, adapter, cfg, ex, batch=batch, pdr_step_length=pdr_step_length, quiet=quiet, methods=METHODS, pages=pages)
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
    from pdr_core.pipeline.evaluate import format_report

    return format_report(rows, fmt)


def evaluate_files(files: list[Path], adapter, cfg, executor, *, batch: int = 64, pdr_step_length: float | None = None, quiet: bool = False, methods=None, prog: str = "pdr-eval", pages=None) -> TaskReport:
    """pdr-eval's work on ``files`` (from :func:`expand_inputs`) by ``executor`` (this process or a cluster,
    :func:`pdr_core.pipeline.cluster.open_executor`): a TaskReport whose ``rows`` are the metrics rows of
    :func:`pdr_core.pipeline.evaluate.evaluate_sequences`, recordings in the order given, and ``failures`` the
    recordings reported and skipped (their lines already on stderr). ``pages``: an
    :class:`~pdr_core.pipeline.evaluate.EvalReport` already checked; the tasks write the pages, the report's
    ``pages`` are theirs in the rows' order."""
    from pdr_core.pipeline.evaluate import METHODS

    raw = getattr(files, "raw", {})
    position = {f: i for i, f in enumerate(files)}
    got, failures = [], 0
    ex = executor
    moved = None if pages is None else pages.moved(ex.where(pages.out_dir), ex.where)
    job = Job(adapter, ex, cfg=cfg, quiet=quiet, batch=batch, pdr_step_length=pdr_step_length, methods=tuple(methods or METHODS), prog=prog, pages=moved)
    if moved is not None:
        ex.expect_outputs(pages.page_paths())
    back = {ex.where(f): f for f in files}
    tasks = [(job, [ex.where(f) for f in g], {ex.where(f): raw[f] for f in g if f in raw}) for g in plan_batches(list(files), raw, batch)]
    bar = progress_bar(range(len(files)), "evaluating") if len(files) > 1 else None
    try:
        for rep in _run_tasks(ex, eval_task, tasks, lambda t: [back[p] for p in t[1]], bar, prog):
            failures += rep.failures
            got.extend((back.get(Path(p), Path(p)), r, pg) for (p, r), pg in zip(rep.rows, rep.pages or [None] * len(rep.rows)))
    finally:
        if bar is not None:
            bar.close()
    got.sort(key=lambda g: position[g[0]])
    return TaskReport([r for _, rs, _ in got for r in rs], [], failures, len(files), [pg for _, _, pg in got])
