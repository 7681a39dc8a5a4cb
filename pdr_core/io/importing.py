"""Library entry point of ``pdr-import``: raw recordings -> sequence files, one per recording."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from pdr_core.errors import InputError
from pdr_core.io.importers import FILE_SUFFIXES, FORMAT_MODULES, get_importer
from pdr_core.io.importers._sync import DEFAULT_RATE_HZ
from pdr_core.io.sequence import Sequence, check_creatable, write_sequence


@dataclass
class ImportRow:
    """One line of the import summary."""

    name: str
    path: Path | None
    duration_s: float = float("nan")
    rate_hz: float = float("nan")
    valid_fraction: float = float("nan")
    path_length_m: float = float("nan")
    acc_lin_source: str = ""
    error: str | None = None
    gt_kind: str = ""  # "" without a reference
    n_waypoints: int = 0  # valid samples of a sparse reference
    notices: list[str] = field(default_factory=list)  # what the importer said of it (:func:`recording_notices`)


@dataclass
class ImportSummary:
    rows: list[ImportRow] = field(default_factory=list)
    notices: list[str] = field(default_factory=list)

    @property
    def failed(self) -> list[ImportRow]:
        return [r for r in self.rows if r.error is not None]

    def table(self) -> str:
        """The summary as a Markdown table."""
        head = "| recording | duration (s) | rate (Hz) | reference | path length (m) | acc_lin from |"
        lines = [head, "|---|---:|---:|---:|---:|---|"]
        for r in self.rows:
            if r.error is not None:
                lines.append(f"| {r.name} | failed: {r.error} | | | | |")
                continue
            if r.gt_kind not in ("", "dense"):
                vf = f"{r.n_waypoints} {'waypoints' if r.gt_kind == 'waypoints' else r.gt_kind + ' fixes'}"
            else:
                vf = "none" if np.isnan(r.valid_fraction) else f"{100 * r.valid_fraction:.1f}% valid"
            pl = "" if np.isnan(r.path_length_m) else f"{r.path_length_m:.1f}"
            lines.append(f"| {r.name} | {r.duration_s:.1f} | {r.rate_hz:.0f} | {vf} | {pl} | {r.acc_lin_source} |")
        return "\n".join(lines)


def reference_path_length_m(seq: Sequence) -> float:
    """Horizontal length of the reference path, m: a dense reference's valid samples sampled once a second; a
    sparse one's straight segments between successive valid waypoints (a lower bound of the walk)."""
    if seq.gt is None or not np.any(seq.gt.valid):
        return float("nan")
    g = seq.gt
    if not g.is_dense:
        w = g.p_m[g.valid, :2]
        return float(np.sum(np.linalg.norm(np.diff(w, axis=0), axis=1)))
    t = np.arange(g.t_s[0], g.t_s[-1], 1.0)
    v = g.valid
    p = np.stack([np.interp(t, g.t_s[v], g.p_m[v, j]) for j in range(2)], axis=1)
    return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))


NO_SYNC_REPAIR = "no duplicate stamps or gaps"  # the importers' sync_report when synchronising repaired nothing


def recording_notices(seq: Sequence) -> list[str]:
    """What the importer has to say about a recording it read, one line each (what ``pdr-import`` prints as
    notices, and ``pdr-run`` on a raw recording): its own notices (``import_notices``: the spans where the phone's
    orientation was judged off in tilt, a folder name read loosely, ...), the repairs of synchronisation
    (``sync_report``: duplicate stamps removed, gaps) and, for a recording without the phone's orientation, that a
    run from the phone alone starts level with yaw 0. Each line begins with the recording's name."""
    name = seq.name or str(seq.attrs.get("name", "recording"))
    out = [str(n) if str(n).startswith(f"{name}:") else f"{name}: {n}" for n in seq.attrs.get("import_notices", []) or []]
    sync = str(seq.attrs.get("sync_report", "") or "")
    if sync and sync != NO_SYNC_REPAIR:
        out.append(f"{name}: synchronised: {sync}")
    if seq.q_device_wxyz is None:
        out.append(f"{name}: no phone orientation in the recording: a run from the phone alone (--init device, or no reference) starts level with yaw 0, its heading relative to the start")
    return out


