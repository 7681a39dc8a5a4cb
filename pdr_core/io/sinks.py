"""The outputs of a run as sinks fed by one estimate stream (``docs/outputs.md``).

A run produces its estimates once, as a whole recording (:func:`pdr_core.pipeline.run.run_sequences`) or piece
by piece (:func:`pdr_core.pipeline.stream.stream_run`), and hands each piece to every requested output: the result
HDF5 file, the TUM trajectories, the PNG plot, the metrics, the tracks for other tools (GeoJSON, GPX, CSV:
:mod:`pdr_core.io.exports`). Nothing is written and read back to make another output.

A sink has three calls: ``open(res)`` with the run's header (a :class:`~pdr_core.pipeline.run.RunResult` whose
name, configuration, model and initial state are known), ``append(t_s, est)`` per piece (times (L,) and the fields
of :data:`~pdr_core.io.results.EST_FIELDS`, (L, width) each), and ``close(res)`` with the final result (metrics,
health). ``abort()`` ends a sink that will not be completed: files are written under a temporary name and renamed
only by ``close``, so an aborted or failed run leaves no partial output.
"""

from __future__ import annotations

import contextlib
import io
import os
from pathlib import Path
from typing import Protocol

import numpy as np

from pdr_core.filter.inputs import ESTIMATES
from pdr_core.io.results import ResultAppender
from pdr_core.io.sequence import atomic_output
from pdr_core.io import exports
from pdr_core.io.display import CentredMean, speed_h, window_samples
from pdr_core.io.exports import csv_header, csv_rows, csv_table, map_track_every
from pdr_core.io.plot import write_plot
from pdr_core.io.report import ReportSink

# widths of the estimate fields (columns), in the schema's order (pdr_core.filter.inputs.ESTIMATES)
EST_WIDTHS = {f.name: f.width for f in ESTIMATES}


class Sink(Protocol):
    def open(self, res) -> None: ...

    def append(self, t_s: np.ndarray, est: dict[str, np.ndarray]) -> None: ...

    def close(self, res) -> None: ...

    def abort(self) -> None: ...


class _AtomicFile:
    """A file under a temporary name beside ``path``, renamed onto it by :meth:`commit`, removed by :meth:`discard`."""

    def __init__(self, path: "str | os.PathLike[str]") -> None:
        self.path = Path(path)
        self._cm = None
        self.tmp: Path | None = None

    def begin(self) -> Path:
        self._cm = atomic_output(self.path)
        self.tmp = self._cm.__enter__()
        return self.tmp

    def commit(self) -> None:
        cm, self._cm = self._cm, None
        if cm is not None:
            cm.__exit__(None, None, None)

    def discard(self) -> None:
        cm, self._cm = self._cm, None
        if cm is not None:
            with contextlib.suppress(Exception):
                cm.__exit__(RuntimeError, RuntimeError("aborted"), None)


class ResultSink:
    """The result HDF5 file (``docs/outputs.md``), written piece by piece (``compress``: HDF5 gzip of the estimates)."""

    def __init__(self, path: "str | os.PathLike[str]", compress: bool = False) -> None:
        self.file = _AtomicFile(path)
        self.compress = compress
        self.fh = None
        self.app: ResultAppender | None = None

    @property
    def path(self) -> Path:
        return self.file.path

    @property
    def n(self) -> int:
        """Rows written so far."""
        return 0 if self.app is None else self.app.n

    def open(self, res) -> None:
        import h5py

        self.fh = h5py.File(self.file.begin(), "w", rdcc_nbytes=ResultAppender.CHUNK_CACHE_BYTES)
        self.app = ResultAppender(self.fh, res, EST_WIDTHS, self.compress)

    def append(self, t_s, est) -> None:
        self.app.append(t_s, est)

    def close(self, res) -> None:
        self.app.finish(res)
        self.fh.close()
        self.fh = None
        self.file.commit()

    def abort(self) -> None:
        if self.fh is not None:
            with contextlib.suppress(Exception):
                self.fh.close()
            self.fh = None
        self.file.discard()


class _TextSink:
    """A text file written piece by piece and committed at ``close`` (``header``, then ``rows`` of each piece)."""

    def __init__(self, path: "str | os.PathLike[str]") -> None:
        self.file = _AtomicFile(path)
        self.fh = None

    def header(self) -> str:
        return ""

    def rows(self, t_s, est) -> str:
        raise NotImplementedError

    def open(self, res) -> None:
        self.fh = open(self.file.begin(), "w")
        self.fh.write(self.header())

    def append(self, t_s, est) -> None:
        self.fh.write(self.rows(t_s, est))

    def close(self, res) -> None:
        self.fh.close()
        self.fh = None
        self.file.commit()

    def abort(self) -> None:
        if self.fh is not None:
            self.fh.close()
            self.fh = None
        self.file.discard()


