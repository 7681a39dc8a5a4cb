"""``python -m pdr_core.demo``: track the bundled demo recording and show where the results are.

Runs ``pdr-run examples/demo_walk.h5 --tum --plot --out-dir out/demo --force`` with the default model.
"""

from __future__ import annotations

import sys
from pathlib import Path

DEMO = Path(__file__).resolve().parents[1] / "examples" / "demo_walk.h5"


def main() -> None:
    from pdr_core.cli import run_cmd

    if not DEMO.exists():
        print(f"pdr demo: error: {DEMO}: the bundled demo recording is missing (run from a source checkout)", file=sys.stderr)
        sys.exit(2)
    out = Path("out") / "demo"
    print(f"Tracking {DEMO.name} (a simulated 2-minute walk, phone in the hand) ...", file=sys.stderr)
    try:
        run_cmd.main([str(DEMO), "--tum", "--plot", "--out-dir", str(out), "--force"], standalone_mode=False)
    except SystemExit as e:
        if e.code:
            raise
    print(f"\nResults in {out}/: demo_walk.h5 (all estimates), demo_walk.tum and demo_walk.inter.tum (TUM trajectories), demo_walk.png (plot)", file=sys.stderr)


if __name__ == "__main__":
    main()
