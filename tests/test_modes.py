"""The measurement modes as objects (pdr_core.model.modes): mode_of picks the class of an adapter (the constant one,
the shipped models), an unknown name is refused in plain words, whole and streamed runs take the same mode methods,
and the mode's string is compared nowhere in pdr_core outside the modes module and the model contract."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from pdr_core.config import mode_defaults
from pdr_core.errors import InputError
from pdr_core.io.sequence import Sequence, check_preconditions, read_sequence, write_sequence
from pdr_core.model import modes
from pdr_core.model.adapter import MODEL_MODES, ConstantAdapter, load_adapter
from pdr_core.model.modes import MODES, PaperMode, VelocityMode, mode_class, mode_of
from pdr_core.pipeline.run import run_sequences
from pdr_core.pipeline.stream import stream_run
from pdr_core.sim import SimConfig, simulate_walk

REPO = Path(__file__).resolve().parents[1]
MODELS = REPO / "models"

# the files that may name a mode's string: the name-to-class table, and the model contract (export and load)
ALLOWED = {"pdr_core/model/modes.py", "pdr_core/model/adapter.py"}
# lines elsewhere that match and are known, each with its reason (to be removed, not added to)
KNOWN = {
    # the filter's dispatch on its measurement model's fast path (a tag of the model's class, not the run's mode);
    # the pipeline no longer goes through run_filter_checked
    "pdr_core/filter/loop.py": ['if fast_path == "velocity":'],
    # the plot reads a result's described adapter (no adapter, no mode object there): its own work
    "pdr_core/io/plot.py": ['if res.adapter.get("model_mode", "paper") == "paper":'],
}
# a comparison with a measurement mode's name, an adapter's mode read, or its old default by getattr
MODE_BRANCH = re.compile(
    r"""[!=]=\s*["'](?:paper|velocity)["']"""
    r"""|["'](?:paper|velocity)["']\s*[!=]="""
    r"""|\bin\s*[(\[{]\s*["'](?:paper|velocity)["']"""
    r"""|\badapter\.mode\b"""
    r"""|getattr\(\s*\w+\s*,\s*["']mode["']"""
)


def _mode_branches(text: str) -> list[str]:
    return [line.strip() for line in text.splitlines() if MODE_BRANCH.search(line.split("#")[0])]


def test_mode_of_picks_the_class_of_the_constant_adapter_and_the_shipped_models():
    assert type(mode_of(ConstantAdapter())) is PaperMode
    for name, cls in (("velocity", VelocityMode), ("paper", PaperMode)):
        path = MODELS / f"{name}.onnx"
        if not path.exists():
            pytest.skip(f"{path} is not in this checkout")
        ad = load_adapter(path)
        m = mode_of(ad)
        assert type(m) is cls and m.adapter is ad and m.name == name
    m = mode_of(ConstantAdapter())
    assert mode_of(m) is m  # a mode is its own mode


def test_the_table_matches_the_model_contract_and_the_configuration():
    assert set(MODES) == set(MODEL_MODES)
    for name, cls in MODES.items():
        assert cls.name == name and mode_class(name) is cls and mode_class(cls) is cls
        assert cls.defaults() == mode_defaults(name)
    assert VelocityMode.velocity and not PaperMode.velocity
    assert VelocityMode.defaults().acc_mode == "raw" and PaperMode.defaults().acc_mode == "linear"
    assert next(iter(MODES)) == "velocity"  # the default first (as the shipped models)


@pytest.mark.parametrize("name", ["sideways", "Velocity", "", None, 3])
def test_an_unknown_mode_is_refused_in_plain_words(name):
    with pytest.raises(ValueError, match=r"unknown filter mode .* \(known: velocity, paper\)"):
        mode_class(name)

    class Odd:
        mode = name

    with pytest.raises(ValueError, match="unknown filter mode"):
        mode_of(Odd())
    with pytest.raises(ValueError, match="unknown filter mode"):
        mode_defaults(name)


def test_the_velocity_mode_needs_the_accelerometer_with_gravity():
    seq, _ = simulate_walk(SimConfig(duration_s=10.0, n_turns=0, n_stops=0, seed=3))
    bare = Sequence(seq.t_s, seq.gyro_rad_s, seq.acc_lin_m_s2, None, attrs=dict(seq.attrs), name="bare")
    check_preconditions(bare, seq.rate_hz, PaperMode)
    check_preconditions(bare, seq.rate_hz, mode_of(ConstantAdapter()))
    check_preconditions(bare, seq.rate_hz, None)
    with pytest.raises(InputError, match="velocity mode needs /imu/acc"):
        check_preconditions(bare, seq.rate_hz, VelocityMode)
    check_preconditions(seq, seq.rate_hz, VelocityMode)


