"""Export the adapter to ONNX with the metadata contract that :class:`pdr_core.model.adapter.OnnxAdapter` checks."""

from __future__ import annotations

import copy
import os
import warnings
from pathlib import Path
from typing import Any

import torch

import pdr_core.strict_json as strict_json
from pdr_core.model.adapter import INPUT_NAME, OUTPUT_NAME, contract_metadata
from pdr_core.io.sequence import atomic_output


def export_onnx(net, path: "str | os.PathLike[str]", *, rate_hz: float, acc_input: str, mode: str = "paper", extra: dict[str, Any] | None = None) -> Path:
    """Write ``net`` (in eval mode, float32) to ``path`` with named input ``imu`` (batch, 6, time) and output
    ``z`` (batch, time, 3), and the contract metadata. Written atomically."""
    m = copy.deepcopy(net).float().eval()
    x = torch.zeros(1, 6, 64, dtype=torch.float32)
    md = contract_metadata(mode, rate_hz, acc_input, m.receptive_field, m.mean.numpy(), m.std.numpy(), _strict_extra(extra))
    with atomic_output(path) as tmp:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(
                m,
                (x,),
                str(tmp),
                input_names=[INPUT_NAME],
                output_names=[OUTPUT_NAME],
                dynamic_axes={INPUT_NAME: {0: "batch", 2: "time"}, OUTPUT_NAME: {0: "batch", 1: "time"}},
                opset_version=17,
                dynamo=False,
            )
        _add_metadata(tmp, md)
    return Path(path)


def export_velocity_onnx(net, path: "str | os.PathLike[str]", *, rate_hz: float, update_every: int, extra: dict[str, Any] | None = None) -> Path:
    """Write a :class:`pdr_learn.velocity_net.VelocityNet` with input ``imu_local`` (batch, 6, window) and output
    ``vel`` (batch, 5), and the velocity-mode contract metadata. Written atomically."""
    from pdr_core.model import velocity as V

    m = copy.deepcopy(net).float().eval()
    x = torch.zeros(2, 6, m.window, dtype=torch.float32)
    md = contract_metadata(
        "velocity", rate_hz, "raw", m.window, m.mean.numpy(), m.std.numpy(),
        {"window_samples": str(m.window), "update_every": str(int(update_every)), **_strict_extra(extra)},
    )
    with atomic_output(path) as tmp:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(
                m, (x,), str(tmp), input_names=[V.INPUT_NAME], output_names=[V.OUTPUT_NAME],
                dynamic_axes={V.INPUT_NAME: {0: "batch"}, V.OUTPUT_NAME: {0: "batch"}}, opset_version=17, dynamo=False,
            )
        _add_metadata(tmp, md)
    return Path(path)


def _strict_extra(extra: dict[str, Any] | None) -> dict[str, Any]:
    """The extra metadata with every non-finite number as None: its JSON values are strict (missing figures null)."""
    return {k: v if isinstance(v, str) else strict_json.finite_or_none(v) for k, v in (extra or {}).items()}


def _add_metadata(path: Path, md: dict[str, str]) -> None:
    """Add the contract metadata to the exported ONNX file at ``path``, check the model and save it in place."""
    import onnx

    model = onnx.load(str(path))
    for k, v in md.items():
        model.metadata_props.append(onnx.StringStringEntryProto(key=k, value=v))
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
