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

Context per piece: paper mode, ``receptive_field - 1`` samples of IMU before the piece (the causal network's
input, :meth:`pdr_core.model.adapter.OnnxAdapter.z`); velocity mode, ``window_samples - 1`` samples and the window ends
counted from the run's first sample (:func:`pdr_core.model.velocity.recording_windows`).
"""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

import numpy as np

from pdr_core.config import FilterConfig
from pdr_core.errors import InputError
from pdr_core.filter.iekf import make_state
from pdr_core.filter.inputs import estimates_of
from pdr_core.io.sequence import REPAIR_MAX_S, Sequence, SequenceReader, check_preconditions
from pdr_core.model import fusion

STREAM_MIN_S = 600.0  # pdr-run streams recordings longer than this (s)
INIT_HEAD_S = 600.0  # the initial state is found in this first part of the recording (s)
DEFAULT_PIECE_S = 60.0  # samples per piece, in seconds of recording (memory: ~1 MB per second of piece)


def _run_samples(seq: Sequence, cfg: FilterConfig, i0: int):
    """The filter's inputs of rows of the file from ``i0``: gyro, acc (per the mode), times."""
    from pdr_core.pipeline.run import filter_acc

    return seq.gyro_rad_s[i0:], filter_acc(seq, cfg)[i0:], seq.t_s[i0:]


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
    from pdr_core.filter.fast import FastFilter
    from pdr_core.pipeline.init import initial_covariance, initial_state, with_device_gyro_bias
    from pdr_core.io.sinks import ResultSink, Sinks, TrajectorySink
    from pdr_core.model.velocity import device_yaw_offset
    from pdr_core.pipeline.run import RunResult, clipped_count

    velocity = getattr(adapter, "mode", "paper") == "velocity"
    with SequenceReader(path) as rd:
        if not (np.isfinite(rd.rate_hz) and rd.rate_hz > 0):
            raise InputError(rd.path, f"attribute 'rate_hz' must be a positive number of Hz, found {rd.attrs.get('rate_hz')!r}")
        n_piece = max(2, int(round(piece_s * rd.rate_hz)))
        head = rd.piece(0, min(rd.n, max(n_piece, int(round(INIT_HEAD_S * rd.rate_hz)))), repair_max_s, units=True, gt=True)
        check_preconditions(head, cfg.rate_hz, "velocity" if velocity else "paper", cfg.acc_mode)
        ini = with_device_gyro_bias(initial_state(head, init_mode), head, cfg.device_gyro_bias_min_z)
        i0 = ini.index
        # the heading aid: whether the run fuses it and its measured value (velocity mode)
        ref = fusion.heading_reference(rd.attrs, head.q_device_wxyz is not None)
        use_heading = velocity and fusion.uses_heading(cfg, ref)
        yaw0 = 0.0 if head.q_device_wxyz is None else device_yaw_offset(ini.R_wi, head.q_device_wxyz[i0])
        counts = fusion.FusionCounts(ref, use_heading, cfg.speed_source, fusion.update_interval_s(adapter, None, rd.rate_hz)) if velocity else None
        history, yaw_run = None, None
        del head  # (memory: the pieces are read on their own)
        ctx = (max(adapter.contract.window_samples, _step_context(cfg, rd.rate_hz)) if velocity else getattr(getattr(adapter, "contract", None), "receptive_field", 1)) - 1
        state0 = make_state(R_wi=ini.R_wi[None], v_w=ini.v_w[None], p_w=ini.p_w[None], bg=ini.bg_rad_s[None], R_bi=ini.R_bi[None])
        ff = FastFilter(state0, initial_covariance(cfg, ini)[None], cfg, v_fw0_m_s=None if velocity else np.array([ini.speed0_m_s]), velocity=velocity)
        res = RunResult(rd.name, np.array([np.nan, np.nan]), {}, ini, cfg, adapter.describe(), input_path=Path(path))
        sinks = Sinks([ResultSink(out, compress)] if isinstance(out, (str, os.PathLike)) else out)
        # the metrics need the whole trajectory: kept in memory from the stream (never read back from an output)
        track = TrajectorySink(("p_w", "p_inter_w"), rows=rd.n - i0) if evaluate and "/gt" in rd.fh else None
        sinks.open(res)
        try:
            # the rows before the piece kept as context (a Sequence): before the first, the file's rows before
            # the run's first sample (the paper adapter sees the whole recording)
            prev = _rows(rd.piece(max(0, i0 - max(ctx, 1)), i0 + 1, repair_max_s), slice(0, -1)) if i0 > 0 else None
            a = i0  # first row of the file in this piece
            n_rows = 0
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
                gyro, acc, t = _run_samples(cur, cfg, 0)
                if velocity:
                    model, noise, rec, valid = _velocity_piece(adapter, ctx_seq, k, a - i0, i0, cfg, ini.bg_rad_s, (use_heading, yaw0), history, yaw_run)
                    out_piece = ff.advance(gyro[None], acc[None], t, noise[None], velocity=model)
                    history = rec.history
                    yaw_run = model.yaw.gated_run if model.yaw is not None else yaw_run
                    counts.add_updates(rec, valid)
                    counts.add_aids(model, 0)
                    counts.add_samples(len(cur), clipped_count(cur))
                    counts.add_speeds(out_piece.v_w[0, model.ends - (a - i0)])
                else:
                    nz = adapter.noise_diag(ctx_seq.gyro_rad_s[None], ctx_seq.acc_lin_m_s2[None], None if ctx_seq.acc_m_s2 is None else ctx_seq.acc_m_s2[None], cfg, rate_hz=rd.rate_hz)[0]
                    out_piece = ff.advance(gyro[None], acc[None], t, nz[None, k:])
                est = estimates_of(out_piece)
                sinks.append(t, est)
                if track is not None:
                    track.append(t, est)
                n_rows += len(t)
                if np.isnan(res.t_s[0]):
                    res.t_s[0] = t[0]
                res.t_s[1] = t[-1]
                prev = _keep_context(ctx_seq, ctx)
                a = b
                if on_piece is not None:
                    on_piece(a - i0, rd.n - i0)  # the run's rows done, of its rows
            h = ff.health
            del ff, out_piece, est, cur, ctx_seq, prev, gyro, acc, t
            stop = int(h.stop_sample[0])
            res.status, res.n_gated, res.n_floored, res.stop_sample = h.status(0), int(h.n_gated[0]), int(h.n_floored[0]), stop
            res.extra["n_samples"] = n_rows
            if counts is not None:
                res.fusion = counts.summary()
            res.judge()
            gt = rd.reference(orientations=False) if track is not None and res.status == "ok" else None
            if gt is not None:
                track.close(res)
                from pdr_core.evaluation.metrics import evaluate as eval_metrics

                res.metrics = eval_metrics(track.t_s, track.est["p_w"], gt)
                res.metrics_inter = eval_metrics(track.t_s, track.est["p_inter_w"], gt)
            sinks.close(res)
        except BaseException:
            sinks.abort()
            raise
    return res


