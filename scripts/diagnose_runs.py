"""Why a run loses: heading of motion, forward speed and misalignment, per recording.

    python scripts/diagnose_runs.py SEQ_DIR RUN_DIR

For each ``RUN_DIR/NAME.h5`` written by ``pdr-run`` (and its input ``SEQ_DIR/NAME.h5``), while the walker moves
(reference horizontal speed above 0.3 m/s): the RMS angle between the estimated and the reference direction of
horizontal motion, the ratio of estimated to reference mean speed, and the RMS angle between the filter's body x
axis (R_wi R_bi) and the reference direction of motion. Also the reference speed at the start of the run.
"""

from __future__ import annotations

import sys
from pathlib import Path

import h5py
import numpy as np

from pdr_core.filter.lie import quat_to_rot
from pdr_core.evaluation.metrics import velocity_h
from pdr_core.evaluation.reference import gt_on_clock
from pdr_core.io.sequence import read_sequence
from pdr_core.model.velocity import wrap_angle


def diagnose(seq, run_file):
    with h5py.File(run_file) as fh:
        t = fh["est/t"][()]
        p = fh["est/p_w"][()]
        q_wi = fh["est/q_wi"][()]
        q_bi = fh["est/q_bi"][()]
    p_ref, _, ok = gt_on_clock(seq.gt, t)
    v_ref, okr = velocity_h(t, np.where(ok[:, None], p_ref, 0.0))
    v_est, oke = velocity_h(t, p)
    m = ok & okr & oke & (np.linalg.norm(v_ref, axis=1) > 0.3)
    hd = wrap_angle(np.arctan2(v_est[:, 1], v_est[:, 0]) - np.arctan2(v_ref[:, 1], v_ref[:, 0]))
    x_b = (quat_to_rot(q_wi) @ quat_to_rot(q_bi))[:, :, 0]
    bd = wrap_angle(np.arctan2(x_b[:, 1], x_b[:, 0]) - np.arctan2(v_ref[:, 1], v_ref[:, 0]))
    speed_ratio = np.linalg.norm(v_est[m], axis=1).mean() / np.linalg.norm(v_ref[m], axis=1).mean()
    v0 = np.linalg.norm(v_ref[np.argmax(okr & ok)])
    return np.degrees(np.sqrt(np.mean(hd[m] ** 2))), speed_ratio, np.degrees(np.sqrt(np.mean(bd[m] ** 2))), v0


def main(seq_dir, run_dir):
    rows = []
    print("| recording | motion heading error (deg RMS) | speed ratio | body-axis error (deg RMS) | start speed (m/s) |")
    print("|---|---:|---:|---:|---:|")
    for f in sorted(Path(run_dir).glob("*.h5")):
        seq = read_sequence(Path(seq_dir) / f.name)
        r = diagnose(seq, f)
        rows.append((seq.attrs["source_format"], *r))
        print(f"| {f.stem} | {r[0]:.0f} | {r[1]:.2f} | {r[2]:.0f} | {r[3]:.2f} |")
    for ds in sorted({r[0] for r in rows}):
        a = np.array([r[1:] for r in rows if r[0] == ds])
        print(f"| mean {ds} ({len(a)}) | {a[:, 0].mean():.0f} | {a[:, 1].mean():.2f} | {a[:, 2].mean():.0f} | {a[:, 3].mean():.2f} |")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2])
