"""The phone's heading held steady against its gyro (``FilterConfig.yaw_aid_window_s``; pdr_core.model.fusion): the
phone's turn away from its gyro, its running sum carried from piece to piece bit for bit, the turn at each update,
the run's start turned with it, and what it is for: a compass whose error swings along the walk (a magnetic
disturbance indoors) no longer swings the track's heading, while the compass still sets where north is."""

from __future__ import annotations

import numpy as np
import pytest

from pdr_core.config import FilterConfig, mode_defaults
from pdr_core.filter.lie import quat_to_rot, rot_to_quat, so3_exp
from pdr_core.model import fusion
from pdr_core.model.velocity import device_yaw_offset, wrap_angle, yaw_of_rotation
from pdr_core.pipeline.init import initial_state, run_start, with_device_gyro_bias
from pdr_core.pipeline.run import run_sequences
from pdr_core.sim import SimConfig, simulate_walk
from tests.test_yaw_aid import _ExactVelocity


def _turned(R: np.ndarray, yaw_rad: np.ndarray) -> np.ndarray:
    """Orientations (N, 3, 3) turned about the world's vertical by ``yaw_rad`` (N,)."""
    return so3_exp(np.stack([np.zeros_like(yaw_rad), np.zeros_like(yaw_rad), yaw_rad], axis=1)) @ R


@pytest.fixture(scope="module")
def walk():
    seq, truth = simulate_walk(SimConfig(duration_s=150.0, n_turns=4, placement="hand", seed=3))
    return seq, truth


def _swinging_compass(seq, truth, offset_deg=6.0, swing_deg=20.0, period_s=25.0):
    """The phone's orientation: the truth with a constant offset and a compass error swinging ``swing_deg`` about it."""
    t = seq.t_s - seq.t_s[0]
    err = np.radians(offset_deg + swing_deg * np.cos(2 * np.pi * t / period_s))  # 26 deg at the start
    return rot_to_quat(_turned(truth.R_wi, err)), err


def test_turn_away_from_the_gyro_and_its_running_sum_in_pieces(walk):
    seq, truth = walk
    rate = seq.rate_hz
    # the truth's own orientation follows the (noisy) gyro's truth: what the phone's heading adds is its error
    q, err = _swinging_compass(seq, truth)
    clean = fusion.compass_less_gyro_rad(seq.gyro_rad_s, rot_to_quat(truth.R_wi), rate, np.zeros(3), 0)
    swung = fusion.compass_less_gyro_rad(seq.gyro_rad_s, q, rate, np.zeros(3), 0)
    assert clean.shape == (len(seq),) and clean[0] == 0.0
    # the compass error, less its value at the start, is what the turn shows beyond the orientation's own agreement
    np.testing.assert_allclose(wrap_angle(swung - clean), err - err[0], atol=1e-9)
    # in pieces: each goes on from the last row of the one before (its context row), the whole's numbers bit for bit
    cuts = [0, 777, 2000, 2001, 9999, len(seq)]
    parts, before = [], None
    for a, b in zip(cuts[:-1], cuts[1:]):
        lo = max(0, a - 3)  # three context rows in front
        part = fusion.compass_less_gyro_rad(seq.gyro_rad_s[lo:b], q[lo:b], rate, np.zeros(3), a - lo, before if a > 0 else None)
        assert len(part) == b - a
        parts.append(part)
        before = part[-1]
    np.testing.assert_array_equal(np.concatenate(parts), swung)


def test_turn_at_the_updates_holds_the_window_mean():
    turn = np.array([0.0, 0.1, 0.2, 0.9, 0.4, 0.5])
    passed = np.array([True, True, True, False, True, True])
    sums = fusion.compass_sums(turn, passed)
    # before: the sums of earlier updates carried in, the same rows after them
    np.testing.assert_array_equal(fusion.compass_sums(turn[3:], passed[3:], before=sums[3])[1:], sums[4:])
    from pdr_core.model.direction import window_sums

    m = window_sums(sums, np.arange(6), 1, 6)
    out = fusion.compass_turn_rad(turn, m)
    # update 3 failed the test: it is left out of every mean, its own turn still taken off
    want = [np.mean([0.0, 0.1]) - 0.0, np.mean([0.0, 0.1, 0.2]) - 0.1, np.mean([0.1, 0.2]) - 0.2, np.mean([0.2, 0.4]) - 0.9, np.mean([0.4, 0.5]) - 0.4, np.mean([0.4, 0.5]) - 0.5]
    np.testing.assert_allclose(out, want, atol=1e-15)
    # no update of the window passed: no turn (the phone's heading as it is)
    assert fusion.compass_turn_rad(np.array([0.3]), np.array([[0.0, 0.0]]))[0] == 0.0


