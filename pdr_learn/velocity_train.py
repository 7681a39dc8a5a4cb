"""Training the velocity-measurement network (``pdr-train --mode velocity``).

(Over 600 lines with a reason: the dense and the waypoint targets, the likelihood and the training loop use one
window cutting and one configuration; split apart they would pass both back and forth.)

Supervised on reference velocities: for each recording with a reference, windows every ``train_every``
samples are cut exactly as the runtime cuts them (:func:`pdr_core.model.velocity.recording_windows`), and the target is
the reference's horizontal velocity in the window's local frame L, ``(R_wi_ref R_il)^T v_ref``. Augmentation:
gait tempo (the recording resampled in time by a factor s: gyro x s, gravity-free acceleration x s^2,
velocity x s), a random yaw of each window and its target (the network must not depend on how the phone is
held), a small random tilt of the window, a random constant gyro bias and acceleration noise. Loss: the Gaussian negative log-likelihood of the
target under the predicted mean and variances, so the variances the filter uses are learned. Validation is by
recording (patterns, for example one person left out), never by window.

Recordings with waypoints (a sparse reference: positions every few seconds, no orientation) train the same
network (docs/velocity.md, "Training on waypoints"): the target of a window inside the interval between two
waypoints is the interval's mean velocity ``(w_k - w_{k-1}) / (t_k - t_{k-1})`` (the displacement between them
spread evenly over the interval), brought from the map's frame into the window's L frame through the phone's own
orientation and a per-recording yaw between the phone's world frame and the map. That yaw is fitted (closed form,
:func:`pdr_core.evaluation.metrics.fit_yaw_2d`) between the waypoint displacements and the displacements that a
network trained first on the dense recordings alone predicts over the same intervals. Windows are cut every
``wp_train_every`` samples there (the walks are long).
"""

from __future__ import annotations

import csv
import dataclasses
import fnmatch
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from pdr_core.config import FilterConfig, dataclass_from_dict, toml_section
from pdr_core.errors import InputError
from pdr_core.filter.lie import so3_exp
from pdr_core.evaluation.metrics import fit_yaw_2d
from pdr_core.io.sequence import REPAIR_MAX_S, Sequence, check_preconditions, read_sequence
from pdr_core.model.velocity import DEFAULT_UPDATE_EVERY, DEFAULT_WINDOW, recording_windows
from pdr_learn.examples import Examples, build_examples, gyro_bias_removed, interval_sums, is_sparse, recording_examples, speed_scale
from pdr_learn.velocity_net import CHANNEL_SCALINGS, HEADS, VelocityNet


WP_LOSSES = ("vector", "speed", "speed_direction")  # VelocityTrainConfig.wp_loss


