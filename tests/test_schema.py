"""One estimate schema (pdr_core.filter.inputs.ESTIMATES): a run's estimates, the result file's datasets and the
sinks' widths all take their fields from it, in its order."""

from __future__ import annotations

import h5py
import numpy as np

from pdr_core.config import mode_defaults
from pdr_core.filter.inputs import ESTIMATES, FilterOutput
from pdr_core.io.results import EST_FIELDS
from pdr_core.io.sinks import EST_WIDTHS, write_result
from pdr_core.model.adapter import load_adapter
from pdr_core.pipeline.run import run_sequences
from pdr_core.sim import SimConfig, simulate_walk


def test_a_run_and_its_result_file_follow_the_schema(tmp_path):
    assert {f.output for f in ESTIMATES} <= set(FilterOutput._fields)
    assert list(EST_FIELDS) == list(EST_WIDTHS) == [f.name for f in ESTIMATES]
    seq, _ = simulate_walk(SimConfig(duration_s=25.0, n_turns=1, seed=3))
    res = run_sequences([seq], load_adapter(None), mode_defaults("paper"), init_mode="gt")[0]
    assert list(res.est) == [f.name for f in ESTIMATES]
    for f in ESTIMATES:
        assert res.est[f.name].shape == (len(res.t_s), f.width), f.name
    write_result(res, tmp_path / "r.h5")
    with h5py.File(tmp_path / "r.h5") as fh:
        for f in ESTIMATES:
            assert fh[f"est/{f.name}"].shape == (len(res.t_s), f.width)
            assert fh[f"est/{f.name}"].attrs["description"] == f.description
            np.testing.assert_array_equal(fh[f"est/{f.name}"][()], res.est[f.name])
