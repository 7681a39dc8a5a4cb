"""The filter's measurement modes as objects behind one interface, built from an adapter in one place (:func:`mode_of`).

- :class:`PaperMode`: the adapter's noise per sample (``noise_diag``; the constant adapter's ``N0``) on the
  filter's own body-velocity pseudo-measurement (:class:`pdr_core.filter.measurements.BodyVelocityPseudo`);
- :class:`VelocityMode` (the default): the network's velocity every ``update_every`` samples (the adapter's
  ``velocity_measurements``) with the fused aids (:mod:`pdr_core.model.fusion`: the steps, the phone's heading),
  counted in a :class:`~pdr_core.model.fusion.FusionCounts`.

The pipeline asks the mode, never the adapter's mode string: what a recording must hold (:meth:`check_recording`),
the default configuration (:meth:`defaults`), the context rows a streamed piece needs (:meth:`context_rows`), the
filter to run (:meth:`new_filter`), the state a run carries from piece to piece (:meth:`start`), the pieces handed
on once what they need of the pieces after them is in (:meth:`look_ahead`), and one step of the
runs (:meth:`advance`: the measurements of a :class:`Piece`, the filter over it, the counts), which whole padded
batches and streamed pieces both go through; then the run's summary (:meth:`summary`).

Recordings are :class:`pdr_core.io.sequence.Sequence` objects, read by their attributes only (this layer is below
``io``); the initial state is a :class:`pdr_core.pipeline.init.InitialState` (``index``, ``R_wi``, ``bg_rad_s``).
"""

from __future__ import annotations

from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from pdr_core.config import FilterConfig, mode_defaults
from pdr_core.errors import InputError
from pdr_core.filter.fast import FastFilter, compiled_module
from pdr_core.model import fusion
from pdr_core.model.direction import SUM_COLUMNS, directions_of_sums, half_width_updates, phone_sums, window_sums
from pdr_core.model.steps import step_windows
from pdr_core.model.velocity import LearnedVelocity, device_yaw_offset


@dataclass
class Piece:
    """B recordings' rows for one step of their runs: a whole batch (padded to its longest) or a streamed piece.

    ``rows[b]``: recording ``b``'s rows as a Sequence, ``k[b]`` rows of context in front (rows before the piece,
    some of them maybe before the run's first sample), then its ``lens[b]`` rows of the piece; the filter's inputs
    are padded beyond them to ``n`` samples. ``r0``: the run's sample number of the piece's first row (0 at a run's
    start; every recording of a piece is at the same one). ``clipped(b)``: recording ``b``'s accelerometer samples
    at the sensor's range among its rows of the piece (asked only by a mode that reports them)."""

    rows: list
    k: list[int]
    lens: list[int]
    r0: int
    gyro_rad_s: np.ndarray  # (B, n, 3) the filter's inputs of the piece, padded
    acc_m_s2: np.ndarray  # (B, n, 3) the acceleration it propagates with (pdr_core.pipeline.run.filter_acc)
    t_s: np.ndarray  # (B, n) or (n,) s
    clipped: Callable[[int], int]

    @property
    def n(self) -> int:
        """Samples of the piece (padded)."""
        return int(self.gyro_rad_s.shape[1])


@dataclass
class Measurements:
    """A mode's measurements of one :class:`Piece`."""

    noise_m2_s2: np.ndarray  # (B, n, 3) measurement variances per sample, (m/s)^2
    model: LearnedVelocity | None = None  # handed to the filter as ``velocity=`` (None: its pseudo-measurement)
    updates: list = field(default_factory=list)  # velocity mode: a fusion.RecordingUpdates per recording
    valid: np.ndarray | None = None  # (B, E) velocity mode: the updates inside each recording (not its padding)
    ends: np.ndarray | None = None  # (E,) velocity mode: the run's samples where the piece's updates fall


@dataclass
class RunState:
    """What one recording's run carries from piece to piece (nothing in the paper mode)."""


