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


def _burn(n: int) -> int:
    s = 0
    for i in range(n):
        s += i * i
    return s


def capacity(workers: int, n: int = 4_000_000) -> float:
    """The speed-up that ``workers`` plain processes get on this machine now (a pure-Python loop, 2 x workers
    pieces, against one process): what the other load leaves of the cores."""
    import multiprocessing as mp

    t0 = time.perf_counter()
    for _ in range(2 * workers):
        _burn(n)
    one = time.perf_counter() - t0
    with mp.get_context("spawn").Pool(workers) as pool:
        pool.map(_burn, [1000] * workers)
        t0 = time.perf_counter()
        pool.map(_burn, [n] * (2 * workers), chunksize=1)
        par = time.perf_counter() - t0
    return one / par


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
    print(f"\n## pdr-import auto + pdr-run + pdr-eval on {raw} ({', '.join(sorted(p.name for p in raw.iterdir() if not p.name.startswith('.')))})\n")
    print(f"| command | one process: wall (s) | CPU (s) | peak MB | --workers {workers}: wall (s) | CPU (s) | speed-up | {workers} plain processes | command MB | worker peaks MB | identical |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---|---|")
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
        cap = capacity(workers)  # what the machine's other load leaves now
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
        print(f"| {prog} | {s['wall']:.1f} | {s['cpu']:.0f} | {s['main_mb']:.0f} | {d['wall']:.1f} | {d['cpu']:.0f} | {s['wall'] / d['wall']:.2f}x | {cap:.2f}x | {d['main_mb']:.0f} | {w} | {ident} |")
    print(f"| **all three** | **{total[0]:.1f}** | | | **{total[1]:.1f}** | | **{total[0] / total[1]:.2f}x** | | | | |")
    n = len(list((tmp / "serial" / "seqs").glob("*.h5")))
    print(f"\n{n} sequences imported")
    return walls["pdr-run"] / max(1, n)


def overhead(tmp: Path, workers: int, n_noop: int, n_trivial: int) -> tuple[float, float]:
    """The cluster's own costs, measured with warm workers through the executor the commands use: its start-up
    (start, the workers' first task: their imports, close), a no-op task, and ``pdr-run``'s task on a trivial
    recording (8 s, one per task) against the same tasks in this process. Returns (one-off s, per task s)."""
    from pdr_core.pipeline.tasks import Job, run_task
    from pdr_core.config import mode_defaults
    from pdr_core.io.sequence import write_sequence
    from pdr_core.model.adapter import ConstantAdapter
    from pdr_core.pipeline.cluster import InProcess, open_executor
    from pdr_core.sim import SimConfig, simulate_walk

    print(f"\n## The cluster's own cost (--workers {workers})\n")
    seqs = tmp / "trivial"
    seqs.mkdir()
    files = []
    for i in range(n_trivial + 2 * workers):
        s, _ = simulate_walk(SimConfig(duration_s=8.0, n_turns=0, n_stops=0, seed=i))
        s.name = f"t{i:03d}"
        files.append(write_sequence(s, seqs / f"t{i:03d}.h5"))
    cfg = mode_defaults("paper")

    def tasks(ex, out, fs):
        job = Job.of(ConstantAdapter(), ex, cfg=cfg, init_mode="auto", out_dir=str(tmp / out), tum=False, plot=False, report=False, floor_plans=None, compress=False, quiet=True, batch=1, exports=())
        return [(job, "batch", [f], {}) for f in fs]

    warm, timed = files[: 2 * workers], files[2 * workers :]
    here = InProcess()
    list(here.map(run_task, tasks(here, "here", warm[:1])))
    t0 = time.perf_counter()
    list(here.map(run_task, tasks(here, "here", timed)))
    t1 = (time.perf_counter() - t0) / len(timed)

    t0 = time.perf_counter()
    ex = open_executor(workers=workers)
    t_start = time.perf_counter() - t0
    t0 = time.perf_counter()
    list(ex.map(run_task, tasks(ex, "warm", warm)))  # every worker's first task: its imports
    t_warm = time.perf_counter() - t0
    t0 = time.perf_counter()
    list(ex.map(run_task, tasks(ex, "dask", timed)))
    tc = (time.perf_counter() - t0) / len(timed)
    t0 = time.perf_counter()
    list(ex.map(divmod, [(i, 3) for i in range(n_noop)]))
    t_noop = (time.perf_counter() - t0) / n_noop
    t0 = time.perf_counter()
    ex.close()
    t_close = time.perf_counter() - t0
    per_task = workers * tc - t1  # a worker's time per task beyond the work (N workers in parallel: tc = (t1 + o) / N)
    once = t_start + max(0.0, t_warm - 2 * t1) + t_close
    print(f"- LocalCluster of {workers} workers: start {t_start:.2f} s, the workers' first tasks (imports) {t_warm:.2f} s for "
          f"{len(warm)} trivial recordings, close {t_close:.2f} s: about **{once:.1f} s once**")
    print(f"- a no-op task: **{1e3 * t_noop:.1f} ms** (wall / {n_noop} tasks)")
    print(f"- `pdr-run`'s task on a trivial recording (8 s simulated, paper mode, constant noise; read, run, write; warm): "
          f"{1e3 * t1:.0f} ms in this process, {1e3 * tc:.0f} ms per task on the cluster ({len(timed)} tasks): "
          f"**{1e3 * per_task:.0f} ms** of a worker's time per task beyond the work (scheduling and results; here the "
          f"command and the scheduler share the 2 cores with the workers)")
    return once, per_task


def payoff(start: float, per_task: float, workers: int, w_s: float, batch: int = 1) -> str:
    """The fewest recordings of ``w_s`` seconds of work each (in one process) that the cluster runs faster, in tasks of
    ``batch`` recordings: ``start + ceil(ceil(K / batch) / N) (batch w_s + per_task) < K w_s``."""
    for k in range(1, 100_001):
        n_tasks = -(-k // batch)
        if start + -(-n_tasks // workers) * (min(k, batch) * w_s + per_task) < k * w_s:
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
    print(f"machine: {os.cpu_count()} cores; load average {' '.join(f'{x:.1f}' for x in os.getloadavg())} at the start; "
          f"{args.workers} plain processes get {capacity(args.workers):.2f}x")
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
        print("- so, one task per recording, the cluster is faster from about " + ", ".join(f"{payoff(start, per_task, args.workers, w)} recordings of {w:g} s each" for w in (0.05, 0.2, 1.0, 5.0)))
        if w_run:
            print(f"- in batches of 64 (pdr-run's default; the development recordings' {w_run:.2f} s each above): from about {payoff(start, per_task, args.workers, w_run, 64)} recordings")
    print(f"\nload average {' '.join(f'{x:.1f}' for x in os.getloadavg())} at the end; {args.workers} plain processes get {capacity(args.workers):.2f}x")


if __name__ == "__main__":
    main()
