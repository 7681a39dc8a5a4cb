"""Quantities derived from a motion-capture reference: positions and orientations on the IMU clock,
world velocity, the walker's body frame, the body-frame velocity target and the reference initial state; and
the position of a sparse (waypoint) reference at a time.

The reference (:class:`~pdr_core.io.sequence.Reference`) keeps its own rate with times on the phone clock;
everything here resamples it onto the IMU clock with a validity mask. Differentiation is robust to
mocap jitter (a centred difference over +-``half_window_s``) and to gaps (short holes bridged linearly,
long ones left invalid).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pdr_core.filter.lie import quat_slerp, quat_to_rot

MAX_BRIDGE_S = 0.25  # holes in the reference up to this long are bridged by interpolation
VEL_HALF_WINDOW_S = 0.1  # half-width of the centred difference for the reference velocity


def _bridged_valid(t: np.ndarray, valid: np.ndarray, max_bridge_s: float) -> np.ndarray:
    """Valid mask of the reference after bridging invalid runs no longer than ``max_bridge_s``."""
    out = valid.copy()
    idx = np.flatnonzero(valid)
    if len(idx) < 2:
        return out
    # each invalid run lies between two valid samples idx[k] and idx[k+1]
    gaps = np.flatnonzero(np.diff(idx) > 1)
    for k in gaps:
        a, b = idx[k], idx[k + 1]
        if t[b] - t[a] <= max_bridge_s:
            out[a + 1 : b] = True
    return out


def _valid_on(t_query: np.ndarray, t: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """True where the query time lies inside the reference span and both neighbouring samples are ok."""
    i = np.searchsorted(t, t_query, side="right") - 1
    inside = (t_query >= t[0]) & (t_query <= t[-1])
    i = np.clip(i, 0, len(t) - 2)
    return inside & ok[i] & ok[i + 1]


def require_dense(gt, what: str) -> None:
    """``ValueError`` unless ``gt`` is a dense (motion-capture) reference: ``what`` needs one."""
    kind = getattr(gt, "kind", "dense")
    if kind != "dense":
        raise ValueError(f"{what} needs a dense (motion-capture) reference; this one is of kind {kind!r}")


def gt_on_clock(gt, t_s: np.ndarray, max_bridge_s: float = MAX_BRIDGE_S, orientations: bool = True) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """Reference positions (N,3) m, orientations (N,4) w x y z and validity (N,) at the times ``t_s``.

    Positions interpolate linearly and orientations by slerp over valid samples; holes up to
    ``max_bridge_s`` are bridged, longer ones and times outside the reference are invalid (NaN there).
    ``orientations=False`` skips the slerp (None in their place: the metrics need positions only).
    A dense reference only (``ValueError`` otherwise: see :func:`waypoint_position_at` for a sparse one).
    """
    require_dense(gt, "the reference on the IMU clock")
    t_s = np.asarray(t_s, dtype=float)
    v = np.asarray(gt.valid, dtype=bool)
    if v.sum() < 2:
        n = len(t_s)
        return np.full((n, 3), np.nan), np.full((n, 4), np.nan) if orientations else None, np.zeros(n, bool)
    tv = gt.t_s[v]
    p = np.empty((len(t_s), 3))
    for j in range(3):  # column by column (np.stack of the three would hold them twice)
        p[:, j] = np.interp(t_s, tv, gt.p_m[v, j])
    ok = _valid_on(t_s, gt.t_s, _bridged_valid(gt.t_s, v, max_bridge_s))
    p[~ok] = np.nan
    if not orientations:
        return p, None, ok
    q = quat_slerp(t_s, tv, gt.q_wxyz[v])
    q[~ok] = np.nan
    return p, q, ok


def velocity_w(gt, t_s: np.ndarray, half_window_s: float = VEL_HALF_WINDOW_S, max_bridge_s: float = MAX_BRIDGE_S) -> tuple[np.ndarray, np.ndarray]:
    """World velocity of the reference (N,3) m/s at ``t_s`` and its validity (N,).

    ``v(t) = (p(t + h) - p(t - h)) / 2h`` with ``h = half_window_s`` on the bridged reference; valid where
    the whole window ``[t - h, t + h]`` is covered by valid (or bridged) reference samples. A dense reference
    only (``ValueError`` otherwise).
    """
    require_dense(gt, "the reference velocity")
    t_s = np.asarray(t_s, dtype=float)
    vmask = np.asarray(gt.valid, dtype=bool)
    n = len(t_s)
    if vmask.sum() < 2:
        return np.full((n, 3), np.nan), np.zeros(n, bool)
    tv = gt.t_s[vmask]
    h = float(half_window_s)
    pp = np.stack([np.interp(t_s + h, tv, gt.p_m[vmask, j]) for j in range(3)], axis=1)
    pm = np.stack([np.interp(t_s - h, tv, gt.p_m[vmask, j]) for j in range(3)], axis=1)
    v = (pp - pm) / (2.0 * h)
    ok_ref = _bridged_valid(gt.t_s, vmask, max_bridge_s)
    # the window is covered when no un-bridged invalid sample falls inside it
    bad_t = gt.t_s[~ok_ref]
    lo = np.searchsorted(bad_t, t_s - h, side="left")
    hi = np.searchsorted(bad_t, t_s + h, side="right")
    ok = (hi == lo) & (t_s - h >= gt.t_s[0]) & (t_s + h <= gt.t_s[-1])
    v[~ok] = np.nan
    return v, ok


def waypoint_position_at(gt, t_s: float) -> np.ndarray:
    """Position (3,) m of a sparse reference at the time ``t_s``: x and y linearly interpolated between the valid
    waypoints around it (held at the first or last one outside their span), z likewise over the waypoints with a
    known height, 0 when none has one. ``ValueError`` when no waypoint is valid."""
    v = np.asarray(gt.valid, dtype=bool) & np.all(np.isfinite(gt.p_m[:, :2]), axis=1)
    if not v.any():
        raise ValueError("the reference has no valid waypoint")
    p = np.zeros(3)
    for j in range(2):
        p[j] = np.interp(t_s, gt.t_s[v], gt.p_m[v, j])
    vz = v & np.isfinite(gt.p_m[:, 2])
    if vz.any():
        p[2] = np.interp(t_s, gt.t_s[vz], gt.p_m[vz, 2])
    return p


def yaw_of(v_w: np.ndarray) -> np.ndarray:
    """Heading angle (rad, from world x towards y) of the horizontal part of ``v_w`` (..., 3)."""
    v_w = np.asarray(v_w, dtype=float)
    return np.arctan2(v_w[..., 1], v_w[..., 0])


def rot_z(yaw_rad: np.ndarray) -> np.ndarray:
    """Rotation about world z, (...,) rad -> (..., 3, 3)."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    R = np.zeros(np.shape(yaw_rad) + (3, 3))
    R[..., 0, 0] = c
    R[..., 0, 1] = -s
    R[..., 1, 0] = s
    R[..., 1, 1] = c
    R[..., 2, 2] = 1.0
    return R