@dataclass
class VelocityRun(RunState):
    """The velocity mode's run of one recording: its heading aid, the consistency test's speeds and the heading
    gate's count that the next piece goes on from, and the counts so far."""

    rate_hz: float
    bg0_rad_s: np.ndarray  # (3,) the gyro bias the run starts with, rad/s
    heading_reference: str  # fusion.heading_reference
    heading: bool  # the run fuses the phone's heading (fusion.uses_heading)
    yaw0_rad: float  # the heading aid's measured value (pdr_core.model.velocity.device_yaw_offset)
    speed_source: str
    history: fusion.SpeedHistory | None = None  # the consistency test's last speeds
    yaw_gated_run: int | None = None  # the heading gate's recovery count (DeviceYaw.gated_run)
    counts: fusion.FusionCounts | None = None  # made at the first piece (its update interval from the updates)
    # the network's measurements of the piece being measured, (ends (E,) the run's samples, y_l, noise, R_il),
    # directions held steady (VelocityMode.look_ahead); None: each piece computes its own
    network: tuple | None = None
    # the phone's heading held steady against its gyro for the piece being measured, (turn (E,) rad, the disturbance
    # test passed (E,)) (fusion.compass_turn_rad; VelocityMode.look_ahead), None: the phone's heading as it is; and the
    # turn away from the gyro at the last row measured, that the next piece's running sum goes on from
    compass: tuple | None = None
    compass_before: float | None = None


@dataclass
class PaperRun(RunState):
    """The paper mode's run of one recording: what it reports (the steps, the distance, the speeds), counted every
    :data:`PAPER_COUNT_S` on the step measurement's windows; the speed comes from the filter alone."""

    rate_hz: float
    counts: fusion.FusionCounts


PAPER_COUNT_S = 0.1  # the paper mode counts its steps and speeds this often (s; the velocity mode at its updates)
PAPER_SPEED_SOURCE = "the paper's pseudo-measurements (no speed measurement)"


def pad_rows(a: np.ndarray, n: int, value: np.ndarray | float = 0.0) -> np.ndarray:
    """``a`` (L, ...) extended to n rows of ``value`` (``a`` itself when L = n)."""
    if len(a) == n:
        return a
    pad = np.empty((n - len(a),) + a.shape[1:])
    pad[...] = value
    return np.concatenate([a, pad], axis=0)


