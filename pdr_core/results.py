"""Writing a run's outputs: the result HDF5 file, TUM trajectories and a PNG plot. See ``docs/outputs.md``."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from pdr_core.errors import InputError
from pdr_core.sequence import atomic_output

RESULT_FORMAT = "pdr-result"
RESULT_VERSION = 1
# datasets of /est, in the order written: name -> (attribute of RunResult.est, description)
# the estimate datasets with ``compress``: HDF5's own shuffle and gzip filters (readable by any HDF5 reader); level 1
# writes an hour at 200 Hz in 3.8 s against 6.0 s for gzip 4 without shuffle, and 12% smaller (146 against 166 MB).
# Without (the default) the same hour is written in 0.7 s and takes 277 MB (benchmarks/README.md).
COMPRESSION = {"compression": "gzip", "compression_opts": 1, "shuffle": True}


def _filters(compress: bool) -> dict:
    return COMPRESSION if compress else {}
EST_FIELDS = {
    "p_w": "IEKF position (the state p), m, world",
    "p_inter_w": "Inter position (integral of the state v), m, world",
    "v_w": "velocity, m/s, world",
    "q_wi": "orientation world-from-phone, w x y z",
    "bg": "gyro bias, rad/s, phone frame",
    "ba": "accelerometer bias, m/s^2, phone frame",
    "q_bi": "misalignment R_bi (body-to-IMU; world-from-body = R_wi R_bi), w x y z",
    "v_body": "body-frame velocity (R_wi R_bi)^T v, m/s",
    "noise_diag": "measurement noise variances used (forward, lateral, up), (m/s)^2",
    "P_diag": "diagonal of the error covariance P (18, layout of docs/method.md)",
}


def _write_header(fh, res) -> None:
    """The root attributes of a result file that are known before the run (all but metrics and health)."""
    fh.attrs["format"] = RESULT_FORMAT
    fh.attrs["format_version"] = RESULT_VERSION
    fh.attrs["name"] = res.name
    fh.attrs["input"] = str(res.input_path or "")
    fh.attrs["config"] = json.dumps(res.config.to_dict())
    fh.attrs["adapter"] = json.dumps(res.adapter)
    fh.attrs["init"] = json.dumps({"method": res.init.method, "index": res.init.index, "note": res.init.note, "bg_rad_s": [float(x) for x in res.init.bg_rad_s]})


def write_result(res, path: "str | os.PathLike[str]", compress: bool = False) -> Path:
    """Write a :class:`pdr_core.run.RunResult` to ``path`` atomically (``compress``: gzip the estimates)."""
    import h5py

    with atomic_output(path) as tmp:
        with h5py.File(tmp, "w") as fh:
            _write_header(fh, res)
            fh.attrs["metrics"] = json.dumps(res.metrics or {})
            write_health_attrs(fh, res)
            g = fh.create_group("est")
            g.create_dataset("t", data=res.t_s)
            for k, desc in EST_FIELDS.items():
                d = g.create_dataset(k, data=np.asarray(res.est[k]), **_filters(compress))
                d.attrs["description"] = desc
    return Path(path)


class ResultAppender:
    """A result file written piece by piece into an open ``h5py.File`` (resizable datasets, the layout of
    :func:`write_result`); the caller owns the file and its atomic rename.

    Parameters
    ----------
    fh : h5py.File open for writing.  res : the run's RunResult (name, input, config, adapter, init).
    widths : per field of :data:`EST_FIELDS`, the number of columns.  compress : as :func:`write_result`.
    """

    ROWS_PER_CHUNK = 16384  # HDF5 chunk length (rows)

    def __init__(self, fh, res, widths: dict[str, int], compress: bool = False) -> None:
        _write_header(fh, res)
        self.fh = fh
        self.n = 0
        g = fh.create_group("est")
        c = self.ROWS_PER_CHUNK
        self.t = g.create_dataset("t", shape=(0,), maxshape=(None,), dtype="f8", chunks=(c,))
        self.d = {}
        for k, desc in EST_FIELDS.items():
            w = widths[k]
            self.d[k] = g.create_dataset(k, shape=(0, w), maxshape=(None, w), dtype="f8", chunks=(c, w), **_filters(compress))
            self.d[k].attrs["description"] = desc

    def append(self, t_s: np.ndarray, est: dict[str, np.ndarray]) -> None:
        """Append L rows: times ``t_s`` (L,) and each field of ``est`` (L, width)."""
        L = len(t_s)
        a, b = self.n, self.n + L
        self.t.resize((b,))
        self.t[a:b] = t_s
        for k, d in self.d.items():
            d.resize((b, d.shape[1]))
            d[a:b] = est[k]
        self.n = b

    def finish(self, res) -> None:
        """The attributes known at the end: metrics and health."""
        self.fh.attrs["metrics"] = json.dumps(res.metrics or {})
        write_health_attrs(self.fh, res)


def write_health_attrs(fh, res) -> None:
    """Root attributes ``status``, ``stop_sample``, ``gated_updates`` and ``floor_events`` of a result file."""
    fh.attrs["status"] = res.status
    fh.attrs["stop_sample"] = int(getattr(res, "stop_sample", -1))
    fh.attrs["gated_updates"] = int(getattr(res, "n_gated", 0))
    fh.attrs["floor_events"] = int(getattr(res, "n_floored", 0))


def write_tum(path: "str | os.PathLike[str]", t_s: np.ndarray, p_w: np.ndarray, q_wxyz: np.ndarray) -> Path:
    """TUM trajectory file: ``t x y z qx qy qz qw`` per line (evo reads it)."""
    q = np.asarray(q_wxyz)
    rows = np.column_stack([t_s, p_w, q[:, 1], q[:, 2], q[:, 3], q[:, 0]])
    with atomic_output(path) as tmp:
        np.savetxt(tmp, rows, fmt="%.9f")
    return Path(path)


def write_plot(path: "str | os.PathLike[str]", res, seq, baselines: dict | None = None) -> Path:
    """PNG: horizontal trajectory (against the reference when present) and speed over time."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise InputError(None, "--plot needs matplotlib (pip install 'pdr[plot]')") from None
    from pdr_core.reference import gt_on_clock, velocity_w

    t = res.t_s
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(13, 5.5))
    if seq.gt is not None and not seq.gt.is_dense:  # the waypoints as they are (their frame may differ by a yaw)
        w = seq.gt.p_m[seq.gt.valid]
        ax1.plot(w[:, 0], w[:, 1], "ks--", lw=0.6, ms=4, label=f"{seq.gt.kind} (reference frame)")
    elif seq.gt is not None:
        p_ref, _, ok = gt_on_clock(seq.gt, t, orientations=False)
        ax1.plot(p_ref[:, 0], p_ref[:, 1], "k-", lw=1.5, label="reference")
        v_ref, okv = velocity_w(seq.gt, t)
        ax2.plot(t - t[0], np.where(okv, np.hypot(v_ref[:, 0], v_ref[:, 1]), np.nan), "k-", lw=1, label="reference")
    ax1.plot(res.est["p_w"][:, 0], res.est["p_w"][:, 1], "C0-", lw=1.2, label="IEKF")
    ax1.plot(res.est["p_inter_w"][:, 0], res.est["p_inter_w"][:, 1], "C1--", lw=0.8, label="Inter")
    for i, (name, p) in enumerate((baselines or {}).items()):
        ax1.plot(p[:, 0], p[:, 1], f"C{i + 2}:", lw=0.8, label=name)
    ax1.plot(res.est["p_w"][0, 0], res.est["p_w"][0, 1], "ko", ms=5)
    ax1.set_aspect("equal", adjustable="datalim")
    ax1.set_xlabel("x (m)")
    ax1.set_ylabel("y (m)")
    ax1.legend(loc="best", fontsize=8)
    title = res.name
    if res.metrics and np.isfinite(res.metrics.get("ate", np.nan)):
        title += f"   ATE {res.metrics['ate']:.2f} m, RTE {res.metrics['rte']:.2f} m"
    ax1.set_title(title, fontsize=10)
    v = res.est["v_w"]
    ax2.plot(t - t[0], np.hypot(v[:, 0], v[:, 1]), "C0-", lw=1, label="IEKF horizontal speed")
    if res.adapter.get("model_mode", "paper") == "paper":  # the body frame is the paper mode's (unused in velocity mode)
        ax2.plot(t - t[0], res.est["v_body"][:, 0], "C0:", lw=0.8, label="body forward velocity")
    ax2.set_xlabel("time since start (s)")
    ax2.set_ylabel("speed (m/s)")
    ax2.legend(loc="best", fontsize=8)
    fig.tight_layout()
    with atomic_output(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return Path(path)