def test_whole_and_streamed_runs_take_the_same_mode_methods(tmp_path, monkeypatch):
    """run_sequences (one piece, a batch) and stream_run (many pieces) both go through MeasurementMode.advance, with
    the mode's measurements (measure) and counts (record), and nothing else computes a mode's measurements."""
    path = MODELS / "velocity.onnx"
    if not path.exists():
        pytest.skip(f"{path} is not in this checkout")
    seq, _ = simulate_walk(SimConfig(duration_s=30.0, n_turns=1, seed=5))
    f = tmp_path / "walk.h5"
    write_sequence(seq, f)
    calls: list[tuple[str, str, int]] = []
    for cls in (PaperMode, VelocityMode):
        for meth in ("advance", "measure", "record"):
            orig = getattr(cls, meth)
            monkeypatch.setattr(cls, meth, lambda self, *a, _o=orig, _m=meth, **k: calls.append((self.name, _m, a[-2].r0 if _m == "advance" else -1)) or _o(self, *a, **k))
    for adapter in (ConstantAdapter(), load_adapter(path)):
        m = mode_of(adapter)
        cfg = m.defaults().replace(backend="numpy")
        calls.clear()
        whole = run_sequences([read_sequence(f)], adapter, cfg, init_mode="gt")[0]
        assert [c[:2] for c in calls] == [(m.name, "advance"), (m.name, "measure"), (m.name, "record")]
        calls.clear()
        streamed = stream_run(f, adapter, cfg, tmp_path / f"{m.name}.h5", init_mode="gt", piece_s=8.0)
        steps = [c for c in calls if c[1] == "advance"]
        assert len(steps) >= 3 and [c[2] for c in steps] == [1600 * j for j in range(len(steps))]  # r0 of each piece
        assert len(calls) == 3 * len(steps)
        assert whole.fusion.keys() == streamed.fusion.keys()
        if m.velocity:
            assert whole.fusion["steps"] == streamed.fusion["steps"] and whole.fusion["heading_updates"] == streamed.fusion["heading_updates"]
        else:  # the paper mode's summary: the steps, the distance and the speeds, the same in pieces
            assert whole.fusion["steps"] > 20 and whole.fusion["distance_m"] > 5.0
            assert json.dumps(whole.fusion, sort_keys=True) == json.dumps(streamed.fusion, sort_keys=True)


def test_no_mode_branch_outside_the_modes_module():
    """Like tests/test_layers.py: the sources read as text. A mode's name compared, ``adapter.mode`` read or the
    old ``getattr(adapter, "mode", ...)`` default appear only in the modes module and the model contract (plain
    ``mode ==`` cannot be the test: the initial-state and acceleration modes share the word)."""
    bad = {}
    for f in sorted((REPO / "pdr_core").rglob("*.py")):
        rel = f.relative_to(REPO).as_posix()
        if rel in ALLOWED:
            continue
        found = [x for x in _mode_branches(f.read_text()) if not any(x.startswith(k) for k in KNOWN.get(rel, ()))]
        if found:
            bad[rel] = found
    assert not bad, bad


def test_the_branch_check_sees_a_branch():
    """The check above is not vacuous: it finds each form, and not the init or acceleration modes."""
    for line in (
        'velocity = getattr(adapter, "mode", "paper") == "velocity"',
        'if adapter.mode == "velocity":',
        "if mode != 'paper':",
        'if "velocity" == mode:',
        'if mode in ("velocity", "paper"):',
        "cfg = load_config(None, None, adapter.mode)",
    ):
        assert _mode_branches(line), line
    for line in ('if mode == "auto":', 'a if cfg.acc_mode == "raw" else 0.0', "m = mode_of(adapter)", 'x = 1  # if mode == "velocity"'):
        assert not _mode_branches(line), line
    assert _mode_branches((REPO / "pdr_core" / "model" / "adapter.py").read_text())  # the contract's own, allowed
    assert modes.__file__.endswith("pdr_core/model/modes.py")
    assert np.isfinite(mode_defaults("velocity").yaw_aid_std_deg)
