"""Peak memory of ``pdr-eval`` on many recordings: the batch plan bounded by samples against one bounded by count.

Run from the repository root: ``.venv/bin/python -m benchmarks.bench_batch_memory [--files 10,45,90] [--minutes 2]``.

1. Writes ``max(--files)`` simulated recordings of ``--minutes`` at 200 Hz (:func:`pdr_core.sim.simulate_walk`, a
   phone in the hand, motion-capture-like reference) to a temporary folder.
2. For each count, runs ``pdr-eval`` on the first that many files (shipped model, the velocity mode, ``--batch 64``,
   in this process's interpreter but a fresh process) twice: with the plan by samples
   (``pdr_core.pipeline.run.BATCH_MAX_SAMPLES``) and with that bound lifted (a batch of up to 64 recordings whatever
   their length, the plan before 2026-12-24), and prints the wall time, the peak resident memory (``getrusage`` of
   the child) and the number of batches.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CHILD = r"""
import json, resource, sys
from pdr_core.pipeline import run
if sys.argv[2] == "count":
    run.BATCH_MAX_SAMPLES = 10**15
from pdr_core.cli import eval_cmd
try:
    eval_cmd.main([*sys.argv[3:], "--quiet", "--format", "json", "-o", sys.argv[1]], standalone_mode=False)
finally:
    print(json.dumps({"peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--files", default="10,45,90", help="comma-separated counts of recordings")
    ap.add_argument("--minutes", type=float, default=2.0, help="length of each recording")
    a = ap.parse_args()
    counts = [int(c) for c in a.files.split(",")]
    from pdr_core.io.sequence import write_sequence
    from pdr_core.pipeline.run import BATCH_MAX_SAMPLES, length_batches
    from pdr_core.sim import SimConfig, simulate_walk

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        files = []
        for i in range(max(counts)):
            seq, _ = simulate_walk(SimConfig(duration_s=60.0 * a.minutes, n_turns=4, placement="hand", seed=i))
            f = tmp / f"walk{i:03d}.h5"
            write_sequence(seq, f)
            files.append(f)
        n = len(seq)
        print(f"{max(counts)} simulated recordings of {a.minutes:g} min at 200 Hz ({n} samples each); BATCH_MAX_SAMPLES {BATCH_MAX_SAMPLES}; {sys.platform}")
        print("| files | plan | batches | wall (s) | peak memory (MB) |")
        print("|---:|---|---:|---:|---:|")
        for c in counts:
            d = tmp / f"set{c}"
            d.mkdir()
            for f in files[:c]:
                (d / f.name).symlink_to(f)
            for plan in ("samples", "count"):
                nb = len(length_batches([n] * c, 64, None if plan == "samples" else 10**15))
                t0 = time.perf_counter()
                p = subprocess.run([sys.executable, "-c", CHILD, str(tmp / f"out{c}{plan}.json"), plan, str(d), "--batch", "64"], capture_output=True, text=True)
                wall = time.perf_counter() - t0
                if p.returncode != 0:
                    print(p.stderr[-2000:], file=sys.stderr)
                    raise SystemExit(f"pdr-eval failed on {c} files ({plan})")
                peak = json.loads(p.stdout.strip().splitlines()[-1])["peak_mb"]
                print(f"| {c} | {plan} | {nb} | {wall:.1f} | {peak:.0f} |")


if __name__ == "__main__":
    main()
