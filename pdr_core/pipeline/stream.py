"""Long recordings run from their file in pieces, with memory that does not grow with their length.

:func:`stream_run` reads ``/imu/*`` slices of a sequence file (:class:`pdr_core.io.sequence.SequenceReader`, never the whole file), computes the adapter
for each piece with the left context its output needs, advances one :class:`pdr_core.filter.fast.FastFilter` across
the pieces and appends the per-sample outputs to the result file (``docs/outputs.md``, the same format as
:func:`pdr_core.io.sinks.write_result`), written to a temporary name and renamed when complete. The numbers are
those of :func:`pdr_core.pipeline.run.run_sequences` on the whole recording (to rounding error), with these limits:

- the initial state is found in the first :data:`INIT_HEAD_S` seconds: a reference that becomes valid, or a walker
  who starts moving, only after that gives another initial state than a whole-recording run;
- short runs of non-finite samples are repaired within their piece (held, not interpolated, at a piece's edge);
  the unit checks look at the first piece;
- the metrics (when the file has a reference) read the written positions and the reference back, so they need
  memory for those (about 50 bytes a sample), not for every output.

Each piece goes through the run's measurement mode as a whole batch does (:func:`pdr_core.pipeline.run.run_pieces`,
:meth:`pdr_core.model.modes.MeasurementMode.advance`), with the rows before it that the mode asks for
(:meth:`~pdr_core.model.modes.MeasurementMode.context_rows`: the paper network's receptive field, the velocity
network's window and what the steps look back at) and the state its run carries from the piece before (the
consistency test's speeds, the heading gate's count).
"""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

import numpy as np

from pdr_core.config import FilterConfig
from pdr_core.errors import InputError
from pdr_core.evaluation.metrics import evaluate as eval_metrics
from pdr_core.filter.iekf import make_state
from pdr_core.filter.inputs import estimates_of
from pdr_core.io.sequence import REPAIR_MAX_S, Sequence, SequenceReader, check_preconditions, clipped_count
from pdr_core.io.sinks import ResultSink, Sinks, TrajectorySink
from pdr_core.model.modes import Piece, mode_of
from pdr_core.pipeline.init import initial_covariance, run_start
from pdr_core.pipeline.run import RunResult, filter_acc, run_pieces

STREAM_MIN_S = 600.0  # pdr-run streams recordings longer than this (s)
INIT_HEAD_S = 600.0  # the initial state is found in this first part of the recording (s)
DEFAULT_PIECE_S = 60.0  # samples per piece, in seconds of recording (memory: ~1 MB per second of piece)


def stream_run(
    path: "str | os.PathLike[str]",
    adapter,
    cfg: FilterConfig,
    out: "str | os.PathLike[str] | list",
    init_mode: str = "auto",
    piece_s: float = DEFAULT_PIECE_S,
    evaluate: bool = True,
    repair_max_s: float = REPAIR_MAX_S,
    notices: list | None = None,
    compress: bool = False,
    on_piece=None,
):
    """Run one recording from its file in pieces and write its result file (see the module notes).

    Parameters
    ----------
    path : the sequence file.  adapter : ConstantAdapter or OnnxAdapter (paper or velocity mode).
    cfg : FilterConfig.  out : the result file (written atomically), or the sinks to feed
        (:mod:`pdr_core.io.sinks`; a result file is one of them when wanted).
    init_mode : "auto", "gt" or "device" (:func:`pdr_core.pipeline.init.initial_state`, on the first ``INIT_HEAD_S``).
    piece_s : length of a piece, s.  evaluate : compute the metrics when the file has a reference.
    repair_max_s : non-finite runs up to this long are repaired (per piece); each repair is appended to
        ``notices`` (a list of :class:`pdr_core.io.sequence.Repair`) when given.
    compress : gzip the result's estimates (:func:`pdr_core.io.sinks.write_result`).
    on_piece : called after each piece as ``on_piece(rows_done, rows)`` (the run's rows; a progress bar).

    Returns
    -------
    RunResult with ``est`` empty (the per-sample outputs went to the sinks), ``t_s`` the first and last time
    of the run, ``extra["n_samples"]`` the number of samples of the run.
    """
    mode = mode_of(adapter)
    with SequenceReader(path) as rd:
        if not (np.isfinite(rd.rate_hz) and rd.rate_hz > 0):
            raise InputError(rd.path, f"attribute 'rate_hz' must be a positive number of Hz, found {rd.attrs.get('rate_hz')!r}")
        n_piece = max(2, int(round(piece_s * rd.rate_hz)))
        head = rd.piece(0, min(rd.n, max(n_piece, int(round(INIT_HEAD_S * rd.rate_hz)))), repair_max_s, units=True, gt=True)
        check_preconditions(head, cfg.rate_hz, mode, cfg.acc_mode)
        ini = run_start(head, init_mode, cfg)
        run = mode.start(head, ini, cfg)  # the heading aid: whether the run fuses it, its measured value
        del head  # (memory: the pieces are read on their own)
        state0 = make_state(R_wi=ini.R_wi[None], v_w=ini.v_w[None], p_w=ini.p_w[None], bg=ini.bg_rad_s[None], R_bi=ini.R_bi[None])
        ff = mode.new_filter(state0, initial_covariance(cfg, ini)[None], cfg, np.array([ini.speed0_m_s]))
        res = RunResult(rd.name, np.array([np.nan, np.nan]), {}, ini, cfg, adapter.describe(), input_path=Path(path))
        sinks = Sinks([ResultSink(out, compress)] if isinstance(out, (str, os.PathLike)) else out)
        # the metrics need the whole trajectory: kept in memory from the stream (never read back from an output)
        track = TrajectorySink(("p_w", "p_inter_w"), rows=rd.n - ini.index) if evaluate and "/gt" in rd.fh else None
        sinks.open(res)
        try:
            n_rows = 0
            ctx = mode.context_rows(cfg, rd.rate_hz)
            pieces = _pieces(rd, ini.index, n_piece, ctx, cfg, repair_max_s, notices)
            # read once: a mode that looks ahead holds the pieces it needs (pdr_core.model.modes.VelocityMode.look_ahead)
            for piece, out_piece in run_pieces(mode, ff, [run], pieces, cfg):
                t = piece.t_s
                est = estimates_of(out_piece)
                sinks.append(t, est)
                if track is not None:
                    track.append(t, est)
                n_rows += len(t)
                if np.isnan(res.t_s[0]):
                    res.t_s[0] = t[0]
                res.t_s[1] = t[-1]
                if on_piece is not None:
                    on_piece(piece.r0 + len(t), rd.n - ini.index)  # the run's rows done, of its rows
            h = ff.health
            del ff, pieces, piece, out_piece, est, t
            stop = int(h.stop_sample[0])
            res.status, res.n_gated, res.n_floored, res.stop_sample = h.status(0), int(h.n_gated[0]), int(h.n_floored[0]), stop
            res.extra["n_samples"] = n_rows
            res.fusion = mode.summary(run)
            res.judge()
            gt = rd.reference(orientations=False) if track is not None and res.status == "ok" else None
            if gt is not None:
                track.close(res)
                res.metrics = eval_metrics(track.t_s, track.est["p_w"], gt)
                res.metrics_inter = eval_metrics(track.t_s, track.est["p_inter_w"], gt)
            sinks.close(res)
        except BaseException:
            sinks.abort()
            raise
    return res


