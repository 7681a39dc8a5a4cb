"""Training the noise adapter through the differentiable filter (``docs/method.md``, "Training").

Loss: mean over valid samples of ``||v_body - [|v_h|, 0, v_z]||^2`` (the paper), optionally plus a
displacement term (the error of the filter's displacement over the window). Adam, learning rate from
``lr`` down to ``lr_min`` (cosine), dropout, gradient clipping; a non-finite loss skips the batch and is
counted. Validation by recording (never by window) with the NumPy filter; early stopping; checkpoints.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Callable

import numpy as np
import torch

from pdr_core.model.adapter import ConstantAdapter, OnnxAdapter
from pdr_core.config import FilterConfig, dataclass_from_dict, toml_section
from pdr_core.errors import InputError
from pdr_core.filter.loop import run_filter as run_filter_np
from pdr_core.filter.iekf import make_state as make_state_np
from pdr_core.filter.measurements import BodyVelocityPseudo as BodyVelocityPseudoNp
from pdr_core.pipeline.run import run_sequences
from pdr_learn import data as D
from pdr_learn import filter as tf
from pdr_learn.export import export_onnx
from pdr_learn.net import ADAPTER_INPUTS, NoiseAdapterNet


@dataclass(frozen=True)
class TrainConfig:
    """Every setting of a training run (``[train]`` table of the TOML file)."""

    window: int = 8000  # samples per training window (40 s at 200 Hz)
    batch: int = 8  # windows per batch, cut at random from several recordings
    epochs: int = 30
    steps_per_epoch: int = 8
    lr: float = 1e-3
    lr_min: float = 1e-5
    weight_decay: float = 0.0
    dropout: float = 0.5
    clip_norm: float = 1.0
    patience: int = 6  # epochs without a better validation loss before stopping
    loss: str = "velocity"  # "velocity" (the paper) or "velocity+displacement"
    displacement_weight: float = 0.1  # weight of the displacement term, per m^2
    acc_input: str = "linear"  # acceleration the network sees: "linear" (gravity-free) or "raw"
    inputs: str = "imu"  # what the convolutions see: the six IMU axes ("imu") or rotation invariants ("invariant")
    normalise: bool = True  # per-channel input normalisation from the training recordings; False: none (mean 0, std 1)
    val_patterns: tuple[str, ...] = ()  # recordings whose names match validate (glob); none: a fifth by name
    val_window: int = 8000
    seed: int = 0
    threads: int = 2
    max_minutes: float = 30.0  # training stops (cleanly, with the best model) after this wall time

    def __post_init__(self) -> None:
        if self.loss not in ("velocity", "velocity+displacement"):
            raise ValueError(f"loss must be 'velocity' or 'velocity+displacement', not {self.loss!r}")
        if self.acc_input not in ("linear", "raw"):
            raise ValueError(f"acc_input must be 'linear' or 'raw', not {self.acc_input!r}")
        if self.inputs not in ADAPTER_INPUTS:
            raise ValueError(f"inputs must be one of {', '.join(ADAPTER_INPUTS)}, not {self.inputs!r}")
        for k in ("window", "batch", "epochs", "steps_per_epoch", "val_window", "threads"):
            if int(getattr(self, k)) < 1:
                raise ValueError(f"{k} must be at least 1")
        if not (0.0 <= self.dropout < 1.0):
            raise ValueError("dropout must be in [0, 1)")
        object.__setattr__(self, "val_patterns", tuple(self.val_patterns))

    @classmethod
    def from_toml(cls, path) -> "TrainConfig":
        return dataclass_from_dict(cls, toml_section(path, "train"), path)

    def to_dict(self) -> dict[str, Any]:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()}


@dataclass
class TrainReport:
    model_path: Path
    best_epoch: int
    best_val_loss: float
    epochs_run: int
    skipped_batches: int
    minutes: float
    table: list[dict]
    log_path: Path


def masked_mean_sq(err: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean over the samples where ``mask`` (B, L) is true of ``||err||^2`` (B, L, k)."""
    e = torch.where(mask[..., None], err, torch.zeros_like(err))
    return (e**2).sum() / torch.clamp(mask.sum(), min=1).to(err.dtype)


def window_loss(out, batch_t: dict[str, torch.Tensor], tcfg: TrainConfig) -> torch.Tensor:
    """The paper's body-velocity loss, plus ``displacement_weight`` times the mean squared horizontal error of the
    position relative to the window's start when ``loss = "velocity+displacement"``."""
    loss = masked_mean_sq(out.v_body - batch_t["target"], batch_t["mask"])
    if tcfg.loss == "velocity+displacement":
        d = out.p_w[..., :2] - batch_t["disp_ref"][..., :2]
        loss = loss + tcfg.displacement_weight * masked_mean_sq(d, batch_t["disp_mask"])
    return loss


