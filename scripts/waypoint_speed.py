"""The velocity network alone on recordings with waypoints: how much of each interval's length its velocities cover.

For each recording the network's velocities (windows every `update_every` samples of the model's contract, the runtime's spacing: 20 for the shipped model; the phone's
orientation takes them to its world frame) are summed over each interval between two waypoints and compared in
length with the interval's displacement; dense recordings give the mean predicted and reference speed. No filter:
this separates the network's reading of the speed from the filter's.

    python scripts/waypoint_speed.py MODEL.onnx SEQ.h5...

Prints the mean over recordings of (sum of the intervals' predicted lengths / sum of their lengths - 1), and the
mean predicted speed against the mean target speed of the windows. With ``--filter`` also, like for like, the
runtime's measurements (every update, the run's first 2 s as the runtime fills them) integrated in time in the
phone's world frame and the filter's positions, each read at the waypoints inside the updates' span: their
distance error against the waypoints' (the mean of sum |e_k - e_{k-1}| / sum |w_k - w_{k-1}| - 1).

    python scripts/waypoint_speed.py MODEL.onnx SEQ.h5... [--filter]
"""

from __future__ import annotations

import dataclasses
import sys

import numpy as np

from pdr_core.config import mode_defaults
from pdr_core.io.sequence import REPAIR_MAX_S, read_sequence
from pdr_core.model.adapter import load_adapter
from pdr_learn.examples import gyro_bias_removed, interval_sums, recording_examples
from pdr_learn.velocity_train import VelocityTrainConfig


def main() -> None:
    if len(sys.argv) < 3:
        raise SystemExit(__doc__)
    args = [a for a in sys.argv[1:] if a != "--filter"]
    if "--filter" in sys.argv[1:]:
        _like_for_like(args[0], args[1:])
    ad = load_adapter(args[0])
    predict, c = ad.velocity_outputs, ad.contract  # windows as the model's contract says, every update
    vcfg = dataclasses.replace(VelocityTrainConfig(), window=c.window_samples, update_every=c.update_every, wp_train_every=c.update_every, train_every=c.update_every)
    cfg = mode_defaults("velocity")
    ratios, sp_pred, sp_tgt = [], [], []
    for f in args[1:]:
        s = gyro_bias_removed(read_sequence(f, repair_max_s=REPAIR_MAX_S), cfg, lambda m: None)
        if s.gt is None:
            continue
        if s.gt.is_dense:
            x, y = recording_examples(s, vcfg, 1.0)
            p = predict(x)
            sp_pred.append(np.linalg.norm(p[:, :2], axis=1).mean())
            sp_tgt.append(np.linalg.norm(y, axis=1).mean())
            continue
        sums = interval_sums(predict, s, vcfg)  # lengths: the map's yaw does not matter
        if sums is None:
            continue
        est, ref, p, u_map = sums
        ratios.append(np.linalg.norm(est, axis=1).sum() / np.linalg.norm(ref, axis=1).sum() - 1)
        sp_pred.append(np.linalg.norm(p[:, :2], axis=1).mean())
        sp_tgt.append(np.linalg.norm(u_map, axis=1).mean())
    if ratios:
        print(f"{len(ratios)} recordings with waypoints: the network's length of the intervals {np.mean(ratios):+.3f} (mean of sum predicted / sum reference - 1)")
    if sp_pred:
        print(f"mean predicted speed {np.mean(sp_pred):.3f} m/s, mean target speed {np.mean(sp_tgt):.3f} m/s ({len(sp_pred)} recordings)")


def _like_for_like(model: str, files: list[str]) -> None:
    """The runtime's velocity measurements integrated in time and the filter's positions over the same span, each
    scored at the waypoints by :func:`pdr_core.evaluation.metrics.waypoint_metrics` (its ``dist_err``)."""
    from pdr_core.evaluation.metrics import waypoint_metrics
    from pdr_core.filter.lie import quat_to_rot
    from pdr_core.pipeline.run import run_sequences

    ad, cfg = load_adapter(model), mode_defaults("velocity")
    net, filt = [], []
    for f in files:
        s = read_sequence(f)
        if s.gt is None or s.gt.is_dense or s.q_device_wxyz is None:
            continue
        [res] = run_sequences([s], ad, cfg)
        i0 = res.init.index
        acc = s.acc_m_s2[i0:]
        ends, y, _, R_il = ad.velocity_measurements(s.gyro_rad_s[i0:] - res.init.bg_rad_s, acc, acc - s.acc_lin_m_s2[i0:], cfg, rate_hz=s.rate_hz)
        if len(ends) < 2:
            continue
        v_w = np.einsum("eij,ejk,ek->ei", quat_to_rot(s.q_device_wxyz[i0:][ends]), R_il, y)[:, :2]
        t_e = s.t_s[i0:][ends]
        p_net = np.concatenate([np.zeros((1, 2)), np.cumsum(v_w[:-1] * np.diff(t_e)[:, None], axis=0)])
        span = (res.t_s >= t_e[0]) & (res.t_s <= t_e[-1])
        wt, wp = s.gt.t_s[s.gt.valid], s.gt.p_m[s.gt.valid][:, :2]
        m_net = waypoint_metrics(t_e, p_net, wt, wp)
        m_filt = waypoint_metrics(res.t_s[span], res.est["p_w"][span, :2], wt, wp)
        if np.isfinite(m_net["dist_err"]) and np.isfinite(m_filt["dist_err"]):
            net.append(m_net["dist_err"])
            filt.append(m_filt["dist_err"])
    if net:
        print(f"{len(net)} recordings, at the waypoints inside the updates' span: distance error of the runtime's measurements integrated {np.mean(net):+.3f}, of the filter {np.mean(filt):+.3f}")


if __name__ == "__main__":
    main()
