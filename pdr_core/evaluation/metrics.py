"""Trajectory metrics of ``docs/method.md`` ("Outputs and metrics"), all on the horizontal plane.

Positions are ``(N, 2)`` or ``(N, 3)`` in metres on a uniform clock ``t_s`` (N,); only x and y are used.
``valid`` (N,) marks the samples where the reference is usable; the reference may hold NaN elsewhere.

- ATE: RMSE of the horizontal position error over the valid samples.
- RTE: RMSE over every window of ``window_s`` (each start sample whose start and end are valid) of the
  horizontal error in relative displacement; a sequence shorter than the window is one window over its
  whole length, the error scaled by ``window_s / duration`` (RoNIN's convention).
- Velocity RMSE from central differences over +-0.5 s; distance travelled with the path sampled once a second.

A sparse reference (waypoints: a few positions a minute, no orientation) has its own metrics, at the waypoint
times: :func:`waypoint_metrics` per recording and :func:`aggregate_waypoint_metrics` per dataset
(``docs/metrics.md``).
"""

from __future__ import annotations

import numpy as np

from pdr_core.evaluation.reference import gt_on_clock

RTE_WINDOW_S = 60.0
RTE_SHORT_WINDOW_S = 10.0
VEL_HALF_WINDOW_S = 0.5
DIST_SAMPLE_S = 1.0

# How each figure is shown in tables and reports (pdr-eval's Markdown, the HTML pages; one place for both): its
# label, with its unit, and how its number is written (FORMATS). "{points}" is what the reference's positions are
# (points_word: waypoints, GPS fixes).
METRIC_TEXT = {
    "ate": ("ATE (m)", "m"),
    "rte": ("RTE over 60 s (m)", "m"),
    "ate_aligned": ("ATE after a 2-D fit (m)", "m"),
    "rte_aligned": ("RTE over 60 s after a 2-D fit (m)", "m"),
    "rte_10s": ("RTE over 10 s (m)", "m"),
    "vel_rmse": ("velocity RMSE (m/s)", "m/s"),
    "dist_err": ("distance error (%, absolute)", "abs_pct"),
    "wp_rmse_aligned": ("RMSE at the {points}, yaw fitted (m)", "m"),
    "wp_rmse_abs": ("RMSE at the {points}, not rotated (m)", "m"),
    "seg_vel_rmse": ("velocity RMSE between {points} (m/s)", "m/s"),
    "wp_p75_aligned": ("75th percentile at the {points}, yaw fitted (m)", "m"),
    "wp_p75_abs": ("75th percentile at the {points}, not rotated (m)", "m"),
    "fit_yaw_rad": ("yaw of the fit (deg)", "deg"),
    "n_wp": ("{points} used", "int"),
    "dist_est_m": ("distance estimated (m)", "m"),
    "dist_ref_m": ("distance of the reference (m)", "m"),
    "duration_s": ("duration (s)", "s"),
    "wp_duration_s": ("first to last of the {points} (s)", "s"),
    "valid_fraction": ("reference valid (%)", "pct"),
}
DENSE_KEYS = ("ate", "rte", "ate_aligned", "rte_aligned", "rte_10s", "vel_rmse", "dist_err")
SPARSE_KEYS = ("wp_rmse_aligned", "wp_rmse_abs", "dist_err", "seg_vel_rmse")
POINTS_WORDS = {"waypoints": "waypoints", "gps": "GPS fixes"}


def points_word(gt_kinds="waypoints") -> str:
    """What a sparse reference's positions are called in a label: "waypoints", "GPS fixes", or for several kinds
    (or an unknown one) "reference points"."""
    kinds = {gt_kinds} if isinstance(gt_kinds, str) else set(gt_kinds)
    words = {POINTS_WORDS.get(k, "reference points") for k in kinds}
    return words.pop() if len(words) == 1 else "reference points"


def metric_label(key: str, points: str = "reference points") -> str:
    """The label of a figure, with its unit (:data:`METRIC_TEXT`); the key itself for an unknown one."""
    return METRIC_TEXT.get(key, (key, ""))[0].format(points=points)


