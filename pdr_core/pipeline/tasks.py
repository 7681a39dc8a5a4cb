"""The owner of a command's run: plans the inputs into tasks (a long recording streamed from its file, short ones in
batches), checks each recording's preconditions once, runs the tasks in this process or on a cluster's workers
(:mod:`pdr_core.pipeline.cluster`) and feeds the estimates into the sinks.

``run_files`` is pdr-run's work, ``evaluate_files`` pdr-eval's (and pdr-train's validation); a task is
``run_task`` / ``eval_task`` on a :class:`Job`. Their error and notice lines go to an ``echo`` callable as each task
completes (stderr by default); the commands print the tables.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from pdr_core.config import FilterConfig
from pdr_core.errors import InputError
from pdr_core.io.sequence import SequenceReader, check_preconditions, recording_size
from pdr_core.io.sinks import feed, output_paths, run_outputs
from pdr_core.model.modes import mode_of
from pdr_core.pipeline import stream
from pdr_core.pipeline.cluster import InProcess, Lost, cached_adapter, model_of
from pdr_core.pipeline.evaluate import METHODS, evaluate_sequences
from pdr_core.pipeline.init import initial_state
from pdr_core.pipeline.inputs import Inputs, echo_stderr, floor_plan_for, read_inputs
from pdr_core.pipeline.run import length_batches, run_sequences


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


@dataclass
class Job:
    """The settings every task of a command shares (small: it travels with each task). ``model``: the adapter's
    file as the workers see it; a worker loads it itself, once (``cached_adapter``); in this process the loaded
    adapter is used (``local_adapter``). Make one with :meth:`Job.of`."""

    model: str | None
    threads: int | None  # onnxruntime's threads of the adapter a worker loads (cached_adapter): 1
    cfg: FilterConfig
    quiet: bool = False
    batch: int = 64
    # pdr-run
    init_mode: str = "auto"
    out_dir: str = "out"
    tum: bool = False
    plot: bool = False
    report: bool = False
    floor_plans: str | None = None
    compress: bool = False
    exports: tuple[str, ...] = ()
    # pdr-eval
    pdr_step_length: float | None = None
    methods: tuple[str, ...] = METHODS
    prog: str = "pdr-eval"
    pages: object = None  # an EvalReport as the workers see it, or None
    local_adapter: object = field(default=None, repr=False, compare=False)
    local_progress: object = field(default=None, repr=False, compare=False)  # a Progress, in this process only

    @classmethod
    def of(cls, adapter, executor, progress=None, **settings) -> "Job":
        """The job of ``adapter`` run by ``executor``, with the given fields; ``progress`` (a :data:`Progress`) draws
        a streamed recording's bar where the tasks run in this process."""
        model = model_of(adapter)
        here = isinstance(executor, InProcess)
        return cls(model=None if model is None else str(executor.where(model)), threads=1, local_adapter=adapter if here else None, local_progress=progress if here else None, **settings)

    def adapter(self):
        return self.local_adapter if self.local_adapter is not None else cached_adapter(self.model, self.threads)

    def __getstate__(self) -> dict:
        return {**self.__dict__, "local_adapter": None, "local_progress": None}


# raw recordings per task (their length is unknown until imported): eight two-minute recordings at 200 Hz fill
# the sample bound of a batch (pdr_core.pipeline.run.BATCH_MAX_SAMPLES), and 60 raw walks make 8 tasks for the workers
RAW_TASK_FILES = 8


def plan_batches(files: list[Path], raw: dict, batch: int, sizes: dict | None = None) -> list[list[Path]]:
    """Short inputs in tasks: sequence files in the batches :func:`~pdr_core.pipeline.run.length_batches` forms of
    their sample counts (at most ``batch`` recordings and ``BATCH_MAX_SAMPLES`` padded samples each: memory bounded
    whatever the number of files, and several tasks for the workers where the files are many or long), raw
    recordings (length unknown until imported; their task batches them again by length) after them in groups of up
    to :data:`RAW_TASK_FILES` (and ``batch``) in the order given. The tasks depend on the inputs only, never on where
    they run. ``sizes``: :func:`~pdr_core.io.sequence.recording_size` of the sequence files, where already read."""
    sizes = sizes if sizes is not None else {}
    n = {f: sizes[f] if f in sizes else recording_size(f) for f in files if f not in raw}
    n = {f: v[0] for f, v in n.items() if v is not None}
    known = [f for f in files if f in n]
    rest = [f for f in files if f not in set(known)]
    groups = [[known[i] for i in g] for g in length_batches([n[f] for f in known], batch)]
    k = max(1, min(batch, RAW_TASK_FILES))
    return groups + [rest[i : i + k] for i in range(0, len(rest), k)]


def _task_inputs(files: list[Path], raw: dict) -> Inputs:
    g = Inputs(files)
    g.raw = {f: raw[f] for f in files if f in raw}
    return g


