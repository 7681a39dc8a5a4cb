"""One process against a local Dask cluster: ``pdr-import`` + ``pdr-run`` + ``pdr-eval`` on the development recordings,
and the scheduler's own cost per task.

Run from the repository root: ``.venv/bin/python -m benchmarks.bench_dask [RAW] [--datasets a,b] [--workers 2]``.
RAW holds the unpacked development recordings (default ``$PDR_TEST_CACHE/raw``, else ``/tmp/raw``); ``--datasets``
takes some of its folders only (default all). Prints, for each command in one process and with ``--workers N``: the
wall time, the peak memory of the command's process and of each worker (resident set, sampled every 0.1 s), whether
the outputs are identical (every dataset of every file, the report's text); then the cost of a task on the cluster
(no-op tasks, and ``pdr-run --batch 1`` on trivial recordings) and the cluster's start-up, from which the number of
recordings where the cluster pays off.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from benchmarks._measure import REPO

DEFAULT_RAW = [Path(os.environ.get("PDR_TEST_CACHE", "/nonexistent")) / "raw", Path("/tmp/raw")]
ENTRY = {"pdr-import": "import_cmd", "pdr-run": "run_cmd", "pdr-eval": "eval_cmd"}


def command(prog: str, *args) -> list[str]:
    return [sys.executable, "-c", f"import sys; from pdr_core.cli import {ENTRY[prog]}; sys.argv[0] = '{prog}'; {ENTRY[prog]}()", *map(str, args)]


def run_sampled(cmd: list[str]) -> dict:
    """Run ``cmd``; its wall time, exit code, stderr, the CPU time of its process and the processes below it, and the
    peak resident memory (MB) of its own process and of each worker process (``multiprocessing.spawn`` children),
    sampled every 0.1 s."""
    import psutil

    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    peaks: dict[int, float] = {}
    cpu: dict[int, float] = {}
    kinds: dict[int, str] = {}
    done = threading.Event()

    def sample():
        root = psutil.Process(proc.pid)
        while not done.is_set():
            try:
                procs = [root] + root.children(recursive=True)
            except psutil.Error:
                break
            for p in procs:
                try:
                    rss = p.memory_info().rss / 2**20
                    ct = p.cpu_times()
                    cpu[p.pid] = ct.user + ct.system
                    if p.pid not in kinds:
                        line = " ".join(p.cmdline())
                        kinds[p.pid] = "main" if p.pid == proc.pid else ("worker" if "spawn_main" in line else "other")
                except psutil.Error:
                    continue
                peaks[p.pid] = max(peaks.get(p.pid, 0.0), rss)
            time.sleep(0.1)

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    out, err = proc.communicate()
    wall = time.perf_counter() - t0
    done.set()
    th.join()
    return {
        "cpu": sum(cpu.values()),  # CPU seconds of the command and its workers (as last sampled)
        "cpu_main": sum(v for k, v in cpu.items() if kinds.get(k) == "main"),
        "wall": wall,
        "rc": proc.returncode,
        "stdout": out,
        "stderr": err,
        "main_mb": max((v for k, v in peaks.items() if kinds.get(k) == "main"), default=float("nan")),
        "worker_mb": sorted((v for k, v in peaks.items() if kinds.get(k) == "worker"), reverse=True),
    }


def same_files(a: Path, b: Path) -> tuple[int, int]:
    """(files compared, files that differ): every HDF5 dataset and attribute bit for bit, other files byte for byte."""
    import h5py
    import numpy as np

    names = sorted(p.name for p in a.iterdir())
    bad = len(set(names) ^ {p.name for p in b.iterdir()})
    for n in names:
        if not (b / n).exists():
            continue
        if not n.endswith(".h5"):
            bad += (a / n).read_bytes() != (b / n).read_bytes()
            continue
        with h5py.File(a / n) as fa, h5py.File(b / n) as fb:
            ka, kb = [], []
            fa.visit(ka.append)
            fb.visit(kb.append)
            ok = ka == kb and dict(fa.attrs) == dict(fb.attrs)
            for k in ka if ok else []:
                if isinstance(fa[k], h5py.Dataset):
                    x, y = fa[k][()], fb[k][()]
                    ok = ok and x.shape == y.shape and np.array_equal(x, y, equal_nan=x.dtype.kind == "f")
            bad += not ok
    return len(names), bad


def errors(res: dict) -> list[str]:
    return sorted(ln for ln in res["stderr"].splitlines() if ": error:" in ln)


def pipeline(raw: Path, tmp: Path, workers: int) -> float:
    print(f"\n## pdr-import auto + pdr-run + pdr-eval on {raw} ({', '.join(sorted(p.name for p in raw.iterdir()))})\n")
    print(f"| command | one process: wall (s) | CPU (s) | peak MB | --workers {workers}: wall (s) | CPU (s) | speed-up | command MB | worker peaks MB | identical |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---|---|")
    total = [0.0, 0.0]
    walls: dict[str, float] = {}
    flags = {"serial": [], "dask": ["--workers", str(workers)]}
    steps = [
        ("pdr-import", lambda m: ("auto", raw, tmp / m / "seqs", "-q")),
        # both read the sequences of the serial import (identical to the cluster's, checked): the same input paths
        ("pdr-run", lambda m: (tmp / "serial" / "seqs", "--out-dir", tmp / m / "run", "-q")),
        ("pdr-eval", lambda m: (tmp / "serial" / "seqs", "-q", "--format", "json", "-o", tmp / m / "eval.json")),
    ]
    for prog, args in steps:
        got = {}
        for m in ("serial", "dask"):
            got[m] = r = run_sampled(command(prog, *args(m), *flags[m]))
            if r["rc"] not in (0, 2) or "Traceback" in r["stderr"] or "internal error" in r["stderr"]:
                raise SystemExit(f"{prog} ({m}) failed ({r['rc']}):\n{r['stderr'][-3000:]}")
        s, d = got["serial"], got["dask"]
        if prog == "pdr-eval":
            same = (tmp / "serial" / "eval.json").read_text() == (tmp / "dask" / "eval.json").read_text()
            ident = "report: yes" if same else "report: **NO**"
        else:
            n, bad = same_files(tmp / "serial" / ("seqs" if prog == "pdr-import" else "run"), tmp / "dask" / ("seqs" if prog == "pdr-import" else "run"))
            ident = f"{n - bad} of {n} files"
        if errors(s) != errors(d) or s["rc"] != d["rc"]:
            ident += f"; error lines differ ({len(errors(s))} / {len(errors(d))})"
        elif errors(s):
            ident += f"; the same {len(errors(s))} error line(s), exit {s['rc']}"
        total[0] += s["wall"]
        total[1] += d["wall"]
        walls[prog] = s["wall"]
        w = ", ".join(f"{x:.0f}" for x in d["worker_mb"])
        print(f"| {prog} | {s['wall']:.1f} | {s['cpu']:.0f} | {s['main_mb']:.0f} | {d['wall']:.1f} | {d['cpu']:.0f} | {s['wall'] / d['wall']:.2f}x | {d['main_mb']:.0f} | {w} | {ident} |")
    print(f"| **all three** | **{total[0]:.1f}** | | | **{total[1]:.1f}** | | **{total[0] / total[1]:.2f}x** | | | |")
    n = len(list((tmp / "serial" / "seqs").glob("*.h5")))
    print(f"\n{n} sequences imported")
    return walls["pdr-run"] / max(1, n)


def overhead(tmp: Path, workers: int, n_noop: int, n_trivial: int) -> tuple[float, float]:
    from pdr_core.io.sequence import write_sequence
    from pdr_core.pipeline.cluster import open_executor
    from pdr_core.sim import SimConfig, simulate_walk

    print(f"\n## The cluster's own cost (--workers {workers})\n")
    t0 = time.perf_counter()
    ex = open_executor(workers=workers)
    t_start = time.perf_counter() - t0
    list(ex.map(divmod, [(i, 3) for i in range(2 * workers)]))  # warm
    t0 = time.perf_counter()
    list(ex.map(divmod, [(i, 3) for i in range(n_noop)]))
    t_noop = (time.perf_counter() - t0) / n_noop
    t0 = time.perf_counter()
    ex.close()
    t_close = time.perf_counter() - t0
    print(f"- LocalCluster start {t_start:.2f} s, close {t_close:.2f} s (in this process)")
    print(f"- {n_noop} no-op tasks: {1e3 * t_noop:.2f} ms a task (wall / tasks, {workers} workers)")

    seqs = tmp / "trivial"
    seqs.mkdir()
    for i in range(n_trivial):
        s, _ = simulate_walk(SimConfig(duration_s=8.0, n_turns=0, n_stops=0, seed=i))
        s.name = f"t{i:03d}"
        write_sequence(s, seqs / f"t{i:03d}.h5")
    wall = {}
    for m, fl in (("serial", []), ("dask", ["--workers", str(workers)])):
        for k, src in ((n_trivial, seqs), (1, seqs / "t000.h5")):
            r = run_sampled(command("pdr-run", src, "--no-model", "--batch", "1", "-q", "--force", "--out-dir", tmp / f"triv_{m}_{k}", *fl))
            assert r["rc"] == 0, r["stderr"][-2000:]
            wall[m, k] = r["wall"]
    t1 = (wall["serial", n_trivial] - wall["serial", 1]) / (n_trivial - 1)  # a trivial recording, one process
    tc = (wall["dask", n_trivial] - wall["dask", 1]) / (n_trivial - 1)  # the same on the cluster
    start = wall["dask", 1] - wall["serial", 1]
    per_task = workers * tc - t1  # a worker's time per task beyond the work (workers in parallel: tc = (t1 + o) / N)
    print(f"- `pdr-run --batch 1 --no-model` on trivial recordings (8 s, simulated; one task each): one process "
          f"{wall['serial', 1]:.1f} s for one, {wall['serial', n_trivial]:.1f} s for {n_trivial} ({1e3 * t1:.0f} ms each); "
          f"--workers {workers} {wall['dask', 1]:.1f} s for one, {wall['dask', n_trivial]:.1f} s for {n_trivial} ({1e3 * tc:.0f} ms each)")
    print(f"- so the cluster costs {start:.1f} s once (start, the workers' imports, close) and {1e3 * per_task:.0f} ms of a "
          f"worker's time per task beyond the work itself (scheduling, results; on this machine the command and the "
          f"scheduler share the 2 cores with the workers)")
    return start, per_task


def payoff(start: float, per_task: float, workers: int, w_s: float) -> str:
    """The fewest recordings of ``w_s`` seconds of work each (in one process) that the cluster runs faster, one task
    each: ``start + ceil(K / N) (w_s + per_task) < K w_s``."""
    for k in range(1, 100_001):
        if start + -(-k // workers) * (w_s + per_task) < k * w_s:
            return f"{k}"
    return "never"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("raw", nargs="?", type=Path, default=None)
    ap.add_argument("--datasets", default=None, help="comma-separated folders of RAW to use (default: all)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--no-pipeline", action="store_true", help="only the cluster's own cost")
    ap.add_argument("--noop", type=int, default=400)
    ap.add_argument("--trivial", type=int, default=40)
    args = ap.parse_args()
    raw = args.raw or next((p for p in DEFAULT_RAW if p.is_dir()), None)
    print(f"machine: {os.cpu_count()} cores; load average {' '.join(f'{x:.1f}' for x in os.getloadavg())} at the start")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if not args.no_pipeline:
            if raw is None:
                raise SystemExit("no raw recordings: give RAW")
            if args.datasets:
                root = tmp / "raw"
                root.mkdir()
                for name in args.datasets.split(","):
                    (root / name).symlink_to((raw / name).resolve(), target_is_directory=True)
                raw = root
            w_run = pipeline(raw, tmp, args.workers)
        else:
            w_run = None
        start, per_task = overhead(tmp, args.workers, args.noop, args.trivial)
        ws = ([w_run] if w_run else []) + [0.05, 0.2, 1.0, 5.0]
        print("- the cluster pays off from about " + ", ".join(f"{payoff(start, per_task, args.workers, w)} recordings of {w:.2f} s of work each" for w in ws)
              + (" (the first: the development recordings' mean in pdr-run above)" if w_run else ""))
    print(f"\nload average {' '.join(f'{x:.1f}' for x in os.getloadavg())} at the end")


if __name__ == "__main__":
    main()