def format_metric(value, key: str) -> str:
    """A figure as a table shows it: metres and m/s with 2 decimals, seconds with 1, counts as integers, angles
    in degrees, fractions in percent (``dist_err`` as its absolute value); "n/a" for a missing one."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        return "n/a"
    if value is None or isinstance(value, (bool, np.bool_)) or not np.isfinite(v):
        return "n/a"
    how = METRIC_TEXT.get(key, ("", "m"))[1]
    if how == "abs_pct":
        return f"{100 * abs(v):.0f}%"
    if how == "pct":
        return f"{100 * v:.0f}%"
    if how == "int":
        return f"{int(round(v))}"
    if how == "deg":
        return f"{np.degrees(v):.1f}"
    if how == "s":
        return f"{v:.1f}"
    return f"{v:.2f}" if abs(v) < 1000 else f"{v:.0f}"


METRIC_LABELS = {k: metric_label(k) for k in DENSE_KEYS}
WP_LABELS = {k: metric_label(k) for k in SPARSE_KEYS}
WP_P75_LABELS = {k: metric_label(k) for k in ("wp_p75_aligned", "wp_p75_abs")}

def _h(p: np.ndarray) -> np.ndarray:
    """Horizontal part (N, 2) of positions (N, 2|3)."""
    p = np.asarray(p, dtype=float)
    if p.ndim != 2 or p.shape[1] not in (2, 3):
        raise ValueError(f"positions must have shape (N, 2) or (N, 3), found {p.shape}")
    return p[:, :2]


def _finite_rows(x: np.ndarray) -> np.ndarray:
    """(N,) True where every column of ``x`` (N, k) is finite (column by column: ``np.all(axis=1)`` over a short
    axis is several times slower)."""
    ok = np.isfinite(x[:, 0])
    for j in range(1, x.shape[1]):
        ok &= np.isfinite(x[:, j])
    return ok


def _rms_of_rows(d: np.ndarray, ok: np.ndarray) -> float:
    """``sqrt(mean_ok |d_n|^2)`` of the rows of ``d`` (N, k) where ``ok`` (N,) holds (at least one), in place: the
    other rows are zeroed, no masked copy is made."""
    d[~ok] = 0.0
    return float(np.sqrt(np.einsum("ij,ij->", d, d) / np.count_nonzero(ok)))


def _mask(valid, n: int) -> np.ndarray:
    valid = np.asarray(valid, dtype=bool)
    if valid.shape != (n,):
        raise ValueError(f"valid must have shape ({n},), found {valid.shape}")
    return valid


def _steps(t_s: np.ndarray, span_s: float) -> int:
    """Number of samples spanning ``span_s`` on the uniform clock ``t_s``."""
    dt = float(np.median(np.diff(t_s)))
    return max(1, int(round(span_s / dt)))


def ate(t_s: np.ndarray, p_est: np.ndarray, p_ref: np.ndarray, valid: np.ndarray) -> float:
    """Absolute trajectory error (m): ``sqrt(mean_n |p_est_h(n) - p_ref_h(n)|^2)`` over valid samples.

    Parameters
    ----------
    t_s : (N,) s. p_est, p_ref : (N, 2|3) m. valid : (N,) bool.

    Returns NaN when no sample is valid.
    """
    e, r = _h(p_est), _h(p_ref)
    ok = _mask(valid, len(e)) & _finite_rows(e) & _finite_rows(r)
    if not ok.any():
        return float("nan")
    return _rms_of_rows(e - r, ok)


def rte(t_s: np.ndarray, p_est: np.ndarray, p_ref: np.ndarray, valid: np.ndarray, window_s: float = RTE_WINDOW_S) -> float:
    """Relative trajectory error (m) over windows of ``window_s``.

    For every start sample i with i and ``j = i + round(window_s / dt)`` valid, the error is
    ``(p_est(j) - p_est(i)) - (p_ref(j) - p_ref(i))`` (horizontal); RTE is the RMSE of its norm.
    A sequence shorter than the window gives one window from its first to its last valid sample,
    the error scaled by ``window_s / (t_last - t_first)``. Returns NaN when no window is available.
    """
    t_s = np.asarray(t_s, dtype=float)
    e, r = _h(p_est), _h(p_ref)
    n = len(e)
    ok = _mask(valid, n) & _finite_rows(e) & _finite_rows(r)
    if n < 2:
        return float("nan")
    if t_s[-1] - t_s[0] < window_s:
        idx = np.flatnonzero(ok)
        if len(idx) < 2:
            return float("nan")
        i, j = idx[0], idx[-1]
        err = (e[j] - e[i]) - (r[j] - r[i])
        return float(np.linalg.norm(err) * window_s / (t_s[j] - t_s[i]))
    k = _steps(t_s, window_s)
    if k >= n:
        return float("nan")
    pair = ok[:-k] & ok[k:]
    if not pair.any():
        return float("nan")
    d = e[k:] - e[:-k]  # (p_est(j) - p_est(i)) - (p_ref(j) - p_ref(i)) in one array
    d -= r[k:]
    d += r[:-k]
    return _rms_of_rows(d, pair)


def align_2d(p_est: np.ndarray, p_ref: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rigid 2-D alignment (rotation about z and translation, no scale) of the estimate.

    Minimises ``sum_valid |R2 p_est_h + t2 - p_ref_h|^2`` (Kabsch/Umeyama in the plane).

    Returns
    -------
    R2 : (2, 2) rotation. t2 : (2,) m. Identity and zero when fewer than 2 samples are valid.
    """
    e, r = _h(p_est), _h(p_ref)
    ok = _mask(valid, len(e)) & _finite_rows(e) & _finite_rows(r)
    if ok.sum() < 2:
        return np.eye(2), np.zeros(2)
    cols = [e[:, 0], e[:, 1], r[:, 0], r[:, 1]]  # column by column, centred: four (N,) arrays at most
    if not ok.all():
        cols = [x[ok] for x in cols]
    means = [float(np.mean(x)) for x in cols]
    ex, ey, rx, ry = (x - m for x, m in zip(cols, means))
    # the optimal angle maximises sum r . (R e): atan2 of the cross and dot sums
    th = np.arctan2(np.dot(ex, ry) - np.dot(ey, rx), np.dot(ex, rx) + np.dot(ey, ry))
    R2 = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    me, mr = np.array(means[:2]), np.array(means[2:])
    return R2, mr - R2 @ me