def _net_noise(net: NoiseAdapterNet, imu_net: torch.Tensor, cfg: FilterConfig, context: int) -> torch.Tensor:
    z = net(imu_net)[:, context:]
    return torch.as_tensor(cfg.N0, dtype=z.dtype) * torch.pow(torch.tensor(10.0, dtype=z.dtype), z)


def train_step(net, opt, batch: dict[str, np.ndarray], cfg: FilterConfig, tcfg: TrainConfig, context: int) -> float:
    """One optimisation step on a batch; returns the loss (NaN when skipped)."""
    dt = torch.float32
    T = lambda a: torch.as_tensor(a, dtype=dt)  # noqa: E731
    net.train()
    noise = _net_noise(net, T(batch["imu_net"]), cfg, context)
    state0 = tf.make_state(T(batch["R_wi"]), T(batch["v_w"]), T(batch["p_w"]), R_bi=T(batch["R_bi"]))
    P0 = T(np.broadcast_to(cfg.P0, (len(batch["speed0"]), 18, 18)).copy())
    out = tf.run_filter(T(batch["gyro"]), T(batch["acc"]), torch.as_tensor(batch["t_s"], dtype=torch.float64), noise, state0, P0, cfg, model=tf.BodyVelocityPseudo(cfg, v_fw0_m_s=T(batch["speed0"])), outputs="train")
    bt = {"target": T(batch["target"]), "mask": torch.as_tensor(batch["mask"]), "disp_ref": T(batch["disp_ref"]), "disp_mask": torch.as_tensor(batch["disp_mask"])}
    loss = window_loss(out, bt, tcfg)
    if not torch.isfinite(loss):
        opt.zero_grad(set_to_none=True)
        return float("nan")
    opt.zero_grad(set_to_none=True)
    loss.backward()
    grads_ok = all(torch.isfinite(p.grad).all() for p in net.parameters() if p.grad is not None)
    if not grads_ok:
        opt.zero_grad(set_to_none=True)
        return float("nan")
    torch.nn.utils.clip_grad_norm_(net.parameters(), tcfg.clip_norm)
    opt.step()
    return float(loss.detach())


def _noise_np(net, imu_net: np.ndarray, cfg: FilterConfig, context: int) -> np.ndarray:
    net.eval()
    with torch.no_grad():
        return _net_noise(net, torch.as_tensor(imu_net, dtype=torch.float32), cfg, context).double().numpy()


def validation_loss(net, windows: list[D.Window], cfg: FilterConfig, context: int, tcfg: TrainConfig, constant: bool = False) -> float:
    """The training loss of the NumPy filter over fixed validation windows (the noise of ``net``, or N0)."""
    if not windows:
        return float("nan")
    b = D.batch_arrays(windows, 1.0 / cfg.rate_hz, cfg.acc_mode)
    noise = np.broadcast_to(cfg.N0, b["gyro"].shape).copy() if constant else _noise_np(net, b["imu_net"], cfg, context)
    state0 = make_state_np(b["R_wi"], b["v_w"], b["p_w"], R_bi=b["R_bi"])
    P0 = np.broadcast_to(cfg.P0, (len(windows), 18, 18)).copy()
    out = run_filter_np(b["gyro"], b["acc"], b["t_s"], noise, state0, P0, cfg, model=BodyVelocityPseudoNp(cfg, v_fw0_m_s=b["speed0"]))
    t = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float64))  # noqa: E731
    outs = SimpleNamespace(v_body=t(out.v_body), p_w=t(out.p_w))
    bt = {"target": t(b["target"]), "mask": torch.as_tensor(b["mask"]), "disp_ref": t(b["disp_ref"]), "disp_mask": torch.as_tensor(b["disp_mask"])}
    return float(window_loss(outs, bt, tcfg))


def _lr_at(step: int, total: int, tcfg: TrainConfig) -> float:
    return tcfg.lr_min + 0.5 * (tcfg.lr - tcfg.lr_min) * (1.0 + math.cos(math.pi * min(step, total) / max(1, total)))


