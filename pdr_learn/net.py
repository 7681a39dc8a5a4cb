"""The noise-adapter network (``docs/method.md``, "The noise adapter").

Conv1d(6->32, k=6, dilation=2) -> ReLU -> Dropout -> Conv1d(32->32, k=5, dilation=3) -> ReLU -> Dropout ->
Linear(32->3) -> 3 tanh. Causal (left padding only), receptive field 23 samples. The input normalisation is
part of the model (buffers ``mean`` and ``std``), so the model takes raw IMU in SI units, (batch, 6, time),
channel order :data:`pdr_core.config.IMU_CHANNELS`; the output ``z`` is (batch, time, 3), ``N = N0 * 10**z``.

With ``inputs = "invariant"`` the convolutions see, instead of the six IMU axes, four quantities that do not depend
on how the phone is held (any rotation of the phone frame leaves them unchanged), computed inside the model from
the same raw input: ``|w|``, ``|a|``, the rotation rate about the acceleration ``w . a / |a|`` and across it
``|w x a| / |a|`` (with the raw accelerometer, ``a`` is mostly gravity: the vertical and horizontal rotation rates).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from pdr_core.model.adapter import Z_MAX
from pdr_core.config import IMU_CHANNELS

N_CHANNELS = len(IMU_CHANNELS)
ADAPTER_INPUTS = ("imu", "invariant")
N_INVARIANT = 4
_EPS_ACC = 1e-3  # m/s^2, floor of |a| in the invariant features


def invariant_features(imu: torch.Tensor) -> torch.Tensor:
    """(B, 6, T) gyro then acceleration -> (B, 4, T): ``|w|``, ``|a|``, ``w . a / |a|``, ``|w x a| / |a|``."""
    w, a = imu[:, :3], imu[:, 3:]
    na = torch.sqrt((a * a).sum(1) + _EPS_ACC**2)
    along = (w * a).sum(1) / na
    across = torch.sqrt((torch.linalg.cross(w, a, dim=1) ** 2).sum(1) + 1e-12) / na
    return torch.stack([torch.sqrt((w * w).sum(1) + 1e-12), na, along, across], dim=1)


class NormalisedInput:
    """Input normalisation inside a model (buffers ``mean`` and ``std``, float64, per channel), so that the
    exported model takes raw SI units. Mixed into an ``nn.Module``."""

    def _register_normalisation(self, n_channels: int, mean=None, std=None) -> None:
        as64 = lambda x, fill: torch.full((n_channels,), fill, dtype=torch.float64) if x is None else torch.as_tensor(np.asarray(x), dtype=torch.float64)  # noqa: E731
        self.register_buffer("mean", as64(mean, 0.0))
        self.register_buffer("std", as64(std, 1.0))

    def set_normalisation(self, mean: np.ndarray, std: np.ndarray) -> None:
        self.mean.copy_(torch.as_tensor(np.asarray(mean), dtype=self.mean.dtype))
        self.std.copy_(torch.as_tensor(np.maximum(np.asarray(std), 1e-6), dtype=self.std.dtype))

    def normalise(self, x: torch.Tensor) -> torch.Tensor:
        """``(x - mean) / std`` for ``x`` (B, channels, time), in ``x``'s dtype."""
        return (x - self.mean.to(x.dtype)[None, :, None]) / self.std.to(x.dtype)[None, :, None]


class NoiseAdapterNet(NormalisedInput, nn.Module):
    """The paper's adapter. The head starts at zero (``head_init_std = 0``), so an untrained model is the constant
    adapter exactly; its gradient is not zero, so training moves it (and then the convolutions) at once."""

    def __init__(self, hidden: int = 32, dropout: float = 0.5, head_init_std: float = 0.0, mean=None, std=None, inputs: str = "imu"):
        super().__init__()
        if inputs not in ADAPTER_INPUTS:
            raise ValueError(f"inputs must be one of {ADAPTER_INPUTS}, not {inputs!r}")
        self.inputs = inputs
        n_in = N_INVARIANT if inputs == "invariant" else N_CHANNELS
        self.k1, self.d1, self.k2, self.d2 = 6, 2, 5, 3
        self.conv1 = nn.Conv1d(n_in, hidden, kernel_size=self.k1, dilation=self.d1)
        self.conv2 = nn.Conv1d(hidden, hidden, kernel_size=self.k2, dilation=self.d2)
        self.drop = nn.Dropout(dropout)
        self.head = nn.Linear(hidden, 3)
        if head_init_std > 0:
            nn.init.normal_(self.head.weight, std=head_init_std)
        else:
            nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)
        self._register_normalisation(n_in, mean, std)

    def features(self, imu: torch.Tensor) -> torch.Tensor:
        """What the convolutions see before normalisation: the IMU itself, or :func:`invariant_features`."""
        return invariant_features(imu) if self.inputs == "invariant" else imu

    @property
    def receptive_field(self) -> int:
        return 1 + (self.k1 - 1) * self.d1 + (self.k2 - 1) * self.d2

    def forward(self, imu: torch.Tensor) -> torch.Tensor:
        """``imu`` (B, 6, T) raw SI units -> ``z`` (B, T, 3) in [-3, 3]."""
        x = self.normalise(self.features(imu))
        x = nn.functional.pad(x, ((self.k1 - 1) * self.d1, 0))
        x = self.drop(torch.relu(self.conv1(x)))
        x = nn.functional.pad(x, ((self.k2 - 1) * self.d2, 0))
        x = self.drop(torch.relu(self.conv2(x)))
        return Z_MAX * torch.tanh(self.head(x.transpose(1, 2)))