def apply_2d(R2: np.ndarray, t2: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Apply a 2-D alignment to positions (N, 2|3) (z kept), returning a new array."""
    out = np.array(p, dtype=float, copy=True)
    (a, b), (c, d) = np.asarray(R2, dtype=float).tolist()
    tx, ty = np.asarray(t2, dtype=float).tolist()
    x, y = out[:, 0].copy(), out[:, 1].copy()
    out[:, 0] = a * x + b * y + tx  # R2 [x, y] + t2 (not a product with the strided (N, 2) view: 20x slower)
    out[:, 1] = c * x + d * y + ty
    return out


def _apply_2d_h(R2: np.ndarray, t2: np.ndarray, p: np.ndarray) -> np.ndarray:
    """The horizontal part (N, 2) of :func:`apply_2d`, the same numbers, without the copy of p and of its columns."""
    (a, b), (c, d) = np.asarray(R2, dtype=float).tolist()
    tx, ty = np.asarray(t2, dtype=float).tolist()
    p = np.asarray(p, dtype=float)
    x, y = p[:, 0], p[:, 1]
    out = np.empty((len(p), 2))
    tmp = np.empty(len(p))
    for j, (r0, r1, t) in enumerate(((a, b, tx), (c, d, ty))):  # (r0 x + r1 y) + t, as apply_2d
        o = out[:, j]
        np.multiply(x, r0, out=o)
        np.multiply(y, r1, out=tmp)
        o += tmp
        o += t
    return out


def velocity_h(t_s: np.ndarray, p: np.ndarray, half_window_s: float = VEL_HALF_WINDOW_S) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal velocity (N, 2) m/s by central differences ``(p(n+k) - p(n-k)) / (t(n+k) - t(n-k))``
    with ``k = round(half_window_s / dt)``, and its validity (N,): the window lies inside the sequence
    (NaN elsewhere)."""
    t_s = np.asarray(t_s, dtype=float)
    ph = _h(p)
    n = len(ph)
    v = np.full((n, 2), np.nan)
    ok = np.zeros(n, bool)
    if n < 3:
        return v, ok
    k = _steps(t_s, half_window_s)
    if 2 * k >= n:
        return v, ok
    v[k : n - k] = (ph[2 * k :] - ph[: n - 2 * k]) / (t_s[2 * k :] - t_s[: n - 2 * k])[:, None]
    ok[k : n - k] = True
    return v, ok


def velocity_rmse(t_s: np.ndarray, p_est: np.ndarray, p_ref: np.ndarray, valid: np.ndarray) -> float:
    """RMSE (m/s) of the horizontal velocity error, over samples whose difference window has valid ends
    and a valid centre. NaN when there is none.

    The difference of the two :func:`velocity_h`, computed in one array (an hour at 200 Hz: 11 MB instead of the
    four of two velocities and their difference)."""
    t_s = np.asarray(t_s, dtype=float)
    pe, pr = _h(p_est), _h(p_ref)
    n = len(t_s)
    valid = _mask(valid, n)
    if n < 3:
        return float("nan")
    k = _steps(t_s, VEL_HALF_WINDOW_S)
    if 2 * k >= n:
        return float("nan")
    dv = pe[2 * k :] - pe[: n - 2 * k]
    dv -= pr[2 * k :]
    dv += pr[: n - 2 * k]
    dv /= (t_s[2 * k :] - t_s[: n - 2 * k])[:, None]
    ok = valid[k : n - k] & valid[2 * k :] & valid[: n - 2 * k] & _finite_rows(dv)
    if not ok.any():
        return float("nan")
    return _rms_of_rows(dv, ok)


def distance_travelled(t_s: np.ndarray, p: np.ndarray, valid: np.ndarray, sample_s: float = DIST_SAMPLE_S) -> float:
    """Horizontal path length (m) with the path sampled every ``sample_s`` from the first sample;
    a segment counts when both its ends are valid."""
    ph = _h(p)
    valid = _mask(valid, len(ph)) & _finite_rows(ph)
    if len(ph) < 2:
        return 0.0
    k = _steps(np.asarray(t_s, dtype=float), sample_s)
    idx = np.arange(0, len(ph), k)
    q, ok = ph[idx], valid[idx]
    seg = ok[1:] & ok[:-1]
    return float(np.sum(np.linalg.norm(q[1:][seg] - q[:-1][seg], axis=1)))


def distance_error(t_s: np.ndarray, p_est: np.ndarray, p_ref: np.ndarray, valid: np.ndarray) -> float:
    """Signed relative distance-travelled error ``(d_est - d_ref) / d_ref`` on the same segments
    (NaN when the reference travels no distance)."""
    d_ref = distance_travelled(t_s, p_ref, valid)
    if d_ref <= 0:
        return float("nan")
    return float((distance_travelled(t_s, p_est, valid) - d_ref) / d_ref)


def evaluate(t_s: np.ndarray, p_est: np.ndarray, gt) -> dict[str, float]:
    """All metrics of an estimate (N, 3) m at times ``t_s`` (N,) against a reference ``gt``
    (:class:`~pdr_core.io.sequence.Reference`), brought onto the clock by ``gt_on_clock``.

    The plain figures compare the estimate as it is (it starts at the reference initial pose);
    ``ate_aligned`` and ``rte_aligned`` first apply :func:`align_2d`.

    Returns
    -------
    dict with ``ate, rte, ate_aligned, rte_aligned, rte_10s`` (m), ``vel_rmse`` (m/s), ``dist_err``
    (signed, relative), ``dist_ref_m`` (m), ``duration_s`` (s), ``valid_fraction``, and the fit that the
    yaw-fitted figures apply (:func:`frame_fit`): ``fit_yaw_rad``, ``fit_tx_m``, ``fit_ty_m``. Against a sparse reference
    (waypoints or GPS fixes: no motion capture to compare every sample with) those figures are NaN but
    ``duration_s``, and the metrics at the reference's positions of :func:`sparse_metrics` are given instead
    (``dist_err`` is then theirs).
    """
    t_s = np.asarray(t_s, dtype=float)
    p_est = np.asarray(p_est, dtype=float)
    if p_est.shape[0] != len(t_s):
        raise ValueError(f"p_est has {p_est.shape[0]} rows for {len(t_s)} times")
    if not getattr(gt, "is_dense", True):
        nan = float("nan")
        keys = ("ate", "rte", "ate_aligned", "rte_aligned", "rte_10s", "vel_rmse", "dist_err", "dist_ref_m")
        dense = {**{k: nan for k in keys}, "duration_s": float(t_s[-1] - t_s[0]) if len(t_s) > 1 else 0.0, "valid_fraction": nan}
        return {**dense, **sparse_metrics(t_s, p_est, gt)}
    p_ref, _, valid = gt_on_clock(gt, t_s, orientations=False)
    valid = valid & _finite_rows(p_est)
    R2, t2 = align_2d(p_est, p_ref, valid)
    p_al = _apply_2d_h(R2, t2, p_est)  # the horizontal part only: the aligned figures are horizontal
    return {
        "ate": ate(t_s, p_est, p_ref, valid),
        "rte": rte(t_s, p_est, p_ref, valid, RTE_WINDOW_S),
        "ate_aligned": ate(t_s, p_al, p_ref, valid),
        "rte_aligned": rte(t_s, p_al, p_ref, valid, RTE_WINDOW_S),
        "rte_10s": rte(t_s, p_est, p_ref, valid, RTE_SHORT_WINDOW_S),
        "vel_rmse": velocity_rmse(t_s, p_est, p_ref, valid),
        "dist_err": distance_error(t_s, p_est, p_ref, valid),
        "dist_ref_m": distance_travelled(t_s, p_ref, valid),
        "duration_s": float(t_s[-1] - t_s[0]) if len(t_s) > 1 else 0.0,
        "valid_fraction": float(np.mean(valid)) if len(valid) else 0.0,
        "fit_yaw_rad": float(np.arctan2(R2[1, 0], R2[0, 0])) if valid.sum() >= 2 else float("nan"),
        "fit_tx_m": float(t2[0]),
        "fit_ty_m": float(t2[1]),
    }


# --- metrics at waypoints (sparse references, docs/metrics.md) -----------------------------------------

WP_PERCENTILE = 75.0  # the IPIN competitions' score: the 75th percentile of the landmark errors
# A waypoint up to this far outside the estimate's span still counts, with the estimate held at its end value:
# in every xyz10 walk the first tap precedes the first IMU sample (median 0.12 s, at most 0.4 s); a strict span
# drops 15% of the waypoints, the start among them. At walking speed the hold costs at most about 0.7 m,
# below the taps' metre-level accuracy.
WP_SPAN_TOL_S = 0.5


def waypoints_in_span(
    t_est_s: np.ndarray, p_est_w: np.ndarray, t_wp_s: np.ndarray, p_wp: np.ndarray, span_tol_s: float = WP_SPAN_TOL_S
) -> np.ndarray:
    """(K,) bool: the waypoints that the metrics at waypoints use.

    A waypoint is used when its time lies inside ``[t_est_s[0] - span_tol_s, t_est_s[-1] + span_tol_s]``
    (:data:`WP_SPAN_TOL_S`; the estimate is interpolated linearly inside its span and held at its first or last
    value outside), its x and y are finite and the estimate there is finite (a run that stopped leaves NaN
    rows: the waypoints after the stop are not used).

    Parameters
    ----------
    t_est_s : (N,) s, strictly increasing. p_est_w : (N, 2|3) m. t_wp_s : (K,) s. p_wp : (K, 2|3) m.
    span_tol_s : s, 0 for the strict span.
    """
    return _wp_select(t_est_s, p_est_w, t_wp_s, p_wp, span_tol_s)[0]


def _wp_select(t_est_s, p_est_w, t_wp_s, p_wp, span_tol_s):
    """The used-waypoint mask (K,), the estimate at the waypoints (K, 2) and the waypoints (K, 2)."""
    t = np.asarray(t_est_s, dtype=float)
    e = _h(p_est_w)
    tw = np.asarray(t_wp_s, dtype=float)
    w = _h(p_wp)
    if t.ndim != 1 or len(t) != len(e):
        raise ValueError(f"t_est_s must have shape ({len(e)},), found {t.shape}")
    if tw.ndim != 1 or len(tw) != len(w):
        raise ValueError(f"t_wp_s must have shape ({len(w)},), found {tw.shape}")
    if len(t) > 1 and not np.all(np.diff(t) > 0):
        raise ValueError("t_est_s must be strictly increasing")
    e_wp = np.full((len(tw), 2), np.nan)
    ok = np.isfinite(tw) & _finite_rows(w)
    if len(t):
        ok &= (tw >= t[0] - span_tol_s) & (tw <= t[-1] + span_tol_s)  # np.interp holds the end values
        for j in range(2):
            e_wp[ok, j] = np.interp(tw[ok], t, e[:, j])
        ok &= _finite_rows(e_wp)
    else:
        ok[:] = False
    used = tw[ok]
    if len(used) > 1 and not np.all(np.diff(used) > 0):
        raise ValueError("the waypoint times must be strictly increasing")
    return ok, e_wp, w


def fit_yaw_2d(a: np.ndarray, b: np.ndarray, weights: np.ndarray | None = None) -> float:
    """Yaw (rad) minimising ``sum_k c_k |R(yaw) a_k - b_k|^2`` over 2-D vectors ``a, b`` (K, 2).

    Closed form: with ``a_k, b_k`` as complex numbers, ``yaw = arg sum_k c_k conj(a_k) b_k``, that is
    ``atan2(sum c (a_x b_y - a_y b_x), sum c (a_x b_x + a_y b_y))``. 0 when the sum vanishes (every yaw is
    equally good, e.g. an estimate that never moves).
    """
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    c = np.ones(len(a)) if weights is None else np.asarray(weights, dtype=float)
    s = np.sum(c * (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]))
    co = np.sum(c * (a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1]))
    if s == 0.0 and co == 0.0:
        return 0.0
    return float(np.arctan2(s, co))


