"""The network's walking direction held steady relative to the phone (pdr_core.model.direction)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pdr_core.config import FilterConfig, mode_defaults
from pdr_core.model.direction import half_width_updates, phone_velocities, smooth_directions


def _windows(E: int, seed: int = 0, scatter_deg: float = 25.0):
    """E windows of a phone whose attitude wanders, a walker going along the phone's fixed axis ``d_i`` at 1-1.5
    m/s; each window's L frame gravity-aligned with a random yaw (the axis choice), the network's direction off by
    ``scatter_deg`` (1 sigma). Returns (y_l, R_il, the true direction in the phone's axes)."""
    rng = np.random.default_rng(seed)
    R_wi = Rotation.from_rotvec(np.column_stack([0.3 * np.sin(np.arange(E) / 7.0), 0.2 * np.cos(np.arange(E) / 5.0), np.arange(E) * 0.05])).as_matrix()
    d_i = np.array([0.2, 0.95, 0.1]) / np.linalg.norm([0.2, 0.95, 0.1])
    y, R_il = np.zeros((E, 3)), np.zeros((E, 3, 3))
    for e in range(E):
        R_wl = Rotation.from_euler("z", rng.uniform(-np.pi, np.pi)).as_matrix()  # L: gravity-aligned, any yaw
        R_il[e] = R_wi[e].T @ R_wl
        v_l = R_il[e].T @ d_i
        psi = np.arctan2(v_l[1], v_l[0]) + np.radians(scatter_deg) * rng.standard_normal()
        sp = rng.uniform(1.0, 1.5)
        y[e] = [sp * np.cos(psi), sp * np.sin(psi), 0.01 * rng.standard_normal()]
    return y, R_il, d_i


def _direction_error_deg(y, R_il, d_i):
    """Angle (deg) between each window's horizontal direction and the true one, both in L."""
    d_l = np.einsum("eji,j->ei", R_il, d_i)
    a = np.arctan2(y[:, 1], y[:, 0]) - np.arctan2(d_l[:, 1], d_l[:, 0])
    return np.degrees(np.abs((a + np.pi) % (2 * np.pi) - np.pi))


def test_smoothing_takes_out_the_scatter_and_keeps_the_speeds():
    y, R_il, d_i = _windows(600)
    out = smooth_directions(y, R_il, 50)
    np.testing.assert_allclose(np.hypot(out[:, 0], out[:, 1]), np.hypot(y[:, 0], y[:, 1]), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(out[:, 2], y[:, 2])
    before, after = _direction_error_deg(y, R_il, d_i), _direction_error_deg(out, R_il, d_i)
    assert np.sqrt(np.mean(before**2)) > 20.0
    assert np.sqrt(np.mean(after**2)) < 5.0  # 25 deg / sqrt(101) plus the tilt's share


def test_independent_of_the_axis_that_defines_L():
    y, R_il, _ = _windows(200, seed=1)
    out = smooth_directions(y, R_il, 20)
    turn = Rotation.from_euler("z", np.random.default_rng(2).uniform(-np.pi, np.pi, (200, 1))).as_matrix()  # L' = L Rz
    y2 = np.einsum("eji,ej->ei", turn, y)  # the same velocities in L'
    out2 = smooth_directions(y2, R_il @ turn, 20)
    np.testing.assert_allclose(phone_velocities(out2, R_il @ turn), phone_velocities(out, R_il), atol=1e-12)


def test_off_and_the_configuration():
    y, R_il, _ = _windows(30, seed=4)
    np.testing.assert_array_equal(smooth_directions(y, R_il, 0), y)
    assert half_width_updates(0.0, 0.1) == 0 and half_width_updates(30.0, 0.1) == 300 and half_width_updates(0.01, 0.1) == 1
    assert mode_defaults("velocity").direction_window_s == 30.0
    assert mode_defaults("paper").direction_window_s == 0.0
    with pytest.raises(ValueError, match="direction_window_s"):
        FilterConfig(direction_window_s=-1.0)
    with pytest.raises(ValueError, match="direction_window_s"):
        FilterConfig(direction_window_s=float("inf"))


def test_a_carry_change_is_followed_within_the_window():
    """The phone turned against the walker by 90 deg half-way (from the hand to a pocket): away from the change by
    more than the half-width the direction is the new one; only the updates within it mix the two."""
    y1, R1, d1 = _windows(300, seed=5, scatter_deg=5.0)
    y2, R2, _ = _windows(300, seed=6, scatter_deg=5.0)
    turn = Rotation.from_euler("z", 90, degrees=True).as_matrix()  # the same walk, the phone's axes turned
    d2 = turn @ d1
    # the second half: the same speeds and frames, the velocities along d2 (without scatter)
    d_l = np.einsum("eji,j->ei", R2, d2)
    sp = np.hypot(y2[:, 0], y2[:, 1])
    y2 = np.column_stack([sp * d_l[:, 0] / np.hypot(d_l[:, 0], d_l[:, 1]), sp * d_l[:, 1] / np.hypot(d_l[:, 0], d_l[:, 1]), y2[:, 2]])
    y, R_il = np.concatenate([y1, y2]), np.concatenate([R1, R2])
    out = smooth_directions(y, R_il, 40)
    err1, err2 = _direction_error_deg(out[:300], R1, d1), _direction_error_deg(out[300:], R2, d2)
    assert err1[:255].max() < 10.0 and err2[45:].max() < 10.0  # outside the window: the carry's own direction
    assert err1[-5:].min() > 20.0  # just before the change: the two mixed (the price of the centred window)


def test_running_sums_carried_from_piece_to_piece_are_the_whole_runs():
    """The phone-axis sums of a run's pieces, each started from the sum before it, are the whole run's bit for bit
    (what lets a streamed run hold its directions steady over a buffer: pdr_core.model.modes.NetworkAhead)."""
    from pdr_core.model.direction import phone_sums

    y, R_il, _ = _windows(500, seed=3)
    whole = phone_sums(y, R_il)
    parts, cs = [whole[:1]], np.zeros((1, whole.shape[1]))
    for a, b in ((0, 7), (7, 8), (8, 130), (130, 131), (131, 500)):
        cs = phone_sums(y[a:b], R_il[a:b], before=cs[-1])
        parts.append(cs[1:])
    np.testing.assert_array_equal(np.concatenate(parts), whole)
    assert np.abs(whole[-1]).max() > 10.0  # sums that grew: the rounding of another order would show


def _held(tilt_deg: float, E: int = 50, yaw_deg: float = 30.0, roll_deg: float = 0.0):
    """E windows of a phone held in portrait, its top edge towards the walker's way (world yaw ``yaw_deg``), pitched
    up by ``tilt_deg`` about its x axis (and rolled ``roll_deg`` about its y axis), each window's L frame with a
    random yaw: ``R_il`` (E, 3, 3) and the top edge's horizontal direction in each L (E,) rad."""
    rng = np.random.default_rng(7)
    R_wi = Rotation.from_euler("ZXY", [yaw_deg - 90.0, tilt_deg, roll_deg], degrees=True).as_matrix()  # y axis at yaw
    R_il = np.stack([R_wi.T @ Rotation.from_euler("z", rng.uniform(-np.pi, np.pi)).as_matrix() for _ in range(E)])
    fwd_w = np.array([np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg)), 0.0])
    fwd_l = np.einsum("eij,ei->ej", R_il, np.broadcast_to(R_wi.T @ fwd_w, (E, 3)))  # (R_wi R_il)^T fwd_w
    return R_il, np.arctan2(fwd_l[:, 1], fwd_l[:, 0])


