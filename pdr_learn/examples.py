"""The training examples of recordings (NumPy only): the windows the runtime cuts
(:func:`pdr_core.model.velocity.recording_windows`) and their targets, from a dense reference (motion capture) or
from waypoints, at a gait tempo; and what the training and the studies measure on them (the network's sums over
waypoint intervals, the speed scale). :mod:`pdr_learn.velocity_train` trains on them; the research scripts
(``scripts/``) read them through this module. ``vcfg`` is a :class:`pdr_learn.velocity_train.VelocityTrainConfig`
(``window``, ``train_every``, ``wp_train_every``, ``update_every``, ``wp_loss``)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from pdr_core.config import FilterConfig
from pdr_core.errors import InputError
from pdr_core.evaluation.reference import gt_on_clock, velocity_w
from pdr_core.filter.lie import quat_to_rot
from pdr_core.io.sequence import Sequence, check_preconditions
from pdr_core.model.modes import VelocityMode
from pdr_core.model.velocity import recording_windows
from pdr_core.pipeline.init import significant_device_gyro_bias

@dataclass
class Examples:
    """Training windows of some recordings: inputs (M, 6, W) float32, targets (M, 2) float32, recording index (M,);
    ``speed_only`` (M,) bool: the waypoint windows under ``wp_loss = "speed"`` or ``"speed_direction"`` (scored by
    :func:`nll_loss` on their target's length, and direction), or None."""

    imu: np.ndarray
    target: np.ndarray
    rec: np.ndarray
    names: list[str]
    speed_only: np.ndarray | None = None
    group: np.ndarray | None = None  # (M,) the interval of a waypoint window (one id per recording, tempo, interval), -1 else

    def __len__(self) -> int:
        return len(self.target)


def _resampled(seq: Sequence, s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """The recording played ``s`` times faster: gyro, acc (with gravity), gravity in IMU axes on the new clock,
    and the original times of the new samples; ``(gyro, acc, gravity_i, t_orig, s)``."""
    t = seq.t_s
    grav = seq.acc_m_s2 - seq.acc_lin_m_s2
    if s == 1.0:
        return seq.gyro_rad_s, seq.acc_m_s2, grav, t, 1.0
    dt = 1.0 / seq.rate_hz
    tq = t[0] + s * dt * np.arange(int((t[-1] - t[0]) / (s * dt)) + 1)
    col = lambda a: np.stack([np.interp(tq, t, a[:, j]) for j in range(3)], axis=1)  # noqa: E731
    gyro = col(seq.gyro_rad_s) * s
    lin = col(seq.acc_lin_m_s2)
    g = col(grav)
    return gyro, g + s * s * lin, g, tq, s


def recording_examples(seq: Sequence, vcfg, tempo: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Windows and targets of one recording (valid reference only), at one gait tempo."""
    if seq.gt is None or not np.any(seq.gt.valid):
        raise InputError(seq.attrs.get("_path", seq.name), "has no reference: it cannot be used for training")
    if not seq.gt.is_dense:
        raise InputError(seq.attrs.get("_path", seq.name), f"has a {seq.gt.kind} reference: training needs a dense (motion-capture) one")
    check_preconditions(seq, None, VelocityMode, path=seq.attrs.get("_path", seq.name))
    gyro, acc, grav, t_orig, s = _resampled(seq, tempo)
    ends, imu, R_il = recording_windows(gyro, acc, seq.rate_hz, vcfg.window, vcfg.train_every, gravity_i=grav)
    if len(ends) == 0:
        return imu, np.zeros((0, 2), np.float32)
    te = t_orig[ends]
    _, q, ok = gt_on_clock(seq.gt, te)
    v, okv = velocity_w(seq.gt, te)
    good = ok & okv & (ends >= vcfg.window - 1)
    R_wl = quat_to_rot(q[good]) @ R_il[good]
    v_l = (R_wl.mT @ (v[good] * s)[:, :, None])[:, :, 0]
    return imu[good], v_l[:, :2].astype(np.float32)


def _waypoint_segments(seq: Sequence) -> tuple[np.ndarray, np.ndarray]:
    """The valid waypoints of a sparse reference: times (K,) and horizontal positions (K, 2), map frame."""
    g = seq.gt
    v = np.asarray(g.valid) & np.all(np.isfinite(g.p_m[:, :2]), axis=1)
    return np.asarray(g.t_s)[v], np.asarray(g.p_m)[v, :2]


def waypoint_windows(seq: Sequence, vcfg, tempo: float = 1.0):
    """Windows of a recording with waypoints inside the interval between two of them, at one gait tempo:
    ``(imu (E, 6, W), R_wl (E, 3, 3) from the phone's orientation, u_map (E, 2) the interval's mean velocity in the
    map's frame (m/s, scaled by the tempo), segment (E,) the interval's index)``."""
    path = seq.attrs.get("_path", seq.name)
    check_preconditions(seq, None, VelocityMode, path=path)
    if seq.q_device_wxyz is None:
        raise InputError(path, "has waypoints but no phone orientation (/imu/q_device): its targets cannot be brought into the phone's frame")
    t_wp, p_wp = _waypoint_segments(seq)
    gyro, acc, grav, t_orig, s = _resampled(seq, tempo)
    ends, imu, R_il = recording_windows(gyro, acc, seq.rate_hz, vcfg.window, vcfg.wp_train_every, gravity_i=grav)
    te = t_orig[ends] if len(ends) else np.zeros(0)
    seg = np.searchsorted(t_wp, te, side="right") - 1
    good = (seg >= 0) & (seg < len(t_wp) - 1) & (ends >= vcfg.window - 1)
    seg = seg[good]
    dt = t_wp[seg + 1] - t_wp[seg]
    u_map = (p_wp[seg + 1] - p_wp[seg]) / dt[:, None] * s
    i = np.clip(np.searchsorted(seq.t_s, te[good]), 0, len(seq.t_s) - 1)
    R_wl = quat_to_rot(seq.q_device_wxyz[i]) @ R_il[good]
    return imu[good], R_wl, u_map, seg


def _rot2(yaw: float, v: np.ndarray) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1]], axis=1)


def interval_sums(predict: Callable[[np.ndarray], np.ndarray], seq: Sequence, vcfg):
    """The network on the windows of a recording with waypoints (:func:`waypoint_windows`, at tempo 1), summed
    over each interval: ``(est (K, 2), ref (K, 2), p (E, >= 2), u_map (E, 2))``, the sums of its velocities through
    the phone's orientation (world frame) and of the intervals' mean velocities (map frame), the predictions and
    the windows' targets; None without windows. ``predict``: network inputs (E, 6, W) -> outputs (E, >= 2)."""
    imu, R_wl, u_map, seg = waypoint_windows(seq, vcfg, 1.0)
    if len(seg) == 0:
        return None
    p = np.asarray(predict(imu), dtype=float)
    v_w = (R_wl[:, :2, :2] @ p[:, :2, None])[:, :, 0]
    K = int(seg.max()) + 1
    est, ref = np.zeros((K, 2)), np.zeros((K, 2))
    np.add.at(est, seg, v_w)
    np.add.at(ref, seg, u_map)
    return est, ref, p, u_map


def waypoint_examples(seq: Sequence, vcfg, yaw_map_rad: float, tempo: float = 1.0, with_segments: bool = False):
    """Windows and targets of a recording with waypoints: each window's interval velocity in its L frame
    (``(imu, target)``; with ``with_segments`` also each window's interval index)."""
    imu, R_wl, u_map, seg = waypoint_windows(seq, vcfg, tempo)
    u_w = np.zeros((len(u_map), 3))
    u_w[:, :2] = _rot2(-yaw_map_rad, u_map)
    v_l = (R_wl.mT @ u_w[:, :, None])[:, :, 0]
    if with_segments:
        return imu, v_l[:, :2].astype(np.float32), seg
    return imu, v_l[:, :2].astype(np.float32)


def is_sparse(seq: Sequence) -> bool:
    """True for a recording whose reference is sparse (waypoints, landmarks, GPS fixes)."""
    return seq.gt is not None and not seq.gt.is_dense


def build_examples(seqs: list[Sequence], vcfg, tempos: tuple[float, ...], map_yaws: dict[str, float] | None = None) -> Examples:
    """Windows of the recordings at each tempo; recordings with waypoints need their map yaw in ``map_yaws``."""
    imus, targets, recs, speed, groups = [], [], [], [], []
    next_group = 0
    for i, s in enumerate(seqs):
        for tempo in tempos:
            if is_sparse(s):
                x, y, seg = waypoint_examples(s, vcfg, map_yaws.get(s.name, 0.0) if vcfg.wp_loss == "speed" else map_yaws[s.name], tempo, with_segments=True)
                groups.append(next_group + seg)
                next_group += int(seg.max()) + 1 if len(seg) else 0
            else:
                x, y = recording_examples(s, vcfg, tempo)
                groups.append(np.full(len(y), -1))
            imus.append(x)
            targets.append(y)
            recs.append(np.full(len(y), i))
            speed.append(np.full(len(y), is_sparse(s) and vcfg.wp_loss != "vector"))
    if not imus:
        return Examples(np.zeros((0, 6, vcfg.window), np.float32), np.zeros((0, 2), np.float32), np.zeros(0, int), [])
    only = np.concatenate(speed)
    group = np.concatenate(groups).astype(np.int64)
    return Examples(np.concatenate(imus), np.concatenate(targets), np.concatenate(recs), [s.name for s in seqs], only if only.any() else None, group if (group >= 0).any() else None)


def gyro_bias_removed(seq: Sequence, cfg: FilterConfig, echo: Callable[[str], None] = print) -> Sequence:
    """``seq`` with the gyro bias from the phone's own orientation taken out where the runtime would take it
    (``cfg.device_gyro_bias_min_z``, :func:`pdr_core.pipeline.init.significant_device_gyro_bias`): the network and the
    filter then train on the gyro they are fed at run time."""
    b = significant_device_gyro_bias(seq, cfg.device_gyro_bias_min_z)
    if b is None:
        return seq
    d = np.degrees(b)
    echo(f"{seq.name}: gyro bias [{d[0]:.2f}, {d[1]:.2f}, {d[2]:.2f}] deg/s from the phone's orientation taken out")
    return dataclasses.replace(seq, gyro_rad_s=seq.gyro_rad_s - b)


def speed_scale(predict: Callable[[np.ndarray], np.ndarray], seqs: list[Sequence], vcfg) -> tuple[float, int]:
    """The factor on the network's velocities that makes its reading of waypoint intervals as long as the intervals:
    the median over the recordings with waypoints of ``sum_k |d_k| / sum_k |sum of the network's velocities over
    interval k|`` (windows at the runtime's spacing, ``update_every``; through the phone's orientation, so the map's
    yaw does not matter), with the number of recordings it came from; ``(1.0, 0)`` without any.
    ``predict``: network inputs (E, 6, W) -> outputs (E, >= 2)."""
    wcfg = dataclasses.replace(vcfg, wp_train_every=vcfg.update_every)
    ratios = []
    for s in seqs:
        sums = interval_sums(predict, s, wcfg) if is_sparse(s) and s.q_device_wxyz is not None else None
        if sums is None:
            continue
        e = np.linalg.norm(sums[0], axis=1).sum()
        if e > 0:
            ratios.append(np.linalg.norm(sums[1], axis=1).sum() / e)
    return (float(np.median(ratios)), len(ratios)) if ratios else (1.0, 0)
