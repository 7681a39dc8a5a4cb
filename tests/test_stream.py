"""Streaming: the fast filter resumed across pieces, and whole recordings run from their file in pieces, give the
numbers of one run on the whole recording (paper and velocity mode, pieces that cut the speed window and the
velocity windows anywhere); errors in a later piece leave no output; pdr-run streams long recordings."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from pdr_core.model.adapter import ConstantAdapter, load_adapter
from pdr_core.config import FilterConfig, mode_defaults
from pdr_core.errors import InputError
from pdr_core.filter.fast import FastFilter, run_filter_fast_checked
from pdr_core.filter.loop import FilterOutput
from pdr_core.io.results import EST_FIELDS
from pdr_core.pipeline.run import run_sequences
from pdr_core.io.sequence import read_sequence, write_sequence
from pdr_core.sim import SimConfig, simulate_walk
from pdr_core.pipeline.stream import stream_run
from pdr_core.model.velocity import LearnedVelocity, recording_windows
from tests.test_fastfilter import TOL, assert_same, varying_noise, walks

MODEL = "models/paper.onnx"


def _velocity_inputs(gyro, acc_raw, B, seed):
    """Velocity measurements every 20 samples (random values, the windows' own local frames) and their variances."""
    rw = [recording_windows(gyro[b], acc_raw[b], 200.0, 400, 20) for b in range(B)]
    ends = rw[0][0]
    rng = np.random.default_rng(seed)
    y = np.concatenate([rng.normal(0, 1, (B, len(ends), 2)), np.zeros((B, len(ends), 1))], -1)
    return LearnedVelocity(ends, y, np.stack([r[2] for r in rw])), 10 ** rng.uniform(-2, 0, (B, len(ends), 3))


def concat(outs: list[FilterOutput]) -> FilterOutput:
    """Pieces' outputs end to end (state and P of the last)."""
    fields = {name: np.concatenate([getattr(o, name) for o in outs], axis=1) for name in FilterOutput._fields[:-2]}
    return FilterOutput(**fields, state=outs[-1].state, P=outs[-1].P)


def cut_points(n: int, sizes) -> list[int]:
    pts, a = [0], 0
    for s in sizes:
        a += s
        if a >= n:
            break
        pts.append(a)
    return pts + [n]


@pytest.mark.parametrize("velocity, backend", [(False, "numpy"), (True, "numpy"), (True, "numba")])
def test_fast_filter_in_pieces_equals_one_run(velocity, backend):
    """Pieces of 1, 2, 999, 1000, 1001 samples and more (the 1000-sample speed window cut before, at and after
    its length; velocity updates every 20 samples cut anywhere): every output equals the one-piece run (the NumPy
    loop, and the velocity mode's compiled loop where numba is installed)."""
    if backend == "numba":
        pytest.importorskip("numba", reason="the compiled backend needs numba (the fast extra)")
    mode = "raw" if velocity else "linear"
    cfg = FilterConfig(acc_mode=mode, backend=backend)
    gyro, acc, t, s0 = walks(("hand", "pocket"), mode, seed0=90)
    B, n = gyro.shape[:2]
    noise = varying_noise(cfg, B, n, seed=9)
    P0 = np.tile(cfg.P0, (B, 1, 1))
    model = None
    if velocity:
        _, acc_raw, _, _ = walks(("hand", "pocket"), "raw", seed0=90)
        model, noise_e = _velocity_inputs(gyro, acc_raw, B, 2)
        noise[:, model.ends] = noise_e
    whole, h_whole = run_filter_fast_checked(gyro, acc, t, noise, s0, P0, cfg, velocity=model)
    ff = FastFilter(s0, P0, cfg, velocity=velocity)
    pts = cut_points(n, [1, 2, 999, 1000, 1001, 17, 333])
    outs = []
    for a, b in zip(pts[:-1], pts[1:]):
        piece_model = None
        if velocity:
            sel = (model.ends >= a) & (model.ends < b)
            piece_model = LearnedVelocity(model.ends[sel], model.y_l[:, sel], model.R_il[:, sel])
        outs.append(ff.advance(gyro[:, a:b], acc[:, a:b], t[a:b], noise[:, a:b], velocity=piece_model))
    assert_same(concat(outs), whole, tol=0.0)
    assert ff.health.stop_sample.tolist() == h_whole.stop_sample.tolist() == [-1, -1]
    # a piece that does not follow on in time is refused
    with pytest.raises(ValueError, match="strictly increasing"):
        ff.advance(gyro[:, :5], acc[:, :5], t[:5], noise[:, :5], velocity=LearnedVelocity(np.zeros(0, int), np.zeros((B, 0, 3)), np.zeros((B, 0, 3, 3))) if velocity else None)


def test_fast_filter_stops_in_a_later_piece():
    cfg = FilterConfig()
    gyro, acc, t, s0 = walks(("hand",), "linear", seed0=91)
    gyro, acc, t = gyro[:, :3000], acc[:, :3000], t[:3000]
    noise = varying_noise(cfg, 1, 3000, seed=1)
    noise[0, 2100] = -100.0  # S not positive definite there
    whole, h = run_filter_fast_checked(gyro, acc, t, noise, s0, cfg.P0[None], cfg)
    ff = FastFilter(s0, cfg.P0[None], cfg)
    outs = [ff.advance(gyro[:, a:b], acc[:, a:b], t[a:b], noise[:, a:b]) for a, b in ((0, 1500), (1500, 2500), (2500, 3000))]
    assert h.stop_sample[0] == ff.health.stop_sample[0] == 2100
    assert_same(concat(outs), whole, tol=0.0)
    assert np.all(np.isnan(outs[2].p_w)) and np.all(np.isnan(outs[1].p_w[0, 600:])) and np.all(np.isfinite(outs[1].p_w[0, :600]))


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    seq, _ = simulate_walk(SimConfig(duration_s=45.0, n_turns=2, placement="swinging", seed=11))
    path = tmp_path_factory.mktemp("stream") / "walk.h5"
    write_sequence(seq, path)
    return path


def assert_file_equals_run(out_path, ref, tol=TOL):
    with h5py.File(out_path) as f:
        np.testing.assert_array_equal(f["est/t"][()], ref.t_s)
        for k in EST_FIELDS:
            x, y = f[f"est/{k}"][()], ref.est[k]
            assert x.shape == y.shape, k
            assert np.array_equal(np.isnan(x), np.isnan(y)), k
            ok = ~np.isnan(y)
            err = float(np.max(np.abs(x - y)[ok] / np.maximum(1.0, np.abs(y[ok])), initial=0.0))
            assert err <= tol, f"{k}: {err:.3g}"
        assert f.attrs["status"] == ref.status and f.attrs["format"] == "pdr-result"
        return dict(f.attrs)


@pytest.mark.parametrize("adapter_kind, init_mode, piece_s", [
    ("constant", "gt", 4.995),  # pieces shorter than the speed window, boundaries off the sample grid of 1 s
    ("onnx", "gt", 7.3),
    ("onnx", "device", 12.0),
])
def test_stream_equals_run_sequences_paper(recording, tmp_path, adapter_kind, init_mode, piece_s):
    adapter = ConstantAdapter() if adapter_kind == "constant" else load_adapter(MODEL)
    cfg = FilterConfig()
    ref = run_sequences([read_sequence(recording)], adapter, cfg, init_mode=init_mode)[0]
    res = stream_run(recording, adapter, cfg, tmp_path / "out.h5", init_mode=init_mode, piece_s=piece_s)
    attrs = assert_file_equals_run(tmp_path / "out.h5", ref)
    assert res.status == "ok" and res.extra["n_samples"] == len(ref.t_s)
    assert res.init.index == ref.init.index and (init_mode == "device" or ref.init.index > 0)
    if ref.metrics is not None:
        assert res.metrics == pytest.approx(ref.metrics, rel=1e-9, nan_ok=True)
    assert attrs["gated_updates"] == 0 and attrs["floor_events"] == 0 and attrs["stop_sample"] == -1
    assert not [p for p in tmp_path.iterdir() if p.name != "out.h5"]  # no temporary left


def test_stream_last_piece_of_one_sample_is_merged(recording, tmp_path):
    """Pieces of N - 1 samples would leave one sample (not a valid piece): it joins the piece before."""
    cfg = FilterConfig()
    ref = run_sequences([read_sequence(recording)], ConstantAdapter(), cfg)[0]
    n_run = len(ref.t_s)
    stream_run(recording, ConstantAdapter(), cfg, tmp_path / "out.h5", piece_s=(n_run - 1) / 200.0)
    assert_file_equals_run(tmp_path / "out.h5", ref)


def test_stream_equals_run_sequences_velocity(recording, tmp_path):
    pytest.importorskip("torch", reason="the velocity model is built with torch")
    import torch  # the model is built as tests/test_velocity.py::velocity_model builds it

    from pdr_learn.export import export_velocity_onnx
    from pdr_learn.velocity_net import VelocityNet

    torch.manual_seed(0)
    net = VelocityNet(mean=np.zeros(6), std=np.array([1.0, 1.0, 1.0, 2.0, 2.0, 2.0]))
    with torch.no_grad():
        net.head.weight.normal_(std=0.1)
    path = tmp_path / "velocity.onnx"
    export_velocity_onnx(net, path, rate_hz=200.0, update_every=20)
    adapter = load_adapter(path)
    cfg = mode_defaults("velocity")
    ref = run_sequences([read_sequence(recording)], adapter, cfg, init_mode="gt")[0]
    # 3.333 s = 666.6 samples: pieces cut the 400-sample windows and the 20-sample update grid anywhere
    res = stream_run(recording, adapter, cfg, tmp_path / "out.h5", init_mode="gt", piece_s=3.333)
    assert_file_equals_run(tmp_path / "out.h5", ref)
    assert res.status == "ok" and ref.init.index > 0
    # the fusion's counts (the steps, the network's speed set aside) and the verdict: the same in pieces
    assert ref.fusion["steps"] > 0 and json.dumps(res.fusion, sort_keys=True) == json.dumps(ref.fusion, sort_keys=True) and (res.quality, res.quality_reasons) == (ref.quality, ref.quality_reasons)
    with h5py.File(tmp_path / "out.h5") as f:  # the learned velocities moved the estimate: not a vacuous comparison
        assert np.ptp(f["est/noise_diag"][:, 0]) > 0
    # the directions held steady over 30 s on either side reach across about 18 pieces: they moved the estimate too
    ref_own = run_sequences([read_sequence(recording)], adapter, cfg.replace(direction_window_s=0.0), init_mode="gt")[0]
    assert cfg.direction_window_s == 30.0 and np.abs(ref_own.est["p_w"] - ref.est["p_w"]).max() > 1e-2
    # with the yaw aiding (every 3rd update: the pieces cut its grid too), the same again, and not the run without it
    cfg_yaw = cfg.replace(yaw_aid_std_deg=2.0, yaw_aid_every=3, yaw_aid_needs_north=False)  # the simulated phone's frame is not said to be north
    ref_yaw = run_sequences([read_sequence(recording)], adapter, cfg_yaw, init_mode="gt")[0]
    stream_run(recording, adapter, cfg_yaw, tmp_path / "out_yaw.h5", init_mode="gt", piece_s=3.333)
    assert_file_equals_run(tmp_path / "out_yaw.h5", ref_yaw)
    assert np.abs(ref_yaw.est["q_wi"] - ref.est["q_wi"]).max() > 1e-3
    # the phone's heading held steady against the gyro over 30 s on either side (the turn's running sum and its
    # window carried across the pieces): it moved the heading, against the phone's heading as it is
    ref_raw = run_sequences([read_sequence(recording)], adapter, cfg_yaw.replace(yaw_aid_window_s=0.0), init_mode="gt")[0]
    assert cfg_yaw.yaw_aid_window_s == 30.0 and np.abs(ref_raw.est["q_wi"] - ref_yaw.est["q_wi"]).max() > 1e-4
    # a gate so tight that updates are refused (against the phone's heading as it is), with the recovery after 2 (its
    # count carried from piece to piece)
    cfg_rec = cfg_yaw.replace(yaw_aid_std_deg=0.05, yaw_aid_gate_sigmas=0.5, yaw_aid_recover_after=2, yaw_aid_window_s=0.0)
    ref_rec = run_sequences([read_sequence(recording)], adapter, cfg_rec, init_mode="gt")[0]
    res_rec = stream_run(recording, adapter, cfg_rec, tmp_path / "out_rec.h5", init_mode="gt", piece_s=3.333)
    assert_file_equals_run(tmp_path / "out_rec.h5", ref_rec)
    assert ref_rec.fusion["heading_gated_fraction"] > 0.05 and json.dumps(res_rec.fusion, sort_keys=True) == json.dumps(ref_rec.fusion, sort_keys=True)


def test_stream_stops_cleanly_and_errors_leave_no_file(recording, tmp_path):
    seq = read_sequence(recording)
    bad = tmp_path / "bad.h5"
    seq.acc_lin_m_s2 = seq.acc_lin_m_s2.copy()
    seq.acc_lin_m_s2[5000] = 1e200  # passes the reader (finite); the filter diverges
    write_sequence(seq, bad)
    cfg = FilterConfig()
    ref = run_sequences([read_sequence(bad)], ConstantAdapter(), cfg)[0]
    res = stream_run(bad, ConstantAdapter(), cfg, tmp_path / "out.h5", piece_s=6.0)
    assert res.status == ref.status and res.status.startswith(f"diverged at sample {5001 - ref.init.index} ")
    attrs = assert_file_equals_run(tmp_path / "out.h5", ref)
    assert attrs["stop_sample"] == 5001 - ref.init.index
    # a gap in a later piece: an InputError naming the rows, and no output file
    gap = tmp_path / "gap.h5"
    with h5py.File(recording) as f, h5py.File(gap, "w") as g:
        for k, v in f.attrs.items():
            g.attrs[k] = v
        for name in ("t", "gyro", "acc_lin", "acc"):
            x = f[f"imu/{name}"][()]
            if name == "t":
                x[7000:] += 0.5
            g.create_dataset(f"imu/{name}", data=x)
    with pytest.raises(InputError, match="gap"):
        stream_run(gap, ConstantAdapter(), cfg, tmp_path / "gap_out.h5", init_mode="device", piece_s=10.0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.h5", "gap.h5", "out.h5"]


def test_pdr_run_streams_long_recordings(recording, tmp_path, monkeypatch):
    """pdr-run takes the streaming path above the threshold: the same file, the same table; TUM from the file;
    ``--compress`` gzips the estimates and changes none of their numbers."""
    from tests.cli_helpers import run_cli

    out_a, out_b = tmp_path / "a", tmp_path / "b"
    res_a = run_cli("pdr-run", recording, "--no-model", "--tum", "--out-dir", out_a)
    env_code = "import pdr_core.pipeline.stream as s; s.STREAM_MIN_S = 10.0; from pdr_core.cli import run_cmd; run_cmd()"
    import subprocess
    import sys

    from tests.cli_helpers import REPO

    res_b = subprocess.run([sys.executable, "-c", env_code, str(recording), "--no-model", "--tum", "--compress", "--out-dir", str(out_b)], capture_output=True, text=True, cwd=REPO, timeout=600)
    assert res_a.returncode == 0 and res_b.returncode == 0, (res_a.stderr, res_b.stderr)
    assert res_a.stdout.replace(str(out_a), "OUT") == res_b.stdout.replace(str(out_b), "OUT")
    with h5py.File(out_a / "walk.h5") as fa, h5py.File(out_b / "walk.h5") as fb:
        for k in ("t", *EST_FIELDS):
            np.testing.assert_allclose(fb[f"est/{k}"][()], fa[f"est/{k}"][()], rtol=0, atol=1e-9, err_msg=k)
        for k in EST_FIELDS:
            assert fa[f"est/{k}"].compression is None and fb[f"est/{k}"].compression == "gzip", k
        assert fa.attrs["metrics"] == fb.attrs["metrics"]
    assert (out_a / "walk.tum").read_text() == (out_b / "walk.tum").read_text()


def test_stream_reports_its_progress_piece_by_piece(recording, tmp_path):
    """``on_piece`` (what pdr-run's progress bar for a long recording draws): after every piece, the run's rows done
    and its rows, increasing to all of them."""
    calls = []
    res = stream_run(recording, load_adapter(None), FilterConfig(), tmp_path / "out.h5", init_mode="gt", piece_s=5.0, on_piece=lambda done, total: calls.append((done, total)))
    done = [d for d, _ in calls]
    assert len(calls) >= 8 and done == sorted(done) and len({t for _, t in calls}) == 1
    assert calls[-1][0] == calls[-1][1] == res.extra["n_samples"]


def test_pdr_run_draws_a_long_recordings_progress_over_its_rows(recording, tmp_path, monkeypatch):
    """The command's progress factory reaches the streamed run in this process: one bar over the run's rows,
    filled piece by piece and closed."""
    from pdr_core.pipeline import stream as stream_mod
    from pdr_core.pipeline.cluster import InProcess
    from pdr_core.pipeline.inputs import Inputs
    from pdr_core.pipeline.tasks import run_files

    monkeypatch.setattr(stream_mod, "STREAM_MIN_S", 10.0)
    bars = []

    class Bar:
        def __init__(self, total, desc):
            self.total, self.desc, self.n, self.steps, self.closed = total, desc, 0, 0, False
            bars.append(self)

        def update(self, k):
            self.n += k
            self.steps += 1

        def close(self):
            self.closed = True

    rows, failures = run_files(Inputs([Path(recording)]), load_adapter(None), FilterConfig(), InProcess(), out_dir=tmp_path / "out", progress=Bar, echo=lambda line: None)
    assert failures == 0 and len(rows) == 1
    (bar,) = [b for b in bars if b.desc.startswith("streaming")]
    assert bar.closed and bar.steps >= 1 and bar.n == bar.total == rows[0].extra["n_samples"]


def watch_look_ahead(monkeypatch) -> list:
    """Every :class:`pdr_core.model.modes.NetworkAhead` made from now on, in a list, each keeping its pieces'
    measurements as measured (``measured``), the pieces it held (``held``), and per piece handed on its first
    recording's directions (``handed``), update samples (``handed_ends``) and steady-heading turns (``handed_turns``,
    where set), and the longest its compass sums grew (``compass_longest``)."""
    from pdr_core.model import modes

    made = []

    class Watched(modes.NetworkAhead):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            self.measured, self.handed, self.held, self.handed_ends, self.handed_turns, self.compass_longest = [], [], [], [], [], 0
            made.append(self)

        def feed(self, piece, meas):
            super().feed(piece, meas)
            self.measured.append([tuple(np.array(x) for x in m) for m in self.pending[-1][1]])
            self.held.append(len(self.pending))
            self.compass_longest = max(self.compass_longest, len(self.compass[0]) - 1)

        def ready(self, ended):
            for piece in super().ready(ended):
                run = self.runs[0]
                self.handed.append(np.array(run.network[1]))
                self.handed_ends.append(np.array(run.network[0]))
                if run.compass is not None:
                    self.handed_turns.append(np.array(run.compass[0]))
                yield piece

    monkeypatch.setattr(modes, "NetworkAhead", Watched)
    return made


@pytest.mark.parametrize("placement", ["pocket", "texting"])
def test_stream_looks_ahead_by_pieces_with_a_bounded_buffer(tmp_path, monkeypatch, placement):
    """A streamed velocity run measures the network only a window ahead of the filter (in 7 s pieces, a 30 s window
    on either side): its buffer of the network's sums never spans more than twice the window and two pieces of
    updates, far fewer than the run's; the directions it hands on are those held steady over the whole run's
    measurements, bit for bit (a phone held in front: with its top edge's prior), and the result is the whole run's;
    with the network in a background thread (cfg.network_thread "on") or not ("off"), bit for bit."""
    from pdr_core.model import fusion, modes

    from pdr_core.model import direction

    if placement == "texting":  # the network reads this simulated gait's direction 80-110 deg off the phone's top edge:
        monkeypatch.setattr(direction, "FLAT_GATE_DEG", 180.0)  # the gate opened, so that the top edge's prior acts
    seq, _ = simulate_walk(SimConfig(duration_s=150.0, n_turns=3, placement=placement, seed=5))
    path = tmp_path / "walk.h5"
    write_sequence(seq, path)
    adapter = load_adapter(Path(__file__).resolve().parents[1] / "models" / "velocity.onnx")
    cfg = mode_defaults("velocity")
    made = watch_look_ahead(monkeypatch)
    ref = run_sequences([read_sequence(path)], adapter, cfg, init_mode="gt")[0]
    res = stream_run(path, adapter, cfg.replace(network_thread="on"), tmp_path / "out.h5", init_mode="gt", piece_s=7.0)
    # the network's float32 windows computed in pieces differ from the whole recording's (~1e-8 m, its variances
    # ~1e-6 relative), as they did before the look-ahead
    assert_file_equals_run(tmp_path / "out.h5", ref, tol=1e-6)
    num = lambda d: {k: v for k, v in d.items() if isinstance(v, float)}  # noqa: E731
    assert num(res.fusion) == pytest.approx(num(ref.fusion), rel=1e-9, nan_ok=True) and {k: v for k, v in res.fusion.items() if k not in num(res.fusion)} == {k: v for k, v in ref.fusion.items() if k not in num(ref.fusion)}
    whole, streamed = made  # one look-ahead each: the whole run's over its one piece, the streamed run's
    e, y, _, R_il, inside = (np.concatenate([m[0][j] for m in streamed.measured]) for j in range(5))
    assert inside.all() and len(streamed.handed) == len(streamed.measured) > 20
    np.testing.assert_array_equal(np.concatenate(streamed.handed), fusion.steady_directions(adapter, e, y, R_il, cfg, 200.0))
    without = fusion.steady_directions(adapter, e, y, R_il, cfg.replace(flat_forward_weight=0.0), 200.0)
    moved = np.abs(np.concatenate(streamed.handed) - without).max()
    assert (moved > 1e-3) == (placement == "texting"), moved  # the top edge's prior acts on the phone held in front only
    half, ue = streamed.half, adapter.contract.update_every
    per_piece = int(np.ceil(7.0 * 200.0 / ue))
    n_updates = len(ref.t_s) // ue
    assert half == 300 and whole.peak >= n_updates - 1
    assert streamed.peak <= 2 * half + 2 * per_piece < 0.7 * n_updates
    assert 2 <= max(streamed.held) <= 2 + half // per_piece  # pieces held until the window after them is in
    assert not streamed.pending and streamed.sums[0].shape[0] - 1 <= half + per_piece  # all handed on, the rest dropped
    # the network measured in the calling thread instead of a background one: the same numbers, bit for bit
    assert cfg.network_thread == "auto" and modes.network_thread(cfg) == (importlib.util.find_spec("numba") is not None)
    assert not modes.network_thread(cfg.replace(backend="numpy")) and modes.network_thread(cfg.replace(backend="numpy", network_thread="on"))
    res_one = stream_run(path, adapter, cfg.replace(network_thread="off"), tmp_path / "one.h5", init_mode="gt", piece_s=7.0)
    with h5py.File(tmp_path / "out.h5") as f, h5py.File(tmp_path / "one.h5") as g:
        for k in EST_FIELDS:
            np.testing.assert_array_equal(g[f"est/{k}"][()], f[f"est/{k}"][()], err_msg=k)
    assert json.dumps(res_one.fusion, sort_keys=True) == json.dumps(res.fusion, sort_keys=True)
    np.testing.assert_array_equal(np.concatenate(made[2].handed), np.concatenate(streamed.handed))
