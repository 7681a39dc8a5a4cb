"""A run's outputs pinned: both modes, whole and streamed, on one simulated walk, against the figures stored in
``tests/data/pinned_runs.json``. A refactor must leave them; a change of the method changes them on purpose, and the
file is then rewritten (``PDR_UPDATE_PINS=1 python -m pytest tests/test_pinned.py``) in the same commit, which says
why. The velocity mode runs the shipped model (float32 in onnxruntime, whose kernels differ between CPUs in the last
bits), so its figures are compared to 1e-6; the paper mode's (float64 throughout) to 1e-9."""

from __future__ import annotations

import json
import os
from pathlib import Path

import h5py
import numpy as np
import pytest

from pdr_core.config import mode_defaults
from pdr_core.io.sequence import read_sequence, write_sequence
from pdr_core.model.adapter import load_adapter
from pdr_core.pipeline.run import run_sequences
from pdr_core.pipeline.stream import stream_run
from pdr_core.sim import SimConfig, simulate_walk

PINS = Path(__file__).parent / "data" / "pinned_runs.json"
MODEL = Path(__file__).resolve().parents[1] / "models" / "velocity.onnx"
FIELDS = ("p_w", "v_w", "q_wi", "bg", "P_diag")
TOL = {"paper": 1e-9, "velocity": 1e-6}


def _figures(est: dict, t_s: np.ndarray) -> dict:
    """A run's fingerprint: each field at five samples and its mean over the run."""
    n = len(t_s)
    at = [0, n // 4, n // 2, (3 * n) // 4, n - 1]
    return {k: {"at": np.asarray(est[k])[at].tolist(), "mean": np.asarray(est[k]).mean(axis=0).tolist()} for k in FIELDS} | {"n": n}


def _runs(tmp_path: Path) -> dict:
    seq, _ = simulate_walk(SimConfig(duration_s=40.0, n_turns=2, placement="pocket", seed=21))
    path = tmp_path / "walk.h5"
    write_sequence(seq, path)
    out = {}
    for mode, adapter in (("paper", load_adapter(None)), ("velocity", load_adapter(MODEL))):
        cfg = mode_defaults(mode).replace(backend="numpy")
        whole = run_sequences([read_sequence(path)], adapter, cfg, init_mode="gt")[0]
        out[f"{mode}/whole"] = _figures(whole.est, whole.t_s)
        stream_run(path, adapter, cfg, tmp_path / f"{mode}.h5", init_mode="gt", piece_s=7.0)
        with h5py.File(tmp_path / f"{mode}.h5") as fh:
            est = {k: fh[f"est/{k}"][()] for k in FIELDS}
            out[f"{mode}/streamed"] = _figures(est, fh["est/t"][()])
    return out


def test_runs_match_their_pinned_figures(tmp_path):
    if not MODEL.exists():
        pytest.skip(f"{MODEL} is not in this checkout")
    got = _runs(tmp_path)
    if os.environ.get("PDR_UPDATE_PINS") == "1":
        PINS.parent.mkdir(exist_ok=True)
        PINS.write_text(json.dumps(got, indent=1) + "\n")
    pinned = json.loads(PINS.read_text())
    assert sorted(got) == sorted(pinned)
    for run, figs in pinned.items():
        tol = TOL[run.split("/")[0]]
        assert got[run]["n"] == figs["n"], run
        for k in FIELDS:
            for part in ("at", "mean"):
                np.testing.assert_allclose(got[run][k][part], figs[k][part], rtol=tol, atol=tol, err_msg=f"{run} {k} {part}")
