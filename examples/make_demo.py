"""Write the bundled demo recording ``examples/demo_walk.h5``: a simulated 2-minute walk, phone in the hand.

Deterministic (fixed seed): ``python examples/make_demo.py`` rewrites the same file.
"""

from pathlib import Path

from pdr_core.io.sequence import write_sequence
from pdr_core.sim import SimConfig, simulate_walk

if __name__ == "__main__":
    seq, _ = simulate_walk(SimConfig(duration_s=120.0, placement="hand", n_turns=6, n_stops=1, seed=2026))
    seq.name = "demo_walk"
    out = write_sequence(seq, Path(__file__).resolve().parent / "demo_walk.h5")
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB)")
