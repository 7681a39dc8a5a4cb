"""Filter cost per step: the dense yardstick, the per-step reference ``run_filter(fast=False)``, the fast path and
the compiled loop (``FilterConfig.backend = "numba"``, where numba is installed) side by side.

Run from the repository root: ``.venv/bin/python -m benchmarks.bench_filter [--quick] [--velocity-only] [--backend both|numpy]``. Prints medians of
several repeats and the ratios to the yardstick measured in the same run (absolute speeds drift with the load
of the machine). Inputs are simulated walks (``pdr_core.sim``) started from their reference state.
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import time

import numpy as np

from benchmarks.yardstick import check_parity, check_parity_velocity, yardstick_filter
from pdr_core.config import FilterConfig
from pdr_core.filter.fast import run_filter_fast
from pdr_core.filter.loop import run_filter
from pdr_core.filter.iekf import make_state
from pdr_core.pipeline.init import initial_state
from pdr_core.sim import PLACEMENTS, SimConfig, simulate_walk

COMPILED = False  # the tables' compiled column (set by --backend)


def make_batch(B: int, n: int, cfg: FilterConfig, seed0: int = 0, raw: bool = False):
    """B simulated walks of n samples (placements in turn, different seeds), their initial states and noise
    (``raw``: the accelerometer with gravity instead of the gravity-free acceleration)."""
    duration = max(n / 200.0 + 0.5, 8.0)
    gyro, acc, inits = [], [], []
    for b in range(B):
        seq, _ = simulate_walk(SimConfig(duration_s=duration, n_turns=0, n_stops=0, placement=PLACEMENTS[b % 5], seed=seed0 + b))
        ini = initial_state(seq, "gt")
        gyro.append(seq.gyro_rad_s[ini.index : ini.index + n])
        acc.append((seq.acc_m_s2 if raw else seq.acc_lin_m_s2)[ini.index : ini.index + n])
        inits.append(ini)
    t = np.arange(n) / cfg.rate_hz
    state0 = make_state(
        R_wi=np.stack([i.R_wi for i in inits]), v_w=np.stack([i.v_w for i in inits]),
        p_w=np.stack([i.p_w for i in inits]), R_bi=np.stack([i.R_bi for i in inits]),
    )
    noise = cfg.N0 * 10.0 ** np.random.default_rng(seed0).uniform(-1, 1, size=(B, n, 3))
    return np.stack(gyro), np.stack(acc), t, noise, state0


def timed(fn, repeats: int) -> float:
    """Median wall time of ``fn()`` over ``repeats`` runs, s."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer steps and repeats (a smoke run)")
    ap.add_argument("--velocity-only", action="store_true", help="only the velocity mode's table")
    ap.add_argument("--backend", choices=("both", "numpy"), default="both",
                    help="the NumPy paths and, with 'both' (where numba is installed), the compiled one (backend numba) beside them")
    args = ap.parse_args()
    global COMPILED
    COMPILED = args.backend == "both" and importlib.util.find_spec("numba") is not None
    cfg = FilterConfig(backend="numpy")
    cfg_c = cfg.replace(backend="numba") if COMPILED else None
    repeats = 3 if args.quick else 5
    n_single = 2000 if args.quick else 8000
    if args.velocity_only:
        velocity_mode(repeats, n_single, args.quick)
        return

    # one recording
    gyro, acc, t, noise, state0 = make_batch(1, n_single, cfg)
    worst = check_parity(gyro, acc, t, noise, state0, cfg)
    P0 = cfg.P0[None]
    s = [state0.R_wi[0], state0.v_w[0], state0.p_w[0], state0.R_bi[0]]
    t_y = timed(lambda: yardstick_filter(gyro[0], acc[0], t, noise[0], *s, cfg), repeats)
    t_r = timed(lambda: run_filter(gyro, acc, t, noise, state0, P0, cfg, fast=False), repeats)
    t_f = timed(lambda: run_filter_fast(gyro, acc, t, noise, state0, P0, cfg), repeats)
    rows = [("yardstick (dense)", t_y), ("reference (fast=False)", t_r), ("fast path", t_f)]
    if COMPILED:
        run_filter_fast(gyro[:, :50], acc[:, :50], t[:50], noise[:, :50], state0, P0, cfg_c)  # compiled or loaded first
        rows.append(("compiled", timed(lambda: run_filter_fast(gyro, acc, t, noise, state0, P0, cfg_c), repeats)))
    steps = n_single - 1
    print(f"one recording, {steps} steps, median of {repeats} (yardstick = run_filter to {worst:.1e})")
    print(f"  {'':22s} {'us/step':>9s} {'speed-up':>9s}")
    for name, dt in rows:
        print(f"  {name:22s} {dt / steps * 1e6:9.1f} {t_y / dt:8.1f}x")

    # batches: cost per recording-step; the yardstick runs the recordings one after the other
    print("batches, cost per recording-step (us), speed-up over the yardstick in brackets")
    print(f"  {'B':>4s} {'steps':>6s} {'yardstick':>10s} {'reference':>16s} {'fast path':>16s}" + (f" {'compiled':>16s}" if COMPILED else ""))
    for B, n in ((16, 1500), (64, 1200), (256, 1100)) if not args.quick else ((16, 300), (64, 300), (256, 300)):
        gyro, acc, t, noise, state0 = make_batch(B, n, cfg, seed0=100)
        P0 = np.tile(cfg.P0, (B, 1, 1))
        k = 2  # yardstick on two recordings of the batch, per recording-step
        s = lambda b: [state0.R_wi[b], state0.v_w[b], state0.p_w[b], state0.R_bi[b]]
        t_y = timed(lambda: [yardstick_filter(gyro[b], acc[b], t, noise[b], *s(b), cfg) for b in range(k)], repeats) / k
        t_r = timed(lambda: run_filter(gyro, acc, t, noise, state0, P0, cfg, fast=False), max(1, repeats - 2)) / B
        t_f = timed(lambda: run_filter_fast(gyro, acc, t, noise, state0, P0, cfg), repeats) / B
        per = 1e6 / (n - 1)
        line = f"  {B:4d} {n:6d} {t_y * per:10.2f} {t_r * per:9.2f} ({t_y / t_r:4.1f}x) {t_f * per:9.2f} ({t_y / t_f:4.1f}x)"
        if COMPILED:
            t_c = timed(lambda: run_filter_fast(gyro, acc, t, noise, state0, P0, cfg_c), repeats) / B
            line += f" {t_c * per:9.2f} ({t_y / t_c:4.1f}x)"
        print(line)

    velocity_mode(repeats, n_single, args.quick)