def _step_context(cfg: FilterConfig, rate_hz: float) -> int:
    """The samples the step measurement and the disturbance test look back at each window end (plus one)."""
    return max(int(round(cfg.step_window_s * rate_hz)), int(round(cfg.yaw_disturbance_window_s * rate_hz))) + 1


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


def _velocity_piece(adapter, ctx_seq: Sequence, k: int, r0: int, i0: int, cfg: FilterConfig, bg0_rad_s: np.ndarray, heading=None, history=None, yaw_run=None):
    """The velocity measurements of one piece (:mod:`pdr_core.model.fusion`, as the batch run): a LearnedVelocity
    with the run's sample numbers, the per-sample variances (L, 3), the piece's
    :class:`~pdr_core.model.fusion.RecordingUpdates` and its valid updates. ``ctx_seq`` holds ``k`` context rows, then
    the piece, whose first row is sample ``r0`` of the run (the run starts at row ``i0`` of the file: windows never
    reach before it). ``bg0_rad_s``: the gyro bias the run starts with. ``heading``: ``(use, yaw0)``, whether the
    run fuses the phone's heading and its measured value. ``history``: the consistency test's, from the previous
    piece; ``yaw_run``: the heading gate's recovery count it left."""
    L = len(ctx_seq) - k
    # the run's rows only: context rows before the run's first sample are not part of its windows
    k_run = min(k, r0)
    s = _rows(ctx_seq, slice(k - k_run, None))
    ue = adapter.contract.update_every
    first = max(ue, -(-r0 // ue) * ue)
    ends_run = np.arange(first, r0 + L, ue, dtype=np.int64)
    ends_loc = ends_run - r0 + k_run
    use, yaw0 = heading if heading is not None else (False, 0.0)
    _, rec = fusion.recording_updates(
        adapter, s.gyro_rad_s, s.acc_m_s2, s.acc_m_s2 - s.acc_lin_m_s2, cfg, s.rate_hz, bg0_rad_s, ends=ends_loc,
        q_device_wxyz=s.q_device_wxyz, heading=use, n_e=int(ends_run[0] // ue) - 1 if len(ends_run) else 0, history=history,
    )
    valid = np.ones(len(ends_run), dtype=bool)
    model, noise = fusion.velocity_model(ends_run, [rec], np.array([yaw0]), valid[None], L, cfg, np.array([use]), noise_ends=ends_run - r0, yaw_gated_run=yaw_run)
    return model, noise[0], rec, valid


