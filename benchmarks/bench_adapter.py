"""Cost of the noise adapter (onnxruntime) per hour of 200 Hz data.

Run from the repository root: ``.venv/bin/python -m benchmarks.bench_adapter [--hours H]``. Builds an
(untrained, randomly initialised) :class:`pdr_learn.net.NoiseAdapterNet`, exports it with
:func:`pdr_learn.export.export_onnx` into a temporary file and times
:meth:`pdr_core.model.adapter.OnnxAdapter.noise_diag` on a simulated walk (median of 3).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from pdr_core.model.adapter import OnnxAdapter
from pdr_core.config import FilterConfig
from pdr_core.sim import SimConfig, simulate_walk


def build_model(path: Path, rate_hz: float) -> Path:
    """Export a randomly initialised adapter (head weights large enough to move the output) to ``path``."""
    import torch

    from pdr_learn.export import export_onnx
    from pdr_learn.net import NoiseAdapterNet

    torch.manual_seed(0)
    net = NoiseAdapterNet(head_init_std=0.1)
    return export_onnx(net, path, rate_hz=rate_hz, acc_input="linear")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=1.0, help="length of the simulated recording")
    args = ap.parse_args()
    cfg = FilterConfig()
    seq, _ = simulate_walk(SimConfig(duration_s=3600.0 * args.hours, n_turns=int(60 * args.hours), n_stops=int(10 * args.hours), seed=1))
    n = len(seq)
    with tempfile.TemporaryDirectory() as tmp:
        adapter = OnnxAdapter(build_model(Path(tmp) / "adapter.onnx", cfg.rate_hz))
        times = []
        for _ in range(3):
            t0 = time.perf_counter()
            nd = adapter.noise_diag(seq.gyro_rad_s[None], seq.acc_lin_m_s2[None], None, cfg, rate_hz=seq.rate_hz)
            times.append(time.perf_counter() - t0)
    assert nd.shape == (1, n, 3) and np.all(np.isfinite(nd))
    t = statistics.median(times)
    print(f"adapter (onnxruntime, chunk {adapter.chunk}): {n} samples ({n / cfg.rate_hz / 3600:.2f} h at 200 Hz)")
    print(f"  median of 3: {t:.2f} s, i.e. {t / (n / cfg.rate_hz / 3600):.2f} s per hour of data, {t / n * 1e6:.2f} us per sample")


if __name__ == "__main__":
    main()
