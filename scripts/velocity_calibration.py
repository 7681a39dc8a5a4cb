"""The velocity network's uncertainty by group: are its normalised errors near 1 on each phone, place and walker?

For each recording the network runs on its windows at the runtime's spacing (the model's ``update_every``), the
gyro bias taken out as the runtime does (no filter):
- motion capture (dense reference): each window's error against the reference velocity in its L frame, divided
  by the network's predicted standard deviations; the group's mean squared normalised error ``z2_window`` (1 for
  calibrated variances; the filter then widens them by the model's ``noise_scale`` for the correlation of
  successive windows);
- waypoints (sparse reference): each interval's mean predicted speed against its own (displacement over time),
  divided by the standard deviation of a mean of ``n`` windows whose errors are ``noise_scale`` times correlated
  (``sqrt(mean var * noise_scale / n)``, the runtime's widening); the group's mean squared normalised error
  ``z2_interval``, and the network's reading of the intervals' length (``len_err``: sum predicted / sum reference - 1).

A group whose ``z2`` is well above 1 is one where the network is more wrong than it says: there the run's
consistency test with the steps must catch it.

    python scripts/velocity_calibration.py MODEL.onnx SEQ_DIR... --group NAME=GLOB [--group NAME=GLOB ...]

``GLOB`` matches recording names (``Guillaume_*``) or, with ``device:`` in front, the ``device`` attribute
(``device:vivo vivo X21A``; ``*`` allowed); the first matching group wins. Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import dataclasses
import fnmatch
from pathlib import Path

import numpy as np

from pdr_core.config import mode_defaults
from pdr_core.io.sequence import REPAIR_MAX_S, read_sequence
from pdr_core.model.adapter import load_adapter
from pdr_core.model.velocity import VAR_MAX_M2_S2, VAR_MIN_M2_S2
from pdr_learn.examples import gyro_bias_removed, is_sparse, recording_examples, waypoint_windows
from pdr_learn.velocity_train import VelocityTrainConfig


def _group(seq, groups: list[tuple[str, str]]) -> str | None:
    for name, pat in groups:
        if pat.startswith("device:"):
            if fnmatch.fnmatch(str(seq.attrs.get("device", "")), pat[len("device:") :]):
                return name
        elif fnmatch.fnmatch(seq.name, pat):
            return name
    return None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("model")
    ap.add_argument("inputs", nargs="+")
    ap.add_argument("--group", action="append", required=True, help="NAME=GLOB (repeatable)")
    a = ap.parse_args()
    groups = [tuple(g.split("=", 1)) for g in a.group]
    ad = load_adapter(a.model)
    c = ad.contract
    vcfg = dataclasses.replace(VelocityTrainConfig(), window=c.window_samples, update_every=c.update_every, wp_train_every=c.update_every, train_every=c.update_every)
    cfg = mode_defaults("velocity")
    files = sorted(p for i in a.inputs for p in ([Path(i)] if Path(i).is_file() else Path(i).glob("*.h5")))
    acc: dict[str, dict[str, list]] = {}
    for f in files:
        seq = read_sequence(f, repair_max_s=REPAIR_MAX_S)
        g = _group(seq, groups)
        if g is None or seq.gt is None or seq.acc_m_s2 is None:
            continue
        seq = gyro_bias_removed(seq, cfg, lambda m: None)
        d = acc.setdefault(g, {"zw": [], "zi": [], "len": [], "n": []})
        if seq.gt.is_dense:
            x, y = recording_examples(seq, vcfg, 1.0)
            if len(y) == 0:
                continue
            p = ad.velocity_outputs(x)
            var = np.clip(p[:, 2:4], VAR_MIN_M2_S2, VAR_MAX_M2_S2) * c.speed_scale**2
            d["zw"].append(((p[:, :2] * c.speed_scale - y) ** 2 / var).ravel())
        elif is_sparse(seq) and seq.q_device_wxyz is not None:
            imu, R_wl, u_map, seg = waypoint_windows(seq, vcfg, 1.0)
            if len(seg) == 0:
                continue
            p = ad.velocity_outputs(imu)
            v_w = (R_wl[:, :2, :2] @ (p[:, :2] * c.speed_scale)[:, :, None])[:, :, 0]
            K = int(seg.max()) + 1
            n = np.bincount(seg, minlength=K).astype(float)
            est = np.stack([np.bincount(seg, weights=v_w[:, i], minlength=K) for i in range(2)], axis=1)
            ref = np.stack([np.bincount(seg, weights=u_map[:, i], minlength=K) for i in range(2)], axis=1)
            var = np.clip(p[:, 2:4], VAR_MIN_M2_S2, VAR_MAX_M2_S2).mean(axis=1) * c.speed_scale**2
            var_k = np.bincount(seg, weights=var, minlength=K)
            ok = n >= 2
            s_est = np.linalg.norm(est[ok], axis=1) / n[ok]
            s_ref = np.linalg.norm(ref[ok], axis=1) / n[ok]
            sd = np.sqrt(var_k[ok] / n[ok] * c.noise_scale / n[ok])
            d["zi"].append(((s_est - s_ref) / sd) ** 2)
            d["len"].append(np.linalg.norm(est, axis=1).sum() / np.linalg.norm(ref, axis=1).sum() - 1)
        d["n"].append(1)
    print(f"model {a.model} (noise_scale {c.noise_scale:.2f}, speed_scale {c.speed_scale:.3f})\n")
    print("| group | recordings | windows / intervals | z2_window (dense) | z2_interval (waypoints) | len_err |")
    print("|---|---:|---:|---:|---:|---:|")
    for name in dict.fromkeys(g for g, _ in groups):
        if name not in acc:
            continue
        d = acc[name]
        zw = np.concatenate(d["zw"]) if d["zw"] else np.zeros(0)
        zi = np.concatenate(d["zi"]) if d["zi"] else np.zeros(0)
        cnt = f"{zw.size // 2}" if zw.size else f"{zi.size}"
        fw = f"{zw.mean():.2f}" if zw.size else ""
        fi = f"{zi.mean():.2f} (median {np.median(zi):.2f})" if zi.size else ""
        fl = f"{np.mean(d['len']):+.3f}" if d["len"] else ""
        print(f"| {name} | {len(d['n'])} | {cnt} | {fw} | {fi} | {fl} |")


if __name__ == "__main__":
    main()
