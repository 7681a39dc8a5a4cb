"""``python -m pdr_core.demo``: track the bundled demo recording and show where the results are.

Runs ``pdr-run examples/inria_Thibaud_Nexus5_NoDist_FrontPocket.h5 --tum --plot --out-dir out/demo --force``
with the default model: a real 2-minute walk (Inria attitude benchmark, Nexus 5 in the front pocket, motion-capture
reference; CeCILL licence in ``examples/LICENCE-inria-attitude``).
"""

from __future__ import annotations

import sys
from pathlib import Path
from pdr_core.cli import run_cmd

DEMO = Path(__file__).resolve().parents[1] / "examples" / "inria_Thibaud_Nexus5_NoDist_FrontPocket.h5"


def main() -> None:

    if not DEMO.exists():
        print(f"pdr demo: error: {DEMO}: the bundled demo recording is missing (run from a source checkout)", file=sys.stderr)
        sys.exit(2)
    out = Path("out") / "demo"
    print(f"Tracking {DEMO.name} (a real 2-minute walk, Nexus 5 in the front pocket) ...", file=sys.stderr)
    try:
        run_cmd.main([str(DEMO), "--tum", "--plot", "--out-dir", str(out), "--force"], standalone_mode=False)
    except SystemExit as e:
        if e.code:
            raise
    n = DEMO.stem
    print(f"\nResults in {out}/: {n}.h5 (all estimates), {n}.tum and {n}.inter.tum (TUM trajectories), {n}.png (plot)", file=sys.stderr)


if __name__ == "__main__":
    main()
