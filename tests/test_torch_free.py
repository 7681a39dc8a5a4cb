"""pdr_core imports and runs with torch unavailable (it never imports torch)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

CODE = r"""
import sys, importlib, pkgutil
sys.modules["torch"] = None  # any 'import torch' now raises ImportError
import pdr_core
mods = [m.name for m in pkgutil.walk_packages(pdr_core.__path__, "pdr_core.")]
for m in mods:
    importlib.import_module(m)
from pdr_core.model.adapter import ConstantAdapter
from pdr_core.config import FilterConfig
from pdr_core.pipeline.run import run_sequences
from pdr_core.sim import SimConfig, simulate_walk
seq, _ = simulate_walk(SimConfig(duration_s=20.0, n_turns=1, n_stops=0))
res = run_sequences([seq], ConstantAdapter(), FilterConfig())[0]
assert res.status == "ok" and res.metrics is not None
assert not any(k == "torch" or k.startswith("torch.") for k, v in sys.modules.items() if v is not None)
print("ok", len(mods))
"""


def test_pdr_core_without_torch():
    res = subprocess.run([sys.executable, "-c", CODE], capture_output=True, text=True, cwd=REPO, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stdout.startswith("ok")
    assert int(res.stdout.split()[1]) >= 15  # every module of pdr_core was imported
