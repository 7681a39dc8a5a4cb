"""What the plot and the report show of an estimate stream: the speed smoothed over a stride, and a decimation that
keeps a bounded number of samples of a stream of unknown length. NumPy only; for display, never for the numbers.

The speed smoother (``docs/outputs.md``, "The speed shown")
------------------------------------------------------------
The horizontal speed of a phone carried by a walker swings within every stride: a phone in a pocket or a swinging
hand moves once per stride (about 0.85 Hz on the demo walk), a held one once per step (twice as fast). What is shown
is the centred moving average of the horizontal speed ``|v_xy|`` over :data:`SPEED_WINDOW_S` (1.2 s, one stride,
two steps, at a usual cadence of 1.7 steps/s): it nulls a swing whose period is the window and divides the gait band
(0.6-3 Hz) of the demo walk's speed by 14 (``scripts/report_figures.py``). Near the ends of the run and around non-finite samples the window holds
fewer samples (the mean of the finite ones in it). A one-step window would leave the stride swing of a phone in a
pocket. :func:`centred_mean` does it on a whole array, :class:`CentredMean` on a stream of pieces (the same numbers).
"""

from __future__ import annotations

import numpy as np

SPEED_WINDOW_S = 1.2  # the speed shown: centred moving average over one stride (two steps)
MIN_WALK_SPEED_M_S = 0.2  # below this smoothed speed the walking direction is not shown (standing)


def window_samples(rate_hz: float, window_s: float = SPEED_WINDOW_S) -> int:
    """The odd number of samples ``2h + 1`` nearest to ``window_s`` at ``rate_hz`` (at least 1)."""
    h = int(round(0.5 * (float(window_s) * float(rate_hz) - 1.0)))
    return 2 * max(0, h) + 1


