"""Small synthetic inputs written by the tests themselves (no real data needed)."""

from __future__ import annotations

import numpy as np
import scipy.io

from pdr_core.io.importers._sync import GRAVITY_M_S2 as GRAVITY


def write_rows(path, rows):
    path.write_text("".join(" ".join(f"{v:.9g}" for v in r) + "\n" for r in rows))


def synthetic_inria_recording(tmp_path, name="Tester_Nexus5_NoDist_AR", time_diff=0.5):
    """A 3 s Android recording at rest (phone flat) with its mocap file; returns the folder."""
    rec = tmp_path / "android" / name
    rec.mkdir(parents=True)
    t = 0.1 + np.arange(600) / 200.0
    z, o = np.zeros_like(t), np.ones_like(t)
    write_rows(rec / "gyroscope-calibrated.txt", np.c_[t, z, z, z])
    write_rows(rec / "accelerometer.txt", np.c_[t, z, z, GRAVITY * o])
    write_rows(rec / "rotation-vector.txt", np.c_[t, z, z, z, o, z])
    write_rows(rec / "linear-acceleration.txt", np.c_[t, z, z, z])
    (rec / "timeAlignment.txt").write_text(f"  {time_diff:.7e}\n")
    (rec / "record.properties").write_text("[Device]\nManufacturer = LGE\nModel = Nexus 5\n")
    (tmp_path / "qualisys").mkdir()
    n = 240
    pos = np.tile(np.array([100.0, 200.0, 1000.0])[None, :, None], (1, 1, n))
    rot = np.tile(np.eye(3).reshape(1, 9, 1, order="F"), (1, 1, n))
    body = {"Bodies": 1.0, "Name": "Phone", "Positions": pos, "Rotations": rot}
    scipy.io.savemat(tmp_path / "qualisys" / f"{name}.mat", {"another_name": {"FrameRate": 60.0, "Frames": float(n), "RigidBodies": body}})
    return rec