class TumSink(_TextSink):
    """A TUM trajectory file, ``t x y z qx qy qz qw`` per line (evo reads it), of the position field ``position``
    (``p_w``: IEKF, ``p_inter_w``: Inter) with the orientation ``q_wi``."""

    def __init__(self, path: "str | os.PathLike[str]", position: str = "p_w") -> None:
        super().__init__(path)
        self.position = position

    def rows(self, t_s, est) -> str:
        q = np.asarray(est["q_wi"])
        buf = io.StringIO()
        np.savetxt(buf, np.column_stack([t_s, est[self.position], q[:, 1], q[:, 2], q[:, 3], q[:, 0]]), fmt="%.9f")
        return buf.getvalue()


class CsvSink(_TextSink):
    """The CSV track (:mod:`pdr_core.io.exports`): one row per sample, written piece by piece."""

    def header(self) -> str:

        return csv_header()

    def rows(self, t_s, est) -> str:

        return csv_rows(csv_table(t_s, est))


class MapTrackSink:
    """The map track of a run (GeoJSON or GPX, :mod:`pdr_core.io.exports`): every k-th sample of the stream and the
    last one (:func:`~pdr_core.io.exports.map_track_every` of the run's rate), written at ``close`` in the frame of
    :func:`~pdr_core.io.exports.track_frame` (``attrs``: the recording's attributes). ``kind``: ``geojson`` or
    ``gpx``; a GPX of a run without a geographic frame is not written, and ``notices`` gets a line saying why."""

    def __init__(self, path: "str | os.PathLike[str]", kind: str, attrs=None, notices: list | None = None) -> None:
        if kind not in ("geojson", "gpx"):
            raise ValueError(f"unknown map track format {kind!r}")
        self.path = Path(path)
        self.kind = kind
        self.attrs = dict(attrs or {})
        self.notices = notices if notices is not None else []
        self._reset()

    def _reset(self) -> None:
        self._t: list[np.ndarray] = []
        self._p: list[np.ndarray] = []
        self._seen = 0
        self._first_t = self._last_t = None
        self._last_p = None

    def open(self, res) -> None:

        self._reset()
        self.every = map_track_every(float(getattr(res.config, "rate_hz", 0.0) or 0.0))

    def append(self, t_s, est) -> None:
        L = len(t_s)
        if L == 0:
            return
        sl = slice((-self._seen) % self.every, None, self.every)  # samples 0, every, 2 every, ... of the whole run
        self._t.append(np.array(t_s[sl], dtype=float))
        self._p.append(np.array(est["p_w"][sl], dtype=float))
        if self._first_t is None:
            self._first_t = float(t_s[0])
        self._last_t, self._last_p = float(t_s[-1]), np.array(est["p_w"][-1], dtype=float)
        self._seen += L

    def track(self) -> tuple[np.ndarray, np.ndarray]:
        """Times (M,) and positions (M, 3) kept: :func:`~pdr_core.io.exports.map_track_indices` of the run."""
        t = np.concatenate(self._t) if self._t else np.empty(0)
        p = np.concatenate(self._p) if self._p else np.empty((0, 3))
        if self._seen and (self._seen - 1) % self.every:
            t, p = np.append(t, self._last_t), np.vstack([p, self._last_p])
        return t, p

    def close(self, res) -> None:

        frame = exports.track_frame(self.attrs, res.init.method)
        t, p = self.track()
        unix = exports.unix_time_offset_s(self.attrs)
        if self.kind == "geojson":
            duration = 0.0 if self._first_t is None else self._last_t - self._first_t
            exports.write_geojson(self.path, exports.geojson_track(res.name, t, p, frame, duration_s=duration, every=self.every, unix_time_offset_s=unix))
        elif not frame.geographic:
            self.notices.append(f"{self.path.name} not written (GPX needs a geographic origin): {frame.note}")
        else:
            if unix is None:
                self.notices.append(f"{self.path.name}: its points have no times (the recording has no absolute clock)")
            exports.write_gpx(self.path, res.name, t, p, frame, unix)
        self._reset()

    def abort(self) -> None:
        self._reset()


