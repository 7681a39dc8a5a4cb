"""The configuration object: paper defaults, TOML loading, strictness."""

from __future__ import annotations

import numpy as np
import pytest

from pdr_core.config import ErrorState, FilterConfig, ProcessNoise, STATE_DIM
from pdr_core.errors import InputError


def test_paper_defaults():
    c = FilterConfig()
    np.testing.assert_array_equal(np.diag(c.P0), [1e-6] * 3 + [1e-5] * 3 + [0] * 3 + [1e-6] * 3 + [1e-3] * 3 + [1e-5] * 3)
    np.testing.assert_array_equal(np.diag(c.Q), [2e-4] * 3 + [1e-3] * 3 + [1e-6] * 3 + [2e-5] * 3 + [1e-3] * 3)
    np.testing.assert_array_equal(c.N0, [3, 2, 0.2])
    assert (c.speed_window_s, c.speed_cap_m_s, c.rate_hz, c.acc_mode) == (5.0, 2.0, 200.0, "linear")
    np.testing.assert_array_equal(c.gravity_w, 0.0)
    np.testing.assert_array_equal(c.replace(acc_mode="raw").gravity_w, [0, 0, -9.81])


def test_layout_covers_state_once():
    cover = np.zeros(STATE_DIM, int)
    for s in (ErrorState.R, ErrorState.V, ErrorState.P, ErrorState.BG, ErrorState.BA, ErrorState.RBI):
        cover[s] += 1
    assert np.all(cover == 1)
    assert ProcessNoise.RBI_WALK.stop == 15


def test_toml(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text('acc_mode = "raw"\nn0_m2_s2 = [1.0, 0.5, 0.1]\nspeed_cap_m_s = 3\n')
    c = FilterConfig.from_toml(p)
    assert c.acc_mode == "raw" and c.n0_m2_s2 == (1.0, 0.5, 0.1) and c.speed_cap_m_s == 3.0
    assert FilterConfig.from_dict(c.to_dict()) == c


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("nonsense_key = 1\n", "unknown configuration key(s): nonsense_key"),
        ('acc_mode = "sideways"\n', "acc_mode must be one of"),
        ("n0_m2_s2 = [1, 2]\n", "n0_m2_s2 must be"),
        ("speed_cap_m_s = -1\n", "speed_cap_m_s must be a positive number"),
        ("q_acc = [-1, 1, 1]\n", "q_acc must not be negative"),
        ("this is = not toml [\n", "not valid TOML"),
        ('network_thread = "sometimes"\n', "network_thread must be one of"),
        ("yaw_disturbance_deg = -3\n", "yaw_disturbance_deg"),
    ],
)
def test_toml_errors(tmp_path, text, fragment):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(InputError) as ei:
        FilterConfig.from_toml(p)
    assert str(ei.value).startswith(str(p)) and fragment in str(ei.value)


def test_frozen():
    with pytest.raises(Exception):
        FilterConfig().rate_hz = 100.0  # type: ignore[misc]


def test_toml_tables(tmp_path):
    p = tmp_path / "t.toml"
    p.write_text('[filter]\nacc_mode = "raw"\n[train]\nwindow = 100\n')
    assert FilterConfig.from_toml(p).acc_mode == "raw"
    p.write_text('acc_mode = "raw"\n[train]\nwindow = 100\n')
    with pytest.raises(InputError, match="outside a table"):
        FilterConfig.from_toml(p)