def _yaw_err_deg(res, truth):
    i0 = len(truth.R_wi) - len(res.t_s)
    return np.degrees(wrap_angle(yaw_of_rotation(quat_to_rot(res.est["q_wi"]) @ truth.R_wi[i0:].mT)))


def test_a_swinging_compass_no_longer_swings_the_heading(walk):
    """A compass 6 deg off with a 20-deg swing of 25 s: with the raw compass the filter's heading follows the swing;
    held steady over 30 s on either side it keeps the gyro's shape (its error's swing a fraction of the compass's)
    and the compass's mean (north), and the run's start is turned onto that mean."""
    seq, truth = walk
    q, err = _swinging_compass(seq, truth)
    seq.q_device_wxyz = q
    seq.attrs["heading_reference"] = "magnetic north"
    adapter = _ExactVelocity(truth)
    cfg = mode_defaults("velocity").replace(speed_source="network", device_gyro_bias_min_z=np.inf)
    raw = run_sequences([seq], adapter, cfg.replace(yaw_aid_window_s=0.0), init_mode="device")[0]
    steady = run_sequences([seq], adapter, cfg, init_mode="device")[0]
    e_raw, e_steady = _yaw_err_deg(raw, truth), _yaw_err_deg(steady, truth)
    swing = lambda e: np.std(e - np.mean(e))  # noqa: E731
    assert cfg.yaw_aid_window_s == 30.0
    assert swing(e_raw) > 8.0, swing(e_raw)  # the raw compass's swing (20 deg amplitude: 14 deg std) passes into the heading
    assert swing(e_steady) < 0.35 * swing(e_raw), (swing(e_steady), swing(e_raw))
    assert abs(np.mean(e_steady) - 6.0) < 2.5, np.mean(e_steady)  # north from the compass: its 6-deg offset, not lost
    # the start: turned onto the compass's mean over its first window (the raw start is on the swing's first value)
    assert abs(steady.init.heading_turn_rad) > 0 and "held steady" in steady.init.note
    # (over the first 30 s the compass reads 7.6 deg off on average, its gyro's bias of about 0.1 deg/s aside; it
    # starts 26 deg off)
    assert abs(e_steady[:200].mean() - 7.6) < 5.0 and abs(e_raw[:200].mean() - 26.0) < 3.0 and raw.init.heading_turn_rad == 0.0


def test_run_start_turns_the_phones_heading_and_keeps_the_aids_offset(walk):
    seq, truth = walk
    q, err = _swinging_compass(seq, truth, period_s=60.0)  # at most 4.2 deg per 2 s: the disturbance test passes all
    seq.q_device_wxyz = q
    seq.attrs["heading_reference"] = "magnetic north"
    cfg = mode_defaults("velocity")
    plain = with_device_gyro_bias(initial_state(seq, "device"), seq, cfg.device_gyro_bias_min_z)
    ini = run_start(seq, "device", cfg)
    a = ini.heading_turn_rad
    # the turn: the steady turn at the start, from the phone's heading turned away from its gyro over the first 30 s
    # (less the start's bias): about the mean compass error there (6 deg) less its first value (26 deg), the gyro's
    # own bias and noise (0.1 deg/s here) aside
    i = plain.index
    assert a == fusion.steady_heading_turn_rad(seq.gyro_rad_s[i : i + 6001], q[i : i + 6001], seq.rate_hz, plain.bg_rad_s, cfg)[0]
    # the phone's turn away from its gyro is the compass's error (less its start's) and the gyro's own drift (what the
    # true orientation turns away from it): their mean on the 0.1-s grid over the first 30 s
    step = int(round(0.1 * seq.rate_hz))
    drift = fusion.compass_less_gyro_rad(seq.gyro_rad_s[i:], rot_to_quat(truth.R_wi[i:]), seq.rate_hz, plain.bg_rad_s, 0)
    want = np.mean(((err[i:] - err[i]) + drift)[: 30 * 10 * step + 1 : step])
    assert abs(a - want) < np.radians(0.3) and abs(np.degrees(a) - (6.0 - 26.0)) < 5.0, (np.degrees(a), np.degrees(want))
    np.testing.assert_allclose(ini.R_wi, so3_exp(np.array([[0.0, 0.0, a]]))[0] @ plain.R_wi, atol=1e-12)
    # the heading aid's offset is measured against the phone's heading as it was: the same as without the turn
    from pdr_core.model.modes import VelocityMode

    class _A:
        mode = "velocity"

    run = VelocityMode(_A()).start(seq, ini, cfg)
    assert run.yaw0_rad == pytest.approx(device_yaw_offset(plain.R_wi, seq.q_device_wxyz[plain.index]), abs=1e-12)
    # off (window 0), or a run that does not fuse the phone's heading, or a start from a reference: no turn
    assert run_start(seq, "device", cfg.replace(yaw_aid_window_s=0.0)).heading_turn_rad == 0.0
    assert run_start(seq, "device", cfg.replace(yaw_aid_std_deg=np.inf)).heading_turn_rad == 0.0
    assert run_start(seq, "gt", cfg).heading_turn_rad == 0.0