@dataclass(frozen=True)
class VelocityTrainConfig:
    """Settings of velocity-mode training (the ``[velocity]`` table of ``pdr-train --config``)."""

    window: int = DEFAULT_WINDOW  # samples per network window
    update_every: int = DEFAULT_UPDATE_EVERY  # samples between the filter's velocity updates (runtime)
    train_every: int = 40  # samples between training windows
    tempos: tuple[float, ...] = (0.85, 1.0, 1.15)  # gait-tempo factors of the augmentation
    batch_size: int = 256
    epochs: int = 10
    max_minutes: float = 8.0
    lr: float = 1e-3
    lr_min: float = 1e-5
    weight_decay: float = 1e-4
    dropout: float = 0.2
    width: int = 64
    # how the network gives the velocity: "cartesian" (two components) or "polar" (speed times unit direction)
    head: str = "cartesian"
    # the acceleration channels: "absolute" (as measured) or "shape" (divided by the window's RMS, log RMS apart;
    # the default since 2026-12-12: leave-one-person-out mean ATE 2.22 / 2.33 m on Inria / OxIOD against 2.41 / 2.37,
    # docs/velocity.md)
    acc_channels: str = "shape"
    gyro_channels: str = "absolute"  # the same choice for the gyro channels
    lowpass_samples: int = 0  # a Hann low-pass of this many samples over the window inside the model (0: none)
    # beta-NLL: each window's negative log-likelihood weighted by its predicted variance ** nll_beta (held
    # constant in the gradient), so that windows the network calls uncertain still pull its mean; 0: the plain
    # likelihood, 1: the mean learns as under a squared error
    nll_beta: float = 0.0
    gyro_bias_std_rad_s: float = 0.02
    acc_noise_std_m_s2: float = 0.05
    # the window's acceleration scaled by a random factor, log-uniform in this range, the target kept (people and
    # placements differ in how hard the phone is shaken at one speed); (1, 1): off. (0.5, 2) from 2026-12-21: the
    # museum left out 6.87 -> 5.90 m aligned, its distance error 0.33 -> 0.23, the malls within 0.1 m
    # (docs/velocity.md, "The acceleration's amplitude"); (0.33, 3) since 2026-12-24: the museum 5.24 -> 4.73 m
    # (docs/results.md, "A wider acceleration scaling")
    acc_scale_range: tuple[float, float] = (0.33, 3.0)
    # small random tilt of each window (L's up axis is an estimate); off: 1.5 deg (0.026) made the held-out
    # validation RMSE worse in the Guillaume fold (0.85 against 0.69 m/s after 15 epochs)
    tilt_std_rad: float = 0.0
    grad_clip: float = 5.0
    seed: int = 0
    threads: int = 0  # torch threads (0: torch's default; 1 is far faster on a 2-core machine busy with other jobs)
    val_patterns: tuple[str, ...] = ()
    # keep the epoch with the best validation likelihood (False: the last epoch; the validation recordings
    # then only report, as in a leave-one-person-out evaluation)
    early_stopping: bool = True
    # end-to-end fine-tuning through the differentiable filter (0 minutes: none): windows of ft_window_s seconds
    # started from the reference state, loss = mean squared horizontal displacement error
    ft_minutes: float = 0.0
    ft_window_s: float = 10.0
    ft_batch_size: int = 8
    ft_lr: float = 1e-4
    # recordings with waypoints: windows every wp_train_every samples; the network that fits each recording's map
    # yaw is first trained wp_bootstrap_epochs epochs on the dense recordings alone
    wp_train_every: int = 200
    wp_bootstrap_epochs: int = 4
    # what a window of a recording with waypoints learns from its interval's mean velocity: "vector" (both
    # components in its L frame, through the phone's orientation and the fitted map yaw) or "speed" (its length
    # only: unaffected by an error of the phone's heading or of the map yaw, which shrink a vector target), or
    # "speed_direction" (its length, and its direction by 1 - cos of the angle to it, which cannot shrink the speed;
    # the default since 2026-12-20: each place left out, better than "vector" at the waypoints aligned, in distance
    # and segment velocity on both malls, docs/velocity.md; the shipped model of 2026-12-17 was trained with "vector")
    wp_loss: str = "speed_direction"
    # after training, the factor on the network's velocities that makes the training recordings' waypoint
    # intervals as long as the network reads them (speed_scale, in the model's metadata; 1 without waypoints)
    calibrate_speed: bool = False
    # weight of the interval term (0: off; 10 the default since 2026-12-20, with wp_map_yaw = "phone": each place
    # left out better in every figure, docs/velocity.md): for the windows of one interval between two waypoints (in one batch),
    # the squared difference (m/s)^2 between the length of their mean predicted velocity, each turned into a
    # frame common to the interval, and the interval's mean speed: the per-window targets' chord speed does not
    # see that window-to-window scatter of the directions shortens the sum of the velocities
    wp_interval_weight: float = 10.0
    # the interval term on the mean vector in that frame against (speed, 0) (its length and its direction, which
    # the length alone leaves free) instead of its length alone
    wp_interval_vector: bool = False
    # the yaw between a waypoint walk's map and the phone's world frame: "fitted" per walk (with a network trained
    # wp_bootstrap_epochs on the dense recordings) or "phone": none, the map taken as east/north like the phone's
    # own orientation (a magnetic-north-referenced rotation vector; landmarks in metres east/north; the default
    # since 2026-12-20)
    wp_map_yaw: str = "phone"

    def __post_init__(self) -> None:
        object.__setattr__(self, "tempos", tuple(float(x) for x in self.tempos))
        object.__setattr__(self, "val_patterns", tuple(self.val_patterns))
        object.__setattr__(self, "acc_scale_range", tuple(float(x) for x in self.acc_scale_range))
        if len(self.acc_scale_range) != 2 or not (0 < self.acc_scale_range[0] <= self.acc_scale_range[1]):
            raise ValueError("acc_scale_range must be two positive factors, the smaller first")
        for name in ("window", "update_every", "train_every", "batch_size", "epochs", "width", "wp_train_every", "wp_bootstrap_epochs"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be a positive whole number")
        if int(self.threads) < 0:
            raise ValueError("threads must be 0 (torch's default) or a positive whole number")
        if not self.tempos or min(self.tempos) <= 0:
            raise ValueError("tempos must be positive factors")
        if self.wp_map_yaw not in ("fitted", "phone"):
            raise ValueError("wp_map_yaw must be 'fitted' or 'phone'")
        if self.head not in HEADS:
            raise ValueError(f"head must be one of {', '.join(HEADS)}")
        if self.acc_channels not in CHANNEL_SCALINGS or self.gyro_channels not in CHANNEL_SCALINGS:
            raise ValueError(f"acc_channels and gyro_channels must be one of {', '.join(CHANNEL_SCALINGS)}")
        if int(self.lowpass_samples) < 0:
            raise ValueError("lowpass_samples must be 0 (off) or a positive whole number")
        if self.wp_loss not in WP_LOSSES:
            raise ValueError(f"wp_loss must be one of {', '.join(WP_LOSSES)}, not {self.wp_loss!r}")
        if not (0 <= self.nll_beta <= 1):
            raise ValueError("nll_beta must be in [0, 1]")
        if not (0 <= self.dropout < 1):
            raise ValueError("dropout must be in [0, 1)")
        if self.max_minutes <= 0 or self.lr <= 0 or self.lr_min <= 0 or self.ft_lr <= 0:
            raise ValueError("max_minutes, lr, lr_min and ft_lr must be positive")
        if not (math.isfinite(float(self.wp_interval_weight)) and float(self.wp_interval_weight) >= 0):
            raise ValueError("wp_interval_weight must be a number >= 0 (0: off)")
        if self.ft_minutes < 0 or self.ft_window_s <= 0 or self.ft_batch_size < 1:
            raise ValueError("ft_minutes must be >= 0, ft_window_s and ft_batch_size positive")

    @classmethod
    def from_toml(cls, path) -> "VelocityTrainConfig":
        return dataclass_from_dict(cls, toml_section(path, "velocity"), path)

    def to_dict(self) -> dict[str, Any]:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()}