class MeasurementMode:
    """The interface of a measurement mode (module notes); one object per run, holding its adapter."""

    name = ""
    velocity = False  # the filter runs with velocity=True (a LearnedVelocity per piece)
    needs_model = False  # no run without a model of this mode (the constant adapter is the paper mode's)
    fuses_heading = False  # the yaw aiding (cfg.yaw_aid_*) applies

    def __init__(self, adapter) -> None:
        self.adapter = adapter

    @classmethod
    def defaults(cls) -> FilterConfig:
        """The mode's default configuration (:data:`pdr_core.config.MODE_DEFAULTS`, which lives with the
        configuration it overrides)."""
        return mode_defaults(cls.name)

    @classmethod
    def check_recording(cls, seq, who=None) -> None:
        """What the mode needs of a recording beyond the rate (:func:`pdr_core.io.sequence.check_preconditions`
        calls it): :class:`InputError` about ``who`` when it lacks it."""

    def check_adapter(self, seq, cfg: FilterConfig) -> None:
        """The adapter run on the first samples of ``seq`` (its refusal raised as it comes)."""
        raise NotImplementedError

    def context_rows(self, cfg: FilterConfig, rate_hz: float) -> int:
        """The rows before a streamed piece that its measurements need."""
        raise NotImplementedError

    def start(self, seq, ini, cfg: FilterConfig) -> RunState:
        """The state of one recording's run, from its rows (``seq``, holding row ``ini.index``) and initial state."""
        return RunState()

    def new_filter(self, state0, P0: np.ndarray, cfg: FilterConfig, speed0_m_s: np.ndarray) -> FastFilter:
        """The filter of B runs from ``state0`` (P0 (B, 18, 18)); ``speed0_m_s`` (B,) the speed each starts at."""
        raise NotImplementedError

    def measure(self, runs: list[RunState], piece: Piece, cfg: FilterConfig) -> Measurements:
        """The measurements of ``piece`` (its runs' states ``runs``, one per recording)."""
        raise NotImplementedError

    def look_ahead(self, runs: list[RunState], pieces, cfg: FilterConfig):
        """The run's pieces (in order, read once) handed on for :meth:`advance`, each once what its measurements
        need of the pieces after it is in ``runs``; here as they come."""
        yield from pieces

    def record(self, runs: list[RunState], piece: Piece, meas: Measurements, v_w: np.ndarray) -> None:
        """After the filter ran over ``piece``: the counts and the state carried to the next piece (``v_w``
        (B, n, 3) the estimate's velocity, m/s)."""

    def summary(self, run: RunState) -> dict:
        """What the run's measurements did (``RunResult.fusion``, the result file's ``fusion``)."""
        return {}

    def advance(self, ff: FastFilter, runs: list[RunState], piece: Piece, cfg: FilterConfig):
        """One step of the runs, whole or streamed: the piece's measurements, the filter over it, the counts; the
        filter's :class:`~pdr_core.filter.inputs.FilterOutput` of the piece."""
        meas = self.measure(runs, piece, cfg)
        out = ff.advance(piece.gyro_rad_s, piece.acc_m_s2, piece.t_s, meas.noise_m2_s2, velocity=meas.model)
        self.record(runs, piece, meas, out.v_w)
        return out


def network_thread(cfg: FilterConfig) -> bool:
    """Whether the velocity mode measures the network in a background thread (``cfg.network_thread``; "auto": with
    the compiled loop, :func:`pdr_core.filter.fast.compiled_module`)."""
    if cfg.network_thread == "auto":
        return compiled_module(cfg) is not None
    return cfg.network_thread == "on"


def run_rows(s, k: int, r0: int, n: int):
    """A recording's arrays that a piece's windows read: the context rows inside the run (none before its first
    sample), then the piece's, padded past its end with its last sample (the gyro with zeros) to ``n``:
    ``(gyro, acc or None, gravity or None, q_device or None, the number of context rows kept)``."""
    k_run = min(k, r0)
    i, m = k - k_run, k_run + n
    acc = grav = None
    if s.acc_m_s2 is not None:
        acc = s.acc_m_s2[i:]
        grav = pad_rows(acc - s.acc_lin_m_s2[i:], m, (acc - s.acc_lin_m_s2[i:])[-1])
        acc = pad_rows(acc, m, acc[-1])
    q = None if s.q_device_wxyz is None else pad_rows(s.q_device_wxyz[i:], m, s.q_device_wxyz[-1])
    return pad_rows(s.gyro_rad_s[i:], m), acc, grav, q, k_run