def compare_on_validation(model_path: Path, val: list[D.TrainRecording], cfg: FilterConfig, executor=None) -> list[dict]:
    """ATE / RTE / velocity RMSE of the learned and the constant adapter on whole validation recordings.

    ``executor`` (:func:`pdr_core.pipeline.cluster.open_executor`; None: this process, as before) runs the NumPy
    filter's validation runs as tasks: the batches of one :func:`run_sequences` call, each reading its recordings
    from their files (``attrs["_path"]``) on a worker, so the numbers are the same bit for bit."""
    seqs = [r.seq for r in val]
    if not seqs:
        return []
    if executor is None:
        learned = [(r.metrics, r.metrics_inter, r.status) for r in run_sequences(seqs, OnnxAdapter(model_path), cfg, init_mode="gt")]
        const = [(r.metrics, r.metrics_inter, r.status) for r in run_sequences(seqs, ConstantAdapter(), cfg, init_mode="gt")]
    else:
        from pdr_core.pipeline.run import length_batches, metrics_task

        groups = length_batches([len(s) for s in seqs])
        paths = [executor.where(s.attrs["_path"]) for s in seqs]
        model = str(executor.where(model_path))
        tasks = [(m, 1, cfg, [paths[i] for i in g]) for m in (model, None) for g in groups]
        got: dict[int, list] = {}
        for k, res in executor.map(metrics_task, tasks):
            if not isinstance(res, list):  # lost with its workers
                raise InputError(None, f"validation run lost: {getattr(res, 'reason', res)}")
            got[k] = res
        learned, const = [None] * len(seqs), [None] * len(seqs)
        for k, (m, _, _, _) in enumerate(tasks):
            dest = learned if m is not None else const
            for i, r in zip(groups[k % len(groups)], got[k]):
                dest[i] = r
    rows = []
    for s, a, c in zip(seqs, learned, const):
        ma, mc = a[0] or {}, c[0] or {}
        rows.append({"recording": s.name, **{f"learned_{k}": ma.get(k, float("nan")) for k in ("ate", "rte", "vel_rmse")}, **{f"constant_{k}": mc.get(k, float("nan")) for k in ("ate", "rte", "vel_rmse")}})
    return rows


def default_val_patterns(recs: list[D.TrainRecording]) -> tuple[str, ...]:
    """A fifth of the recordings (every fifth by name), when no pattern is given."""
    names = sorted(r.name for r in recs)
    return tuple(names[2::5]) if len(names) >= 5 else (names[-1],)