def _problem(e: InputError, seq) -> str:
    """The problem of an error raised about ``seq`` by name, without the name repeated in front."""
    msg = e.problem
    for pre in (f"{seq.name}: ", f"{seq.attrs.get('_path', '')}: "):
        if pre.strip(": ") and msg.startswith(pre):
            msg = msg[len(pre) :]
    return msg


def check_runnable(seq, adapter, cfg, init_mode: str) -> None:
    """Everything ``run_sequences`` needs of one recording, checked on its own: the rate, what the measurement
    mode needs of it, the initial state, and the adapter on the first samples
    (:meth:`pdr_core.model.modes.MeasurementMode.check_adapter`). Raises :class:`InputError`: about the model (its
    path) when the adapter refuses the recording, about the recording (no path) otherwise."""
    mode = mode_of(adapter)
    check_preconditions(seq, cfg.rate_hz, mode, cfg.acc_mode)
    initial_state(seq, init_mode)
    try:
        mode.check_adapter(seq, cfg)
    except InputError:
        raise
    except Exception as e:  # noqa: BLE001 - onnxruntime's own error types: the model cannot run this input
        if not type(e).__module__.startswith("onnxruntime"):
            raise
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise InputError(getattr(adapter, "path", None), f"model fails on this recording's input ({first[:200]})") from None


def select_runnable(seqs: list, adapter, cfg, init_mode: str, prog: str, echo=echo_stderr) -> tuple[list, int]:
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


def run_streamed(f: Path, adapter, cfg, init_mode: str, out_dir: Path, tum: bool, plot: bool, quiet: bool, compress: bool = False, report: bool = False, echo=echo_stderr, exports=(), progress=None):
    """``pdr-run`` on one long recording by :func:`pdr_core.pipeline.stream.stream_run`, its pieces fed to every
    output as they are produced; its error and notice lines as for the others (to ``echo``); ``progress`` (a
    :data:`Progress`, or None) draws a bar over its rows. Returns the RunResult (None when it could not run) and the
    number of failures (0, 1)."""
    notices: list = []
    said: list[str] = []
    bar = None

    def on_piece(done: int, total: int) -> None:
        nonlocal bar
        if bar is None:
            bar = progress(total, f"streaming {f.name} (rows)")
        bar.update(done - bar.n)

    try:
        gt, rate_hz, n, attrs = None, None, None, None
        if plot or report or exports:
            with SequenceReader(f) as rd:
                gt, rate_hz, n, attrs = rd.reference(), rd.rate_hz, rd.n, rd.attrs
        sinks = run_outputs(out_dir, f.stem, tum=tum, plot=plot, report=report, gt=gt, attrs=attrs, notes=notices, rate_hz=rate_hz, duration_s=None if n is None else n / rate_hz, compress=compress, exports=exports, notices=said)
        try:
            r = stream.stream_run(f, adapter, cfg, sinks, init_mode=init_mode, notices=notices, compress=compress, on_piece=None if progress is None or quiet else on_piece)
        finally:
            if bar is not None:
                bar.close()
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


def run_task(job: Job, kind: str, files: list[Path], raw: dict) -> TaskReport:
    """pdr-run on one long recording (``kind`` "stream") or one batch of short ones ("batch"): read, check, run,
    write the outputs; the table's rows (without estimates) and the error lines come back."""
    lines: list[str] = []
    adapter, cfg, out_dir = job.adapter(), job.cfg, Path(job.out_dir)
    if kind == "stream":
        r, failed = run_streamed(files[0], adapter, cfg, job.init_mode, out_dir, job.tum, job.plot, job.quiet, job.compress, job.report, echo=lines.append, exports=job.exports, progress=job.local_progress)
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


def run_tasks(ex, fn, tasks: list[tuple], files_of, bar, prog: str, echo=echo_stderr):
    """Run ``tasks`` on the executor ``ex``; echo each task's lines as it completes, advance ``bar`` (an object with
    ``update(n)``, or None) by its recordings. Yields the TaskReports (a task lost with its workers: one error line
    per recording, counted)."""
    for i, rep in ex.map(fn, tasks):
        if isinstance(rep, Lost):
            files = files_of(tasks[i])
            rep = TaskReport([], [f"{prog}: error: {f}: {rep.reason}; skipped" for f in files], len(files), len(files))
        for line in rep.lines:
            echo(line)
        if bar is not None:
            bar.update(rep.n)
        yield rep


Progress = Callable[[int, str], object]  # (total, description) -> a bar with update(n) and close()


def _bar(progress: Progress | None, n: int, desc: str):
    return progress(n, desc) if progress is not None and n > 1 else None


