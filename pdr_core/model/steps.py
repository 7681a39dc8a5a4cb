"""The step measurement: the walker's speed from the steps the accelerometer shows, window by window.

At each velocity update (a window end ``e``), the last ``step_window_s`` seconds of the accelerometer are looked at
on their own, as the network's windows are (so a recording run whole or in pieces gives the same numbers):

1. the step signal is the specific-force magnitude ``|a|`` minus its window mean (whatever the carry: held in
   front, texting, phoning, pockets, swinging hand, running), low-passed by a Hann window of
   :data:`STEP_LOWPASS_S` (a length in seconds: the same at every rate);
2. a step is a sample that is the largest within ``STEP_MIN_INTERVAL_S`` on either side, at least
   ``STEP_MIN_PEAK_M_S2`` above the window mean and ``STEP_MIN_SWING_M_S2`` above the lowest value of the
   preceding :data:`TROUGH_S` (the thresholds of the step-and-heading baseline); peaks in the last
   :data:`EDGE_S` of the window, whose neighbourhood is not yet seen, are not counted;
3. with at least two steps the cadence is ``(n - 1) / (t_last - t_first)`` and the step length Weinberg's rule
   ``K mean((a_max - a_min)^(1/4))`` (``FilterConfig.step_weinberg_k``, fitted on training walks:
   ``scripts/fit_step_length.py``); the speed is their product, with the standard deviation
   ``step_speed_std_m_s + step_speed_rel_std * speed``;
4. no step and a still accelerometer (standard deviation of ``|a|`` under :data:`STILL_STD_M_S2`): the walker
   stands, the horizontal velocity is zero (``step_still_std_m_s``); anything else (one step, motion without a
   walking rhythm) gives no measurement.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import convolve1d, maximum_filter1d, minimum_filter1d

# the step thresholds, shared with the step-and-heading baseline (pdr_core.evaluation.baselines)
STEP_LOWPASS_S = 0.25  # length of the Hann smoothing window of the step signal (-6 dB near 4 Hz)
STEP_MIN_INTERVAL_S = 0.3  # at most about 3.3 steps per second
STEP_MIN_PEAK_M_S2 = 0.6  # a step peak rises at least this far above 1 g (here: above the window's mean)
STEP_MIN_SWING_M_S2 = 1.0  # and swings at least this much from the preceding trough

TROUGH_S = 0.6  # the trough of a step is looked for this far before its peak (one step at 1.7 steps/s)
EDGE_S = 0.15  # peaks this close to the window's end are not counted (their right-hand neighbours are unseen)
STILL_STD_M_S2 = 0.25  # a window whose |a| varies less than this (std) is a phone at rest
CADENCE_HZ = (0.5, 4.0)  # steps per second a walk or run can have; outside: no walking rhythm
_CHUNK = 256  # windows analysed at once (bounds the temporaries: some ten (256, W) arrays, 0.8 MB each at 200 Hz)


@dataclass(frozen=True)
class StepWindows:
    """The step measurement at E window ends (arrays (E,))."""

    speed_m_s: np.ndarray  # the walker's speed over the window (0 when still); NaN: no measurement
    std_m_s: np.ndarray  # its standard deviation; NaN: no measurement
    n_steps: np.ndarray  # steps counted in the window (int)
    cadence_hz: np.ndarray  # steps per second (NaN with fewer than two steps)
    walking: np.ndarray  # bool: a walking rhythm (speed from the steps)
    still: np.ndarray  # bool: the phone at rest (zero velocity)

    @classmethod
    def empty(cls) -> "StepWindows":
        z = np.zeros(0)
        return cls(z, z, np.zeros(0, dtype=np.int64), z, np.zeros(0, dtype=bool), np.zeros(0, dtype=bool))


def _hann(rate_hz: float, length_s: float) -> np.ndarray:
    m = max(3, int(round(length_s * rate_hz)) | 1)
    w = np.hanning(m + 2)[1:-1]
    return w / w.sum()


def step_windows(acc_m_s2: np.ndarray, ends: np.ndarray, rate_hz: float, cfg) -> StepWindows:
    """The step measurement (:class:`StepWindows`) of the windows of ``cfg.step_window_s`` ending at ``ends``
    (indices into ``acc_m_s2`` (N, 3), the accelerometer with gravity, m/s^2). Samples before the first repeat
    it (a phone at rest before the recording), as the network's windows."""
    acc = np.asarray(acc_m_s2, dtype=float)
    ends = np.asarray(ends, dtype=np.int64)
    E_ = len(ends)
    if E_ == 0:
        return StepWindows.empty()
    rate = float(rate_hz)
    W = max(8, int(round(cfg.step_window_s * rate)))
    mag = np.linalg.norm(acc, axis=1)
    kern = _hann(rate, STEP_LOWPASS_S)
    gap = max(1, int(round(STEP_MIN_INTERVAL_S * rate)))
    trough = max(2, int(round(TROUGH_S * rate)))
    edge = max(1, int(round(EDGE_S * rate)))
    out = {k: np.empty(E_) for k in ("speed", "std", "cad")}
    n_steps = np.zeros(E_, dtype=np.int64)
    still = np.zeros(E_, dtype=bool)
    walking = np.zeros(E_, dtype=bool)
    # the windows (E, W), a view: before the first sample, copies of it
    windows = np.lib.stride_tricks.sliding_window_view(np.concatenate([np.full(W - 1, mag[0]), mag]), W)
    for s0 in range(0, E_, _CHUNK):
        e = ends[s0 : s0 + _CHUNK]
        x = windows[e]  # (e, W)
        sd = x.std(axis=1)
        x = x - x.mean(axis=1, keepdims=True)
        sm = convolve1d(x, kern, axis=1, mode="nearest")
        peak = (sm >= maximum_filter1d(sm, size=2 * gap + 1, axis=1, mode="nearest")) & (sm >= STEP_MIN_PEAK_M_S2)
        peak[:, 1:] &= sm[:, 1:] > sm[:, :-1]  # the first sample of a plateau only
        peak[:, W - edge :] = False
        peak[:, 0] = False
        # lowest value of the TROUGH samples before each one (origin: the window looks backwards)
        low = minimum_filter1d(sm, size=trough, axis=1, mode="nearest", origin=(trough - 1) // 2)
        swing = sm - low
        del low
        peak &= swing >= STEP_MIN_SWING_M_S2
        n = peak.sum(axis=1)
        first = np.where(n > 0, np.argmax(peak, axis=1), 0)
        last = np.where(n > 0, W - 1 - np.argmax(peak[:, ::-1], axis=1), 0)
        span_s = (last - first) / rate
        # Weinberg's term of the steps: the fourth root of their swings (taken where there is a step only; the
        # sum over the whole window, zeros elsewhere, as the same numbers in the same order)
        quart = np.zeros(peak.shape)
        quart[peak] = np.maximum(swing[peak], 0.0) ** 0.25
        with np.errstate(invalid="ignore", divide="ignore"):
            cad = np.where(n >= 2, (n - 1) / np.where(span_s > 0, span_s, np.nan), np.nan)
            quart = quart.sum(axis=1) / np.maximum(n, 1)
        length = cfg.step_weinberg_k * quart
        walk = (n >= 2) & (cad >= CADENCE_HZ[0]) & (cad <= CADENCE_HZ[1])
        st = (n == 0) & (sd < STILL_STD_M_S2)
        sp = np.where(walk, cad * length, np.where(st, 0.0, np.nan))
        std = np.where(walk, cfg.step_speed_std_m_s + cfg.step_speed_rel_std * np.nan_to_num(sp), np.where(st, cfg.step_still_std_m_s, np.nan))
        sl = slice(s0, s0 + len(e))
        out["speed"][sl], out["std"][sl], out["cad"][sl] = sp, std, cad
        n_steps[sl], still[sl], walking[sl] = n, st, walk
    return StepWindows(out["speed"], out["std"], n_steps, out["cad"], walking, still)
