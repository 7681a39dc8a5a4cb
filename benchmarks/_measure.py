"""Wall time and peak memory of a command run in a subprocess (``/usr/bin/time -v`` when present)."""

from __future__ import annotations

import os
import re
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
GNU_TIME = "/usr/bin/time"


def console_script(name: str) -> list[str]:
    """The command line of a console script of the package: the venv's own, else through ``python -c``."""
    exe = Path(sys.executable).parent / name
    if exe.exists():
        return [str(exe)]
    func = {"pdr-run": "run_cmd", "pdr-import": "import_cmd"}[name]
    return [sys.executable, "-c", f"import sys; from pdr_core.cli import {func}; sys.argv[0] = '{name}'; {func}()"]


def run_measured(cmd: list[str], cwd: Path = REPO, env: dict | None = None) -> tuple[float, float, str]:
    """Run ``cmd`` (in the environment ``env``, default this process's); return (wall time s, peak resident memory
    MB, stderr). Raises if the command fails.

    The peak is that of the command's own process (GNU time's "Maximum resident set size"); without GNU time,
    ``getrusage(RUSAGE_CHILDREN)``, the largest child so far.
    """
    use_time = os.path.exists(GNU_TIME) and shutil.which(GNU_TIME)
    full = [GNU_TIME, "-v", *cmd] if use_time else cmd
    t0 = time.perf_counter()
    proc = subprocess.run(full, cwd=cwd, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
    if use_time:
        m = re.search(r"Maximum resident set size \(kbytes\): (\d+)", proc.stderr)
        peak_mb = int(m.group(1)) / 1024.0
    else:
        peak_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
    return wall, peak_mb, proc.stderr