def _rot2(yaw: float, v: np.ndarray) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1]], axis=1)


def _wrms(x: np.ndarray, c: np.ndarray) -> float:
    """Weighted RMS ``sqrt(sum c x^2 / sum c)``; NaN when empty or the weights sum to 0."""
    if len(x) == 0 or not np.sum(c) > 0:
        return float("nan")
    return float(np.sqrt(np.sum(c * x**2) / np.sum(c)))


def waypoint_metrics(
    t_est_s: np.ndarray,
    p_est_w: np.ndarray,
    t_wp_s: np.ndarray,
    p_wp: np.ndarray,
    weights: np.ndarray | None = None,
    span_tol_s: float = WP_SPAN_TOL_S,
) -> dict:
    """Horizontal metrics of an estimate at sparse reference positions (waypoints, landmarks, fixes).

    The estimate is interpolated linearly at the waypoint times; only the waypoints of
    :func:`waypoints_in_span` are used (those inside the estimate's span, give or take ``span_tol_s``),
    renumbered ``k = 0..K-1``, with ``e_k`` the estimate and ``w_k`` the waypoint (x, y). With ``a_k = e_k - e_0`` and ``b_k = w_k - w_0`` (the estimate translated so that
    ``e_0 = w_0``) and weights ``c_k``:

    - ``yaw_rad``: the yaw about ``w_0`` minimising ``sum_k c_k |R(yaw) a_k - b_k|^2`` (:func:`fit_yaw_2d`);
      as a map of the estimate's frame onto the reference's, ``p -> R(yaw) p + t`` with
      ``t = (fit_tx_m, fit_ty_m) = w_0 - R(yaw) e_0`` (m);
    - ``wp_rmse_aligned`` (m): ``sqrt(sum_{k>=1} c_k |R a_k - b_k|^2 / sum_{k>=1} c_k)``;
    - ``wp_rmse_abs`` (m): the same with the estimate translated only, ``|a_k - b_k|``;
    - ``dist_err``: ``sum_k |e_k - e_{k-1}| / sum_k |w_k - w_{k-1}| - 1`` (signed, unweighted);
    - ``seg_vel_rmse`` (m/s): over the segments ``k = 1..K-1``, the weighted RMS of
      ``|R (e_k - e_{k-1}) - (w_k - w_{k-1})| / (t_k - t_{k-1})`` with segment weights
      ``c_{k-1} c_k / (c_{k-1} + c_k)`` (the inverse of the summed variances when ``c = 1 / sigma^2``).

    Parameters
    ----------
    t_est_s : (N,) s, strictly increasing. p_est_w : (N, 2|3) m (NaN rows allowed: see
    :func:`waypoints_in_span`). t_wp_s : (K,) s. p_wp : (K, 2|3) m, NaN where unknown.
    weights : (K,) non-negative, optional
        Per waypoint, for example ``1 / accuracy_m^2`` of GPS fixes; None: all 1. They weight the yaw fit and
        the RMS figures, not the anchor ``e_0 = w_0``, ``dist_err`` or the per-waypoint errors.
    span_tol_s : s
        How far outside the estimate's span a waypoint still counts (:func:`waypoints_in_span`).

    Returns
    -------
    dict with ``wp_rmse_aligned, wp_rmse_abs`` (m), ``dist_err``, ``seg_vel_rmse`` (m/s), ``yaw_rad``,
    ``fit_tx_m, fit_ty_m`` (m), ``n_wp`` (waypoints used), ``dist_ref_m, dist_est_m`` (the two sums of ``dist_err``, m), ``duration_s``
    (from the first to the last used waypoint), ``wp_index`` (n_wp,) indices of the used waypoints in the
    input, ``err_aligned_m, err_abs_m`` (n_wp - 1,) the errors at ``wp_index[1:]`` (k >= 1), m.
    With fewer than :data:`MIN_WP_INTERVALS` intervals (3 waypoints) used, every figure is NaN and the errors
    are empty: one interval is matched exactly by the yaw fit, so its score would say nothing.
    """
    ok, e_all, w_all = _wp_select(t_est_s, p_est_w, t_wp_s, p_wp, span_tol_s)
    if weights is None:
        c_all = np.ones(len(ok))
    else:
        c_all = np.asarray(weights, dtype=float)
        if c_all.shape != ok.shape:
            raise ValueError(f"weights must have shape {ok.shape}, found {c_all.shape}")
        if not np.all(np.isfinite(c_all[ok]) & (c_all[ok] >= 0)):
            raise ValueError("weights must be finite and non-negative")
    idx = np.flatnonzero(ok)
    nan = float("nan")
    out = {
        "wp_rmse_aligned": nan, "wp_rmse_abs": nan, "dist_err": nan, "seg_vel_rmse": nan, "yaw_rad": nan,
        "fit_tx_m": nan, "fit_ty_m": nan, "n_wp": int(len(idx)), "dist_ref_m": nan, "dist_est_m": nan, "duration_s": nan,
        "wp_index": idx, "err_aligned_m": np.zeros(0), "err_abs_m": np.zeros(0),
    }
    if len(idx) < MIN_WP_INTERVALS + 1:
        return out
    tw = np.asarray(t_wp_s, dtype=float)[idx]
    e, w, c = e_all[idx], w_all[idx], c_all[idx]
    a, b = e - e[0], w - w[0]
    yaw = fit_yaw_2d(a[1:], b[1:], c[1:])
    err_al = np.linalg.norm(_rot2(yaw, a[1:]) - b[1:], axis=1)
    err_abs = np.linalg.norm(a[1:] - b[1:], axis=1)
    de, dw = np.diff(e, axis=0), np.diff(w, axis=0)
    dist_est, dist_ref = float(np.sum(np.linalg.norm(de, axis=1))), float(np.sum(np.linalg.norm(dw, axis=1)))
    v_err = np.linalg.norm(_rot2(yaw, de) - dw, axis=1) / np.diff(tw)
    cs = c[:-1] + c[1:]
    c_seg = np.divide(c[:-1] * c[1:], cs, out=np.zeros_like(cs), where=cs > 0)
    out.update(
        wp_rmse_aligned=_wrms(err_al, c[1:]),
        wp_rmse_abs=_wrms(err_abs, c[1:]),
        dist_err=float(dist_est / dist_ref - 1.0) if dist_ref > 0 else nan,
        seg_vel_rmse=_wrms(v_err, c_seg),
        yaw_rad=yaw,
        fit_tx_m=float(w[0, 0] - _rot2(yaw, e[:1])[0, 0]),
        fit_ty_m=float(w[0, 1] - _rot2(yaw, e[:1])[0, 1]),
        dist_ref_m=dist_ref,
        dist_est_m=dist_est,
        duration_s=float(tw[-1] - tw[0]),
        err_aligned_m=err_al,
        err_abs_m=err_abs,
    )
    return out


