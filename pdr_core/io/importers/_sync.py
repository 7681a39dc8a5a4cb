"""Shared reading and synchronisation for the importers.

Asynchronous sensor streams are cleaned (duplicate stamps removed, decreasing time refused), then
interpolated onto one uniform clock over the span where every needed stream exists: linearly for
vectors, by slerp for orientations. Gaps longer than :data:`GAP_S` are reported.

Text files are read as published: a UTF-8 byte-order mark, CRLF line ends and empty lines (trailing or
not) change nothing. Accelerometer samples at the sensor's range are found from the data
(:func:`clipped_samples`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pdr_core.config import DEFAULT_RATE_HZ, GRAVITY_M_S2  # noqa: F401 - the importers take them from here
from pdr_core.errors import InputError
from pdr_core.filter.lie import quat_mul, quat_slerp, quat_to_rot

GAP_S = 0.1  # a hole in a stream longer than this is reported
MAX_GAP_S = 0.5  # a hole in a sensor stream longer than this is not bridged by interpolation (gap_free_span)
MAX_SPAN_S = 2 * 86400.0  # a longer recording means a time column that is not in seconds (ms, ns)


@dataclass
class SyncReport:
    """What synchronisation found: removed duplicate stamps and gaps, per stream."""

    duplicates: dict[str, int] = field(default_factory=dict)
    gaps: dict[str, list[tuple[float, float]]] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)  # columns not used, and why (one phrase each)

    def summary(self) -> str:
        parts = [f"{k}: {n} duplicate stamps removed" for k, n in self.duplicates.items() if n]
        parts += [f"{k}: {len(g)} gap(s), longest {max(b - a for a, b in g):.2f} s" for k, g in self.gaps.items() if g]
        parts += self.notes
        return "; ".join(parts)


def read_table(
    path: "str | os.PathLike[str]", ncols: int, *, delimiter: str | None = None, min_rows: int = 2, empty_as_nan: bool = False
) -> np.ndarray:
    """Read a numeric text table with at least ``ncols`` columns; return (rows, ncols) float64.

    A UTF-8 byte-order mark, CRLF line ends and empty lines are accepted; ``NaN`` cells read as NaN, and with
    ``empty_as_nan`` so do empty cells (``1,,3``). Raises :class:`InputError` for a missing or empty file,
    non-numeric content or too few columns.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(path, "no such file")
    if path.is_dir():
        raise InputError(path, "is a folder, not a data file")
    try:
        with open(path, "r", encoding="utf-8-sig", errors="strict") as fh:
            rows = [ln for ln in fh if ln.strip() and not ln.lstrip().startswith("#")]
    except UnicodeDecodeError:
        raise InputError(path, "not a text file") from None
    if not rows:
        raise InputError(path, "file is empty")
    split = (lambda s: s.split(delimiter)) if delimiter else (lambda s: s.split())
    first = split(rows[0])
    try:
        [float(v) for v in first]
    except ValueError:
        rows = rows[1:]  # a header line
        if not rows:
            raise InputError(path, "file holds a header but no data")
    cells = [split(r) for r in rows]
    short = [i for i, c in enumerate(cells) if len(c) < ncols]
    if short:
        raise InputError(path, f"expected at least {ncols} columns, found {len(cells[short[0]])} (data row {short[0] + 1})")
    try:
        if empty_as_nan:
            data = np.array([[float(v) if v.strip() else np.nan for v in c[:ncols]] for c in cells], dtype=float)
        else:
            data = np.array([[float(v) for v in c[:ncols]] for c in cells], dtype=float)
    except ValueError as e:
        raise InputError(path, f"non-numeric value ({e})") from None
    if len(data) < min_rows:
        raise InputError(path, f"has {len(data)} data row(s); at least {min_rows} are needed")
    return data


