"""The compiled backend's start-up: the first run after an install (numba compiles the velocity step) and a run
with numba's cache warm, each in a fresh process.

Run from the repository root: ``.venv/bin/python -m benchmarks.bench_compile [--repeat N]``. Each run is a fresh
Python that imports the filter and runs the velocity mode (``backend = "numba"``) over 2 s of a simulated walk;
"cold" points ``NUMBA_CACHE_DIR`` at an empty folder (as after an install), "warm" at the folder the cold run filled.
Printed: the wall time of the import and of the first filter call (compilation or cache load included), and the
same call again in that process (the compiled step's own cost).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

CHILD = r"""
import json, time
t0 = time.perf_counter()
import numpy as np
from pdr_core.config import mode_defaults
from pdr_core.filter.fast import run_filter_fast
from pdr_core.filter import compiled
from pdr_core.model.velocity import LearnedVelocity, window_ends
from benchmarks.bench_filter import make_batch
t1 = time.perf_counter()
cfg = mode_defaults("velocity").replace(backend="numba")
gyro, acc, t, _, s0 = make_batch(1, 400, cfg, raw=True)
ends = window_ends(400, 20)
model = LearnedVelocity(ends, np.zeros((1, len(ends), 3)), np.broadcast_to(np.eye(3), (1, len(ends), 3, 3)).copy())
noise = np.broadcast_to(cfg.N0, (1, 400, 3)).copy()
t2 = time.perf_counter()
run_filter_fast(gyro, acc, t, noise, s0, cfg.P0[None], cfg, velocity=model)
t3 = time.perf_counter()
run_filter_fast(gyro, acc, t, noise, s0, cfg.P0[None], cfg, velocity=model)
t4 = time.perf_counter()
print(json.dumps({"import_s": t1 - t0, "first_call_s": t3 - t2, "second_call_s": t4 - t3}))
"""


def child(cache_dir: str) -> dict:
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir)
    out = subprocess.run([sys.executable, "-c", CHILD], env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=2, help="cold and warm runs each")
    args = ap.parse_args()
    print("fresh processes, velocity mode, backend numba, 400 samples (s)")
    print(f"  {'':6s} {'import':>8s} {'first call':>11s} {'again':>8s}")
    for _ in range(args.repeat):
        with tempfile.TemporaryDirectory() as cache:
            for label in ("cold", "warm"):
                r = child(cache)
                print(f"  {label:6s} {r['import_s']:8.2f} {r['first_call_s']:11.2f} {r['second_call_s']:8.4f}", flush=True)


if __name__ == "__main__":
    main()