def body_frame(v_w: np.ndarray) -> np.ndarray:
    """World-from-body rotation ``R_wb = Rz(atan2(v_y, v_x))`` of the walker (x along the horizontal
    walking direction, z up), (..., 3) -> (..., 3, 3)."""
    return rot_z(yaw_of(v_w))


def body_velocity_target(v_w: np.ndarray) -> np.ndarray:
    """The body-frame velocity target ``[|v_h|, 0, v_z]`` (..., 3) m/s of ``docs/method.md``."""
    v_w = np.asarray(v_w, dtype=float)
    out = np.zeros_like(v_w)
    out[..., 0] = np.hypot(v_w[..., 0], v_w[..., 1])
    out[..., 2] = v_w[..., 2]
    return out


@dataclass(frozen=True)
class ReferenceInit:
    """Initial state from the reference at sample ``index`` of the IMU clock (method.md, "Initialisation")."""

    index: int  # first IMU sample where the reference (position, orientation, velocity) is valid
    t_s: float
    R_wi: np.ndarray  # (3,3) world-from-phone
    v_w: np.ndarray  # (3,) m/s
    p_w: np.ndarray  # (3,) m
    R_wb: np.ndarray  # (3,3) body frame from the horizontal direction of v_w
    R_bi: np.ndarray  # (3,3) = R_wi^T R_wb, so that world-from-body = R_wi @ R_bi


def reference_initial_state(seq, start_index: int = 0) -> ReferenceInit:
    """The reference-initialised state at the first IMU sample at or after ``start_index`` where the reference
    is valid. Raises ``ValueError`` when the sequence has no reference, no valid sample, or a sparse reference
    (no orientation: :func:`pdr_core.pipeline.init.initial_state` starts such a recording from its waypoints and the
    phone's orientation)."""
    if seq.gt is None:
        raise ValueError(f"{seq.name}: no reference to initialise from")
    if not getattr(seq.gt, "is_dense", True):
        raise ValueError(f"{seq.name}: the reference is of kind {seq.gt.kind!r}, without the orientation the reference initial state needs")
    t = seq.t_s[start_index:]
    p, q, okp = gt_on_clock(seq.gt, t)
    v, okv = velocity_w(seq.gt, t)
    ok = okp & okv
    if not ok.any():
        raise ValueError(f"{seq.name}: the reference is never valid")
    k = int(np.argmax(ok))
    R_wi = quat_to_rot(q[k])
    R_wb = body_frame(v[k])
    return ReferenceInit(
        index=start_index + k,
        t_s=float(t[k]),
        R_wi=R_wi,
        v_w=v[k].copy(),
        p_w=p[k].copy(),
        R_wb=R_wb,
        R_bi=R_wi.T @ R_wb,
    )