def summarise(seq: Sequence, path: Path | None) -> ImportRow:
    return ImportRow(
        name=seq.name,
        path=path,
        duration_s=seq.duration_s,
        rate_hz=seq.rate_hz,
        valid_fraction=seq.gt.valid_fraction if seq.gt is not None else float("nan"),
        path_length_m=reference_path_length_m(seq),
        acc_lin_source=str(seq.attrs.get("acc_lin_source", "")),
        gt_kind="" if seq.gt is None else seq.gt.kind,
        n_waypoints=0 if seq.gt is None or seq.gt.is_dense else int(np.sum(seq.gt.valid)),
    )


AUTO = "auto"


def _find_any(src: Path, fmt: str) -> tuple[list[tuple[str, Path, str]], list[str]]:
    """Recordings of ``fmt`` (or of every known format for ``auto``) under ``src``: ``[(format, recording,
    name)]`` and notices. ``auto`` tries each format on ``src`` and on each folder directly inside it."""

    fmts = list(FORMAT_MODULES) if fmt == AUTO else [fmt]
    found: list[tuple[str, Path, str]] = []
    notices: list[str] = []
    seen: set[Path] = set()
    candidates = [src] + (sorted(p for p in src.iterdir() if p.is_dir()) if fmt == AUTO and src.is_dir() else [])
    for cand in candidates:
        for f in fmts:
            imp = get_importer(f)
            try:
                recs, notes = imp.find(cand)
            except InputError:
                if fmt != AUTO:
                    raise
                continue
            root = cand if cand.is_dir() else cand.parent
            for r in recs:
                key = r.resolve()
                if key not in seen:
                    seen.add(key)
                    found.append((f, r, imp.name_for(r, root)))
            notices.extend(n for n in notes if n not in notices)
    return found, notices


def find_recordings(src: "str | os.PathLike[str]") -> tuple[list[tuple[str, Path, str]], list[str]]:
    """The raw recordings that some importer recognises in ``src`` (as ``pdr-import auto``): ``[(format,
    recording, name)]`` and notices; empty when none does."""
    src = Path(src)
    if not src.exists():
        raise InputError(src, "no such file or folder")
    return _find_any(src, AUTO)


def why_not_a_recording(path: "str | os.PathLike[str]") -> InputError | None:
    """Why the file ``path``, which no importer recognises, is no recording: the messages of the importers whose
    recordings can be a file of its suffix (:data:`pdr_core.io.importers.FILE_SUFFIXES`; for a ``.zip``: "not a
    Sensor Logger export (...)"), joined into one line; None when no importer reads files of that suffix."""

    path = Path(path)
    problems: list[str] = []
    for fmt, suffixes in FILE_SUFFIXES.items():
        if path.suffix.lower() not in suffixes:
            continue
        try:
            recs, _ = get_importer(fmt).find(path)
        except InputError as e:
            problems.append(e.problem if e.path in (None, str(path)) else str(e))
            continue
        if recs:  # recognised after all
            return None
    return InputError(path, "; ".join(problems)) if problems else None


def load_recording(fmt: str, rec: "str | os.PathLike[str]", name: str | None = None, rate_hz: float = DEFAULT_RATE_HZ) -> Sequence:
    """One raw recording imported in memory by the importer of ``fmt`` (its defaults), named ``name``."""
    seq = get_importer(fmt).load(Path(rec), rate_hz=rate_hz)
    if name:
        seq.name = name
    return seq


def plan_import(fmt: str, src: "str | os.PathLike[str]", out: "str | os.PathLike[str]") -> tuple[list[tuple[str, Path, str, Path]], list[str]]:
    """Find the recordings under ``src`` and where each goes: ``[(format, recording, name, output path)]`` and
    notices.

    ``fmt`` is a format name or ``auto`` (every dataset found under ``src``). ``out`` ending in ``.h5`` names one
    output file (``src`` must hold exactly one recording); otherwise it is a folder that receives ``NAME.h5`` per
    recording.
    """
    if fmt != AUTO:
        get_importer(fmt)  # an unknown format is an InputError
    src = Path(src)
    out = Path(out)
    if not src.exists():
        raise InputError(src, "no such file or folder")
    found, notices = _find_any(src, fmt)
    if not found:
        raise InputError(src, "no recording of a known format found" if fmt == AUTO else f"no {fmt} recording found")
    if out.suffix.lower() in (".h5", ".hdf5"):
        if len(found) != 1:
            raise InputError(out, f"is a file name but {src} holds {len(found)} recordings: give a folder")
        if out.is_dir():
            raise InputError(out, "is a folder; a .h5 output names a file")
        check_creatable(out)
        f, r, n = found[0]
        if out.exists() and out.resolve() in _input_files(r):
            raise InputError(out, "is an input file of the recording; give another output name")
        return [(f, r, n, out)], notices
    if out.exists() and not out.is_dir():
        raise InputError(out, "exists and is not a folder")
    check_creatable(out)
    names = [n for _, _, n in found]
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise InputError(src, f"two recordings would get the same name: {sorted(dup)[0]}")
    return [(f, r, n, out / f"{n}.h5") for f, r, n in found], notices


