"""The velocity network's cost per window under onnxruntime's session options (the network's share of a run).

Run from the repository root: ``.venv/bin/python -m benchmarks.bench_onnx_options [--model models/velocity.onnx]``.
Times the shipped model on 4096 random windows (float32, one intra-op thread) at batch sizes 64-4096, with the
adapter's options, with sequential execution and with the thread pool's spinning off, and prints microseconds per
window and the hour at 200 Hz (36 000 windows) at that rate.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def _session(path: str, variant: str):
    import onnxruntime as ort

    o = ort.SessionOptions()
    o.log_severity_level = 3
    o.intra_op_num_threads = 1
    if variant == "sequential":
        o.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    elif variant == "no-spinning":
        o.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(path, sess_options=o, providers=["CPUExecutionProvider"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="models/velocity.onnx")
    a = ap.parse_args()
    probe = _session(a.model, "default")
    inp = probe.get_inputs()[0]
    T = int(inp.shape[2])
    x = np.random.default_rng(0).normal(size=(4096, 6, T)).astype(np.float32)
    print(f"{a.model}: input {inp.name} (batch, 6, {T})")
    print("| session | batch | us per window | hour at 200 Hz (s) |")
    print("|---|---:|---:|---:|")
    for variant in ("default", "sequential", "no-spinning"):
        s = _session(a.model, variant)
        for B in (64, 256, 1024, 4096):
            s.run(None, {inp.name: x[:B]})
            t0 = time.perf_counter()
            for k in range(0, len(x), B):
                s.run(None, {inp.name: x[k : k + B]})
            dt = (time.perf_counter() - t0) / len(x)
            print(f"| {variant} | {B} | {1e6 * dt:.1f} | {36000 * dt:.2f} |")


if __name__ == "__main__":
    main()
