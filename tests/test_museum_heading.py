"""The museum's walks (IPIN 2023, a Galaxy S7 held in front): the phone's top edge and true north each lower the
run's absolute (east-north) error at the landmarks, with the shipped model (docs/results.md, "The phone's top edge
and true north"). A wrong sign of the declination's turn, or a top edge pointing elsewhere, raises it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pdr_core.config import mode_defaults
from pdr_core.io.importers import gsd
from pdr_core.io.importers._geo import to_true_north
from pdr_core.model.adapter import load_adapter, shipped_model
from pdr_core.pipeline.run import run_sequences

pytestmark = pytest.mark.slow


def test_top_edge_and_true_north_lower_the_museums_absolute_error(raw_data_dir):
    logs = sorted((raw_data_dir / "ipin2023-t3" / "logs").glob("*.txt"))
    assert len(logs) == 26
    adapter = load_adapter(shipped_model())
    cfg = mode_defaults("velocity")
    errors = []  # per walk: the default, without the top edge's prior, with the phone's magnetic north
    for path in logs[::3]:
        seq = gsd.load(path)
        d = seq.attrs["magnetic_declination_deg"]
        magnetic = dataclasses.replace(seq, q_device_wxyz=to_true_north(seq.q_device_wxyz, -d), attrs={**seq.attrs, "heading_reference": "magnetic north"})
        runs = [(seq, cfg), (seq, cfg.replace(flat_forward_weight=0.0)), (magnetic, cfg)]
        errors.append([run_sequences([s], adapter, c, init_mode="gt")[0].metrics["wp_rmse_abs"] for s, c in runs])
    default, no_prior, magnetic_north = np.mean(errors, axis=0)
    # measured: 3.61 m against 3.70 (no prior) and 3.74 (magnetic) over these 9 walks
    assert default < no_prior - 0.04 and default < magnetic_north - 0.06, (default, no_prior, magnetic_north)
    assert default < 4.2