def _grid(every: int, r0: int, n: int) -> np.ndarray:
    """The run's samples ``every``, ``2 every``, ... that lie in the n samples from run sample ``r0``."""
    return np.arange(max(every, -(-r0 // every) * every), r0 + n, every, dtype=np.int64)


class PaperMode(MeasurementMode):
    """The paper's mode: the adapter's variances per sample (``noise_diag``) on the body-velocity
    pseudo-measurement. It measures no speed; what it reports (:meth:`summary`: the steps from the accelerometer,
    the distance and speeds of the estimate, the clipping) is counted every :data:`PAPER_COUNT_S`."""

    name = "paper"

    def check_adapter(self, seq, cfg: FilterConfig) -> None:
        k = min(len(seq), 256)
        acc = None if seq.acc_m_s2 is None else seq.acc_m_s2[None, :k]
        self.adapter.noise_diag(seq.gyro_rad_s[None, :k], seq.acc_lin_m_s2[None, :k], acc, cfg, rate_hz=seq.rate_hz)

    def context_rows(self, cfg: FilterConfig, rate_hz: float) -> int:
        """The causal network's receptive field (:meth:`pdr_core.model.adapter.OnnxAdapter.z`; one sample for the
        constant adapter) or the step measurement's window, whichever is longer, less one."""
        c = getattr(self.adapter, "contract", None)
        return max(1 if c is None else c.receptive_field, int(round(cfg.step_window_s * rate_hz)) + 1) - 1

    def start(self, seq, ini, cfg: FilterConfig) -> PaperRun:
        ref = fusion.heading_reference(seq.attrs, seq.q_device_wxyz is not None)
        every = self._every(seq.rate_hz)
        return PaperRun(seq.rate_hz, fusion.FusionCounts(ref, False, PAPER_SPEED_SOURCE, every / seq.rate_hz))

    @staticmethod
    def _every(rate_hz: float) -> int:
        return max(1, int(round(PAPER_COUNT_S * rate_hz)))

    def new_filter(self, state0, P0: np.ndarray, cfg: FilterConfig, speed0_m_s: np.ndarray) -> FastFilter:
        """The filter with its own pseudo-measurement, the forward speed ``speed0_m_s`` over the first window."""
        return FastFilter(state0, P0, cfg, v_fw0_m_s=speed0_m_s)

    def measure(self, runs: list[PaperRun], piece: Piece, cfg: FilterConfig) -> Measurements:
        """The adapter's variances of each recording's rows (their context in front), padded with ``N0``; the step
        measurement at the counting grid, for the summary only."""
        noise = [pad_rows(self._noise(s, cfg)[k:], piece.n, cfg.N0) for s, k in zip(piece.rows, piece.k)]
        steps = []
        for run, s, k, L in zip(runs, piece.rows, piece.k, piece.lens):
            ends = _grid(self._every(run.rate_hz), piece.r0, L)
            k_run = min(k, piece.r0)  # the context rows inside the run (the windows end inside the piece's own rows)
            steps.append((ends, None if s.acc_m_s2 is None else step_windows(s.acc_m_s2[k - k_run :], ends - piece.r0 + k_run, s.rate_hz, cfg)))
        return Measurements(np.stack(noise), updates=steps)

    def record(self, runs: list[PaperRun], piece: Piece, meas: Measurements, v_w: np.ndarray) -> None:
        """The piece's steps (none without ``/imu/acc``), samples and the estimate's speeds counted."""
        for b, (run, (ends, st)) in enumerate(zip(runs, meas.updates)):
            c = run.counts
            if st is not None:
                c.add_steps(st, np.ones(len(ends), dtype=bool))
            else:
                c.n["updates"] += len(ends)
            c.add_samples(piece.lens[b], piece.clipped(b))
            c.add_speeds(v_w[b, ends - piece.r0])

    def summary(self, run: PaperRun) -> dict:
        """:meth:`pdr_core.model.fusion.FusionCounts.summary` of the run (no step counted without ``/imu/acc``:
        its steps, cadence and walking fraction are then NaN)."""
        out = run.counts.summary()
        if not run.counts.cadence:
            out.update(steps=None, cadence_hz=float("nan"), walking_fraction=float("nan"), still_fraction=float("nan"))
        return out

    def _noise(self, s, cfg: FilterConfig) -> np.ndarray:
        acc = None if s.acc_m_s2 is None else s.acc_m_s2[None]
        return self.adapter.noise_diag(s.gyro_rad_s[None], s.acc_lin_m_s2[None], acc, cfg, rate_hz=s.rate_hz)[0]


class VelocityMode(MeasurementMode):
    """The velocity mode: the network's velocity and the fused aids (:mod:`pdr_core.model.fusion`), counted in a
    :class:`~pdr_core.model.fusion.FusionCounts` per run."""

    name = "velocity"
    velocity = True
    needs_model = True
    fuses_heading = True

    @classmethod
    def check_recording(cls, seq, who=None) -> None:
        """The accelerometer with gravity (``/imu/acc``): the network's input and its gravity."""
        if seq.acc_m_s2 is None:
            raise InputError(who, "the velocity mode needs /imu/acc (accelerometer with gravity), which the recording lacks (the paper mode does not: --mode paper)")

    def check_adapter(self, seq, cfg: FilterConfig) -> None:
        k = min(len(seq), 1024)
        self.adapter.velocity_measurements(seq.gyro_rad_s[:k], seq.acc_m_s2[:k], (seq.acc_m_s2 - seq.acc_lin_m_s2)[:k], cfg, rate_hz=seq.rate_hz)

    def context_rows(self, cfg: FilterConfig, rate_hz: float) -> int:
        """A window of the network, or what the step measurement and the disturbance test look back at, less one;
        the window ends are counted from the run's first sample (:func:`pdr_core.model.velocity.recording_windows`)."""
        step = max(int(round(cfg.step_window_s * rate_hz)), int(round(cfg.yaw_disturbance_window_s * rate_hz))) + 1
        return max(self.adapter.contract.window_samples, step) - 1

    def start(self, seq, ini, cfg: FilterConfig) -> VelocityRun:
        q = seq.q_device_wxyz
        ref = fusion.heading_reference(seq.attrs, q is not None)
        # against the phone's heading as it was (a start turned as the phone's is held steady: the same offset)
        turn = float(ini.heading_turn_rad)
        R_wi = ini.R_wi if turn == 0.0 else fusion.rot_z(np.array(-turn)) @ ini.R_wi
        yaw0 = 0.0 if q is None else device_yaw_offset(R_wi, q[ini.index])
        return VelocityRun(seq.rate_hz, ini.bg_rad_s, ref, fusion.uses_heading(cfg, ref), yaw0, cfg.speed_source)

    def new_filter(self, state0, P0: np.ndarray, cfg: FilterConfig, speed0_m_s: np.ndarray) -> FastFilter:
        """The filter updated by a :class:`~pdr_core.model.velocity.LearnedVelocity` per piece (the start's speed
        is the state's)."""
        return FastFilter(state0, P0, cfg, velocity=True)

    def _piece_ends(self, r0: int, n: int) -> tuple[np.ndarray | None, int]:
        """The run's update samples inside the n samples from run sample ``r0`` and the number of the first among
        the run's updates; at a run's start (None, 0): the adapter's own schedule, every ``update_every``."""
        if r0 == 0:
            return None, 0
        ue = self.adapter.contract.update_every
        ends = np.arange(max(ue, -(-r0 // ue) * ue), r0 + n, ue, dtype=np.int64)
        return ends, int(ends[0] // ue) - 1 if len(ends) else 0

    def look_ahead(self, runs: list[VelocityRun], pieces, cfg: FilterConfig):
        """The network's directions held steady over a centred window (``cfg.direction_window_s``) need the
        updates up to that far ahead: the pieces go through a :class:`NetworkAhead`, which takes each piece's
        network measurements (:meth:`network_of`) as they come and hands each piece on with ``run.network`` set
        once the window after it is measured (as they come when the window is off). With a network thread
        (:func:`network_thread`) the network of the piece after runs in one background thread while the pieces
        handed on are filtered (the same calls on the same arrays: the same numbers)."""
        if not (cfg.direction_window_s > 0 or self._compass_window(runs, cfg)):
            yield from pieces
            return
        ahead = NetworkAhead(self, runs, cfg)
        if not network_thread(cfg):
            for piece in pieces:
                ahead.feed(piece, self.network_of(runs, piece, cfg))
                yield from ahead.ready(ended=False)
            yield from ahead.ready(ended=True)
            return
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="pdr-network") as pool:
            before = None  # (piece, the future of its network_of)
            for piece in pieces:
                job = (piece, pool.submit(self.network_of, runs, piece, cfg))
                if before is not None:
                    ahead.feed(before[0], before[1].result())
                    yield from ahead.ready(ended=False)  # filtered while the network measures ``piece``
                before = job
            if before is not None:
                ahead.feed(before[0], before[1].result())
        yield from ahead.ready(ended=True)

    @staticmethod
    def _compass_window(runs: list[VelocityRun], cfg: FilterConfig) -> bool:
        """Whether the runs hold the phone's heading steady against the gyro (``cfg.yaw_aid_window_s``; a run that
        fuses the heading)."""
        return cfg.yaw_aid_window_s > 0 and any(r.heading for r in runs)

    def network_of(self, runs: list[VelocityRun], piece: Piece, cfg: FilterConfig) -> list[tuple]:
        """The network's measurements of each recording of ``piece`` at its updates,
        ``(ends (E,) the run's samples, y_l, noise, R_il, inside (E,): not in the recording's padding, compass)``;
        ``compass``: where the run holds the phone's heading steady against the gyro, ``(turn away from the gyro
        (E,) rad, the disturbance test passed (E,))`` (:func:`pdr_core.model.fusion.compass_less_gyro_rad`), else
        None. Called on the pieces in order (the turn's running sum goes on from piece to piece)."""
        ends_run, _ = self._piece_ends(piece.r0, piece.n)
        compass = self._compass_window(runs, cfg)
        out = []
        for b, (run, s, k) in enumerate(zip(runs, piece.rows, piece.k)):
            gyro, acc, grav, q, k_run = run_rows(s, k, piece.r0, piece.n)
            loc = None if ends_run is None else ends_run - piece.r0 + k_run
            ends, y, noise, R_il = fusion.network_measurements(self.adapter, gyro, acc, grav, cfg, s.rate_hz, run.bg0_rad_s, loc)
            e = ends - k_run + piece.r0
            c = None
            if compass and run.heading and q is not None:
                turn = fusion.compass_less_gyro_rad(gyro, q, s.rate_hz, run.bg0_rad_s, k_run, run.compass_before if piece.r0 > 0 else None)
                run.compass_before = float(turn[piece.lens[b] - 1])
                c = (turn[ends - k_run], ~fusion.heading_disturbed(gyro, q, ends, s.rate_hz, run.bg0_rad_s, cfg))
            out.append((e, y, noise, R_il, e - piece.r0 < piece.lens[b], c))
        return out

    def measure(self, runs: list[VelocityRun], piece: Piece, cfg: FilterConfig) -> Measurements:
        """The updates of each recording at the piece's window ends (:func:`pdr_core.model.fusion.recording_updates`
        on :func:`run_rows`; the network's measurements :meth:`look_ahead` left for the piece, where it ran), in one
        :class:`~pdr_core.model.velocity.LearnedVelocity` with its aids (:func:`pdr_core.model.fusion.velocity_model`)."""
        n, r0 = piece.n, piece.r0
        ends_run, n_e = self._piece_ends(r0, n)
        recs = []
        for run, s, k, L in zip(runs, piece.rows, piece.k, piece.lens):
            gyro, acc, grav, q, k_run = run_rows(s, k, r0, n)
            net = None  # the piece's own network measurements, at its updates (NetworkAhead)
            if run.network is not None:
                net = (run.network[0] - r0 + k_run, *run.network[1:])
            ends, rec = fusion.recording_updates(
                self.adapter, gyro, acc, grav, cfg, s.rate_hz, run.bg0_rad_s, ends=None if ends_run is None else ends_run - r0 + k_run,
                q_device_wxyz=q, heading=run.heading, n_e=n_e, history=run.history, network=net, n_samples=k_run + L, compass=run.compass,
            )
            recs.append(rec)
        if ends_run is None:
            ends_run = ends  # a run's start: the adapter's ends, the same for every recording (k_run = 0, m = n)
        valid = np.stack([ends_run - r0 < L for L in piece.lens])  # no update past a recording's end, in the padding
        gated = None if all(r.yaw_gated_run is None for r in runs) else np.array([r.yaw_gated_run or 0 for r in runs])
        model, noise = fusion.velocity_model(
            ends_run, recs, np.array([r.yaw0_rad for r in runs]), valid, n, cfg, np.array([r.heading for r in runs]), noise_ends=ends_run - r0, yaw_gated_run=gated
        )
        return Measurements(noise, model, recs, valid, ends_run)

    def record(self, runs: list[VelocityRun], piece: Piece, meas: Measurements, v_w: np.ndarray) -> None:
        """The piece's updates, aids, samples and speeds counted; the consistency test's speeds and the heading
        gate's count kept for the next piece."""
        rows = meas.ends - piece.r0
        yaw = meas.model.yaw
        for b, run in enumerate(runs):
            if run.counts is None:
                run.counts = self._counts(run, meas.ends)
            c, ok = run.counts, meas.valid[b]
            c.add_updates(meas.updates[b], ok)
            c.add_aids(meas.model, b)
            c.add_samples(piece.lens[b], piece.clipped(b))
            c.add_speeds(v_w[b, rows[ok]])
            run.history = meas.updates[b].history
            if yaw is not None:
                run.yaw_gated_run = int(yaw.gated_run[b])

    def _counts(self, run: VelocityRun, ends: np.ndarray | None) -> fusion.FusionCounts:
        dt_s = fusion.update_interval_s(self.adapter, ends, run.rate_hz)
        return fusion.FusionCounts(run.heading_reference, run.heading, run.speed_source, dt_s)

    def summary(self, run: VelocityRun) -> dict:
        """:meth:`pdr_core.model.fusion.FusionCounts.summary` of the run."""
        return (run.counts if run.counts is not None else self._counts(run, None)).summary()


class NetworkAhead:
    """The velocity mode's look-ahead over B runs: :meth:`feed` takes their pieces in order with the network's
    measurements of each (:meth:`VelocityMode.network_of`); :meth:`ready` hands the pieces back in order, each with
    ``run.network`` set to its measurements, directions held steady as over the whole run
    (:func:`pdr_core.model.fusion.steady_directions`, bit for bit: the running sums of
    :func:`pdr_core.model.direction.phone_sums` carried from piece to piece), and ``run.compass`` to the phone's heading
    held steady against its gyro (:func:`pdr_core.model.fusion.compass_turn_rad` on the running sums of
    :func:`pdr_core.model.fusion.compass_sums`, ``cfg.yaw_aid_window_s``), once the updates within the longer window
    after its last are measured or the run has ended. Only the sums from the window before the next piece to hand on
    are kept, so a recording's buffer spans at most twice the window and two pieces of updates (:attr:`peak`),
    whatever the run's length. The updates in a batch's padding neither move nor count."""

    def __init__(self, mode: VelocityMode, runs: list[VelocityRun], cfg: FilterConfig) -> None:
        self.mode, self.runs, self.cfg = mode, runs, cfg
        self.half: int | None = None  # the direction window's half-width in updates (fusion.direction_half_width)
        self.half_compass = 0  # the heading's window's, in updates
        self.pending: deque = deque()  # (piece, its network_of, each recording's run update number of its first)
        self.first = [0] * len(runs)  # each buffer's row 0: the sum of the run's first ``first`` updates
        self.sums = [np.zeros((1, SUM_COLUMNS)) for _ in runs]  # (K + 1, 5) each recording's running sums (phone_sums)
        self.compass = [np.zeros((1, fusion.COMPASS_SUM_COLUMNS)) for _ in runs]  # (K + 1, 2) (compass_sums)
        self.peak = 0  # the most updates one recording's buffer spanned so far

    def _count(self, b: int) -> int:
        """Recording ``b``'s updates measured so far (none in padding)."""
        return self.first[b] + len(self.sums[b]) - 1

    def feed(self, piece: Piece, meas: list[tuple]) -> None:
        """``piece`` (the runs' next) and its network measurements (:meth:`VelocityMode.network_of`) taken, their
        sums buffered."""
        if self.half is None:
            dt_s = fusion.update_interval_s(self.mode.adapter, meas[0][0], self.runs[0].rate_hz)
            self.half = fusion.direction_half_width(self.mode.adapter, meas[0][0], self.cfg, self.runs[0].rate_hz)
            self.half_compass = half_width_updates(self.cfg.yaw_aid_window_s, dt_s)
        g0 = [self._count(b) for b in range(len(self.runs))]
        for b, (_, y, _, R_il, inside, compass) in enumerate(meas):
            cs = self.sums[b]
            self.sums[b] = np.concatenate([cs, phone_sums(y[inside], R_il[inside], before=cs[-1])[1:]])
            hs = self.compass[b]
            add = np.zeros((int(inside.sum()), fusion.COMPASS_SUM_COLUMNS)) if compass is None else fusion.compass_sums(compass[0][inside], compass[1][inside], before=hs[-1])[1:]
            self.compass[b] = np.concatenate([hs, add])
        self.peak = max(self.peak, max(len(cs) - 1 for cs in self.sums))
        self.pending.append((piece, meas, g0))

    def ready(self, ended: bool):
        """The fed pieces whose updates have the windows after them measured (all that are left once ``ended``:
        no piece comes after), in order, each with ``run.network`` and ``run.compass`` set; the buffers then keep
        only the sums from the windows before the next."""
        h, hc = self.half, self.half_compass
        ahead = max(h, hc)
        while self.pending:
            piece, meas, g0 = self.pending[0]
            g1 = [g + int(m[4].sum()) for g, m in zip(g0, meas)]
            if not ended and any(g + ahead > self._count(b) for b, g in enumerate(g1)):
                return
            self.pending.popleft()
            for b, (run, (e, y, noise, R_il, inside, compass)) in enumerate(zip(self.runs, meas)):
                cs, i0 = self.sums[b], self.first[b]
                idx = np.arange(g0[b], g1[b])
                if h > 0:
                    y[inside] = directions_of_sums(y[inside], R_il[inside], window_sums(cs, idx, h, self._count(b), i0), self.cfg.flat_forward_weight)
                run.network = (e, y, noise, R_il)
                run.compass = None
                if compass is not None:
                    turn = np.zeros(len(e))
                    turn[inside] = fusion.compass_turn_rad(compass[0][inside], window_sums(self.compass[b], idx, hc, self._count(b), i0))
                    run.compass = (turn, compass[1])
                drop = max(0, g1[b] - ahead - i0)
                self.sums[b], self.compass[b], self.first[b] = cs[drop:], self.compass[b][drop:], i0 + drop
            yield piece


# the modes by name (``--mode``, a model's contract ``mode``), the default first
MODES: dict[str, type[MeasurementMode]] = {"velocity": VelocityMode, "paper": PaperMode}


def mode_class(mode) -> type[MeasurementMode]:
    """The class of the mode named ``mode`` (a mode class or object: its own); ValueError for an unknown name."""
    if isinstance(mode, MeasurementMode):
        return type(mode)
    if isinstance(mode, type) and issubclass(mode, MeasurementMode):
        return mode
    try:
        return MODES[mode]
    except (KeyError, TypeError):
        raise ValueError(f"unknown filter mode {mode!r} (known: {', '.join(MODES)})") from None


def mode_of(adapter) -> MeasurementMode:
    """The mode of a run with ``adapter``, from the mode it declares (``adapter.mode``: the constant adapter's
    "paper", a model's from its contract); a mode object is returned as it is."""
    if isinstance(adapter, MeasurementMode):
        return adapter
    return mode_class(adapter.mode)(adapter)