def map_yaw(net: VelocityNet, seq: Sequence, vcfg: VelocityTrainConfig) -> float:
    """The yaw (rad) from the phone's world frame to the map's of a recording with waypoints: ``map = R(yaw)
    world``, fitted between the waypoint displacements and the displacements the network predicts over the same
    intervals (:func:`interval_sums`)."""
    sums = interval_sums(lambda x: _predict(net, x), seq, vcfg)
    return 0.0 if sums is None else fit_yaw_2d(sums[0], sums[1])


def _augment(x: np.ndarray, y: np.ndarray, vcfg: VelocityTrainConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Random yaw of window and target, a small random tilt of the window (the target stays: L's up axis is only
    an estimate), a constant gyro bias, acceleration noise (copies)."""
    B = len(y)
    if vcfg.tilt_std_rad > 0:
        phi = np.zeros((B, 3))
        phi[:, :2] = rng.normal(0, vcfg.tilt_std_rad, (B, 2))
        R_t = so3_exp(phi).astype(np.float32)  # (B, 3, 3) about horizontal axes
        x = np.concatenate([R_t @ x[:, :3], R_t @ x[:, 3:]], axis=1)
    th = rng.uniform(0, 2 * np.pi, B).astype(np.float32)
    c, s = np.cos(th)[:, None], np.sin(th)[:, None]
    x = x.copy()
    for a, b in ((0, 1), (3, 4)):
        xa, xb = x[:, a].copy(), x[:, b]
        x[:, a] = c * xa - s * xb
        x[:, b] = s * xa + c * xb
    y = np.stack([c[:, 0] * y[:, 0] - s[:, 0] * y[:, 1], s[:, 0] * y[:, 0] + c[:, 0] * y[:, 1]], axis=1)
    x[:, :3] += rng.normal(0, vcfg.gyro_bias_std_rad_s, (B, 3, 1)).astype(np.float32)
    lo, hi = vcfg.acc_scale_range
    if hi > lo:
        x[:, 3:] *= np.exp(rng.uniform(math.log(lo), math.log(hi), (B, 1, 1))).astype(np.float32)
    x[:, 3:] += rng.normal(0, vcfg.acc_noise_std_m_s2, x[:, 3:].shape).astype(np.float32)
    return x, y


def nll_loss(out: torch.Tensor, target: torch.Tensor, beta: float = 0.0, speed_only: torch.Tensor | None = None, direction: bool = False) -> torch.Tensor:
    """Mean Gaussian negative log-likelihood of the horizontal target under ``out`` = [v, var, z_up]; with
    ``beta > 0`` each term is weighted by ``var ** beta`` taken as a constant (beta-NLL). Windows flagged in
    ``speed_only`` (bool) are scored on the length of the velocity alone (variance: the mean of the two, counted
    twice so that such a window weighs as much as another); with ``direction`` plus 1 - cos of the angle between the
    velocity and its target."""
    var = out[:, 2:4]
    nll = 0.5 * ((out[:, :2] - target) ** 2 / var + torch.log(var))
    if beta > 0:
        nll = nll * var.detach() ** beta
    nll = nll.sum(-1)
    if speed_only is not None and bool(speed_only.any()):
        v = var.mean(-1)
        speed = torch.sqrt((out[:, :2] ** 2).sum(-1) + 1e-12)
        target_speed = torch.linalg.vector_norm(target, dim=-1)
        s_nll = ((speed - target_speed) ** 2 / v + torch.log(v))
        if beta > 0:
            s_nll = s_nll * v.detach() ** beta
        if direction:
            s_nll = s_nll + 1.0 - (out[:, :2] * target).sum(-1) / (speed * target_speed + 1e-6)
        nll = torch.where(speed_only, s_nll, nll)
    return nll.mean()


INTERVAL_MIN_SPEED_M_S = 0.2  # intervals slower than this have no direction to turn their windows by: left out


def interval_loss(out: torch.Tensor, target: torch.Tensor, group: torch.Tensor, vector: bool = False) -> torch.Tensor:
    """Mean over the intervals with at least two windows in the batch (``group`` >= 0; target speed at least
    :data:`INTERVAL_MIN_SPEED_M_S`) of (|mean_k R(-angle(target_k)) v_k| - |target|)^2: each window's predicted
    velocity turned by the angle that takes its own target onto +x, which is one frame for all windows of an
    interval (they share the interval's velocity; only their L frames differ), so the mean's length is what the
    sum of the velocities covers; ``vector``: |mean_k R(-angle(target_k)) v_k - (|target|, 0)|^2 instead (the
    length and the direction the interval's windows share). Zero (with a gradient) when no interval qualifies."""
    speed = torch.linalg.vector_norm(target, dim=-1)
    keep = (group >= 0) & (speed >= INTERVAL_MIN_SPEED_M_S)
    if not bool(keep.any()):
        return out[:, 0].sum() * 0.0
    g = torch.unique(group[keep], return_inverse=True)[1]
    c, s = target[keep, 0] / speed[keep], target[keep, 1] / speed[keep]
    v = out[keep, :2]
    r = torch.stack([c * v[:, 0] + s * v[:, 1], -s * v[:, 0] + c * v[:, 1]], dim=-1)  # R(-angle) v
    n_g = int(g.max()) + 1
    sums = torch.zeros(n_g, 2, dtype=out.dtype).index_add(0, g, r)
    cnt = torch.zeros(n_g, dtype=out.dtype).index_add(0, g, torch.ones_like(c))
    tgt = torch.zeros(n_g, dtype=out.dtype).index_add(0, g, speed[keep]) / cnt
    ok = cnt >= 2
    if not bool(ok.any()):
        return out[:, 0].sum() * 0.0
    mean = sums[ok] / cnt[ok, None]
    if vector:
        return ((mean[:, 0] - tgt[ok]) ** 2 + mean[:, 1] ** 2).mean()
    return ((torch.linalg.vector_norm(mean, dim=-1) - tgt[ok]) ** 2).mean()


def normalisation(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel mean and std of inputs (M, 6, W); the horizontal channels share one std (yaw symmetry)."""
    mean = x.mean(axis=(0, 2)).astype(float)
    std = x.std(axis=(0, 2)).astype(float)
    mean[[0, 1, 3, 4]] = 0.0
    for a, b in ((0, 1), (3, 4)):
        std[a] = std[b] = math.sqrt(0.5 * (std[a] ** 2 + std[b] ** 2))
    return mean, std


def error_correlation_scale(net: VelocityNet, seqs: list[Sequence], vcfg: VelocityTrainConfig) -> float:
    """How much the filter must widen the network's variances because successive windows overlap.

    The network's errors, normalised by its predicted standard deviations, at the run-time spacing
    (``update_every``) over the training recordings: the integrated autocorrelation time
    ``1 + 2 sum_k rho_k`` (lags up to one window, summed until the first non-positive value). Measurements
    that are this correlated carry the information of one measurement per that many updates.
    """
    acfs = []
    lags = max(1, vcfg.window // vcfg.update_every)
    cfg_rt = dataclasses.replace(vcfg, train_every=vcfg.update_every)
    for seq in seqs:
        x, y = recording_examples(seq, cfg_rt, 1.0)
        if len(y) <= 2 * lags:
            continue
        p = _predict(net, x)
        z = (p[:, :2] - y) / np.sqrt(p[:, 2:4])
        z = z - z.mean(axis=0)
        var = (z * z).mean(axis=0)
        acfs.append([float(np.mean((z[k:] * z[:-k]).mean(axis=0) / var)) for k in range(1, lags + 1)])
    if not acfs:
        return 1.0
    rho = np.mean(acfs, axis=0)
    pos = rho if np.all(rho > 0) else rho[: int(np.argmax(rho <= 0))]
    return float(1.0 + 2.0 * np.sum(pos))


def dense_noise_t(n: int, ends: np.ndarray, noise_e: torch.Tensor, fill: np.ndarray) -> torch.Tensor:
    """Per-sample variances (B, n, 3): ``noise_e`` (B, E, 3) at ``ends``, ``fill`` elsewhere (differentiable)."""
    B = noise_e.shape[0]
    idx = torch.as_tensor(np.asarray(ends), dtype=torch.long)
    at = torch.zeros(n, dtype=noise_e.dtype).index_fill(0, idx, 1.0)[None, :, None]
    base = torch.as_tensor(fill, dtype=noise_e.dtype).expand(B, n, 3)
    return base * (1 - at) + noise_e.new_zeros((B, n, 3)).index_copy(1, idx, noise_e)


def measurements_t(net: VelocityNet, imu: np.ndarray, n_win: int, n0_up: float, scale: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The network on windows (B * E, 6, W) -> measured values (B, E, 3) and variances (B, E, 3), as the runtime."""
    o = net(torch.from_numpy(imu)).reshape(-1, n_win, 5)
    y = torch.cat([o[..., :2], torch.zeros_like(o[..., :1])], dim=-1)
    var_up = n0_up * torch.pow(torch.tensor(10.0, dtype=o.dtype), o[..., 4:5])
    return y, torch.cat([o[..., 2:4] * scale, var_up], dim=-1)


def _ft_batch(recs, length: int, vcfg: VelocityTrainConfig, cfg: FilterConfig, rng: np.random.Generator) -> dict | None:
    """A batch of windows for fine-tuning: filter inputs, the network's windows and the reference displacement."""
    from pdr_learn.data import random_window

    ctx = vcfg.window - 1
    local_ends = np.arange(vcfg.update_every, length, vcfg.update_every)
    parts = []
    for rec in rng.choice(recs, size=vcfg.ft_batch_size):
        w = random_window(rec, length, ctx, rng)
        if len(w.t_s) < length:
            continue
        k = w.init.index
        idx = np.clip(np.arange(k - ctx, k + length), 0, None)
        seq = rec.seq
        _, imu, R_il = recording_windows(seq.gyro_rad_s[idx], seq.acc_m_s2[idx], seq.rate_hz, vcfg.window, vcfg.update_every, gravity_i=(seq.acc_m_s2 - seq.acc_lin_m_s2)[idx], ends=local_ends + ctx)
        parts.append((w, imu, R_il))
    if not parts:
        return None
    st = lambda f: np.stack([f(p) for p in parts])  # noqa: E731
    return {
        "ends": local_ends,
        "imu": np.concatenate([p[1] for p in parts]),
        "R_il": st(lambda p: p[2]),
        "gyro": st(lambda p: p[0].gyro),
        "acc": st(lambda p: p[0].acc),
        "t_s": st(lambda p: p[0].t_s - p[0].t_s[0]),
        "R_wi": st(lambda p: p[0].init.R_wi),
        "v_w": st(lambda p: p[0].init.v_w),
        "R_bi": st(lambda p: p[0].init.R_bi),
        "disp": st(lambda p: p[0].disp_ref),
        "mask": st(lambda p: p[0].disp_mask),
    }


def fine_tune(net: VelocityNet, seqs: list[Sequence], vcfg: VelocityTrainConfig, cfg: FilterConfig, echo: Callable[[str], None] = print, noise_scale: float = 1.0) -> list[float]:
    """End-to-end fine-tuning of ``net`` through the differentiable filter (velocity mode) for ``vcfg.ft_minutes``.

    Each step: a batch of ``ft_window_s`` windows started from the reference state (position at the origin), the
    network's measurements on their windows (variances times ``noise_scale``, as the runtime), the torch filter
    over them, and the mean squared horizontal error of the position against the reference displacement.
    Returns the losses.
    """
    from pdr_learn import filter as tf
    from pdr_learn.data import prepare

    recs = [prepare(s, cfg, "raw") for s in seqs]
    rng = np.random.default_rng(vcfg.seed + 1)
    opt = torch.optim.Adam(net.parameters(), lr=vcfg.ft_lr)
    length = int(round(vcfg.ft_window_s * cfg.rate_hz))
    t0, losses = time.time(), []
    dt = torch.float32
    T = lambda a: torch.as_tensor(np.asarray(a), dtype=dt)  # noqa: E731
    while (time.time() - t0) / 60 < vcfg.ft_minutes:
        b = _ft_batch(recs, length, vcfg, cfg, rng)
        if b is None:
            break
        net.train()
        B, E = b["R_il"].shape[:2]
        y, noise_e = measurements_t(net, b["imu"], E, float(cfg.N0[2]), noise_scale * cfg.velocity_noise_scale)
        noise = dense_noise_t(length, b["ends"], noise_e, cfg.N0)
        state0 = tf.make_state(T(b["R_wi"]), T(b["v_w"]), torch.zeros(B, 3, dtype=dt), R_bi=T(b["R_bi"]))
        P0 = T(np.broadcast_to(cfg.P0, (B, 18, 18)).copy())
        out = tf.run_filter(T(b["gyro"]), T(b["acc"]), torch.as_tensor(b["t_s"], dtype=torch.float64), noise, state0, P0, cfg,
                            model=tf.LearnedVelocity(b["ends"], y, T(b["R_il"])), outputs="train")
        err = out.p_w[..., :2] - T(b["disp"])[..., :2]
        mask = torch.as_tensor(b["mask"])
        loss = (torch.where(mask[..., None], err, torch.zeros_like(err)) ** 2).sum() / torch.clamp(mask.sum(), min=1)
        if not torch.isfinite(loss):
            continue
        opt.zero_grad()
        loss.backward()
        if all(torch.isfinite(p.grad).all() for p in net.parameters() if p.grad is not None):
            torch.nn.utils.clip_grad_norm_(net.parameters(), vcfg.grad_clip)
            opt.step()
            losses.append(float(loss.detach()))
            echo(f"fine-tuning step {len(losses)}: displacement loss {losses[-1]:.4g} m^2 ({(time.time() - t0) / 60:.1f} min)")
    return losses


@dataclass
class VelocityTrainReport:
    model_path: Path
    log_path: Path
    epochs_run: int
    best_epoch: int
    minutes: float
    val_rmse_m_s: float | None
    n_train_windows: int
    train_names: list[str]
    val_names: list[str]
    val_paths: list[Path]


def _predict(net: VelocityNet, x: np.ndarray, batch: int = 2048) -> np.ndarray:
    net.eval()
    with torch.no_grad():
        return np.concatenate([net(torch.from_numpy(x[k : k + batch])).numpy() for k in range(0, len(x), batch)]) if len(x) else np.zeros((0, 5))


def _new_net(vcfg: VelocityTrainConfig, tr: Examples) -> VelocityNet:
    mean, std = normalisation(tr.imu[:: max(1, len(tr) // 5000)])
    return VelocityNet(window=vcfg.window, width=vcfg.width, dropout=vcfg.dropout, mean=mean, std=std, head=vcfg.head, acc_channels=vcfg.acc_channels, gyro_channels=vcfg.gyro_channels, lowpass_samples=vcfg.lowpass_samples)


def _window_order(tr: Examples, rng: np.random.Generator, by_interval: bool) -> np.ndarray:
    """A random order of the training windows; ``by_interval``: the windows of one interval together (the
    intervals, and the other windows, in random order), so that the interval term sees them in one batch."""
    if not by_interval or tr.group is None:
        return rng.permutation(len(tr))
    n_groups = int(tr.group.max()) + 1
    unit = np.where(tr.group >= 0, tr.group, n_groups + np.arange(len(tr)))
    key = rng.permutation(n_groups + len(tr))[unit]
    return np.argsort(key, kind="stable")


def _fit(net: VelocityNet, tr: Examples, va: Examples | None, vcfg: VelocityTrainConfig, rng: np.random.Generator, progress, echo, t0: float):
    """The supervised epochs (AdamW, cosine learning rate, the likelihood loss); returns ``(rows, last epoch,
    best epoch, best state)``: the log rows, and the state of the epoch with the best validation likelihood
    (``early_stopping``; else the last)."""
    opt = torch.optim.AdamW(net.parameters(), lr=vcfg.lr, weight_decay=vcfg.weight_decay)
    steps_per_epoch = max(1, len(tr) // vcfg.batch_size)
    total = steps_per_epoch * vcfg.epochs
    rows = []
    best, best_state, best_epoch, step, epoch = math.inf, None, 0, 0, 0
    for epoch in range(1, vcfg.epochs + 1):
        net.train()
        order = _window_order(tr, rng, vcfg.wp_interval_weight > 0)
        losses = []
        batches = range(steps_per_epoch)
        for b in progress(batches, f"epoch {epoch}") if progress is not None else batches:
            idx = np.sort(order[b * vcfg.batch_size : (b + 1) * vcfg.batch_size])
            x, y = _augment(tr.imu[idx], tr.target[idx], vcfg, rng)
            lr = vcfg.lr_min + 0.5 * (vcfg.lr - vcfg.lr_min) * (1 + math.cos(math.pi * min(step, total) / total))
            for g in opt.param_groups:
                g["lr"] = lr
            out = net(torch.from_numpy(x))
            loss = nll_loss(out, torch.from_numpy(y), vcfg.nll_beta, None if tr.speed_only is None else torch.from_numpy(tr.speed_only[idx]), vcfg.wp_loss == "speed_direction")
            if vcfg.wp_interval_weight > 0 and tr.group is not None:
                loss = loss + vcfg.wp_interval_weight * interval_loss(out, torch.from_numpy(y), torch.from_numpy(tr.group[idx]), vcfg.wp_interval_vector)
            if not torch.isfinite(loss):
                continue
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), vcfg.grad_clip)
            opt.step()
            losses.append(float(loss.detach()))
            step += 1
        train_loss = float(np.mean(losses)) if losses else math.nan
        row = {"epoch": epoch, "train_nll": train_loss, "minutes": (time.time() - t0) / 60}
        score = train_loss
        if va is not None and len(va):
            p = _predict(net, va.imu)
            row["val_rmse_m_s"] = float(np.sqrt(np.mean(np.sum((p[:, :2] - va.target) ** 2, axis=1))))
            row["val_nll"] = float(nll_loss(torch.from_numpy(p), torch.from_numpy(va.target), speed_only=None if va.speed_only is None else torch.from_numpy(va.speed_only), direction=vcfg.wp_loss == "speed_direction"))
            if vcfg.early_stopping:
                score = row["val_nll"]
        if not vcfg.early_stopping:
            score = -epoch  # the last epoch
        rows.append(row)
        echo("  ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in row.items()))
        if score < best:
            best, best_epoch = score, epoch
            best_state = {k: v.clone() for k, v in net.state_dict().items()}
        if (time.time() - t0) / 60 > vcfg.max_minutes:
            echo(f"time limit of {vcfg.max_minutes:g} min reached after epoch {epoch}")
            break
    return rows, epoch, best_epoch, best_state


def train_velocity(
    paths: list[Path],
    out: Path,
    vcfg: VelocityTrainConfig,
    cfg: FilterConfig,
    progress: Callable | None = None,
    echo: Callable[[str], None] = print,
) -> VelocityTrainReport:
    """Train on the recordings ``paths`` (validation: names matching ``vcfg.val_patterns``), export ``out``."""
    from pdr_learn.export import export_velocity_onnx

    t0 = time.time()
    if vcfg.threads > 0:
        torch.set_num_threads(vcfg.threads)
    rng = np.random.default_rng(vcfg.seed)
    torch.manual_seed(vcfg.seed)
    seqs = [read_sequence(p, repair_max_s=REPAIR_MAX_S) for p in paths]
    for s in seqs:
        check_preconditions(s, cfg.rate_hz, path=s.name)
    seqs = [gyro_bias_removed(s, cfg, echo) for s in seqs]
    is_val = [any(fnmatch.fnmatch(s.name, p) for p in vcfg.val_patterns) for s in seqs]
    train_seqs = [s for s, v in zip(seqs, is_val) if not v]
    val_seqs = [s for s, v in zip(seqs, is_val) if v]
    if not train_seqs:
        raise InputError(None, "every recording matches the validation patterns: nothing left to train on")
    echo(f"velocity training: {len(train_seqs)} training, {len(val_seqs)} validation recordings; cutting windows")
    dense_train = [s for s in train_seqs if not is_sparse(s)]
    map_yaws: dict[str, float] = {}
    if any(is_sparse(s) for s in seqs):
        if not dense_train:
            raise InputError(None, "recordings with waypoints train only beside dense (motion-capture) ones: the filter's noise scale is measured on those (and, with wp_map_yaw = 'fitted', the walks' map yaws with a network trained on them first)")
        if vcfg.wp_loss != "speed" and vcfg.wp_map_yaw == "phone":
            map_yaws = {s.name: 0.0 for s in seqs if is_sparse(s)}
            echo("waypoint recordings: the map taken as the phone's east/north frame (wp_map_yaw = \"phone\")")
        elif vcfg.wp_loss != "speed":  # the speed-only loss needs no map yaw
            boot_tr = build_examples(dense_train, vcfg, vcfg.tempos)
            boot = _new_net(vcfg, boot_tr)
            echo(f"waypoint recordings: fitting each one's map yaw with a network trained {vcfg.wp_bootstrap_epochs} epochs on the {len(dense_train)} dense recordings")
            _fit(boot, boot_tr, None, dataclasses.replace(vcfg, epochs=vcfg.wp_bootstrap_epochs, early_stopping=False), rng, progress, lambda m: None, t0)
            map_yaws = {s.name: map_yaw(boot, s, vcfg) for s in seqs if is_sparse(s)}
            del boot_tr
    tr = build_examples(train_seqs, vcfg, vcfg.tempos, map_yaws)
    va = build_examples(val_seqs, vcfg, (1.0,), map_yaws) if val_seqs else None
    net = _new_net(vcfg, tr)
    log_path = out.with_suffix(".csv")
    echo(f"{len(tr)} training windows ({len(tr.names)} recordings x {len(vcfg.tempos)} tempos), {0 if va is None else len(va)} validation windows")
    rows, epoch, best_epoch, best_state = _fit(net, tr, va, vcfg, rng, progress, echo, t0)
    if best_state is not None:
        net.load_state_dict(best_state)
    noise_scale = error_correlation_scale(net, dense_train, vcfg)
    echo(f"error correlation over successive windows: variances widened {noise_scale:.2f}x in the filter")
    extra = {"noise_scale": repr(noise_scale)}
    if vcfg.ft_minutes > 0:
        ft = fine_tune(net, dense_train, vcfg, cfg, echo, noise_scale=noise_scale)
        rows.append({"epoch": "fine-tuning", "train_nll": float("nan"), "minutes": (time.time() - t0) / 60,
                     "ft_steps": len(ft), "ft_loss_first": ft[0] if ft else float("nan"), "ft_loss_last": ft[-1] if ft else float("nan")})
        if va is not None and len(va):
            p = _predict(net, va.imu)
            rows[-1]["val_rmse_m_s"] = float(np.sqrt(np.mean(np.sum((p[:, :2] - va.target) ** 2, axis=1))))
        echo(f"fine-tuned: {len(ft)} steps")
    if vcfg.calibrate_speed:
        scale, n_cal = speed_scale(lambda x: _predict(net, x), train_seqs, vcfg)
        if not n_cal:
            echo("speed calibration: no training recording with waypoints, velocities unscaled")
        elif not (0.5 <= scale <= 2.0):
            echo(f"speed calibration on {n_cal} training recordings with waypoints: factor {scale:.3f} outside 0.5-2 (the network reads almost no speed, or the references are wrong), velocities unscaled")
        else:
            extra["speed_scale"] = repr(scale)
            echo(f"speed calibration on {n_cal} training recordings with waypoints: velocities x {scale:.3f}")
    with open(log_path, "w", newline="") as fh:
        keys = list(dict.fromkeys(k for r in rows for k in r))
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    summary = {
        "training_recordings": tr.names,
        "validation_recordings": [s.name for s in val_seqs],
        "train_config": vcfg.to_dict(),
        "best_epoch": best_epoch,
        "map_yaw_rad": {k: round(v, 4) for k, v in map_yaws.items()},
    }
    export_velocity_onnx(net, out, rate_hz=cfg.rate_hz, update_every=vcfg.update_every, extra={"training": summary, **extra})
    last = rows[-1] if vcfg.ft_minutes > 0 else (rows[best_epoch - 1] if best_epoch else {})
    val_rmse = last.get("val_rmse_m_s") if rows else None
    return VelocityTrainReport(out, log_path, epoch, best_epoch, (time.time() - t0) / 60, val_rmse, len(tr), tr.names, [s.name for s in val_seqs], [p for p, v in zip(paths, is_val) if v])
