"""Library entry point of ``pdr-run``: sequences in, trajectories (and metrics) out.

``run_sequences`` runs the filter over recordings of equal rate in lockstep (a leading batch axis; shorter ones are
padded with still samples whose outputs are dropped), each batch one piece of the runs through their measurement
mode (:mod:`pdr_core.model.modes`: the adapter's noise per sample in the paper mode, the velocity model's
measurements and the fused aids in the velocity mode), by the loop a streamed recording's pieces take
(:func:`run_pieces`). A recording whose filter diverges gets ``status`` ``diverged at sample N (t = T s): REASON``
and NaN estimates from there; the others of its batch go on. Long recordings are streamed instead by
:func:`pdr_core.pipeline.stream.stream_run` (``pdr-run`` does it above :data:`pdr_core.pipeline.stream.STREAM_MIN_S`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Callable, Iterable

import numpy as np

from pdr_core.config import FilterConfig
from pdr_core.evaluation.metrics import evaluate as eval_metrics
from pdr_core.filter.iekf import make_state
from pdr_core.filter.inputs import estimates_of
from pdr_core.pipeline.init import InitialState, initial_covariance, run_start
from pdr_core.io.sequence import check_preconditions, clipped_count, read_sequence, Sequence
from pdr_core.model import fusion
from pdr_core.model.modes import MeasurementMode, Piece, mode_of, pad_rows
from pdr_core.pipeline.cluster import cached_adapter

DEFAULT_BATCH = 64
# at most this many samples in one lockstep batch (B times the longest recording's samples): a batch's run holds about
# 2.4 kB per sample (inputs, the network's windows, every estimate and its covariance), so about 500 MB whatever the
# number of files (benchmarks/bench_batch_memory.py)
BATCH_MAX_SAMPLES = 200_000


@dataclass
class RunResult:
    """A run over one recording: per-sample estimates from the first sample of the run (``init.index``)."""

    name: str
    t_s: np.ndarray  # (N,)
    est: dict[str, np.ndarray]  # pdr_core.filter.inputs.ESTIMATES
    init: InitialState
    config: FilterConfig
    adapter: dict[str, str]
    metrics: dict[str, float] | None = None
    metrics_inter: dict[str, float] | None = None
    status: str = "ok"  # "ok", or "diverged at sample N (t = T s): REASON" (N a row of est)
    input_path: "str | os.PathLike[str] | None" = None
    extra: dict = field(default_factory=dict)
    n_gated: int = 0  # updates skipped by the gate (cfg.gate_chi2)
    n_floored: int = 0  # steps after which a diagonal entry of P was raised to cfg.p_floor
    stop_sample: int = -1  # the first NaN row of est when the run stopped, else -1
    # what the run's measurements did (its mode's summary: pdr_core.model.fusion.FusionCounts.summary in the velocity
    # mode, empty in the paper mode) and its verdict
    fusion: dict = field(default_factory=dict)
    quality: str = "ok"  # "ok" or "suspect" (pdr_core.model.fusion.verdict)
    quality_reasons: list = field(default_factory=list)

    def judge(self) -> None:
        """Set ``quality`` and ``quality_reasons`` from the status and the fusion summary."""
        self.quality, self.quality_reasons = fusion.verdict(self.fusion, self.status)


def filter_acc(seq: Sequence, cfg: FilterConfig) -> np.ndarray:
    """The acceleration the filter propagates with: ``acc_lin`` (linear mode) or ``acc`` (raw mode; present once
    :func:`pdr_core.io.sequence.check_preconditions` passed)."""
    return seq.acc_m_s2 if cfg.acc_mode == "raw" else seq.acc_lin_m_s2


def batch_piece(seqs: list[Sequence], inits: list[InitialState], cfg: FilterConfig) -> Piece:
    """Whole recordings from their runs' first samples as one :class:`~pdr_core.model.modes.Piece`, padded to the
    longest: the recordings whole (the rows before each run's first sample are its context), the filter's inputs
    padded with still samples."""
    lens = [len(s) - i.index for s, i in zip(seqs, inits)]
    n = max(lens)
    dt = 1.0 / cfg.rate_hz
    gyro = np.stack([pad_rows(s.gyro_rad_s[i.index :], n) for s, i in zip(seqs, inits)])
    accs = []
    for s, i in zip(seqs, inits):
        a = filter_acc(s, cfg)[i.index :]
        # padding: the last sample's acceleration keeps a still phone still in raw mode, zero in linear mode
        accs.append(pad_rows(a, n, a[-1] if cfg.acc_mode == "raw" else 0.0))
    acc = np.stack(accs)
    # the recording's own clock, extended uniformly over the padding
    t = np.stack([np.concatenate([s.t_s[i.index :], s.t_s[-1] + dt * np.arange(1, n - L + 1)]) for s, i, L in zip(seqs, inits, lens)])
    return Piece(list(seqs), [i.index for i in inits], lens, 0, gyro, acc, t, clipped=lambda b: clipped_count(seqs[b], inits[b].index))


def run_pieces(mode: MeasurementMode, ff, runs: list, pieces: Iterable[Piece], cfg: FilterConfig):
    """The loop of every run, whole (one piece) or streamed (:func:`pdr_core.pipeline.stream.stream_run`): each
    piece through the mode (its measurements, the filter ``ff``, its counts:
    :meth:`~pdr_core.model.modes.MeasurementMode.advance`); yields ``(piece, FilterOutput of the piece)``. The
    pieces are read once, in order, through the mode's look-ahead
    (:meth:`~pdr_core.model.modes.MeasurementMode.look_ahead`: the velocity mode measures the network that far
    ahead of the filter)."""
    for piece in mode.look_ahead(runs, pieces, cfg):
        yield piece, mode.advance(ff, runs, piece, cfg)


def run_batch(seqs: list[Sequence], inits: list[InitialState], cfg: FilterConfig, mode: MeasurementMode) -> list[dict[str, np.ndarray]]:
    """Run the filter over several recordings in lockstep (one piece of their runs, :func:`batch_piece`, through
    the mode as a streamed piece goes); per-recording estimate dictionaries. Each also holds ``_fusion`` (the mode's
    summary of the run) and ``_health`` (the recording's status, gate and floor counts, stop sample)."""
    piece = batch_piece(seqs, inits, cfg)
    runs = [mode.start(s, i, cfg) for s, i in zip(seqs, inits)]
    state0 = make_state(
        R_wi=np.stack([i.R_wi for i in inits]),
        v_w=np.stack([i.v_w for i in inits]),
        p_w=np.stack([i.p_w for i in inits]),
        bg=np.stack([i.bg_rad_s for i in inits]),
        R_bi=np.stack([i.R_bi for i in inits]),
    )
    P0 = np.stack([initial_covariance(cfg, i) for i in inits])
    ff = mode.new_filter(state0, P0, cfg, np.array([i.speed0_m_s for i in inits]))
    [(_, out)] = run_pieces(mode, ff, runs, [piece], cfg)
    health = ff.health
    res = []
    for b, L in enumerate(piece.lens):
        stop = int(health.stop_sample[b])
        res.append(
            {
                "_fusion": mode.summary(runs[b]),
                "_health": {
                    "status": health.status(b) if 0 <= stop < L else "ok",
                    "n_gated": int(health.n_gated[b]),
                    "n_floored": int(health.n_floored[b]),
                    "stop_sample": stop if 0 <= stop < L else -1,
                },
                **estimates_of(out, b, L),
            }
        )
    return res


def run_sequences(
    seqs: list[Sequence],
    adapter,
    cfg: FilterConfig,
    init_mode: str = "auto",
    evaluate: bool = True,
    batch_size: int = DEFAULT_BATCH,
    progress: Callable[[Iterable], Iterable] | None = None,
) -> list[RunResult]:
    """Run the filter over ``seqs`` in the measurement mode of ``adapter``; metrics where a reference exists."""
    mode = mode_of(adapter)
    inits = []
    for s in seqs:
        check_preconditions(s, cfg.rate_hz, mode, cfg.acc_mode)
        inits.append(run_start(s, init_mode, cfg))
    groups = length_batches([len(s) for s in seqs], batch_size)  # similar lengths share a batch: little padding
    results: list[RunResult | None] = [None] * len(seqs)
    for g in progress(groups) if progress is not None else groups:
        ests = run_batch([seqs[i] for i in g], [inits[i] for i in g], cfg, mode)
        for i, est in zip(g, ests):
            s, ini = seqs[i], inits[i]
            t = s.t_s[ini.index :]
            h = est.pop("_health")
            fus = est.pop("_fusion")
            status = h["status"]
            if status == "ok" and not all(np.all(np.isfinite(v)) for v in est.values()):
                status = "diverged (non-finite estimate)"
            r = RunResult(s.name, t, est, ini, cfg, adapter.describe(), status=status, n_gated=h["n_gated"], n_floored=h["n_floored"], stop_sample=h["stop_sample"], fusion=fus)
            r.judge()
            if evaluate and s.gt is not None and status == "ok":
                r.metrics = eval_metrics(t, est["p_w"], s.gt)
                r.metrics_inter = eval_metrics(t, est["p_inter_w"], s.gt)
            results[i] = r
    return results  # type: ignore[return-value]


def metrics_task(model: "str | os.PathLike[str] | None", threads: int | None, cfg: FilterConfig, paths: list, init_mode: str = "gt", batch_size: int = DEFAULT_BATCH) -> list[tuple[dict | None, dict | None, str]]:
    """The metrics of :func:`run_sequences` on sequence files, as a task of :mod:`pdr_core.pipeline.cluster`: it reads
    its own files (:func:`pdr_core.io.sequence.read_sequence`), loads the model once per process (``model`` None:
    the constant adapter) and returns per file only ``(metrics, metrics_inter, status)``."""

    seqs = [read_sequence(p) for p in paths]
    runs = run_sequences(seqs, cached_adapter(model, threads), cfg, init_mode=init_mode, batch_size=batch_size)
    return [(r.metrics, r.metrics_inter, r.status) for r in runs]


def length_batches(lengths: list[int], batch_size: int = DEFAULT_BATCH, max_samples: int | None = None) -> list[list[int]]:
    """The batches (indices into ``lengths``, samples per recording) that :func:`run_sequences` forms: recordings
    by length, shortest first, a batch closed at ``batch_size`` recordings or before its padded size (its count times
    its longest) would exceed ``max_samples`` (a recording longer than that runs alone). The tasks that give a
    cluster's run the numbers of one :func:`run_sequences` call, bit for bit. ``max_samples`` None:
    :data:`BATCH_MAX_SAMPLES`."""
    max_samples = BATCH_MAX_SAMPLES if max_samples is None else int(max_samples)
    order = sorted(range(len(lengths)), key=lambda i: (lengths[i], i))
    out: list[list[int]] = []
    for i in order:
        g = out[-1] if out else None
        if g is not None and len(g) < max(1, batch_size) and (len(g) + 1) * lengths[i] <= max_samples:
            g.append(int(i))
        else:
            out.append([int(i)])
    return out