def clean_stream(path, name: str, t: np.ndarray, x: np.ndarray, report: SyncReport | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Drop rows with repeated stamps (keep the first), refuse time that goes backwards or is not finite.

    ``t`` (N,) s and ``x`` (N, ...) are the stream's time column and values; returns them without the
    repeated rows. Duplicates and gaps longer than :data:`GAP_S` go into ``report``. Raises
    :class:`InputError` (naming ``path`` and the stream) for anything unusable.
    """
    try:
        t = np.asarray(t, dtype=float)
        x = np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        raise InputError(path, f"{name}: time column or values are not numeric") from None
    if t.ndim != 1 or x.ndim < 1 or len(x) != len(t):
        raise InputError(path, f"{name}: time column ({t.shape}) and values ({x.shape}) do not have one row per stamp")
    if len(t) < 2:
        raise InputError(path, f"{name}: fewer than 2 time stamps")
    if not np.all(np.isfinite(t)):
        i = int(np.argmax(~np.isfinite(t)))
        raise InputError(path, f"{name}: time column has non-finite values (first at row {i})")
    dt = np.diff(t)
    if np.any(dt < 0):
        i = int(np.argmax(dt < 0)) + 1
        raise InputError(path, f"{name}: time goes backwards at row {i} ({t[i - 1]:.6f} -> {t[i]:.6f} s)")
    keep = np.concatenate([[True], dt > 0])
    if report is not None:
        report.duplicates[name] = int(np.sum(~keep))
    t, x = t[keep], x[keep]
    if len(t) < 2:
        raise InputError(path, f"{name}: fewer than 2 distinct time stamps")
    if report is not None:
        d = np.diff(t)
        big = np.nonzero(d > GAP_S)[0]
        report.gaps[name] = [(float(t[i]), float(t[i + 1])) for i in big]
    return t, x


def uniform_clock(path, spans: dict[str, tuple[float, float]], rate_hz: float) -> np.ndarray:
    """A uniform clock at ``rate_hz`` over the intersection of the streams' spans (start of the latest
    stream to end of the earliest)."""
    if not (np.isfinite(rate_hz) and rate_hz > 0):
        raise InputError(None, f"rate must be a positive number of Hz, not {rate_hz}")
    if not spans or not all(np.isfinite(a) and np.isfinite(b) for a, b in spans.values()):
        raise InputError(path, "the sensor streams have no finite time span")
    t0 = max(a for a, _ in spans.values())
    t1 = min(b for _, b in spans.values())
    if t1 - t0 < 2.0 / rate_hz:
        desc = ", ".join(f"{k} {a:.3f}-{b:.3f} s" for k, (a, b) in spans.items())
        raise InputError(path, f"the sensor streams do not overlap in time ({desc})")
    if t1 - t0 > MAX_SPAN_S:
        raise InputError(path, f"the recording would span {t1 - t0:.4g} s (over {MAX_SPAN_S / 86400:g} days): is the time column in seconds?")
    n = int(np.floor((t1 - t0) * rate_hz + 1e-9)) + 1
    return t0 + np.arange(n) / rate_hz


def interp_linear(t_query: np.ndarray, t: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Linear interpolation of (M, k) samples onto ``t_query`` (clamped at the ends)."""
    x = np.asarray(x, dtype=float)
    return np.stack([np.interp(t_query, t, x[:, j]) for j in range(x.shape[1])], axis=1)


def interp_quat(t_query: np.ndarray, t: np.ndarray, q_wxyz: np.ndarray) -> np.ndarray:
    """Slerp of (M, 4) w x y z quaternions onto ``t_query``."""
    return quat_slerp(t_query, t, q_wxyz)


def derive_acc_lin(acc_m_s2: np.ndarray, q_wi_wxyz: np.ndarray, g_m_s2: float = GRAVITY_M_S2) -> np.ndarray:
    """Gravity-free acceleration from the specific force and world-from-phone orientation (z up):
    ``acc - R_wi^T [0, 0, g]``."""
    R = quat_to_rot(q_wi_wxyz)
    g_i = np.einsum("nji,j->ni", R, np.array([0.0, 0.0, g_m_s2]))
    return np.asarray(acc_m_s2, dtype=float) - g_i