def train(
    data_paths,
    out_path: "str | os.PathLike[str]",
    tcfg: TrainConfig = TrainConfig(),
    cfg: FilterConfig = FilterConfig(),
    resume: "str | os.PathLike[str] | None" = None,
    progress: Callable | None = None,
    echo: Callable[[str], None] = print,
    executor=None,
) -> TrainReport:
    """Train the adapter on the sequence files ``data_paths`` and export the best model to ``out_path`` (ONNX).

    Writes ``OUT.ckpt`` (checkpoint after every epoch, for ``resume``) and ``OUT.csv`` (the log) beside it.
    ``executor``: where the final validation runs of the NumPy filter go (:func:`compare_on_validation`); the
    training and the per-epoch validation loss (one lockstep batch of windows) stay in this process.
    """
    t_start = time.monotonic()
    torch.set_num_threads(tcfg.threads)
    torch.manual_seed(tcfg.seed)
    rng = np.random.default_rng(tcfg.seed)
    out_path = Path(out_path)
    ckpt_path = out_path.with_suffix(".ckpt")
    log_path = out_path.with_suffix(".csv")
    recs = D.load_recordings(data_paths, cfg, tcfg.acc_input)
    pats = tcfg.val_patterns or default_val_patterns(recs)
    train_recs, val_recs = D.split(recs, pats)
    if not train_recs:
        raise InputError(None, "no training recordings left after the validation split")
    if not val_recs:
        raise InputError(None, f"no recording matches the validation patterns {list(pats)}")
    echo(f"training on {len(train_recs)} recording(s), validating on {len(val_recs)}: {', '.join(r.name for r in val_recs)}")
    net = NoiseAdapterNet(dropout=tcfg.dropout, inputs=tcfg.inputs)
    if tcfg.normalise:
        net.set_normalisation(*D.normalisation(train_recs, net.features))
    context = net.receptive_field - 1
    opt = torch.optim.Adam(net.parameters(), lr=tcfg.lr, weight_decay=tcfg.weight_decay)
    val_windows = [w for r in val_recs for w in D.fixed_windows(r, tcfg.val_window, context)]
    start_epoch, best, best_epoch, skipped, history = 0, float("inf"), -1, 0, []
    best_state = None
    if resume is not None:
        try:
            ck = torch.load(resume, weights_only=False)
        except (OSError, RuntimeError, EOFError) as e:
            raise InputError(resume, f"cannot be read as a checkpoint ({type(e).__name__})") from None
        net.load_state_dict(ck["net"])
        opt.load_state_dict(ck["opt"])
        rng.bit_generator.state = ck["rng"]
        torch.set_rng_state(ck["torch_rng"])
        start_epoch, best, best_epoch, skipped, history, best_state = ck["epoch"] + 1, ck["best"], ck["best_epoch"], ck["skipped"], ck["history"], ck["best_state"]
        echo(f"resumed from {resume} at epoch {start_epoch}")
    const_val = validation_loss(net, val_windows, cfg, context, tcfg, constant=True)
    if not history:
        v0 = validation_loss(net, val_windows, cfg, context, tcfg)
        history.append({"epoch": -1, "train_loss": float("nan"), "val_loss": v0, "val_loss_constant": const_val, "lr": tcfg.lr, "skipped": 0, "minutes": 0.0})
    total_steps = tcfg.epochs * tcfg.steps_per_epoch
    epoch = start_epoch - 1
    stopped = "epochs done"
    for epoch in range(start_epoch, tcfg.epochs):
        losses = []
        steps = range(tcfg.steps_per_epoch)
        bar = progress(steps, f"epoch {epoch + 1}/{tcfg.epochs}") if progress else steps
        for it in bar:
            for g in opt.param_groups:
                g["lr"] = _lr_at(epoch * tcfg.steps_per_epoch + it, total_steps, tcfg)
            wins = [D.random_window(train_recs[int(rng.integers(len(train_recs)))], tcfg.window, context, rng) for _ in range(tcfg.batch)]
            loss = train_step(net, opt, D.batch_arrays(wins, 1.0 / cfg.rate_hz, cfg.acc_mode), cfg, tcfg, context)
            if not np.isfinite(loss):
                skipped += 1
            else:
                losses.append(loss)
            if hasattr(bar, "set_postfix"):
                bar.set_postfix(loss=f"{loss:.4f}", skipped=skipped)
        val = validation_loss(net, val_windows, cfg, context, tcfg)
        minutes = (time.monotonic() - t_start) / 60
        history.append({"epoch": epoch, "train_loss": float(np.mean(losses)) if losses else float("nan"), "val_loss": val, "val_loss_constant": const_val, "lr": opt.param_groups[0]["lr"], "skipped": skipped, "minutes": round(minutes, 2)})
        if np.isfinite(val) and val < best:
            best, best_epoch = val, epoch
            best_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
        echo(f"epoch {epoch + 1}: train {history[-1]['train_loss']:.4f}  val {val:.4f} (constant {const_val:.4f})  best {best:.4f} @ {best_epoch + 1}  skipped {skipped}")
        ck = {"net": net.state_dict(), "opt": opt.state_dict(), "epoch": epoch, "rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state(), "best": best, "best_epoch": best_epoch, "skipped": skipped, "history": history, "best_state": best_state, "train_config": tcfg.to_dict(), "filter_config": cfg.to_dict()}
        tmp = ckpt_path.with_name(ckpt_path.name + ".part")
        torch.save(ck, tmp)
        os.replace(tmp, ckpt_path)
        if epoch - best_epoch >= tcfg.patience:
            stopped = f"early stop: no better validation loss for {tcfg.patience} epochs"
            break
        if minutes >= tcfg.max_minutes:
            stopped = f"time limit of {tcfg.max_minutes:g} min reached"
            break
    with open(log_path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(history[0]))
        w.writeheader()
        w.writerows(history)
    if best_state is not None:
        net.load_state_dict(best_state)
    net.eval()
    minutes = (time.monotonic() - t_start) / 60
    extra = {
        "training": {"train": D.describe(train_recs), "validation": D.describe(val_recs), "train_config": tcfg.to_dict(), "filter_config": cfg.to_dict(), "best_epoch": best_epoch + 1, "best_val_loss": best, "val_loss_constant": const_val, "minutes": round(minutes, 1), "stopped": stopped},
    }
    export_onnx(net, out_path, rate_hz=cfg.rate_hz, acc_input=tcfg.acc_input, mode="paper", extra=extra)
    echo(f"{stopped}; best epoch {best_epoch + 1}; model written to {out_path}")
    table = compare_on_validation(out_path, val_recs, cfg, executor)
    return TrainReport(out_path, best_epoch + 1, best, epoch + 1, skipped, minutes, table, log_path)