class TrajectorySink:
    """Keeps the named fields of the stream in memory (one copy, the pieces concatenated at the end): what the plot,
    the report and the metrics need of the whole trajectory. ``every`` keeps every ``every``-th sample only (for
    display; the metrics keep all). ``rows``: the stream's length in samples where known; the fields are then
    written into arrays of that length as the pieces come (no pieces kept, no concatenation at the end: an hour at
    200 Hz of p_w and p_inter_w holds 40 MB once, not twice while it is joined); more rows than that are kept as
    pieces after them."""

    def __init__(self, fields=("p_w", "p_inter_w", "v_w", "q_wi", "v_body", "P_diag"), every: int = 1, rows: int | None = None) -> None:
        self.fields = tuple(fields)
        self.every = max(1, int(every))
        self.rows = None if rows is None else max(0, int(rows))
        self._t: list[np.ndarray] = []
        self._est: dict[str, list[np.ndarray]] = {k: [] for k in self.fields}
        self._seen = 0
        self._buf: dict[str, np.ndarray] | None = None  # with rows: the arrays written in place, "t_s" among them
        self._n = 0  # their rows written
        self.t_s: np.ndarray | None = None
        self.est: dict[str, np.ndarray] = {}

    def open(self, res) -> None:
        pass

    def append(self, t_s, est) -> None:
        first = (-self._seen) % self.every  # keep samples 0, every, 2 every, ... of the whole run
        sl = slice(first, None, self.every)
        self._seen += len(t_s)
        parts = {"t_s": np.asarray(t_s)[sl], **{k: np.asarray(est[k])[sl] for k in self.fields}}
        if self.rows is not None and self._buf is None:
            size = -(-self.rows // self.every)
            self._buf = {k: np.empty((size,) + v.shape[1:], dtype=v.dtype) for k, v in parts.items()}
        m = len(parts["t_s"])
        if self._buf is not None and not self._t and self._n + m <= len(self._buf["t_s"]):
            for k, v in parts.items():
                self._buf[k][self._n : self._n + m] = v
            self._n += m
            return
        self._t.append(np.array(parts["t_s"]))
        for k in self.fields:
            self._est[k].append(np.array(parts[k]))

    def close(self, res) -> None:
        buf, n = self._buf or {}, self._n
        self._buf, self._n = None, 0
        # field by field, each one's pieces freed once joined (not all the pieces beside all the wholes)
        parts, self._t = ([buf["t_s"][:n]] if buf else []) + self._t, []
        self.t_s = (parts[0] if len(parts) == 1 else np.concatenate(parts)) if parts else np.empty(0)
        self.est = {}
        for k in self.fields:
            parts = ([buf[k][:n]] if buf else []) + self._est.pop(k)
            self._est[k] = []
            self.est[k] = (parts[0] if len(parts) == 1 else np.concatenate(parts)) if parts else np.empty((0,))
        del parts

    def abort(self) -> None:
        self._t, self._est = [], {k: [] for k in self.fields}
        self._buf, self._n = None, 0


class PlotSink(TrajectorySink):
    """The PNG plot (:func:`pdr_core.io.plot.write_plot`), drawn at ``close`` from the trajectory it kept (at most
    about ``max_points`` samples: decimated for display only). ``gt`` is the recording's reference (or None).

    The speeds shown are smoothed at the full rate before the decimation (:mod:`pdr_core.io.display`): the
    horizontal speed and the body-frame forward velocity, kept as ``est["speed_smooth"]`` and ``est["v_fw_smooth"]``.
    """

    def __init__(self, path: "str | os.PathLike[str]", gt=None, rate_hz: float | None = None, duration_s: float | None = None, max_points: int = 200_000) -> None:
        every = 1
        if rate_hz and duration_s and rate_hz * duration_s > max_points:
            every = int(np.ceil(rate_hz * duration_s / max_points))
        super().__init__(("p_w", "p_inter_w", "v_w", "v_body"), every)
        self.path = Path(path)
        self.gt = gt

    def open(self, res) -> None:

        super().open(res)
        rate = float(getattr(res.config, "rate_hz", 0.0) or 0.0)
        self._smooth = CentredMean(window_samples(rate) if rate > 0 else 1)
        self._smoothed: list[np.ndarray] = []

    def _keep_smoothed(self, piece) -> None:
        i0, s = piece
        self._smoothed.append(s[(-i0) % self.every :: self.every])  # the samples TrajectorySink keeps

    def append(self, t_s, est) -> None:

        super().append(t_s, est)
        self._keep_smoothed(self._smooth.push(np.column_stack([speed_h(est["v_w"]), np.asarray(est["v_body"])[:, 0]])))

    def close(self, res) -> None:
        from types import SimpleNamespace


        self._keep_smoothed(self._smooth.finish())
        super().close(res)
        s = np.concatenate(self._smoothed) if self._smoothed else np.empty((0, 2))
        self.est["speed_smooth"], self.est["v_fw_smooth"] = s[:, 0], s[:, 1]
        view = SimpleNamespace(t_s=self.t_s, est=self.est, name=res.name, metrics=res.metrics, adapter=res.adapter)
        write_plot(self.path, view, SimpleNamespace(gt=self.gt))


class Sinks:
    """Several sinks fed together; if any call fails, every sink is aborted (no partial output) and the error raised."""

    def __init__(self, sinks) -> None:
        self.sinks = list(sinks)
        self._opened: list = []

    def _guard(self, call):
        try:
            call()
        except BaseException:
            self.abort()
            raise

    def open(self, res) -> None:
        def go():
            for s in self.sinks:
                s.open(res)
                self._opened.append(s)

        self._guard(go)

    def append(self, t_s, est) -> None:
        self._guard(lambda: [s.append(t_s, est) for s in self.sinks])

    def close(self, res) -> None:
        self._guard(lambda: [s.close(res) for s in self.sinks])
        self._opened = []

    def abort(self) -> None:
        for s in self._opened:
            with contextlib.suppress(Exception):
                s.abort()
        self._opened = []


def feed(res, sinks) -> None:
    """A whole-recording result (``res.t_s``, ``res.est``) through ``sinks`` as one piece."""
    group = sinks if isinstance(sinks, Sinks) else Sinks(sinks)
    group.open(res)
    group.append(res.t_s, res.est)
    group.close(res)


# the tracks for other tools (pdr-run --geojson --gpx --csv, pdr_core.io.exports): format -> file suffix
EXPORT_SUFFIXES = {"geojson": ".geojson", "gpx": ".gpx", "csv": ".csv"}


def run_outputs(out_dir: Path, stem: str, *, tum: bool = False, plot: bool = False, report: bool = False, gt=None, attrs=None, notes=None, floor_plan=None, rate_hz=None, duration_s=None, compress: bool = False, exports=(), notices: list | None = None) -> list:
    """The sinks of ``pdr-run``'s outputs for one recording: ``OUT_DIR/STEM.h5``, and with ``tum`` ``STEM.tum`` /
    ``STEM.inter.tum``, with ``plot`` ``STEM.png``, with ``report`` ``STEM.html`` (:class:`pdr_core.io.report.ReportSink`,
    self-contained: Plotly's script inlined; ``attrs`` the recording's attributes, ``notes`` its warnings,
    ``floor_plan`` ``(png_path, width_m, height_m)`` or None), and ``STEM.geojson`` / ``STEM.gpx`` / ``STEM.csv`` for
    the formats in ``exports`` (:data:`EXPORT_SUFFIXES`; ``notices`` gets what they have to say, e.g. a GPX not
    written)."""
    sinks: list = [ResultSink(out_dir / f"{stem}.h5", compress)]
    if tum:
        sinks += [TumSink(out_dir / f"{stem}.tum", "p_w"), TumSink(out_dir / f"{stem}.inter.tum", "p_inter_w")]
    if plot:
        sinks.append(PlotSink(out_dir / f"{stem}.png", gt, rate_hz, duration_s))
    if report:

        sinks.append(ReportSink(out_dir / f"{stem}.html", gt=gt, attrs=attrs, notes=notes, floor_plan=floor_plan, plotlyjs="inline"))
    for fmt in exports:
        path = out_dir / f"{stem}{EXPORT_SUFFIXES[fmt]}"
        sinks.append(CsvSink(path) if fmt == "csv" else MapTrackSink(path, fmt, attrs, notices))
    return sinks


def write_result(res, path: "str | os.PathLike[str]", compress: bool = False) -> Path:
    """Write a whole-recording :class:`pdr_core.pipeline.run.RunResult` to ``path`` atomically (``compress``: gzip
    the estimates): the file a streamed run writes through :class:`ResultSink`."""
    feed(res, [ResultSink(path, compress)])
    return Path(path)


def output_paths(out_dir: Path, stem: str, *, tum: bool = False, plot: bool = False, report: bool = False, exports=()) -> list[Path]:
    """The files :func:`run_outputs` writes for one recording."""
    d = Path(out_dir)
    return [d / f"{stem}.h5"] + ([d / f"{stem}.tum", d / f"{stem}.inter.tum"] if tum else []) + ([d / f"{stem}.png"] if plot else []) + ([d / f"{stem}.html"] if report else []) + [d / f"{stem}{EXPORT_SUFFIXES[f]}" for f in exports]


def remove_partial_outputs(paths) -> int:
    """Remove the temporary files (``.NAME.*.part`` beside each of ``paths``, :func:`pdr_core.io.sequence.atomic_output`)
    that a writer killed before renaming left behind; a run calls it when its writers are done (none of them may
    still be writing). Returns how many were removed."""
    n = 0
    for p in map(Path, paths):
        with contextlib.suppress(OSError):
            for tmp in p.parent.glob(f".{_glob_escape(p.name)}.*.part"):
                with contextlib.suppress(FileNotFoundError):
                    tmp.unlink()
                    n += 1
    return n


def _glob_escape(name: str) -> str:
    import glob

    return glob.escape(name)
