"""The gravity-free acceleration of motion-capture recordings against their reference: how far the phone's tilt and
the importer's own are from the reference's, and how much velocity each acc_lin misses over 5-s spans.

    python scripts/acc_lin_tilt.py SEQ.h5 ...

Per recording: the median angle (deg) between the reference's up direction in the phone frame and the phone's
(``/imu/q_device``), the importer's own (``pdr_core.io.attitude.own_up``) and the one the file's acc_lin
implies (``acc - acc_lin``); then, over 5-s spans where the reference is valid, the median horizontal length of
``sum(R_ref acc_lin) dt - (v_ref(end) - v_ref(start))`` (m/s) for the file's acc_lin, the phone's
``acc - g R_device^T e_z`` and the own ``acc - g up_own`` (``docs/results.md``, "The paper mode, held out, 2026-12-24").
"""

from __future__ import annotations

import sys

import numpy as np

from pdr_core.evaluation.reference import gt_on_clock, velocity_w
from pdr_core.filter.lie import quat_to_rot
from pdr_core.io.attitude import device_up, own_up
from pdr_core.io.sequence import read_sequence

G_M_S2 = 9.81
SPAN_S = 5.0


def missed_velocity_m_s(acc_lin_m_s2: np.ndarray, R_ref: np.ndarray, v_ref: np.ndarray, ok: np.ndarray, rate_hz: float) -> float:
    """Median over 5-s spans (half-overlapping, reference valid) of the horizontal velocity change that acc_lin misses."""
    a_w = np.einsum("nij,nj->ni", R_ref, acc_lin_m_s2)
    k = int(SPAN_S * rate_hz)
    out = []
    for i in range(0, len(a_w) - k, k // 2):
        j = i + k
        if ok[i:j + 1].all():
            d = a_w[i:j].sum(axis=0) / rate_hz - (v_ref[j] - v_ref[i])
            out.append(np.hypot(d[0], d[1]))
    return float(np.median(out)) if out else float("nan")


def main() -> None:
    print("| recording | tilt off the reference (deg): phone / own / file's acc_lin | missed velocity over 5 s (m/s): file / phone / own |")
    print("|---|---|---|")
    for path in sys.argv[1:]:
        s = read_sequence(path)
        p, q, okp = gt_on_clock(s.gt, s.t_s)
        v, okv = velocity_w(s.gt, s.t_s)
        ok = okp & okv
        R_ref = quat_to_rot(np.where(okp[:, None], q, [1.0, 0.0, 0.0, 0.0]))
        up_ref = R_ref[:, 2, :]
        up_phone = device_up(s.q_device_wxyz)
        up_own = own_up(s.t_s, s.gyro_rad_s, s.acc_m_s2, s.q_device_wxyz)[0]
        g_file = s.acc_m_s2 - s.acc_lin_m_s2
        up_file = g_file / np.linalg.norm(g_file, axis=1, keepdims=True)

        def tilt(u: np.ndarray) -> float:
            return float(np.median(np.degrees(np.arccos(np.clip(np.sum(u * up_ref, axis=1), -1, 1)))[ok]))

        miss = [missed_velocity_m_s(a, R_ref, v, ok, s.rate_hz) for a in (s.acc_lin_m_s2, s.acc_m_s2 - G_M_S2 * up_phone, s.acc_m_s2 - G_M_S2 * up_own)]
        print(f"| {s.name} | {tilt(up_phone):.1f} / {tilt(up_own):.1f} / {tilt(up_file):.1f} | {miss[0]:.2f} / {miss[1]:.2f} / {miss[2]:.2f} |")


if __name__ == "__main__":
    main()
