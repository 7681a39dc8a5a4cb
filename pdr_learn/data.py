"""Training data: recordings in the sequence format, their targets, and windows cut from them.

Targets come from :mod:`pdr_core.evaluation.reference`: the body-frame velocity ``[|v_h|, 0, v_z]`` of the reference
velocity on the IMU clock. A window starts where the reference is valid and carries the paper's initial state
there (``reference_initial_state``), with the position re-centred at the origin (``docs/method.md``: keep p near
the origin), plus ``context`` IMU samples before its start so the causal network has no start-up transient.
"""

from __future__ import annotations

import fnmatch
import os
from dataclasses import dataclass

import numpy as np

from pdr_core.config import FilterConfig
from pdr_core.errors import InputError
from pdr_core.evaluation.reference import ReferenceInit, body_velocity_target, gt_on_clock, reference_initial_state, velocity_w
from pdr_core.io.sequence import Sequence, check_preconditions, read_sequence, sequence_files
from pdr_core.model.modes import PaperMode


@dataclass(eq=False)
class TrainRecording:
    """One recording prepared for training."""

    seq: Sequence
    acc_filter: np.ndarray  # (N, 3) the acceleration the filter propagates with (acc_lin or acc)
    acc_net: np.ndarray  # (N, 3) the acceleration the network sees
    target_body: np.ndarray  # (N, 3) [|v_h|, 0, v_z], NaN where invalid
    valid: np.ndarray  # (N,) bool
    starts: np.ndarray  # sample indices where a window may start (reference valid)

    @property
    def name(self) -> str:
        return self.seq.name


@dataclass
class Window:
    init: ReferenceInit
    imu_net: np.ndarray  # (6, context + L) network input, gyro then acceleration
    gyro: np.ndarray  # (L, 3)
    acc: np.ndarray  # (L, 3)
    t_s: np.ndarray  # (L,)
    target: np.ndarray  # (L, 3)
    mask: np.ndarray  # (L,) bool
    disp_ref: np.ndarray  # (L, 3) reference position relative to the window's start, m (0 where invalid)
    disp_mask: np.ndarray  # (L,) bool


def prepare(seq: Sequence, cfg: FilterConfig, acc_input: str) -> TrainRecording:
    """Targets and filter inputs of one recording with a reference."""
    if seq.gt is None or not np.any(seq.gt.valid):
        raise InputError(seq.attrs.get("_path", seq.name), "has no reference: it cannot be used for training")
    if not seq.gt.is_dense:
        raise InputError(seq.attrs.get("_path", seq.name), f"has a {seq.gt.kind} reference: training needs a dense (motion-capture) one")
    check_preconditions(seq, cfg.rate_hz, PaperMode, cfg.acc_mode, acc_input=acc_input, path=seq.attrs.get("_path", seq.name))
    v, ok = velocity_w(seq.gt, seq.t_s)
    target = body_velocity_target(v)
    return TrainRecording(
        seq=seq,
        acc_filter=seq.acc_m_s2 if cfg.acc_mode == "raw" else seq.acc_lin_m_s2,
        acc_net=seq.acc_m_s2 if acc_input == "raw" else seq.acc_lin_m_s2,
        target_body=target,
        valid=ok,
        starts=np.flatnonzero(ok),
    )


def load_recordings(paths, cfg: FilterConfig, acc_input: str) -> list[TrainRecording]:
    recs = []
    for p in sequence_files(paths):
        s = read_sequence(p)
        s.attrs["_path"] = str(p)
        recs.append(prepare(s, cfg, acc_input))
    return recs


def split(recs: list[TrainRecording], val_patterns: tuple[str, ...]) -> tuple[list[TrainRecording], list[TrainRecording]]:
    """Training and validation recordings: a recording whose name matches one of the glob patterns validates.
    Split by recording, never by window."""
    is_val = [any(fnmatch.fnmatch(r.name, pat) for pat in val_patterns) for r in recs]
    return [r for r, v in zip(recs, is_val) if not v], [r for r, v in zip(recs, is_val) if v]


