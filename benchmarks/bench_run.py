"""``pdr-run`` end to end on a one-hour 200 Hz simulated recording: wall time and peak memory.

Run from the repository root: ``.venv/bin/python -m benchmarks.bench_run [--hours H] [--rate HZ] [--runs no-model,paper,velocity] [--backend numpy,numba] [--yardstick] [--stages] [--compare DIR]``.
Writes the recording with :func:`pdr_core.io.sequence.write_sequence` into a temporary folder, then runs the
``pdr-run`` console script in a subprocess with ``--no-model``, with an (untrained) paper-mode ONNX model and with
the shipped default ``models/velocity.onnx`` (velocity mode), under
``/usr/bin/time -v`` when present. ``--stages`` also runs the pipeline in this process (the calls of
``pdr-run``) and prints the peak memory after each stage. The velocity run is made once per ``--backend``
(``FilterConfig.backend`` through ``--config``: the NumPy loop and the compiled one, side by side); ``--yardstick``
times the velocity mode's dense yardstick on the recording's first steps and scales it to all of them (the unit
of the targets). ``--compare DIR``: the velocity runs also with the code of another checkout (``DIR`` on
``PYTHONPATH``, this checkout's on it for its own runs), alternated with this one's run by run, each code's
compiled backend run once untimed first (its numba cache filled): the figures before and after a change side by
side, on the same recording, in one run.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from benchmarks._measure import console_script, run_measured
from pdr_core.io.sequence import write_sequence
from pdr_core.sim import SimConfig, simulate_walk


def make_recording(folder: Path, hours: float, rate_hz: float = 200.0) -> Path:
    seq, _ = simulate_walk(SimConfig(duration_s=3600.0 * hours, n_turns=int(60 * hours), n_stops=int(10 * hours), seed=2, rate_hz=rate_hz))
    path = folder / "walk.h5"
    write_sequence(seq, path)
    return path


def velocity_model_at(folder: Path, rate_hz: float) -> tuple[Path, Path]:
    """An untrained velocity network for ``rate_hz`` (the shipped one is for 200 Hz): a 2-s window, an update every
    0.1 s, as the shipped model's contract; and the filter configuration for that rate (velocity mode)."""
    import torch

    from pdr_learn.export import export_velocity_onnx
    from pdr_learn.velocity_net import VelocityNet

    torch.manual_seed(0)
    net = VelocityNet(window=int(round(2.0 * rate_hz)), acc_channels="shape")
    model = export_velocity_onnx(net, folder / f"velocity_{rate_hz:g}hz.onnx", rate_hz=rate_hz, update_every=int(round(0.1 * rate_hz)))
    cfg = folder / f"rate_{rate_hz:g}.toml"
    cfg.write_text(f"rate_hz = {rate_hz!r}\n")
    return model, cfg


def yardstick_seconds(rec: Path, n_steps: int = 20000) -> tuple[float, int]:
    """The velocity mode's dense yardstick (:func:`benchmarks.yardstick.yardstick_filter`, an update every 20 samples)
    on the first ``n_steps`` steps of the recording, scaled to all its steps: (seconds, steps of the run)."""
    import time

    import numpy as np

    from benchmarks.yardstick import yardstick_filter
    from pdr_core.config import mode_defaults
    from pdr_core.io.sequence import read_sequence
    from pdr_core.model.velocity import window_ends
    from pdr_core.pipeline.init import initial_state

    cfg = mode_defaults("velocity")
    seq = read_sequence(rec)
    ini = initial_state(seq, "gt")
    n = min(n_steps + 1, len(seq) - ini.index)
    sl = slice(ini.index, ini.index + n)
    ends = window_ends(n, 20)
    rng = np.random.default_rng(0)
    y = np.concatenate([rng.normal(0, 1, (len(ends), 2)), np.zeros((len(ends), 1))], axis=-1)
    R_il = np.broadcast_to(np.eye(3), (len(ends), 3, 3)).copy()
    noise = np.broadcast_to(cfg.N0, (n, 3)).copy()
    t0 = time.perf_counter()
    yardstick_filter(seq.gyro_rad_s[sl], seq.acc_m_s2[sl], seq.t_s[sl], noise, ini.R_wi, ini.v_w, ini.p_w, ini.R_bi, cfg, velocity=(ends, y, R_il))
    per_step = (time.perf_counter() - t0) / (n - 1)
    steps = len(seq) - ini.index - 1
    return per_step * steps, steps


