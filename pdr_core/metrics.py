"""Trajectory metrics of ``docs/method.md`` ("Outputs and metrics"), all on the horizontal plane.

Positions are ``(N, 2)`` or ``(N, 3)`` in metres on a uniform clock ``t_s`` (N,); only x and y are used.
``valid`` (N,) marks the samples where the reference is usable; the reference may hold NaN elsewhere.

- ATE: RMSE of the horizontal position error over the valid samples.
- RTE: RMSE over every window of ``window_s`` (each start sample whose start and end are valid) of the
  horizontal error in relative displacement; a sequence shorter than the window is one window over its
  whole length, the error scaled by ``window_s / duration`` (RoNIN's convention).
- Velocity RMSE from central differences over +-0.5 s; distance travelled with the path sampled once a second.
"""

from __future__ import annotations

import numpy as np

from pdr_core.reference import gt_on_clock

RTE_WINDOW_S = 60.0
RTE_SHORT_WINDOW_S = 10.0
VEL_HALF_WINDOW_S = 0.5
DIST_SAMPLE_S = 1.0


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
    return float(np.sqrt(np.mean(np.sum((e[ok] - r[ok]) ** 2, axis=1))))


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
    d = (e[k:] - e[:-k]) - (r[k:] - r[:-k])
    return float(np.sqrt(np.mean(np.sum(d[pair] ** 2, axis=1))))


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
    e, r = e[ok], r[ok]
    me, mr = e.mean(axis=0), r.mean(axis=0)
    ec, rc = e - me, r - mr
    # the optimal angle maximises sum r . (R e): atan2 of the cross and dot sums
    s = np.sum(ec[:, 0] * rc[:, 1] - ec[:, 1] * rc[:, 0])
    c = np.sum(ec[:, 0] * rc[:, 0] + ec[:, 1] * rc[:, 1])
    th = np.arctan2(s, c)
    R2 = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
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
    and a valid centre. NaN when there is none."""
    ve, oke = velocity_h(t_s, p_est)
    vr, okr = velocity_h(t_s, p_ref)
    n = len(ve)
    valid = _mask(valid, n)
    k = _steps(np.asarray(t_s, dtype=float), VEL_HALF_WINDOW_S)
    ends = np.zeros(n, bool)
    if 2 * k < n:
        ends[k : n - k] = valid[2 * k :] & valid[: n - 2 * k]
    ok = oke & okr & valid & ends & _finite_rows(ve) & _finite_rows(vr)
    if not ok.any():
        return float("nan")
    return float(np.sqrt(np.mean(np.sum((ve[ok] - vr[ok]) ** 2, axis=1))))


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
    (:class:`~pdr_core.sequence.Reference`), brought onto the clock by ``gt_on_clock``.

    The plain figures compare the estimate as it is (it starts at the reference initial pose);
    ``ate_aligned`` and ``rte_aligned`` first apply :func:`align_2d`.

    Returns
    -------
    dict with ``ate, rte, ate_aligned, rte_aligned, rte_10s`` (m), ``vel_rmse`` (m/s), ``dist_err``
    (signed, relative), ``dist_ref_m`` (m), ``duration_s`` (s), ``valid_fraction``. Against a sparse reference
    (waypoints: no motion capture to compare every sample with) every figure but ``duration_s`` is NaN.
    """
    t_s = np.asarray(t_s, dtype=float)
    p_est = np.asarray(p_est, dtype=float)
    if p_est.shape[0] != len(t_s):
        raise ValueError(f"p_est has {p_est.shape[0]} rows for {len(t_s)} times")
    if not getattr(gt, "is_dense", True):
        nan = float("nan")
        keys = ("ate", "rte", "ate_aligned", "rte_aligned", "rte_10s", "vel_rmse", "dist_err", "dist_ref_m")
        return {**{k: nan for k in keys}, "duration_s": float(t_s[-1] - t_s[0]) if len(t_s) > 1 else 0.0, "valid_fraction": nan}
    p_ref, _, valid = gt_on_clock(gt, t_s, orientations=False)
    valid = valid & _finite_rows(p_est)
    R2, t2 = align_2d(p_est, p_ref, valid)
    p_al = apply_2d(R2, t2, p_est)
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
    }
