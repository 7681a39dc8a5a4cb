"""The network's walking direction held steady relative to the phone.

The network gives, window by window, the walker's horizontal velocity in the window's L frame, whose yaw follows
the phone: its direction is the walking direction *relative to the phone*. That direction changes only when the
carry changes (the phone taken from the hand to a pocket), while the network's reading of it wanders from window
to window on a phone or a walker it never saw. :func:`smooth_directions` replaces each window's direction by the
speed-weighted mean of the network's velocities, expressed in the phone's own axes, over the updates within
``half_width`` on either side (centred: the run uses the network's readings up to ``half_width`` ahead; a streamed
run computes them piece by piece that far ahead of the filter, :class:`pdr_core.model.modes.NetworkAhead`). The
speeds are kept.

In the phone's axes the mean is taken in 3-D (``R_il v_L``), so the windows' choice of the phone axis that defines
L (x, or y near the vertical) does not matter; the mean is brought back into each window's L frame and its
horizontal part kept. A phone that turns against the walker all along (a swinging hand, a front pocket) has no
fixed direction: the mean is then the direction of the average phone attitude.

A phone held in front of the walker (its screen up: its z axis within :data:`FLAT_TILT_DEG` of the vertical on the
average of the updates averaged, which a phone swinging in a pocket passes at the ends of its swing only) points its
top edge (its y axis; horizontally, its x axis's horizontal part turned 90 degrees) where the walker goes: the
step-and-heading PDR's assumption, and what a phone's own heading (the azimuth of its y axis) means. There, when the
mean direction is within :data:`FLAT_GATE_DEG` of the top edge (a phone held in portrait, not in landscape or
reversed), the top edge's direction is added to the mean with ``forward_weight`` times the mean's length
(:func:`top_edge_prior`; ``FilterConfig.flat_forward_weight``, 1: both count alike). On a phone the network never
saw, its reading of the direction can carry an offset that no averaging removes (the museum's Galaxy S7: 10 degrees
from the top edge, docs/results.md, "The phone's top edge and true north").
"""

from __future__ import annotations

import numpy as np

FLAT_TILT_DEG = 70.0  # a phone whose z axis is within this of the vertical (screen up) is held in front
FLAT_GATE_DEG = 45.0  # the prior acts where the network's mean direction is within this of the phone's top edge


def phone_velocities(y_l: np.ndarray, R_il: np.ndarray) -> np.ndarray:
    """The network's horizontal velocities (E, 3) m/s in the phone's axes: ``R_il [v_x, v_y, 0]``.

    ``y_l`` (E, >=2) m/s in each window's L frame, ``R_il`` (E, 3, 3) phone-from-L."""
    y_l = np.asarray(y_l, dtype=float)
    v = np.zeros((len(y_l), 3))
    v[:, :2] = y_l[:, :2]
    return np.einsum("eij,ej->ei", np.asarray(R_il, dtype=float), v)


SUM_COLUMNS = 5  # the running sums' columns: the phone-axis velocity (3, m/s), the phone's z axis's up part, 1


def phone_sums(y_l: np.ndarray, R_il: np.ndarray, before: np.ndarray | None = None) -> np.ndarray:
    """The running sums (E + 1, 5) of the network's phone-axis velocities (:func:`phone_velocities`, m/s), of the
    up component of the phone's z axis (``R_il[:, 2, 2]``) and of ones (the updates counted): row j the sum of the
    first j. ``before`` (5,): the sums of the updates before these (a run's earlier pieces), then row 0, each added
    in the whole run's order (the same numbers, bit for bit)."""
    R_il = np.asarray(R_il, dtype=float)
    v = np.concatenate([phone_velocities(y_l, R_il), R_il[:, 2, 2, None], np.ones((len(R_il), 1))], axis=1)
    if before is None:
        return np.concatenate([np.zeros((1, SUM_COLUMNS)), np.cumsum(v, axis=0)])
    return np.cumsum(np.concatenate([np.asarray(before, dtype=float)[None], v]), axis=0)


def window_sums(sums: np.ndarray, i: np.ndarray, half_width: int, n: int, first: int = 0) -> np.ndarray:
    """The sums (len(i), 5) of :func:`phone_sums` over the updates ``i - half_width .. i + half_width`` (clipped to the
    run's ``0 .. n - 1``) from its running sums, whose row 0 is the sum of the run's first ``first`` updates."""
    return sums[np.minimum(i + half_width + 1, n) - first] - sums[np.maximum(i - half_width, 0) - first]


