"""A day-long recording streamed through the filter: wall time, peak memory, and the estimate at the end.

Run from the repository root: ``.venv/bin/python -m benchmarks.bench_stream [--hours 24] [--backend numpy,numba] [--keep DIR]``.

1. Writes a simulated 200 Hz recording of ``--hours`` to a sequence file in pieces: a ten-minute
   :func:`pdr_core.sim.simulate_walk` (phone in the hand, turns and stops) tiled end to end on one clock, appended to
   resizable datasets, so the day is never in memory. No reference: the run initialises from the device.
2. Runs :func:`pdr_core.pipeline.stream.stream_run` on it with the shipped default model in a fresh process and prints its
   wall time, its peak resident memory (``getrusage``), the status, the safety counts and, at the last sample,
   whether the estimate is finite and the largest variance of each block of P; once per ``--backend``
   (``FilterConfig.backend``; default numpy and, where it is installed, numba), side by side.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

TILE_S = 600.0


def write_long_recording(path: Path, hours: float, rate_hz: float = 200.0) -> int:
    """A simulated recording of ``hours`` at ``rate_hz`` written to ``path`` tile by tile; returns its samples."""
    import h5py

    from pdr_core.io.sequence import FORMAT_NAME, FORMAT_VERSION, _attr_store
    from pdr_core.sim import SimConfig, simulate_walk

    seq, _ = simulate_walk(SimConfig(duration_s=TILE_S, n_turns=10, n_stops=2, placement="hand", seed=7, rate_hz=rate_hz))
    n_tile = len(seq)
    total = int(round(hours * 3600.0 * rate_hz))
    with h5py.File(path, "w") as fh:
        attrs = {**seq.attrs, "format": FORMAT_NAME, "format_version": FORMAT_VERSION, "name": "day"}
        attrs.setdefault("source_format", "sim")
        attrs.setdefault("acc_lin_source", "sim")
        for k, v in attrs.items():
            fh.attrs[k] = _attr_store(v)
        d = {
            "t": fh.create_dataset("imu/t", shape=(0,), maxshape=(None,), dtype="f8", chunks=(65536,)),
            **{k: fh.create_dataset(f"imu/{k}", shape=(0, 3), maxshape=(None, 3), dtype="f8", chunks=(65536, 3), compression="gzip", compression_opts=1) for k in ("gyro", "acc_lin", "acc")},
        }
        src = {"gyro": seq.gyro_rad_s, "acc_lin": seq.acc_lin_m_s2, "acc": seq.acc_m_s2}
        n = 0
        while n < total:
            m = min(n_tile, total - n)
            for k, ds in d.items():
                ds.resize((n + m,) + ds.shape[1:])
                ds[n : n + m] = (np.arange(n, n + m) / rate_hz) if k == "t" else src[k][:m]
            n += m
    return total


def run_only(rec: Path, out: Path, piece_s: float, backend: str) -> None:
    """The streaming run (this process): prints one JSON line of figures."""
    import h5py

    from pdr_core.model.adapter import load_adapter
    from pdr_core.pipeline.inputs import default_model, load_config
    from pdr_core.pipeline.stream import stream_run

    adapter = load_adapter(default_model(None))
    cfg = load_config(None, None, adapter.mode).replace(backend=backend)
    t0 = time.perf_counter()
    res = stream_run(rec, adapter, cfg, out, piece_s=piece_s)
    wall = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    with h5py.File(out) as fh:
        n = fh["est/t"].shape[0]
        last = {k: fh[f"est/{k}"][n - 1] for k in ("p_w", "v_w", "q_wi", "P_diag")}
    blocks = {"R": slice(0, 3), "V": slice(3, 6), "P": slice(6, 9), "BG": slice(9, 12), "BA": slice(12, 15), "RBI": slice(15, 18)}
    print(json.dumps({
        "model": str(adapter.describe().get("model_path", "constant")), "backend": backend, "samples": n, "wall_s": round(wall, 1),
        "us_per_step": round(1e6 * wall / max(n - 1, 1), 1), "peak_rss_mb": round(peak, 0), "status": res.status,
        "gated": res.n_gated, "floored": res.n_floored,
        "finite_at_end": bool(all(np.all(np.isfinite(v)) for v in last.values())),
        "p_w_end_m": [round(float(x), 1) for x in last["p_w"]],
        "max_var_end": {k: float(f"{float(np.max(last['P_diag'][s])):.3g}") for k, s in blocks.items()},
    }))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=24.0)
    ap.add_argument("--piece-s", type=float, default=None, help="piece length, s (default pdr_core.pipeline.stream.DEFAULT_PIECE_S)")
    ap.add_argument("--keep", type=Path, default=None, help="write the recording and the result here (default: a temporary folder)")
    ap.add_argument("--backend", default=None, help="FilterConfig.backend values, comma-separated (default numpy,numba where numba is installed)")
    ap.add_argument("--run-only", nargs=2, type=Path, default=None, help=argparse.SUPPRESS)  # the fresh process
    args = ap.parse_args()
    if args.backend is None:
        import importlib.util

        args.backend = "numpy,numba" if importlib.util.find_spec("numba") else "numpy"
    if args.piece_s is None:
        from pdr_core.pipeline.stream import DEFAULT_PIECE_S

        args.piece_s = DEFAULT_PIECE_S
    if args.run_only is not None:
        run_only(*args.run_only, args.piece_s, args.backend)
        return
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.keep or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        rec = folder / "day.h5"
        t0 = time.perf_counter()
        n = write_long_recording(rec, args.hours)
        gen_peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        print(f"wrote {n} samples ({args.hours:g} h at 200 Hz, {rec.stat().st_size / 2**20:.0f} MB) in {time.perf_counter() - t0:.0f} s, peak memory {gen_peak:.0f} MB")
        for backend in args.backend.split(","):
            cmd = [sys.executable, "-m", "benchmarks.bench_stream", "--run-only", str(rec), str(folder / "day_result.h5"), "--piece-s", str(args.piece_s), "--backend", backend]
            proc = subprocess.run(cmd, capture_output=True, text=True)
            if proc.returncode != 0:
                raise RuntimeError(proc.stderr[-2000:])
            print(proc.stdout.strip(), flush=True)
        print(f"result file {(folder / 'day_result.h5').stat().st_size / 2**20:.0f} MB")


if __name__ == "__main__":
    main()
