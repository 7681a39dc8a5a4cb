"""The velocity-measurement network (velocity mode, :mod:`pdr_core.model.velocity`).

Input ``imu_local`` (batch, 6, W): a window of gyro and acceleration (minus its mean) in the local frame L,
SI units; the normalisation is part of the model. Output ``vel`` (batch, 5): the horizontal velocity in L
(m/s, 2), its variances ((m/s)^2, 2, bounded to [VAR_MIN, VAR_MAX]) and ``z_up`` in [-3, 3], the paper's
noise scaling of the zero-vertical-velocity pseudo-measurement (``N_up = N0_up 10**z_up``).

Layers: four strided 1-D convolutions (6 -> 32 -> 64 -> 64 -> 64, ReLU), average over time, dropout, a linear
head. The head starts at zero for ``z_up`` (the paper's constant) and small for the rest. The velocity comes from
the head either as its two Cartesian components (``head = "cartesian"``) or as a speed times a unit direction
(``head = "polar"``: a softplus speed and a 2-vector normalised to length one, so that an uncertain direction
cannot shrink the speed the way averaging vectors does). With ``acc_channels = "shape"`` the convolutions see the
acceleration divided by its window RMS and that RMS's log as a channel of its own (how hard the phone is shaken
apart from the waveform).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from pdr_core.model.velocity import VAR_MAX_M2_S2, VAR_MIN_M2_S2, Z_UP_MAX
from pdr_learn.net import NormalisedInput

N_IN = 6
N_OUT = 5
HEADS = ("cartesian", "polar")
CHANNEL_SCALINGS = ("absolute", "shape")  # acc_channels and gyro_channels


class VelocityNet(NormalisedInput, nn.Module):
    """Window of local-frame IMU -> [v_x, v_y, var_x, var_y, z_up]."""

    def __init__(self, window: int = 400, width: int = 64, dropout: float = 0.2, mean=None, std=None, head: str = "cartesian", acc_channels: str = "absolute", gyro_channels: str = "absolute", lowpass_samples: int = 0) -> None:
        super().__init__()
        if head not in HEADS:
            raise ValueError(f"head must be one of {', '.join(HEADS)}, not {head!r}")
        if acc_channels not in CHANNEL_SCALINGS:
            raise ValueError(f"acc_channels must be one of {', '.join(CHANNEL_SCALINGS)}, not {acc_channels!r}")
        if gyro_channels not in CHANNEL_SCALINGS:
            raise ValueError(f"gyro_channels must be one of {', '.join(CHANNEL_SCALINGS)}, not {gyro_channels!r}")
        if int(lowpass_samples) < 0:
            raise ValueError("lowpass_samples must be 0 (off) or a positive whole number")
        # "shape": the acceleration divided by its window RMS, and the log of that RMS as a channel of its own
        self.shape = acc_channels == "shape"
        self.gyro_shape = gyro_channels == "shape"  # the same for the gyro
        # a Hann low-pass of this many samples over every channel before the convolutions (0: none)
        self.lowpass = int(lowpass_samples)
        if self.lowpass:
            k = torch.hann_window(self.lowpass + 2, periodic=False, dtype=torch.float64)[1:-1]
            self.register_buffer("lowpass_kernel", (k / k.sum()).expand(N_IN, 1, -1).clone())
        self.window = int(window)
        self.polar = head == "polar"
        w1 = width // 2
        self.features = nn.Sequential(
            nn.Conv1d(N_IN + int(self.shape) + int(self.gyro_shape), w1, kernel_size=8, stride=4), nn.ReLU(),
            nn.Conv1d(w1, width, kernel_size=5, stride=2), nn.ReLU(),
            nn.Conv1d(width, width, kernel_size=5, stride=2), nn.ReLU(),
            nn.Conv1d(width, width, kernel_size=3, stride=1), nn.ReLU(),
        )
        self.drop = nn.Dropout(dropout)
        # cartesian: [v_x, v_y, var logits (2), z_up]; polar: the same and a speed logit (last)
        self.head = nn.Linear(2 * width, N_OUT + int(self.polar))
        nn.init.normal_(self.head.weight, std=1e-3)
        nn.init.zeros_(self.head.bias)
        with torch.no_grad():
            self.head.weight[4].zero_()
        self._register_normalisation(N_IN, mean, std)

    def inputs(self, imu_local: torch.Tensor) -> torch.Tensor:
        """What the convolutions see: the normalised window (B, 6, W); with ``acc_channels = "shape"`` the gyro
        normalised, the acceleration over its window RMS (m/s^2, over the three axes and the window) and log RMS
        (B, 7, W); with ``gyro_channels = "shape"`` the gyro likewise (over its RMS in rad/s, log RMS last). With
        ``lowpass_samples`` the window is first smoothed by a Hann kernel of that length."""
        if self.lowpass:
            k = self.lowpass_kernel.to(imu_local.dtype)
            imu_local = nn.functional.conv1d(imu_local, k, padding=self.lowpass // 2, groups=N_IN)[..., : imu_local.shape[-1]]
        x = self.normalise(imu_local)
        if not (self.shape or self.gyro_shape):
            return x

        def shape(a):
            rms = torch.sqrt((a * a).mean(dim=(1, 2), keepdim=True) + 1e-4)
            return a / rms, torch.log(rms).expand(-1, 1, a.shape[-1])

        g, log_g = shape(imu_local[:, :3]) if self.gyro_shape else (x[:, :3], None)
        a, log_a = shape(imu_local[:, 3:6]) if self.shape else (x[:, 3:6], None)
        return torch.cat([c for c in (g, a, log_a, log_g) if c is not None], dim=1)

    def forward(self, imu_local: torch.Tensor) -> torch.Tensor:
        """(B, 6, W) -> (B, 5): v_x, v_y (m/s), var_x, var_y ((m/s)^2), z_up."""
        f = self.features(self.inputs(imu_local))
        f = torch.cat([f.mean(dim=-1), f[:, :, -1]], dim=-1)  # the whole window, and its end
        o = self.head(self.drop(f))
        lo, hi = math.log(VAR_MIN_M2_S2), math.log(VAR_MAX_M2_S2)
        # log variance: a sigmoid between the bounds, centred at their geometric middle for a zero head
        var = torch.exp(lo + (hi - lo) * torch.sigmoid(o[:, 2:4]))
        z_up = Z_UP_MAX * torch.tanh(o[:, 4:5])
        v = o[:, :2]
        if self.polar:
            direction = v / torch.sqrt((v * v).sum(-1, keepdim=True) + 1e-12)
            v = nn.functional.softplus(o[:, 5:6]) * direction
        return torch.cat([v, var, z_up], dim=-1)