def _pieces(rd: SequenceReader, i0: int, n_piece: int, ctx: int, cfg: FilterConfig, repair_max_s: float, notices: list | None):
    """The run's pieces from row ``i0`` of the file, ``n_piece`` rows each (never one alone), as
    :class:`~pdr_core.model.modes.Piece` objects of one recording with up to ``ctx`` rows of context in front; the
    repairs made are appended to ``notices`` (when given); a clock not uniform across two pieces is an InputError."""
    # the rows before the piece kept as context (a Sequence): before the first, the file's rows before the run's
    # first sample (the paper adapter sees the whole recording)
    prev = _rows(rd.piece(max(0, i0 - max(ctx, 1)), i0 + 1, repair_max_s), slice(0, -1)) if i0 > 0 else None
    a = i0  # first row of the file in this piece
    while a < rd.n:
        b = min(rd.n, a + n_piece)
        b = rd.n if rd.n - b == 1 else b  # no one-sample piece (a piece is validated as a recording)
        cur = rd.piece(a, b, repair_max_s)
        if notices is not None:
            notices.extend(replace(r, first_row=r.first_row + a) for r in cur.repairs)
        if prev is not None and not (0.5 / rd.rate_hz < cur.t_s[0] - prev.t_s[-1] < 1.5 / rd.rate_hz):
            raise InputError(rd.path, f"/imu/t is not uniform across rows {a - 1}-{a} ({prev.t_s[-1]:.6f} s, {cur.t_s[0]:.6f} s)")
        ctx_seq = _with_context(prev, cur, ctx)
        k = len(ctx_seq) - len(cur)  # context rows in front
        yield Piece([ctx_seq], [k], [len(cur)], a - i0, cur.gyro_rad_s[None], filter_acc(cur, cfg)[None], cur.t_s, clipped=lambda _b, cur=cur: clipped_count(cur))
        prev = _keep_context(ctx_seq, ctx)
        a = b


def _with_context(prev: Sequence | None, cur: Sequence, ctx: int) -> Sequence:
    """``cur`` with up to ``ctx`` rows of ``prev`` in front (only the arrays the adapters read)."""
    if prev is None or ctx <= 0:
        return cur
    keep = prev if len(prev) <= ctx else _rows(prev, slice(len(prev) - ctx, None))
    cat = lambda x, y: None if x is None or y is None else np.concatenate([x, y])  # noqa: E731
    return Sequence(cat(keep.t_s, cur.t_s), cat(keep.gyro_rad_s, cur.gyro_rad_s), cat(keep.acc_lin_m_s2, cur.acc_lin_m_s2), cat(keep.acc_m_s2, cur.acc_m_s2), cat(keep.q_device_wxyz, cur.q_device_wxyz), attrs=cur.attrs, name=cur.name)


def _rows(s: Sequence, sl: slice) -> Sequence:
    pick = lambda x: None if x is None else x[sl]  # noqa: E731
    return Sequence(s.t_s[sl], s.gyro_rad_s[sl], s.acc_lin_m_s2[sl], pick(s.acc_m_s2), pick(s.q_device_wxyz), attrs=s.attrs, name=s.name)


def _keep_context(ctx_seq: Sequence, ctx: int) -> Sequence:
    """The rows the next piece needs in front: the last ``ctx`` (at least the last row, for the clock check)."""
    if ctx <= 0:
        return _rows(ctx_seq, slice(len(ctx_seq) - 1, None))  # the last row, for the clock check
    return _rows(ctx_seq, slice(max(0, len(ctx_seq) - ctx), None))
