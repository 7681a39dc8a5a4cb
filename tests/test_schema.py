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


def test_trajectory_sink_with_its_length_known_keeps_the_same_trajectory():
    """TrajectorySink given the stream's length writes the pieces into arrays of that length: the same arrays as
    joining the pieces (every sample, or every 3rd across piece boundaries), and pieces beyond the length kept
    after them."""
    import numpy as np

    from pdr_core.io.sinks import TrajectorySink

    rng = np.random.default_rng(0)
    n = 1000
    t = np.arange(n) * 0.005
    est = {"p_w": rng.normal(size=(n, 3)), "p_inter_w": rng.normal(size=(n, 3))}
    cuts = [0, 1, 333, 334, 700, n]
    for every, rows in ((1, n), (3, n), (1, 800), (3, 10)):
        sinks = [TrajectorySink(("p_w", "p_inter_w"), every), TrajectorySink(("p_w", "p_inter_w"), every, rows=rows)]
        for a, b in zip(cuts[:-1], cuts[1:]):
            for s in sinks:
                s.append(t[a:b], {k: v[a:b] for k, v in est.items()})
        for s in sinks:
            s.close(None)
        joined, known = sinks
        assert np.array_equal(known.t_s, joined.t_s) and np.array_equal(known.t_s, t[::every])
        for k in est:
            assert np.array_equal(known.est[k], joined.est[k]) and np.array_equal(known.est[k], est[k][::every])
