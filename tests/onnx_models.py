"""Tiny hand-built ONNX adapter models for tests (no torch): causal conv -> 3 tanh."""

from __future__ import annotations

import numpy as np


def causal_conv_model(path, weight: np.ndarray, bias: np.ndarray, metadata: dict[str, str], input_name="imu", output_name="z", channels=6):
    """Write a model computing ``z[b, t, o] = 3 tanh(sum_{c,k} W[o,c,k] x[b,c,t-K+1+k] + bias[o])`` (zero left pad)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    K = weight.shape[2]
    pads = numpy_helper.from_array(np.array([0, 0, K - 1, 0, 0, 0], dtype=np.int64), "pads")
    W = numpy_helper.from_array(weight.astype(np.float32), "W")
    Bb = numpy_helper.from_array(bias.astype(np.float32), "B")
    three = numpy_helper.from_array(np.array(3.0, dtype=np.float32), "three")
    nodes = [
        helper.make_node("Pad", [input_name, "pads"], ["xp"], mode="constant"),
        helper.make_node("Conv", ["xp", "W", "B"], ["c"], kernel_shape=[K]),
        helper.make_node("Tanh", ["c"], ["th"]),
        helper.make_node("Mul", ["th", "three"], ["zt"]),
        helper.make_node("Transpose", ["zt"], [output_name], perm=[0, 2, 1]),
    ]
    graph = helper.make_graph(
        nodes,
        "adapter",
        [helper.make_tensor_value_info(input_name, TensorProto.FLOAT, ["batch", channels, "time"])],
        [helper.make_tensor_value_info(output_name, TensorProto.FLOAT, ["batch", "time", weight.shape[0]])],
        initializer=[pads, W, Bb, three],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    for k, v in metadata.items():
        model.metadata_props.append(onnx.StringStringEntryProto(key=k, value=v))
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def reference_z(x_b6t: np.ndarray, weight: np.ndarray, bias: np.ndarray) -> np.ndarray:
    """NumPy reference of :func:`causal_conv_model`, (B, T, 3)."""
    K = weight.shape[2]
    B, C, T = x_b6t.shape
    xp = np.concatenate([np.zeros((B, C, K - 1)), x_b6t], axis=2)
    out = np.zeros((B, T, weight.shape[0]))
    for k in range(K):
        out += np.einsum("oc,bct->bto", weight[:, :, k], xp[:, :, k : k + T])
    return 3 * np.tanh(out + bias)
