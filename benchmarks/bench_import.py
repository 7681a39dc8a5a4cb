"""``pdr-import auto`` on the development set: wall time and peak memory.

Run from the repository root: ``.venv/bin/python -m benchmarks.bench_import [RAW]``. RAW is the folder of
unpacked recordings (default ``/tmp/raw`` when it exists); otherwise they are unpacked with
``../shared/data/unpack`` into a temporary folder first (not timed).
"""

from __future__ import annotations

import argparse
import subprocess
import tempfile
from pathlib import Path

from benchmarks._measure import REPO, console_script, run_measured

DEFAULT_RAW = Path("/tmp/raw")
UNPACK = REPO.parent / "shared" / "data" / "unpack"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("raw", nargs="?", type=Path, default=None)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        raw = args.raw
        if raw is None:
            if DEFAULT_RAW.is_dir():
                raw = DEFAULT_RAW
            elif UNPACK.exists():
                raw = tmp / "raw"
                raw.mkdir()
                subprocess.run(["bash", str(UNPACK), str(raw)], check=True, stdout=subprocess.DEVNULL)
            else:
                raise SystemExit(f"no raw recordings: give RAW, or unpack them to {DEFAULT_RAW} ({UNPACK} not found)")
        size = sum(f.stat().st_size for f in raw.rglob("*") if f.is_file())
        wall, peak, _ = run_measured(console_script("pdr-import") + ["auto", str(raw), str(tmp / "seqs"), "-q"])
        outs = sorted((tmp / "seqs").rglob("*.h5"))
        print(f"pdr-import auto {raw}: {size / 2**20:.0f} MB of raw files -> {len(outs)} sequences")
        print(f"  wall {wall:.1f} s   peak memory {peak:.0f} MB")


if __name__ == "__main__":
    main()