def normalisation(recs: list[TrainRecording], features=None) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel mean and std of the network input over the training recordings; ``features`` (a function of
    a (1, 6, T) float64 tensor, e.g. ``NoiseAdapterNet.features``): of what it makes of the input instead."""
    x = np.concatenate([np.concatenate([r.seq.gyro_rad_s, r.acc_net], axis=1) for r in recs], axis=0)
    if features is not None:
        import torch

        with torch.no_grad():
            x = features(torch.as_tensor(x.T[None], dtype=torch.float64))[0].numpy().T
    return x.mean(axis=0), np.maximum(x.std(axis=0), 1e-6)


def cut_window(rec: TrainRecording, start: int, length: int, context: int) -> Window:
    """The window of ``length`` samples from the first valid reference sample at or after ``start``."""
    init = reference_initial_state(rec.seq, start_index=start)
    k = init.index
    n = min(length, len(rec.seq) - k)
    a = max(0, k - context)
    imu = np.concatenate([rec.seq.gyro_rad_s[a : k + n], rec.acc_net[a : k + n]], axis=1).T
    if k - a < context:  # repeat the first sample where the recording has no earlier context
        imu = np.concatenate([np.repeat(imu[:, :1], context - (k - a), axis=1), imu], axis=1)
    p_ref, _, ok_p = gt_on_clock(rec.seq.gt, rec.seq.t_s[k : k + n], orientations=False)
    disp = np.nan_to_num(p_ref - init.p_w)
    init = ReferenceInit(init.index, init.t_s, init.R_wi, init.v_w, np.zeros(3), init.R_wb, init.R_bi)
    return Window(
        init=init,
        imu_net=imu,
        gyro=rec.seq.gyro_rad_s[k : k + n],
        acc=rec.acc_filter[k : k + n],
        t_s=rec.seq.t_s[k : k + n],
        target=np.nan_to_num(rec.target_body[k : k + n]),
        mask=rec.valid[k : k + n].copy(),
        disp_ref=disp,
        disp_mask=ok_p,
    )


def random_window(rec: TrainRecording, length: int, context: int, rng: np.random.Generator) -> Window:
    starts = rec.starts[rec.starts <= max(rec.starts[0], len(rec.seq) - length)]
    return cut_window(rec, int(rng.choice(starts)), length, context)


def fixed_windows(rec: TrainRecording, length: int, context: int) -> list[Window]:
    """Non-overlapping windows covering the recording (for validation), the last one possibly shorter."""
    out, k = [], int(rec.starts[0])
    while k < len(rec.seq) - 10 * context:
        w = cut_window(rec, k, length, context)
        out.append(w)
        k = w.init.index + length
        nxt = rec.starts[rec.starts >= k]
        if not len(nxt):
            break
        k = int(nxt[0])
    return out


def pad_to(a: np.ndarray, n: int, axis: int = 0) -> np.ndarray:
    """Pad by repeating the last slice (keeps a still phone still and times increasing by extrapolation)."""
    m = a.shape[axis]
    if m == n:
        return a
    last = np.take(a, [-1], axis=axis)
    return np.concatenate([a, np.repeat(last, n - m, axis=axis)], axis=axis)


def batch_arrays(windows: list[Window], dt_s: float, acc_mode: str) -> dict[str, np.ndarray]:
    """Stack windows of possibly different lengths into (B, ...) arrays. The padding is a still phone (zero
    gyro; zero acceleration in linear mode, the last specific force in raw mode) and is masked out of the loss."""
    L = max(len(w.t_s) for w in windows)
    t = []
    for w in windows:
        extra = L - len(w.t_s)
        t.append(np.concatenate([w.t_s, w.t_s[-1] + dt_s * np.arange(1, extra + 1)]))
    return {
        "imu_net": np.stack([pad_to(w.imu_net, w.imu_net.shape[1] + L - len(w.t_s), axis=1) for w in windows]),
        "gyro": np.stack([pad_to(w.gyro, L) * (np.arange(L) < len(w.t_s))[:, None] for w in windows]),
        "acc": np.stack([pad_to(w.acc, L) if acc_mode == "raw" else pad_to(w.acc, L) * (np.arange(L) < len(w.t_s))[:, None] for w in windows]),
        "t_s": np.stack(t),
        "target": np.stack([pad_to(w.target, L) for w in windows]),
        "mask": np.stack([np.concatenate([w.mask, np.zeros(L - len(w.t_s), bool)]) for w in windows]),
        "disp_ref": np.stack([pad_to(w.disp_ref, L) for w in windows]),
        "disp_mask": np.stack([np.concatenate([w.disp_mask, np.zeros(L - len(w.t_s), bool)]) for w in windows]),
        "R_wi": np.stack([w.init.R_wi for w in windows]),
        "v_w": np.stack([w.init.v_w for w in windows]),
        "p_w": np.stack([w.init.p_w for w in windows]),
        "R_bi": np.stack([w.init.R_bi for w in windows]),
        "speed0": np.array([float(np.hypot(*w.init.v_w[:2])) for w in windows]),
    }


def describe(recs: list[TrainRecording]) -> dict:
    """A summary of a set of recordings for the model metadata."""
    return {
        "recordings": len(recs),
        "hours": round(sum(r.seq.duration_s for r in recs) / 3600, 3),
        "names": [r.name for r in recs],
        "datasets": sorted({str(r.seq.attrs.get("source_format", "")) for r in recs}),
    }


def person_of(rec: TrainRecording) -> str:
    return str(rec.seq.attrs.get("person", "") or os.path.basename(rec.name).split("_")[0])
