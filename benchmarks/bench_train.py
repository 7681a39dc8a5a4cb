"""Training cost of the torch replica: forward and forward+backward per recording-step, and peak memory.

    .venv/bin/python -m benchmarks.bench_train [--steps 1000] [--batches 8 32]

One training step of ``pdr_learn.train.train_step`` (network, differentiable filter, the paper's loss, backward,
clipping, Adam) on windows cut from a simulated walk, float32, one torch thread; each configuration in a fresh
subprocess so that its peak resident memory is its own. Prints medians of 3 repeats.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

CHILD = r"""
import json, resource, sys, tempfile, time
import numpy as np, torch
from pdr_core.config import FilterConfig
from pdr_core.io.sequence import write_sequence
from pdr_core.sim import SimConfig, simulate_walk
from pdr_learn import data as D, train as T, filter as tf
from pdr_learn.net import NoiseAdapterNet
L, B = int(sys.argv[1]), int(sys.argv[2])
torch.set_num_threads(1)
cfg = FilterConfig()
d = tempfile.mkdtemp()
s, _ = simulate_walk(SimConfig(duration_s=max(60.0, L / 200 + 20), placement="pocket", seed=1))
write_sequence(s, d + "/w.h5")
rec = D.load_recordings([d], cfg, "linear")[0]
rng = np.random.default_rng(0)
b = D.batch_arrays([D.random_window(rec, L, 22, rng) for _ in range(B)], 1 / 200, "linear")
net = NoiseAdapterNet()
opt = torch.optim.Adam(net.parameters())
tc = T.TrainConfig(window=L, batch=B)
Tt = lambda a: torch.as_tensor(a, dtype=torch.float32)
def forward():
    with torch.no_grad():
        noise = T._net_noise(net, Tt(b["imu_net"]), cfg, 22)
        st = tf.make_state(Tt(b["R_wi"]), Tt(b["v_w"]), Tt(b["p_w"]), R_bi=Tt(b["R_bi"]))
        P0 = Tt(np.broadcast_to(cfg.P0, (B, 18, 18)).copy())
        tf.run_filter(Tt(b["gyro"]), Tt(b["acc"]), torch.as_tensor(b["t_s"]), noise, st, P0, cfg, model=tf.BodyVelocityPseudo(cfg, v_fw0_m_s=Tt(b["speed0"])), outputs="train")
fw, fb = [], []
for _ in range(3):
    t0 = time.perf_counter(); forward(); fw.append(time.perf_counter() - t0)
    t0 = time.perf_counter(); T.train_step(net, opt, b, cfg, tc, 22); fb.append(time.perf_counter() - t0)
print(json.dumps({"fw": float(np.median(fw)), "fb": float(np.median(fb)), "maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--batches", type=int, nargs="+", default=[8, 32])
    a = ap.parse_args()
    print("| batch | window | forward (us / recording-step) | forward+backward (us / recording-step) | peak RSS (MB) |")
    print("|---:|---:|---:|---:|---:|")
    for B in a.batches:
        out = subprocess.run([sys.executable, "-c", CHILD, str(a.steps), str(B)], capture_output=True, text=True, check=True)
        r = json.loads(out.stdout.strip().splitlines()[-1])
        n = a.steps * B
        print(f"| {B} | {a.steps} | {r['fw'] / n * 1e6:.0f} | {r['fb'] / n * 1e6:.0f} | {r['maxrss_mb']:.0f} |")


if __name__ == "__main__":
    main()