def _at(R_il, psi_l, off_deg, speed=1.2):
    """Velocities (E, 3) in L at ``off_deg`` from the directions ``psi_l``."""
    a = psi_l + np.radians(off_deg)
    return np.column_stack([speed * np.cos(a), speed * np.sin(a), np.zeros(len(a))])


def _angle_deg(y, psi_l):
    return np.degrees(np.angle(np.exp(1j * (np.arctan2(y[:, 1], y[:, 0]) - psi_l))))


def test_a_phone_held_in_front_points_its_top_edge_forward():
    """The top edge's prior (direction.top_edge_prior): a steady network direction 20 deg from the top edge of a
    phone held in front is halved with the weight 1 (the two alike), and goes nearly all the way with a large one,
    whatever the pitch up to FLAT_TILT_DEG (60 deg here) or a small roll; speeds kept."""
    from pdr_core.model.direction import FLAT_TILT_DEG

    assert FLAT_TILT_DEG == 70.0
    for tilt, roll in ((0.0, 0.0), (60.0, 0.0), (45.0, 10.0)):
        R_il, psi = _held(tilt, roll_deg=roll)
        y = _at(R_il, psi, 20.0)
        one = smooth_directions(y, R_il, 10, forward_weight=1.0)
        big = smooth_directions(y, R_il, 10, forward_weight=100.0)
        tol = 0.5 if roll == 0 else 4.0  # rolled 10 deg at a 45-deg pitch, the x axis's horizontal normal turns 7 deg from the top edge's
        np.testing.assert_allclose(_angle_deg(one, psi), 10.0, atol=tol)
        assert np.abs(_angle_deg(big, psi)).max() < 2 * tol
        np.testing.assert_allclose(np.hypot(one[:, 0], one[:, 1]), 1.2, rtol=0, atol=1e-12)
        np.testing.assert_allclose(_angle_deg(smooth_directions(y, R_il, 10), psi), 20.0, atol=1e-9)  # weight 0