def _input_files(rec: Path) -> set[Path]:
    """The files a recording is read from (the recording file, or every file in its folder), resolved."""
    rec = Path(rec)
    if rec.is_dir():
        return {p.resolve() for p in rec.rglob("*") if p.is_file()}
    return {rec.resolve()}


def import_one(fmt: str, rec: "str | os.PathLike[str]", name: str, dest: "str | os.PathLike[str]", rate_hz: float = DEFAULT_RATE_HZ) -> ImportRow:
    """Import one recording and write ``dest`` atomically (overwriting it): its summary row, or a row with the error
    (a bad recording, an output that cannot be written). The task of ``pdr-import``, on a cluster's worker too."""
    dest = Path(dest)
    try:
        seq = get_importer(fmt).load(Path(rec), rate_hz=rate_hz)
        seq.name = name
        write_sequence(seq, dest)
    except InputError as e:
        return ImportRow(name, None, error=str(e))
    except OSError as e:
        return ImportRow(name, None, error=f"{dest}: cannot write ({e.strerror or e})")
    row = summarise(seq, dest)
    row.notices = recording_notices(seq)
    return row


class _Counted:
    """An iterator with a length (for a progress bar over results that arrive in any order)."""

    def __init__(self, it, n: int) -> None:
        self.it, self.n = it, n

    def __len__(self) -> int:
        return self.n

    def __iter__(self):
        return iter(self.it)


def import_recordings(
    fmt: str,
    src: "str | os.PathLike[str]",
    out: "str | os.PathLike[str]",
    rate_hz: float = DEFAULT_RATE_HZ,
    force: bool = False,
    progress: Callable[[Iterable], Iterable] | None = None,
    executor=None,
) -> ImportSummary:
    """Import every recording of format ``fmt`` under ``src`` into ``out``.

    A recording that fails (bad file, existing output without ``force``) is reported in its summary row and
    skipped; the others are imported. Outputs are written atomically; inputs are never modified. ``executor``
    (:mod:`pdr_core.pipeline.cluster`; default this process) runs :func:`import_one` per recording; ``progress`` wraps
    the iteration over the recordings as they complete. The rows are in the order of the plan whatever the executor.
    """
    if not (np.isfinite(rate_hz) and rate_hz > 0):
        raise InputError(None, f"--rate must be a positive number of Hz, not {rate_hz}")
    plan, notices = plan_import(fmt, src, out)
    summary = ImportSummary(notices=list(notices))
    rows: list[ImportRow | None] = [None] * len(plan)
    tasks, where = [], []
    for k, (f, rec, name, dest) in enumerate(plan):
        if dest.exists() and not force:  # decided here, before any task: a task run again after its worker died overwrites
            rows[k] = ImportRow(name, dest, error=f"{dest} exists (use --force to overwrite)")
            continue
        put = getattr(executor, "where", Path)
        tasks.append((f, put(rec), name, put(dest), rate_hz))
        where.append(k)
    if executor is None:
        done = ((i, import_one(*t)) for i, t in enumerate(progress(tasks) if progress is not None else tasks))
    else:
        executor.expect_outputs(plan[k][3] for k in where)
        done = executor.map(import_one, tasks)
        done = progress(_Counted(done, len(tasks))) if progress is not None else done
    for i, row in done:
        if not isinstance(row, ImportRow):  # a task lost with its workers (pdr_core.pipeline.cluster.Lost)
            row = ImportRow(tasks[i][2], None, error=f"{plan[where[i]][1]}: {getattr(row, 'reason', row)}")
        rows[where[i]] = row
    summary.rows = [r for r in rows if r is not None]
    for r in summary.rows:  # the repairs, each said once
        summary.notices.extend(n for n in r.notices if n not in summary.notices)
    return summary