MIN_WP_INTERVALS = 2  # a waypoint score needs at least this many intervals between used waypoints
WP_MEAN_KEYS = ("wp_rmse_aligned", "wp_rmse_abs", "dist_err", "seg_vel_rmse")


def aggregate_waypoint_metrics(results) -> dict:
    """Dataset figures from the per-recording results of :func:`waypoint_metrics`.

    Means over the recordings where a figure is finite (``n_evaluated``: those with at least 2 waypoints used;
    ``n_recordings``: all), unweighted; ``mean_abs_dist_err``: the mean of ``|dist_err|``;
    ``wp_p75_aligned``, ``wp_p75_abs`` (m): the 75th percentile (:data:`WP_PERCENTILE`, numpy's linear interpolation) of the
    per-waypoint errors ``err_aligned_m``, ``err_abs_m`` of all recordings pooled (``n_wp_errors`` of them;
    the anchors ``k = 0``, zero by construction, are not among them). NaN where there is nothing to average.
    """
    results = list(results)
    out: dict = {"n_recordings": len(results)}
    out["n_evaluated"] = int(sum(np.isfinite(r["wp_rmse_aligned"]) for r in results))

    def mean(vals):
        v = np.asarray([x for x in vals if np.isfinite(x)], dtype=float)
        return float(np.mean(v)) if len(v) else float("nan")

    for k in WP_MEAN_KEYS:
        out[k] = mean(r[k] for r in results)
    out["mean_abs_dist_err"] = mean(abs(r["dist_err"]) for r in results)
    for key, name in (("err_aligned_m", "wp_p75_aligned"), ("err_abs_m", "wp_p75_abs")):
        errs = np.concatenate([np.asarray(r[key], dtype=float) for r in results] or [np.zeros(0)])
        out[name] = float(np.percentile(errs, WP_PERCENTILE)) if len(errs) else float("nan")
    out["n_wp_errors"] = int(sum(len(r["err_aligned_m"]) for r in results))
    return out