def run_files(files: Inputs, adapter, cfg: FilterConfig, executor, *, out_dir: Path, force: bool = False, init_mode: str = "auto", tum: bool = False, plot: bool = False, report: bool = False, exports: tuple[str, ...] = (), floor_plans: Path | None = None, compress: bool = False, quiet: bool = False, batch: int = 64, progress: Progress | None = None, echo=echo_stderr) -> tuple[list, int]:
    """pdr-run's work on ``files`` (from :func:`pdr_core.pipeline.inputs.expand_inputs`) by ``executor``: inputs
    whose outputs would clash are refused; long recordings are streamed (one task each), short ones run in batches;
    every output is written by the tasks. Returns the table's RunResults (without estimates, in the order given,
    ``input_path`` as given) and the number of failures (their lines already echoed)."""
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
            echo(f"pdr-run: error: {problem}")
            failures += 1
            continue
        stems[stem] = f
        todo.append(f)
    position = {f: i for i, f in enumerate(todo)}  # the table lists the recordings in the order given
    # long recordings: streamed from their file, memory bounded (pdr_core.pipeline.stream), one task each
    sizes = {f: recording_size(f) for f in todo if f not in files.raw}
    long = [f for f, v in sizes.items() if v is not None and (v[0] - 1) / v[1] > stream.STREAM_MIN_S]
    short = [f for f in todo if f not in set(long)]
    rows = []
    ex = executor
    job = Job.of(adapter, ex, cfg=cfg, init_mode=init_mode, out_dir=str(ex.where(out_dir)), tum=tum, plot=plot, report=report, floor_plans=None if floor_plans is None else str(ex.where(floor_plans)), compress=compress, quiet=quiet, batch=batch, exports=exports, progress=progress)
    back = {ex.where(f): f for f in todo}  # a task's paths as the workers see them -> as given
    tasks = [(job, "stream", [ex.where(f)], {}) for f in long]
    tasks += [(job, "batch", [ex.where(f) for f in g], {ex.where(f): files.raw[f] for f in g if f in files.raw}) for g in plan_batches(short, files.raw, batch, sizes)]
    ex.expect_outputs(o for f in todo for o in output_paths(out_dir, files.stem(f), tum=tum, plot=plot, report=report, exports=exports))
    bar = _bar(progress, len(todo), "tracking")
    try:
        for rep in run_tasks(ex, run_task, tasks, lambda t: [back[p] for p in t[2]], bar, "pdr-run", echo):
            failures += rep.failures
            rows.extend(rep.rows)
    finally:
        if bar is not None:
            bar.close()
    for r in rows:
        r.input_path = back.get(Path(r.input_path), Path(r.input_path))
    rows.sort(key=lambda r: position[Path(r.input_path)])
    return rows, failures


def evaluate_files(files: list[Path], adapter, cfg, executor, *, batch: int = 64, pdr_step_length: float | None = None, quiet: bool = False, methods=None, prog: str = "pdr-eval", pages=None, progress: Progress | None = None, echo=echo_stderr) -> TaskReport:
    """pdr-eval's work on ``files`` (from :func:`pdr_core.pipeline.inputs.expand_inputs`) by ``executor`` (this
    process or a cluster, :func:`pdr_core.pipeline.cluster.open_executor`): a TaskReport whose ``rows`` are the
    metrics rows of :func:`pdr_core.pipeline.evaluate.evaluate_sequences`, recordings in the order given, and
    ``failures`` the recordings reported and skipped (their lines already echoed). ``pages``: an
    :class:`~pdr_core.pipeline.evaluate.EvalReport` already checked; the tasks write the pages, the report's
    ``pages`` are theirs in the rows' order."""
    raw = getattr(files, "raw", {})
    position = {f: i for i, f in enumerate(files)}
    got, failures = [], 0
    ex = executor
    moved = None if pages is None else pages.moved(ex.where(pages.out_dir), ex.where)
    job = Job.of(adapter, ex, cfg=cfg, quiet=quiet, batch=batch, pdr_step_length=pdr_step_length, methods=tuple(methods or METHODS), prog=prog, pages=moved)
    if moved is not None:
        ex.expect_outputs(pages.page_paths())
    back = {ex.where(f): f for f in files}
    tasks = [(job, [ex.where(f) for f in g], {ex.where(f): raw[f] for f in g if f in raw}) for g in plan_batches(list(files), raw, batch)]
    bar = _bar(progress, len(files), "evaluating")
    try:
        for rep in run_tasks(ex, eval_task, tasks, lambda t: [back[p] for p in t[1]], bar, prog, echo):
            failures += rep.failures
            got.extend((back.get(Path(p), Path(p)), r, pg) for (p, r), pg in zip(rep.rows, rep.pages or [None] * len(rep.rows)))
    finally:
        if bar is not None:
            bar.close()
    got.sort(key=lambda g: position[g[0]])
    return TaskReport([r for _, rs, _ in got for r in rs], [], failures, len(files), [pg for _, _, pg in got])