def velocity_mode(repeats: int, n_single: int, quick: bool) -> None:
    """The velocity mode (an update every 20 samples): the fast path with its preintegrated blocks, the previous block
    path (inner steps checked as computed), the same path step by step (as before the blocks), the reference loop, and
    (``COMPILED``) the compiled loop (``backend = "numba"``); the unit is the velocity mode's own dense yardstick (the
    same updates, checked against the reference loop first), the paper-mode yardstick is printed beside it."""
    from pdr_core.config import mode_defaults
    from pdr_core.model.velocity import LearnedVelocity, dense_noise, window_ends

    cfg = mode_defaults("velocity").replace(backend="numpy")
    print("velocity mode (update every 20 samples), cost per recording-step (us), speed-up over its yardstick")
    print(f"  {'B':>4s} {'steps':>6s} {'paper yardstick':>16s} {'yardstick':>10s} {'reference':>16s} {'fast, per step':>16s} {'checked blocks':>16s} {'preintegrated':>16s}"
          + (f" {'compiled':>16s}" if COMPILED else ""))
    if COMPILED:  # compiled (or loaded from numba's cache) before the timings
        from pdr_core.filter import compiled  # noqa: F401
    for B, n in ((1, n_single), (4, 2000), (64, 1200), (256, 600)) if not quick else ((1, 2000), (64, 300)):
        gyro, acc, t, _, state0 = make_batch(B, n, cfg, seed0=200, raw=True)
        rng = np.random.default_rng(0)
        ends = window_ends(n, 20)
        y = np.concatenate([rng.normal(0, 1, (B, len(ends), 2)), np.zeros((B, len(ends), 1))], axis=-1)
        R_il = np.broadcast_to(np.eye(3), (B, len(ends), 3, 3)).copy()
        model = LearnedVelocity(ends, y, R_il)
        noise = dense_noise(n, ends, 10 ** rng.uniform(-2, 0, (B, len(ends), 3)), cfg.N0)
        P0 = np.tile(cfg.P0, (B, 1, 1))
        k = min(B, 2)
        s = lambda b: [state0.R_wi[b], state0.v_w[b], state0.p_w[b], state0.R_bi[b]]  # noqa: E731
        if B == 1:
            worst = check_parity_velocity(gyro, acc, t, noise, state0, cfg, (ends, y, R_il))
            print(f"  (velocity yardstick against run_filter(fast=False): largest relative difference {worst:.1e})")
        t_p = timed(lambda: [yardstick_filter(gyro[b], acc[b], t, noise[b], *s(b), cfg) for b in range(k)], repeats) / k
        vel = lambda b: (ends, y[b], R_il[b])  # noqa: E731
        t_y = timed(lambda: [yardstick_filter(gyro[b], acc[b], t, noise[b], *s(b), cfg, velocity=vel(b)) for b in range(k)], repeats) / k
        t_r = timed(lambda: run_filter(gyro, acc, t, noise, state0, P0, cfg, model=model, fast=False), max(1, repeats - 2)) / B
        t_b = timed(lambda: run_filter_fast(gyro, acc, t, noise, state0, P0, cfg, velocity=model), repeats) / B
        cfg_s = cfg.replace(numpy_block_max_b=0)  # every step on its own
        t_s = timed(lambda: run_filter_fast(gyro, acc, t, noise, state0, P0, cfg_s, velocity=model), repeats) / B
        cfg_k = cfg.replace(numpy_preintegrate=False)  # the previous block path (each inner step checked as it is computed)
        t_c = timed(lambda: run_filter_fast(gyro, acc, t, noise, state0, P0, cfg_k, velocity=model), repeats) / B
        paths = [t_r, t_s, t_c, t_b]
        if COMPILED:
            cfg_c = cfg.replace(backend="numba")
            run_filter_fast(gyro[:, :50], acc[:, :50], t[:50], noise[:, :50], state0, P0, cfg_c, velocity=LearnedVelocity(ends[:0], y[:, :0], R_il[:, :0]))
            paths.append(timed(lambda: run_filter_fast(gyro, acc, t, noise, state0, P0, cfg_c, velocity=model), repeats) / B)
        per = 1e6 / (n - 1)
        cols = " ".join(f"{x * per:9.2f} ({t_y / x:4.1f}x)" for x in paths)
        print(f"  {B:4d} {n:6d} {t_p * per:16.2f} {t_y * per:10.2f} {cols}")


if __name__ == "__main__":
    main()