def sparse_weights(gt) -> np.ndarray | None:
    """Per-fix weights of a sparse reference's valid samples: ``1 / accuracy^2`` for GPS fixes (an unknown accuracy
    takes the median of the known ones), None (equal weights) for waypoints and landmarks."""
    if gt.kind != "gps" or gt.accuracy_m is None:
        return None
    acc = np.asarray(gt.accuracy_m, dtype=float)[np.asarray(gt.valid)]
    ok = np.isfinite(acc) & (acc > 0)
    if not np.any(ok):
        return None
    acc = np.where(ok, acc, np.median(acc[ok]))
    return 1.0 / acc**2


def sparse_metrics(t_s: np.ndarray, p_est: np.ndarray, gt) -> dict:
    """:func:`waypoint_metrics` of an estimate (N, 3) against a sparse reference's valid samples (x, y), with the
    weights of :func:`sparse_weights` (GPS fixes by their accuracy); JSON-ready: the per-waypoint errors as lists."""
    v = np.asarray(gt.valid)
    m = waypoint_metrics(t_s, np.asarray(p_est)[:, :2], np.asarray(gt.t_s)[v], np.asarray(gt.p_m)[v, :2], sparse_weights(gt))
    out = {k: (float(x) if np.isscalar(x) else x) for k, x in m.items()}
    out["n_wp"] = int(m["n_wp"])
    out["wp_duration_s"] = out.pop("duration_s")  # the estimate's duration_s is evaluate()'s
    out["fit_yaw_rad"] = out["yaw_rad"]
    for k in ("err_aligned_m", "err_abs_m", "wp_index"):
        if k in out:
            out[k] = [float(x) if k != "wp_index" else int(x) for x in np.asarray(out[k]).ravel()]
    return out


