"""One call that tracks one recording: :func:`track` (also ``pdr_core.track``), what ``pdr-run`` does to one input,
without writing a file.

The recording is a sequence file or any raw recording that an importer recognises (``pdr-import auto``: a Sensor
Logger export, an indoor-location path file, a GetSensorData log, an Inria folder, ...), imported in memory. The
whole recording is held in memory (``pdr-run`` streams those over :data:`pdr_core.pipeline.stream.STREAM_MIN_S`);
many recordings at once: :func:`pdr_core.pipeline.run.run_sequences`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pdr_core.config import FilterConfig, dataclass_from_dict, toml_section
from pdr_core.errors import InputError
from pdr_core.io.sequence import Sequence
from pdr_core.model import fusion
from pdr_core.model.modes import mode_class, mode_of
from pdr_core.pipeline.run import RunResult, run_sequences


@dataclass
class Track:
    """The result of :func:`track`.

    ``t_s`` (N,) s and ``p_w`` (N, 3) m: the walker's positions in the run's world frame (z up); ``est`` every
    estimate (``docs/outputs.md``: ``v_w``, ``q_wi``, ``P_diag``, ...); ``summary``: what a person asks first
    (``verdict``, ``walked``, ``steps``, ``heading``, ``speed``: :func:`pdr_core.model.fusion.describe`, as
    ``pdr-run`` prints it); ``metrics`` against the recording's reference (None without one;
    :func:`pdr_core.evaluation.metrics.evaluate`), ``metrics_inter`` those of the integral of the velocity;
    ``notices``: what the importer said (:func:`pdr_core.io.importing.recording_notices`) and the repairs made
    while reading; ``run``: the :class:`~pdr_core.pipeline.run.RunResult`; ``sequence``: the recording read."""

    name: str
    t_s: np.ndarray
    p_w: np.ndarray
    est: dict
    summary: dict[str, str]
    metrics: dict | None
    metrics_inter: dict | None
    status: str
    notices: list[str] = field(default_factory=list)
    run: RunResult | None = None
    sequence: Sequence | None = None


def filter_config(config: "FilterConfig | str | os.PathLike[str] | None", mode) -> FilterConfig:
    """The filter configuration of a run in ``mode`` (a name, or a mode of :mod:`pdr_core.model.modes`): ``config``
    itself when it is a FilterConfig, else the mode's defaults (its ``defaults()``) with the keys of the TOML file
    ``config`` (its ``[filter]`` table, ``pdr-run --config``) when given."""
    if isinstance(config, FilterConfig):
        return config
    base = mode_class(mode).defaults().to_dict()
    if config is None:
        return FilterConfig.from_dict(base)
    return dataclass_from_dict(FilterConfig, {**base, **toml_section(Path(config), "filter")}, Path(config))


def read_recording(path: "str | os.PathLike[str]") -> tuple[Sequence, list[str]]:
    """One recording, from a sequence file or a raw recording an importer recognises, and what its reading said
    (importer notices, repairs). An :class:`InputError` for a path that is neither, or that holds several."""
    from pdr_core.io.importing import find_recordings, load_recording, recording_notices, why_not_a_recording
    from pdr_core.io.sequence import REPAIR_MAX_S, read_sequence

    p = Path(path)
    if not p.exists():
        raise InputError(p, "no such file or folder")
    notices: list[str] = []
    if p.is_file() and p.suffix.lower() in (".h5", ".hdf5"):
        seq = read_sequence(p, repair_max_s=REPAIR_MAX_S)
    else:
        found, notes = find_recordings(p)
        if not found:
            raise why_not_a_recording(p) or InputError(p, "neither a sequence file nor a raw recording of a known format")
        if len(found) > 1:
            raise InputError(p, f"holds {len(found)} recordings; track them one at a time, or all with pdr_core.pipeline.run.run_sequences")
        fmt, rec, name = found[0]
        seq = load_recording(fmt, rec, name)
        notices += list(notes) + recording_notices(seq)
    notices += [r.describe() for r in seq.repairs]
    return seq, notices


def track(path: "str | os.PathLike[str]", model=None, config: "FilterConfig | str | os.PathLike[str] | None" = None, init: str = "auto") -> Track:
    """Track one recording (module notes) and score it against its reference where it has one.

    Parameters
    ----------
    path : a sequence file (``.h5``) or a raw recording (file or folder) that an importer recognises.
    model : None for the shipped default model (``models/velocity.onnx``, the velocity mode), the path of an ONNX
        model, or an adapter (:func:`pdr_core.model.adapter.load_adapter`; ``load_adapter(None)``: the paper mode
        with constant noise).
    config : None for the model's mode defaults, a :class:`~pdr_core.config.FilterConfig`, or a TOML file of its
        keys (``pdr-run --config``).
    init : "auto", "gt" or "device" (``pdr-run --init``).

    Raises :class:`~pdr_core.errors.InputError` (one plain sentence naming the file) for bad input.
    """
    from pdr_core.model.adapter import load_adapter, shipped_model

    if model is None:
        model = shipped_model()
        if model is None:
            raise InputError(None, "no shipped model found (give model=PATH, or model=load_adapter(None) for the paper mode with constant noise)")
    adapter = model if hasattr(model, "mode") and hasattr(model, "describe") else load_adapter(model)
    cfg = filter_config(config, mode_of(adapter))
    seq, notices = read_recording(path)
    [res] = run_sequences([seq], adapter, cfg, init_mode=init)
    res.input_path = Path(path)
    summary = dict(fusion.describe(res.fusion, res.quality, list(res.quality_reasons)))
    return Track(seq.name, res.t_s, res.est["p_w"], res.est, summary, res.metrics, res.metrics_inter, res.status, notices, res, seq)
