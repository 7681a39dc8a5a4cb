"""Running the commands as a user does: a subprocess, exit code, stdout and stderr."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

ENTRY = {"pdr-import": "import_cmd", "pdr-run": "run_cmd", "pdr-eval": "eval_cmd"}


def run_cli(prog: str, *args, timeout: float = 600) -> subprocess.CompletedProcess:
    """Run ``prog`` (pdr-import, pdr-run, pdr-eval or pdr-train) with ``args`` in a fresh interpreter."""
    if prog == "pdr-train":
        code = "from pdr_learn.cli import train_cmd; train_cmd()"
    else:
        code = f"from pdr_core.cli import {ENTRY[prog]}; {ENTRY[prog]}()"
    cmd = [sys.executable, "-c", code, *map(str, args)]
    env = {k: v for k, v in os.environ.items() if k != "PDR_DEBUG"}
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=REPO, env=env)


def assert_clean_error(res: subprocess.CompletedProcess, fragment: str, code: int = 2) -> str:
    """Exit ``code``, no traceback, and an error line that contains ``fragment``; returns that line."""
    assert res.returncode == code, (res.returncode, res.stdout, res.stderr)
    assert "Traceback" not in res.stderr, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if "error:" in ln]
    assert lines, res.stderr
    hit = [ln for ln in lines if fragment in ln]
    assert hit, (fragment, res.stderr)
    return hit[0]