def _window_sums(x: np.ndarray, h: int, rows: slice | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Sums and counts of the finite values of ``x`` (N, ...) in the windows ``[i - h, i + h]`` clipped to the
    array, for the ``rows`` i (all by default)."""
    ok = np.isfinite(x)
    pad = ((h + 1, h),) + ((0, 0),) * (x.ndim - 1)
    # cumulative sums with h (+1) copies of the first (zero) and last values around them: window i is
    # c[i + 2h + 1] - c[i], the window clipped at the ends
    c = np.pad(np.cumsum(np.where(ok, x, 0.0), axis=0), pad, mode="edge")
    k = np.pad(np.cumsum(ok, axis=0, dtype=np.int64), pad, mode="edge")
    c[: h + 1] = 0.0
    k[: h + 1] = 0
    a, b, _ = (rows or slice(0, len(x))).indices(len(x))
    return c[a + 2 * h + 1 : b + 2 * h + 1] - c[a:b], k[a + 2 * h + 1 : b + 2 * h + 1] - k[a:b]


def centred_mean(x: np.ndarray, n_window: int) -> np.ndarray:
    """Centred moving average of ``x`` (N,) or (N, k) over ``n_window`` (odd) samples, of the finite values in each
    window, the window clipped at the ends; NaN where a window holds no finite value."""
    x = np.asarray(x, dtype=float)
    h = (int(n_window) - 1) // 2
    s, k = _window_sums(x, h)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(k > 0, s / np.maximum(k, 1), np.nan)


class CentredMean:
    """:func:`centred_mean` over a stream given in pieces: the same numbers as on the whole array.

    ``push(x)`` returns the averages that are complete so far (each needs the ``h`` samples after it), ``finish()``
    the rest; each returns ``(first_index, values)``, the index of the first value in the whole stream.
    """

    def __init__(self, n_window: int) -> None:
        self.h = (int(n_window) - 1) // 2
        self._buf: np.ndarray | None = None  # the last samples: up to 2h, the window of the next output
        self._buf0 = 0  # stream index of _buf[0]
        self._next = 0  # stream index of the next output

    def _emit(self, upto: int) -> tuple[int, np.ndarray]:
        """The outputs ``_next .. upto - 1`` from the buffer; keeps what later outputs need."""
        buf, b0, h = self._buf, self._buf0, self.h
        n_seen = b0 + len(buf)
        first = self._next
        # windows clipped at the buffer's ends: the stream's windows for the outputs whose window lies in the
        # buffer (or past its end)
        s, k = _window_sums(buf, h, slice(first - b0, upto - b0))
        with np.errstate(invalid="ignore", divide="ignore"):
            out = np.where(k > 0, s / np.maximum(k, 1), np.nan)
        self._next = upto
        keep_from = max(b0, min(upto, n_seen) - h)  # the next output's window starts at upto - h
        self._buf = buf[keep_from - b0 :]
        self._buf0 = keep_from
        return first, out

    def push(self, x: np.ndarray) -> tuple[int, np.ndarray]:
        x = np.asarray(x, dtype=float)
        self._buf = x.copy() if self._buf is None else np.concatenate([self._buf, x])
        n_seen = self._buf0 + len(self._buf)
        return self._emit(max(self._next, n_seen - self.h))

    def finish(self) -> tuple[int, np.ndarray]:
        if self._buf is None:
            return 0, np.empty(0)
        return self._emit(self._buf0 + len(self._buf))


def speed_h(v_w: np.ndarray) -> np.ndarray:
    """Horizontal speed ``|v_xy|`` (N,) m/s of world velocities (N, 2|3)."""
    v = np.asarray(v_w, dtype=float)
    return np.sqrt(v[:, 0] * v[:, 0] + v[:, 1] * v[:, 1])


class Decimator:
    """Every ``stride``-th sample of a stream of unknown length, in bounded memory: at most ``2 max_points`` samples
    are kept while it runs; whenever more would be, every other one is dropped and the stride doubles. ``result()``
    thins once more to at most ``max_points``. The samples kept are those whose index in the whole stream is a
    multiple of the final stride, so two decimators that saw the same number of samples keep the same indices."""

    def __init__(self, max_points: int) -> None:
        self.max_points = max(2, int(max_points))
        self.stride = 1
        self.final_stride = 1  # set by result()
        self.n_seen = 0
        self._parts: dict[str, list[np.ndarray]] = {}
        self._n_kept = 0

    def add(self, first_index: int, fields: dict[str, np.ndarray]) -> None:
        """Samples ``first_index ..`` of the stream (each field (L, ...)); the pieces must follow each other."""
        L = len(next(iter(fields.values())))
        if first_index != self.n_seen:
            raise ValueError(f"piece starts at sample {first_index}, expected {self.n_seen}")
        sl = slice((-first_index) % self.stride, None, self.stride)
        for k, a in fields.items():
            self._parts.setdefault(k, []).append(np.array(np.asarray(a)[sl]))  # a copy: no view keeps the piece alive
        self._n_kept += len(range(L)[sl])
        self.n_seen += L
        while self._n_kept > 2 * self.max_points:
            self._halve()

    def _halve(self) -> None:
        # kept indices are multiples of the stride from 0: keep every other one (the multiples of twice it)
        joined = {k: np.concatenate(v)[::2] for k, v in self._parts.items()}
        self._parts = {k: [v] for k, v in joined.items()}
        self._n_kept = len(next(iter(joined.values()))) if joined else 0
        self.stride *= 2

    def result(self) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """The stream indices kept (M,) and each field's rows there, M <= ``max_points``."""
        joined = {k: np.concatenate(v) for k, v in self._parts.items()}
        idx = np.arange(0, self.n_seen, self.stride)
        f = max(1, int(np.ceil(len(idx) / self.max_points)))
        self.final_stride = self.stride * f  # the samples returned are every final_stride-th
        return idx[::f], {k: v[::f] for k, v in joined.items()}


def yaw_deg_of_q(q_wxyz: np.ndarray) -> np.ndarray:
    """Yaw (deg) of the phone's x axis on the horizontal plane, ``atan2(R[1,0], R[0,0])``, from w x y z."""
    w, x, y, z = (q_wxyz[:, i] for i in range(4))
    return np.degrees(np.arctan2(2.0 * (x * y + w * z), 1.0 - 2.0 * (y * y + z * z)))


def reference_display(gt, t0_s: float, max_points: int = 12_000):
    """What a page draws of a dense reference: positions on its own samples, and its horizontal speed and walking
    direction smoothed like the estimate's (:data:`pdr_core.io.display.SPEED_WINDOW_S`), decimated.

    Returns a dict: ``t`` (M,) s since ``t0_s``, ``x``, ``y`` (M,) m, ``speed`` (M,) m/s, ``walk_deg`` (M,)
    (NaN below :data:`pdr_core.io.display.MIN_WALK_SPEED_M_S`), ``yaw_deg`` (M,) the phone's yaw."""
    ok = np.asarray(gt.valid, dtype=bool)
    t = np.asarray(gt.t_s, dtype=float)
    p = np.where(ok[:, None], gt.p_m, np.nan)
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    # the velocity on the reference's own samples (central differences; NaN next to a missing sample)
    v = np.full((len(t), 2), np.nan)
    if len(t) > 2:
        v[1:-1] = (p[2:, :2] - p[:-2, :2]) / (t[2:] - t[:-2])[:, None]
    n_win = window_samples(1.0 / dt)
    speed = centred_mean(np.hypot(v[:, 0], v[:, 1]), n_win)
    vs = centred_mean(v, n_win)
    walk = np.degrees(np.arctan2(vs[:, 1], vs[:, 0]))
    walk[~(speed >= MIN_WALK_SPEED_M_S)] = np.nan
    yaw = yaw_deg_of_q(np.where(ok[:, None], gt.q_wxyz, np.nan)) if gt.q_wxyz is not None else np.full(len(t), np.nan)
    sl = slice(None, None, max(1, int(np.ceil(len(t) / max(1, max_points)))))
    return {"t": t[sl] - t0_s, "x": p[sl, 0], "y": p[sl, 1], "speed": speed[sl], "walk_deg": walk[sl], "yaw_deg": yaw[sl]}