def stage_memory(rec: Path, out: Path) -> None:
    """The pipeline of ``pdr-run --no-model`` in this process, stage by stage: the peak resident memory after each.

    (tracemalloc would attribute allocations to lines, but it slows the filter loop, which allocates many
    small arrays, by two orders of magnitude.)
    """
    import resource

    from pdr_core.model.adapter import ConstantAdapter
    from pdr_core.config import FilterConfig
    from pdr_core.io.sinks import write_result
    from pdr_core.pipeline.run import run_sequences
    from pdr_core.io.sequence import read_sequence

    peak = lambda: resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # noqa: E731
    print(f"stages (peak resident memory so far): start {peak():.0f} MB")
    seq = read_sequence(rec)
    seq.attrs["_path"] = str(rec)
    print(f"  read_sequence       {peak():6.0f} MB")
    res = run_sequences([seq], ConstantAdapter(), FilterConfig())
    res[0].input_path = rec
    print(f"  run_sequences       {peak():6.0f} MB  (adapter, filter, metrics)")
    write_result(res[0], out / "staged.h5")
    print(f"  write_result        {peak():6.0f} MB")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=1.0)
    ap.add_argument("--rate", type=float, default=200.0, help="sample rate of the recording, Hz; at other rates than 200 the velocity mode runs an untrained network made for that rate")
    ap.add_argument("--runs", default="no-model,paper,velocity", help="which of no-model, paper, velocity to run (comma-separated)")
    ap.add_argument("--repeat", type=int, default=1, help="run each this many times")
    ap.add_argument("--backend", default=None, help="the velocity run's FilterConfig.backend values, comma-separated (default numpy,numba where numba is installed, else numpy)")
    ap.add_argument("--yardstick", action="store_true", help="also the velocity yardstick's time on the same steps (from its first 20 000)")
    ap.add_argument("--stages", action="store_true", help="also the peak memory after each stage, in a fresh process")
    ap.add_argument("--compare", type=Path, default=None, help="the velocity runs also with the code of this checkout (on PYTHONPATH), alternated with this one's")
    ap.add_argument("--stages-of", type=Path, default=None, help=argparse.SUPPRESS)  # the fresh process
    args = ap.parse_args()
    if args.stages_of is not None:
        stage_memory(args.stages_of, args.stages_of.parent)
        return
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        rec = make_recording(tmp, args.hours, args.rate)
        print(f"pdr-run on {rec.stat().st_size / 2**20:.0f} MB of sequence file ({args.hours:g} h at {args.rate:g} Hz)")
        from benchmarks.bench_adapter import build_model

        import importlib.util

        wanted = set(args.runs.split(","))
        backends = args.backend.split(",") if args.backend else (["numpy", "numba"] if importlib.util.find_spec("numba") else ["numpy"])
        rate_line = ""
        if args.rate != 200.0:
            vel_model, cfg_path = velocity_model_at(tmp, args.rate)
            rate_line = cfg_path.read_text()
            vel_label = f"velocity {args.rate:g} Hz"
        else:
            vel_model = Path(__file__).resolve().parents[1] / "models" / "velocity.onnx"
            vel_label = "velocity.onnx"

        def config(backend: str) -> list[str]:
            path = tmp / f"run_{backend}.toml"
            path.write_text(rate_line + f"backend = {backend!r}\n".replace("'", '"'))
            return ["--config", str(path)]

        import os

        def env_of(code: Path | None) -> dict | None:  # the environment of a run with the code of a checkout
            if code is None:
                return None
            env = dict(os.environ)
            env["PYTHONPATH"] = os.pathsep.join([str(code)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
            return env

        codes = [("", None)]
        if args.compare is not None:  # this checkout's code and the other's, explicitly on the path
            codes = [(" (this)", Path(__file__).resolve().parents[1]), (" (compared)", args.compare.resolve())]
        runs = []
        if "no-model" in wanted:
            runs.append([("--no-model", ["--no-model", *config("numpy")], None)])
        if "paper" in wanted:
            runs.append([("paper model", ["--model", str(build_model(tmp / "adapter.onnx", args.rate)), *config("numpy")], None)])
        if "velocity" in wanted and vel_model.exists():  # the shipped default (velocity mode), or its like at this rate
            for backend in backends:  # with several codes: alternated run by run
                runs.append([(f"{vel_label}, {backend}{name}", ["--model", str(vel_model), *config(backend)], code) for name, code in codes])
        out = ["--out-dir", str(tmp / "out"), "--force", "-q"]
        if args.compare is not None and "numba" in backends:  # each code's numba cache filled, untimed
            for name, code in codes:
                run_measured(console_script("pdr-run") + [str(rec), "--model", str(vel_model), *config("numba"), *out], env=env_of(code))
        if args.yardstick:
            secs, steps = yardstick_seconds(rec)
            print(f"  velocity yardstick on the same {steps} steps: {secs:6.1f} s (timed on the first 20 000)", flush=True)
        for alternated in runs:
            for _ in range(args.repeat):
                for label, opts, code in alternated:
                    cmd = console_script("pdr-run") + [str(rec), *opts, *out]
                    wall, peak, _ = run_measured(cmd, env=env_of(code))
                    print(f"  {label:34s} wall {wall:6.1f} s   peak memory {peak:6.0f} MB", flush=True)
        if args.stages:
            import subprocess
            import sys

            subprocess.run([sys.executable, "-m", "benchmarks.bench_run", "--stages-of", str(rec)], check=True)


if __name__ == "__main__":
    main()