def gap_free_span(streams: dict[str, np.ndarray], max_gap_s: float) -> tuple[float, float]:
    """The longest interval inside the common span of ``streams`` (name -> increasing times, s) in which no
    stream has a hole longer than ``max_gap_s``: interpolation never bridges a longer hole."""
    lo = max(float(t[0]) for t in streams.values())
    hi = min(float(t[-1]) for t in streams.values())
    holes = []
    for t in streams.values():
        big = np.nonzero(np.diff(t) > max_gap_s)[0]
        holes += [(float(t[i]), float(t[i + 1])) for i in big]
    edges = [lo]
    for a, b in sorted(holes):
        if b <= edges[-1] or a >= hi:
            continue
        edges += [max(a, edges[-1]), b]
    edges.append(hi)
    pieces = [(edges[k], edges[k + 1]) for k in range(0, len(edges) - 1, 2)]
    return max(pieces, key=lambda ab: ab[1] - ab[0])



def held_rows(x: np.ndarray) -> np.ndarray:
    """(N,) True where a row of ``x`` (N, k) repeats the previous row's values exactly: a value held by the logger
    while the sensor delivered nothing new."""
    x = np.asarray(x, dtype=float)
    return np.concatenate([[False], np.all(x[1:] == x[:-1], axis=1)]) if len(x) else np.zeros(0, bool)


def bridge_held_orientation(t_s: np.ndarray, q_wxyz: np.ndarray, held: np.ndarray, gyro_rad_s: np.ndarray) -> tuple[np.ndarray, int, float]:
    """Replace the held (stale) rows of an orientation stream by the gyro's rotation from the last fresh row,
    corrected so that it meets the next fresh row.

    Over a hold from fresh row ``a`` to fresh row ``b``: ``R(t) = R_a G(a, t) Exp(u phi)`` with ``G(a, t)`` the
    gyro's rotation from ``t_a`` to ``t`` (trapezoidal rule over the rows), ``u = (t - t_a) / (t_b - t_a)`` and
    ``phi = Log((R_a G(a, t_b))^T R_b)``; a hold at the end of the stream is the gyro's rotation alone.

    ``t_s`` (N,) s, ``q_wxyz`` (N, 4) world-from-phone, ``held`` (N,) bool (:func:`held_rows`), ``gyro_rad_s``
    (N, 3) at the same times. Returns the orientation (N, 4), the number of rows replaced and the longest hold (s).
    """
    from scipy.spatial.transform import Rotation


    t_s = np.asarray(t_s, dtype=float)
    q = np.array(q_wxyz, dtype=float, copy=True)
    held = np.asarray(held, dtype=bool).copy()
    held[0] = False
    if not held.any():
        return q, 0, 0.0
    n = len(t_s)
    w = np.asarray(gyro_rad_s, dtype=float)
    steps = Rotation.from_rotvec(0.5 * (w[1:] + w[:-1]) * np.diff(t_s)[:, None]).as_quat()[:, [3, 0, 1, 2]]
    # G[k]: the gyro's rotation from row 0 to row k, by a prefix product (log2 N vectorised products)
    G = np.concatenate([[[1.0, 0.0, 0.0, 0.0]], steps])
    d = 1
    while d < n:
        G[d:] = quat_mul(G[:-d], G[d:])
        d *= 2
    fresh = np.flatnonzero(~held)
    a = fresh[np.searchsorted(fresh, np.arange(n), side="right") - 1]  # the last fresh row at or before each row
    nxt = np.searchsorted(fresh, np.arange(n), side="left")
    b = np.where(nxt < len(fresh), fresh[np.minimum(nxt, len(fresh) - 1)], -1)  # the next fresh row (-1: none)
    rows = np.flatnonzero(held)
    Rq = lambda x: Rotation.from_quat(np.asarray(x)[..., [1, 2, 3, 0]])  # noqa: E731
    Ga_inv = Rq(G[a[rows]]).inv()
    pred = Rq(q[a[rows]]) * Ga_inv * Rq(G[rows])
    ends = b[rows] >= 0
    if ends.any():
        ra, rb = a[rows][ends], b[rows][ends]
        meet = Rq(q[ra]) * Rq(G[ra]).inv() * Rq(G[rb])
        phi = (meet.inv() * Rq(q[rb])).as_rotvec()
        u = (t_s[rows][ends] - t_s[ra]) / (t_s[rb] - t_s[ra])
        pred_e = pred[np.flatnonzero(ends)] * Rotation.from_rotvec(u[:, None] * phi)
        out = pred.as_quat()
        out[ends] = pred_e.as_quat()
    else:
        out = pred.as_quat()
    q[rows] = out[:, [3, 0, 1, 2]]
    hold_end = np.where(b[rows] >= 0, t_s[np.maximum(b[rows], 0)], t_s[-1])
    longest = float(np.max(hold_end - t_s[a[rows]]))
    return q, int(held.sum()), longest