def test_config_checks_the_window():
    assert FilterConfig().yaw_aid_window_s == 0.0 and mode_defaults("paper").yaw_aid_window_s == 0.0
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="yaw_aid_window_s"):
            FilterConfig(yaw_aid_window_s=bad)


def test_streamed_turns_are_the_whole_runs_with_a_bounded_buffer(tmp_path, monkeypatch):
    """Streamed in 7-s pieces, the turns the look-ahead hands on are the whole run's bit for bit and those of the
    rule applied to the whole recording at once; the compass's sums span no more than the window and two pieces."""
    from pathlib import Path

    from pdr_core.io.sequence import read_sequence, write_sequence
    from pdr_core.model.adapter import load_adapter
    from pdr_core.model.direction import window_sums
    from pdr_core.pipeline.stream import stream_run
    from tests.test_stream import assert_file_equals_run, watch_look_ahead

    seq, truth = simulate_walk(SimConfig(duration_s=150.0, n_turns=3, placement="hand", seed=5))
    seq.q_device_wxyz, _ = _swinging_compass(seq, truth)
    seq.attrs["heading_reference"] = "magnetic north"
    path = tmp_path / "walk.h5"
    write_sequence(seq, path)
    adapter = load_adapter(Path(__file__).resolve().parents[1] / "models" / "velocity.onnx")
    cfg = mode_defaults("velocity")
    made = watch_look_ahead(monkeypatch)
    ref = run_sequences([read_sequence(path)], adapter, cfg, init_mode="device")[0]
    res = stream_run(path, adapter, cfg, tmp_path / "out.h5", init_mode="device", piece_s=7.0)
    assert_file_equals_run(tmp_path / "out.h5", ref, tol=1e-6)
    assert res.fusion["heading_fused"] and res.init.heading_turn_rad == ref.init.heading_turn_rad != 0.0
    whole, streamed = made
    turns, ends = np.concatenate(streamed.handed_turns), np.concatenate(streamed.handed_ends)
    np.testing.assert_array_equal(turns, np.concatenate(whole.handed_turns))
    # the rule on the whole recording at once: the turn away from the gyro at the updates, the test, the window's mean
    i = res.init.index
    s = read_sequence(path)
    turn = fusion.compass_less_gyro_rad(s.gyro_rad_s[i:], s.q_device_wxyz[i:], s.rate_hz, res.init.bg_rad_s, 0)[ends]
    passed = ~fusion.heading_disturbed(s.gyro_rad_s[i:], s.q_device_wxyz[i:], ends, s.rate_hz, res.init.bg_rad_s, cfg)
    h = streamed.half_compass
    want = fusion.compass_turn_rad(turn, window_sums(fusion.compass_sums(turn, passed), np.arange(len(ends)), h, len(ends)))
    np.testing.assert_allclose(turns, want, rtol=0, atol=1e-12)
    assert h == 300 and np.abs(turns).max() > np.radians(5.0) and not passed.all()  # the swing turned it; some refused
    per_piece = int(np.ceil(7.0 * 200.0 / adapter.contract.update_every))
    assert streamed.compass_longest <= 2 * h + 2 * per_piece < 0.7 * len(ends) and whole.compass_longest >= len(ends)