def frame_fit(metrics: dict | None) -> tuple[np.ndarray, np.ndarray] | None:
    """The 2-D rigid map of the estimate's frame onto the reference's that the yaw-fitted figures of
    :func:`evaluate` use, ``p_ref ~ R2 p_est + t2``: ``(R2 (2, 2), t2 (2,) m)``; None when the metrics hold none
    (no reference, too few waypoints, an older result file).

    Dense reference: :func:`align_2d` (the least-squares rotation and translation). Sparse reference: the yaw of
    :func:`waypoint_metrics` about the first used waypoint, the estimate translated onto it there."""
    if not metrics:
        return None
    try:
        yaw, t = float(metrics.get("fit_yaw_rad")), np.array([float(metrics.get("fit_tx_m")), float(metrics.get("fit_ty_m"))])
    except (TypeError, ValueError):
        return None
    if not (np.isfinite(yaw) and np.all(np.isfinite(t))):
        return None
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s], [s, c]]), t


def unfit_2d(fit: tuple[np.ndarray, np.ndarray], p_ref: np.ndarray) -> np.ndarray:
    """Reference positions (N, 2|3) in the estimate's frame: the inverse of :func:`frame_fit`'s map,
    ``R2^T (p - t2)`` (z kept)."""
    R2, t2 = fit
    return apply_2d(R2.T, -R2.T @ t2, p_ref)