def test_the_top_edge_prior_leaves_other_carries_alone():
    """No pull where the phone is not held in front (upright at the ear or in a pocket: tilted past FLAT_TILT_DEG;
    face down) nor where the network's direction is beyond FLAT_GATE_DEG from the top edge (a phone held in
    landscape, or its top edge towards the walker)."""
    from pdr_core.model.direction import directions_of_sums, phone_sums, window_sums

    own = lambda y, R: window_sums(phone_sums(y, R), np.arange(len(y)), 0, len(y))  # noqa: E731 (each window's own)
    for tilt, off in ((80.0, 20.0), (90.0, 10.0), (180.0, 10.0), (0.0, 50.0), (0.0, 90.0), (30.0, 180.0)):
        R_il, psi = _held(tilt)
        y = _at(R_il, psi, off)
        out = directions_of_sums(y, R_il, own(y, R_il), forward_weight=1.0)
        np.testing.assert_allclose(out, y, atol=1e-12)
    R_il, psi = _held(0.0)
    y = _at(R_il, psi, 40.0)  # inside the gate: pulled to 20 deg
    np.testing.assert_allclose(_angle_deg(directions_of_sums(y, R_il, own(y, R_il), 1.0), psi), 20.0, atol=1e-9)


def test_the_top_edge_prior_judges_the_tilt_over_the_window():
    """A phone swinging in a pocket, its z axis up to 25 deg above and below the horizontal (past FLAT_TILT_DEG's
    70 deg from the vertical at the top of each swing, 0.42 > cos 70 deg): its windows' mean tilt is level, so no
    window is pulled; averaged over one update only, the top of the swing would be."""
    from pdr_core.model.direction import directions_of_sums, phone_sums, window_sums

    E = 200
    R_il = np.stack([_held(90.0 + 25.0 * np.sin(2 * np.pi * e / 10.0), E=1)[0][0] for e in range(E)])
    psi = np.array([np.arctan2(R[0, 0], -R[0, 1]) for R in R_il])  # each window's top-edge direction in its L
    y = _at(R_il, psi, 20.0)
    sums = phone_sums(y, R_il)
    steady = directions_of_sums(y, R_il, window_sums(sums, np.arange(E), 30, E), 1.0)
    np.testing.assert_array_equal(steady, directions_of_sums(y, R_il, window_sums(sums, np.arange(E), 30, E), 0.0))
    own = directions_of_sums(y, R_il, window_sums(sums, np.arange(E), 0, E), 1.0)
    assert 0 < np.sum(np.abs(own - y).max(axis=1) > 1e-6) < E  # the tops of the swing only


def test_the_top_edge_weight_in_the_configuration():
    assert mode_defaults("velocity").flat_forward_weight == 1.0 and mode_defaults("paper").flat_forward_weight == 0.0
    for bad in (-1.0, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="flat_forward_weight"):
            FilterConfig(flat_forward_weight=bad)