def screen_up(up_z: np.ndarray) -> np.ndarray:
    """Whether a phone is held in front, screen up: the up component of its z axis ``up_z`` (a cosine; any shape)
    above ``cos(FLAT_TILT_DEG)`` (NaN: no)."""
    with np.errstate(invalid="ignore"):
        return np.asarray(up_z, dtype=float) > np.cos(np.radians(FLAT_TILT_DEG))


def top_edge_prior(m_l: np.ndarray, R_il: np.ndarray, up_z: np.ndarray, forward_weight: float) -> np.ndarray:
    """The mean velocities ``m_l`` (E, 3) m/s in each window's L frame with the phone's top edge added where the
    phone is held in front (``up_z`` (E,), the mean up component of its z axis over the updates averaged, above
    ``cos(FLAT_TILT_DEG)``) and the mean points within :data:`FLAT_GATE_DEG` of it (module notes): the top edge's
    horizontal unit vector times ``forward_weight`` times the mean's horizontal length. ``R_il`` (E, 3, 3)
    phone-from-L. A new array."""
    m = np.array(m_l, dtype=float)
    if not forward_weight > 0 or not len(m):
        return m
    R = np.asarray(R_il, dtype=float)
    # the top edge's horizontal direction: the x axis's horizontal part turned 90 deg about the vertical (for a phone
    # pitched up towards the eyes the y axis itself is far from horizontal, its horizontal part short and unsteady)
    top = np.stack([-R[:, 0, 1], R[:, 0, 0]], axis=1)
    n_top = np.hypot(top[:, 0], top[:, 1])
    n_m = np.hypot(m[:, 0], m[:, 1])
    flat = screen_up(up_z)
    with np.errstate(invalid="ignore", divide="ignore"):
        near = (m[:, 0] * top[:, 0] + m[:, 1] * top[:, 1]) > np.cos(np.radians(FLAT_GATE_DEG)) * n_m * n_top
    k = np.flatnonzero(flat & near & (n_top > 0) & (n_m > 0))
    m[k, :2] += (forward_weight * n_m[k] / n_top[k])[:, None] * top[k]
    return m


def directions_of_sums(y_l: np.ndarray, R_il: np.ndarray, m_i: np.ndarray, forward_weight: float = 0.0) -> np.ndarray:
    """The velocities ``y_l`` (E, 3) in L with each horizontal direction that of ``m_i`` (E, 5), sums of
    :func:`phone_sums` over some updates: their phone-axis velocity brought into the window's L frame (the window's
    own direction where it has none), with the phone's top edge added where their mean tilt says it is held in front
    (:func:`top_edge_prior`, ``forward_weight`` 0: none); speeds and the third component kept; a new array."""
    y = np.array(y_l, dtype=float)
    m_i = np.asarray(m_i, dtype=float)
    m_l = np.einsum("eji,ej->ei", np.asarray(R_il, dtype=float), m_i[:, :3])  # into each window's L frame
    with np.errstate(invalid="ignore", divide="ignore"):
        m_l = top_edge_prior(m_l, R_il, m_i[:, 3] / m_i[:, 4], forward_weight)
    psi = np.arctan2(m_l[:, 1], m_l[:, 0])
    speed = np.hypot(y[:, 0], y[:, 1])
    ok = np.hypot(m_l[:, 0], m_l[:, 1]) > 0.0  # no direction at all around it: the window's own
    y[ok, 0], y[ok, 1] = speed[ok] * np.cos(psi[ok]), speed[ok] * np.sin(psi[ok])
    return y


def smooth_directions(y_l: np.ndarray, R_il: np.ndarray, half_width: int, forward_weight: float = 0.0) -> np.ndarray:
    """The network's velocities (E, 3) in L with each horizontal direction the mean direction of the phone-axis
    velocities of the updates ``e - half_width .. e + half_width`` (fewer at the ends), the phone's top edge added
    where it is held in front (:func:`top_edge_prior`); speeds and the third component kept; a new array.
    ``half_width`` 0: ``y_l`` unchanged (a copy)."""
    y = np.array(y_l, dtype=float)
    E = len(y)
    if half_width <= 0 or E == 0:
        return y
    R_il = np.asarray(R_il, dtype=float)
    return directions_of_sums(y, R_il, window_sums(phone_sums(y, R_il), np.arange(E), half_width, E), forward_weight)


def half_width_updates(direction_window_s: float, update_dt_s: float) -> int:
    """``direction_window_s`` (the half-width, s) in updates of ``update_dt_s`` s; 0 when off (0 or not finite)."""
    if not np.isfinite(direction_window_s) or direction_window_s <= 0:
        return 0
    return max(1, int(round(direction_window_s / update_dt_s)))
