"""The result HDF5 file and TUM trajectories of a run (``docs/outputs.md``); :mod:`pdr_core.io.sinks` feeds them
from the estimate stream, :mod:`pdr_core.io.plot` draws the PNG."""

from __future__ import annotations

import numpy as np

import pdr_core.strict_json as strict_json
from pdr_core.filter.inputs import ESTIMATES


RESULT_FORMAT = "pdr-result"
RESULT_VERSION = 1
# datasets of /est, in the order written: name -> (attribute of RunResult.est, description)
# the estimate datasets with ``compress``: HDF5's own shuffle and gzip filters (readable by any HDF5 reader); level 1
# writes an hour at 200 Hz in 3.8 s against 6.0 s for gzip 4 without shuffle, and 12% smaller (146 against 166 MB).
# Without (the default) the same hour is written in 0.7 s and takes 277 MB (benchmarks/README.md).
COMPRESSION = {"compression": "gzip", "compression_opts": 1, "shuffle": True}


def _filters(compress: bool) -> dict:
    return COMPRESSION if compress else {}
# the result file's estimate fields and what they are (the schema: pdr_core.filter.inputs.ESTIMATES)
EST_FIELDS = {f.name: f.description for f in ESTIMATES}


def _write_header(fh, res) -> None:
    """The root attributes of a result file that are known before the run (all but metrics and health)."""
    fh.attrs["format"] = RESULT_FORMAT
    fh.attrs["format_version"] = RESULT_VERSION
    fh.attrs["name"] = res.name
    fh.attrs["input"] = str(res.input_path or "")
    # strict JSON (pdr_core.strict_json): a missing figure is null; in config, null is an infinite setting ("off")
    fh.attrs["config"] = strict_json.dumps(res.config.to_dict())
    fh.attrs["adapter"] = strict_json.dumps(res.adapter)
    fh.attrs["init"] = strict_json.dumps({"method": res.init.method, "index": res.init.index, "note": res.init.note, "bg_rad_s": [float(x) for x in res.init.bg_rad_s], "heading_turn_rad": float(res.init.heading_turn_rad)})


class ResultAppender:
    """A result file written piece by piece into an open ``h5py.File`` (resizable datasets, the layout of
    :func:`pdr_core.io.sinks.write_result`); the caller owns the file and its atomic rename.

    Parameters
    ----------
    fh : h5py.File open for writing.  res : the run's RunResult (name, input, config, adapter, init).
    widths : per field of :data:`EST_FIELDS`, the number of columns.  compress : as :func:`pdr_core.io.sinks.write_result`.
    """

    # HDF5 chunk length (rows): the widest field's chunk (P_diag, 18 columns: 576 kB) fits the chunk cache of
    # CHUNK_CACHE_BYTES that each dataset has, so appends that cut chunks are not read back and rewritten
    ROWS_PER_CHUNK = 4096
    # the chunk cache of each dataset (h5py's default, 8 MiB per dataset, held ~80 MB for the ten fields of an
    # hour-long stream)
    CHUNK_CACHE_BYTES = 1 << 20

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
        self.fh.attrs["metrics"] = strict_json.dumps(res.metrics or {})
        write_health_attrs(self.fh, res)


def write_health_attrs(fh, res) -> None:
    """Root attributes ``status``, ``stop_sample``, ``gated_updates`` and ``floor_events`` of a result file."""
    fh.attrs["status"] = res.status
    fh.attrs["stop_sample"] = int(getattr(res, "stop_sample", -1))
    fh.attrs["gated_updates"] = int(getattr(res, "n_gated", 0))
    fh.attrs["floor_events"] = int(getattr(res, "n_floored", 0))
    # the verdict and what the measurements did (velocity mode; strict JSON: NaN written as null)
    fh.attrs["quality"] = str(getattr(res, "quality", "ok"))
    fh.attrs["quality_reasons"] = strict_json.dumps(list(getattr(res, "quality_reasons", [])))
    fh.attrs["fusion"] = strict_json.dumps(dict(getattr(res, "fusion", {}) or {}))