# --- clipping ------------------------------------------------------------------------------------------

CLIP_MIN_RAIL_M_S2 = 14.7  # an extreme below 1.5 g is no sensor range (phones measure at least +-2 g)
CLIP_BIN_M_S2 = 0.2  # histogram bins of the top 1 m/s^2 below each extreme
CLIP_PILE_FACTOR = 5.0  # a bin is a pile-up when it holds this many times the density 1-3 m/s^2 below the extreme ...
CLIP_PILE_MIN = 10  # ... and at least this many samples


def clipped_samples(acc_m_s2: np.ndarray) -> tuple[np.ndarray, list[dict[str, float]]]:
    """Accelerometer samples at the sensor's range, found from the data.

    For each axis and sign, the values are histogrammed in bins of :data:`CLIP_BIN_M_S2` over the top 1 m/s^2
    below their extreme. A sensor that saturates piles its samples up there (the Nexus 5 repeats one value,
    19.54-19.55 m/s^2 per axis; the iPhone 4S, whose calibration is applied after the saturation, spreads them
    over 0.1-0.2 g below about 2 g), where an unclipped signal thins out towards its extreme. A bin holding more
    than :data:`CLIP_PILE_FACTOR` times the mean density of the bins 1-3 m/s^2 below the extreme (and at least
    :data:`CLIP_PILE_MIN` samples) is a pile-up; every sample from the lowest such bin to the extreme is
    clipped. Extremes below :data:`CLIP_MIN_RAIL_M_S2` are not a range.

    Parameters
    ----------
    acc_m_s2 : (N, 3) the raw accelerometer samples (specific force, m/s^2), before any interpolation.

    Returns
    -------
    mask : (N,) bool, samples with at least one clipped axis.
    rails : one dict per clipped axis and sign: ``axis`` (0-2), ``sign`` (+1/-1), ``from_m_s2`` (the lowest
        value counted as clipped, in that sign), ``extreme_m_s2``, ``samples``.
    """
    a = np.asarray(acc_m_s2, dtype=float)
    mask = np.zeros(len(a), dtype=bool)
    rails: list[dict[str, float]] = []
    nb = int(round(1.0 / CLIP_BIN_M_S2))
    for j in range(3):
        for sign in (1.0, -1.0):
            x = sign * a[:, j]
            m = float(np.max(x)) if len(x) else -np.inf
            if not m >= CLIP_MIN_RAIL_M_S2:
                continue
            ref = np.sum((x >= m - 3.0) & (x < m - 1.0)) / (2.0 / CLIP_BIN_M_S2)
            edges = m - CLIP_BIN_M_S2 * np.arange(nb, -1, -1.0)
            edges[-1] = np.nextafter(m, np.inf)
            h, _ = np.histogram(x, bins=edges)
            pile = np.flatnonzero(h > max(CLIP_PILE_FACTOR * ref, CLIP_PILE_MIN))
            if len(pile):
                lo = float(edges[pile[0]])
                hit = x >= lo
                mask |= hit
                rails.append({"axis": j, "sign": int(sign), "from_m_s2": round(lo, 4), "extreme_m_s2": round(m, 4), "samples": int(hit.sum())})
    return mask, rails


def mask_on_clock(t_query: np.ndarray, t: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """A per-sample flag of a stream (times ``t``) on another clock: true where either stream sample that a
    linear interpolation at ``t_query`` uses is flagged."""
    t = np.asarray(t, dtype=float)
    mask = np.asarray(mask, dtype=bool)
    i = np.clip(np.searchsorted(t, t_query, side="right"), 1, len(t) - 1)
    exact = t[i - 1] == t_query
    return np.where(exact, mask[i - 1], mask[i - 1] | mask[i])
