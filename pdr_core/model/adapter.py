"""The noise adapter at run time: the model contract, an onnxruntime wrapper that checks it, and the
constant adapter (N = N0) for runs without a model.

A model maps raw IMU in SI units, input ``imu`` of shape (batch, 6, time) float32 in the channel order
:data:`~pdr_core.config.IMU_CHANNELS`, to ``z`` of shape (batch, time, 3) in [-3, 3]; the measurement
variances are ``N = N0 * 10**z`` (``docs/method.md``, "The noise adapter"). The network is causal: output t
depends on inputs ``t - receptive_field + 1 .. t`` only, so long recordings are processed in chunks with
``receptive_field - 1`` samples of left context and give the same numbers as one call.
The contract lives in the ONNX ``metadata_props`` (all values are strings; lists and dicts as JSON).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pdr_core.config import IMU_CHANNELS, IMU_UNITS, FilterConfig
from pdr_core.errors import InputError
from pdr_core.model import velocity as V

CONTRACT_VERSION = 1
INPUT_NAME = "imu"
OUTPUT_NAME = "z"
Z_MAX = 3.0
MODEL_MODES = ("paper", "velocity")
# velocity mode (pdr_core.model.velocity): the input is a local-frame window, the output one velocity per window
VELOCITY_CHANNELS = ("gyro_x_L", "gyro_y_L", "gyro_z_L", "acc_x_L", "acc_y_L", "acc_z_L")
# metadata keys every model carries, and how each is parsed
REQUIRED_METADATA = {
    "pdr_contract_version": int,
    "mode": str,
    "rate_hz": float,
    "channels": json.loads,
    "units": json.loads,
    "acc_input": str,
    "receptive_field": int,
    "normalisation": json.loads,
    "output": str,
}
VELOCITY_METADATA = {"window_samples": int, "update_every": int}
DEFAULT_CHUNK = 200_000  # samples per onnxruntime call for long recordings


@dataclass(frozen=True)
class ModelContract:
    """What a model promises, read from its metadata."""

    mode: str
    rate_hz: float
    acc_input: str  # "linear": gravity-free acc_lin; "raw": specific force with gravity
    receptive_field: int
    normalisation: dict[str, Any]
    metadata: dict[str, str]
    window_samples: int = 0  # velocity mode: samples per window
    update_every: int = 0  # velocity mode: samples between updates
    noise_scale: float = 1.0  # velocity mode: factor on the model's variances (correlation of successive windows)
    speed_scale: float = 1.0  # velocity mode: factor on the model's velocities (their variances by its square)


def contract_metadata(mode: str, rate_hz: float, acc_input: str, receptive_field: int, mean: np.ndarray, std: np.ndarray, extra: dict[str, Any] | None = None) -> dict[str, str]:
    """The metadata dictionary a model must carry (used by export; values are strings). A velocity model's
    ``extra`` must hold ``window_samples`` and ``update_every``."""
    md = {
        "pdr_contract_version": str(CONTRACT_VERSION),
        "mode": mode,
        "rate_hz": repr(float(rate_hz)),
        "channels": json.dumps(list(VELOCITY_CHANNELS if mode == "velocity" else IMU_CHANNELS)),
        "units": json.dumps(list(IMU_UNITS)),
        "acc_input": acc_input,
        "receptive_field": str(int(receptive_field)),
        "normalisation": json.dumps({"mean": [float(x) for x in mean], "std": [float(x) for x in std], "inside_model": True}),
        "output": f"z in [-{Z_MAX:g}, {Z_MAX:g}] per pseudo-measurement axis (forward, lateral, up); N = N0 * 10**z",
    }
    if mode == "velocity":

        md["output"] = (
            f"{V.OUTPUT_NAME} (batch, 5) per window of {V.INPUT_NAME} (batch, 6, window_samples) in the local frame L: "
            f"v_x, v_y (m/s), var_x, var_y ((m/s)^2, in [{V.VAR_MIN_M2_S2:g}, {V.VAR_MAX_M2_S2:g}]), z_up in [-{V.Z_UP_MAX:g}, {V.Z_UP_MAX:g}]"
        )
    for k, v in (extra or {}).items():
        md[k] = v if isinstance(v, str) else json.dumps(v)
    return md


def _parse_keys(md: dict[str, str], spec: dict[str, Any], path, lacks: str) -> dict[str, Any]:
    """The values of the metadata keys of ``spec`` (key -> parser); InputError ``lacks`` (a format string) when
    one is missing, "malformed" when its parser refuses it."""
    vals: dict[str, Any] = {}
    for key, conv in spec.items():
        if key not in md:
            raise InputError(path, lacks.format(key))
        try:
            vals[key] = conv(md[key])
        except (ValueError, TypeError):
            raise InputError(path, f"model metadata '{key}' is malformed: {md[key]!r}") from None
    return vals


def parse_contract(md: dict[str, str], path: "str | os.PathLike[str] | None") -> ModelContract:
    """Check and parse a model's metadata; :class:`InputError` on anything missing or unsupported."""
    vals = _parse_keys(md, REQUIRED_METADATA, path, "model metadata lacks '{}' (not a pdr adapter model?)")
    if vals["pdr_contract_version"] != CONTRACT_VERSION:
        raise InputError(path, f"model contract version {vals['pdr_contract_version']} is not supported (this version reads {CONTRACT_VERSION})")
    if vals["mode"] not in MODEL_MODES:
        raise InputError(path, f"model mode {vals['mode']!r} is not supported (known: {', '.join(MODEL_MODES)})")
    channels = VELOCITY_CHANNELS if vals["mode"] == "velocity" else IMU_CHANNELS
    if list(vals["channels"]) != list(channels):
        raise InputError(path, f"model expects channels {vals['channels']}, this version feeds {list(channels)}")
    if vals["mode"] == "velocity":
        vals.update(_parse_keys(md, VELOCITY_METADATA, path, "velocity model metadata lacks '{}'"))
        for key in VELOCITY_METADATA:
            if not (1 <= vals[key] <= 100_000):
                raise InputError(path, f"model metadata '{key}' = {vals[key]} is not plausible")
        if vals["acc_input"] != "raw":
            raise InputError(path, "a velocity model must take the accelerometer with gravity (acc_input 'raw')")
        try:
            vals["noise_scale"] = float(md.get("noise_scale", "1.0"))
        except ValueError:
            raise InputError(path, f"model metadata 'noise_scale' is malformed: {md['noise_scale']!r}") from None
        if not (np.isfinite(vals["noise_scale"]) and 0 < vals["noise_scale"] <= 1000):
            raise InputError(path, f"model metadata 'noise_scale' = {vals['noise_scale']} is not plausible")
        try:
            vals["speed_scale"] = float(md.get("speed_scale", "1.0"))
        except ValueError:
            raise InputError(path, f"model metadata 'speed_scale' is malformed: {md['speed_scale']!r}") from None
        if not (np.isfinite(vals["speed_scale"]) and 0.5 <= vals["speed_scale"] <= 2.0):
            raise InputError(path, f"model metadata 'speed_scale' = {vals['speed_scale']} is not plausible (0.5 to 2)")
    if list(vals["units"]) != list(IMU_UNITS):
        raise InputError(path, f"model expects units {vals['units']}, this version feeds {list(IMU_UNITS)}")
    if vals["acc_input"] not in ("linear", "raw"):
        raise InputError(path, f"model metadata 'acc_input' must be 'linear' or 'raw', not {vals['acc_input']!r}")
    if not (1 <= vals["receptive_field"] <= 100_000):
        raise InputError(path, f"model receptive field {vals['receptive_field']} is not plausible")
    if not (np.isfinite(vals["rate_hz"]) and vals["rate_hz"] > 0):
        raise InputError(path, f"model rate {vals['rate_hz']} Hz is not plausible")
    return ModelContract(
        vals["mode"], vals["rate_hz"], vals["acc_input"], vals["receptive_field"], vals["normalisation"], dict(md),
        vals.get("window_samples", 0), vals.get("update_every", 0), vals.get("noise_scale", 1.0), vals.get("speed_scale", 1.0),
    )


class ConstantAdapter:
    """N = N0 at every sample (``--no-model``; paper mode)."""

    name = "constant"
    mode = "paper"
    contract: ModelContract | None = None

    def noise_diag(self, gyro_rad_s: np.ndarray, acc_lin_m_s2: np.ndarray, acc_m_s2: np.ndarray | None, cfg: FilterConfig, rate_hz: float | None = None) -> np.ndarray:
        """(B, N, 3) variances: ``cfg.N0`` broadcast to the shape of the input."""
        shape = np.shape(gyro_rad_s)[:-1] + (3,)
        return np.broadcast_to(cfg.N0, shape).astype(float).copy()

    def describe(self) -> dict[str, str]:
        return {"adapter": "constant"}


# onnxruntime's intra-op threads: one. Its default (a spinning pool of one thread per core) competes with the
# filter, which runs beside the network in a streamed run: the hour at 200 Hz compiled took 7.1-7.8 s with it,
# 5.5-5.8 s with one thread, on this 2-core machine; the NumPy loop's hour, pdr-eval's batches and the paper mode
# were the same or faster with one (benchmarks/README.md, "onnxruntime's threads"). None: onnxruntime's default.
ONNX_THREADS = 1


class OnnxAdapter:
    """A noise-adapter model run by onnxruntime, checked against the contract when loaded (``threads``: its
    intra-op threads, :data:`ONNX_THREADS` by default)."""

    def __init__(self, path: "str | os.PathLike[str]", chunk: int = DEFAULT_CHUNK, threads: int | None = ONNX_THREADS):
        import onnxruntime as ort

        self.path = Path(path)
        if not self.path.exists():
            raise InputError(self.path, "no such model file")
        if self.path.is_dir():
            raise InputError(self.path, "is a folder, not an ONNX model")
        opts = ort.SessionOptions()
        opts.log_severity_level = 3
        if threads:
            opts.intra_op_num_threads = threads
        try:
            self.session = ort.InferenceSession(str(self.path), sess_options=opts, providers=["CPUExecutionProvider"])
        except Exception:  # onnxruntime raises its own exception types, with protobuf's text: one plain reason instead
            why = "the file is empty" if self.path.stat().st_size == 0 else "the file is damaged, truncated or of another kind"
            raise InputError(self.path, f"not a loadable ONNX model ({why})") from None
        md = self.session.get_modelmeta().custom_metadata_map
        self.contract = parse_contract(md, self.path)
        self.mode = self.contract.mode
        if self.mode == "velocity":
            from pdr_core.model.velocity import INPUT_NAME as in_name, OUTPUT_NAME as out_name
        else:
            in_name, out_name = INPUT_NAME, OUTPUT_NAME
        self._in, self._out = in_name, out_name
        ins = self.session.get_inputs()
        outs = self.session.get_outputs()
        if len(ins) != 1 or ins[0].name != in_name:
            raise InputError(self.path, f"model must have one input named '{in_name}', found {[i.name for i in ins]}")
        shape = ins[0].shape
        if len(shape) != 3 or (isinstance(shape[1], int) and shape[1] != len(IMU_CHANNELS)):
            raise InputError(self.path, f"model input must have shape (batch, {len(IMU_CHANNELS)}, time), found {shape}")
        if out_name not in [o.name for o in outs]:
            raise InputError(self.path, f"model has no output named '{out_name}' (found {[o.name for o in outs]})")
        self.chunk = int(chunk)
        self.name = self.path.name

    def describe(self) -> dict[str, str]:
        return {"adapter": "onnx", "model_path": str(self.path), **{f"model_{k}": v for k, v in self.contract.metadata.items()}}

    def _run(self, x: np.ndarray) -> np.ndarray:
        z = self.session.run([self._out], {self._in: x.astype(np.float32, copy=False)})[0]
        return np.asarray(z, dtype=np.float64)

    def _check_rate(self, rate_hz: float | None) -> None:
        if rate_hz is not None and abs(rate_hz - self.contract.rate_hz) > 1e-6 * self.contract.rate_hz:
            raise InputError(self.path, f"model was trained at {self.contract.rate_hz:g} Hz but the recording is at {rate_hz:g} Hz (re-import it with --rate {self.contract.rate_hz:g})")

    def velocity_measurements(self, gyro_rad_s: np.ndarray, acc_m_s2: np.ndarray, gravity_i: np.ndarray, cfg: FilterConfig, rate_hz: float | None = None, ends: np.ndarray | None = None):
        """Velocity mode: the measurements of one recording, ``(ends (E,), y_l (E, 3), noise (E, 3), R_il (E, 3, 3))``.

        gyro_rad_s, acc_m_s2 (accelerometer with gravity), gravity_i (the phone's gravity estimate in IMU
        axes): (N, 3). ``y_l = [v_x, v_y, 0]`` in the local frame; noise = the model's variances and
        ``N0_up 10**z_up``; the velocities times the model's ``speed_scale`` (1 unless its training calibrated
        it), the variances times its square and ``noise_scale``. ``ends``: window ends (indices into the arrays), default every ``update_every``
        samples (see :func:`pdr_core.model.velocity.recording_windows` for processing a recording in pieces).
        """

        if self.mode != "velocity":
            raise InputError(self.path, f"is a {self.mode!r} model, not a velocity model")
        self._check_rate(rate_hz)
        c = self.contract
        ends, imu, R_il = V.recording_windows(gyro_rad_s, acc_m_s2, c.rate_hz, c.window_samples, c.update_every, gravity_i=gravity_i, ends=ends)
        out = self.velocity_outputs(imu)
        y = np.zeros((len(ends), 3))
        y[:, :2] = out[:, :2] * c.speed_scale
        var = np.clip(out[:, 2:4], V.VAR_MIN_M2_S2, V.VAR_MAX_M2_S2) * (c.noise_scale * c.speed_scale**2 * cfg.velocity_noise_scale)
        noise = V.velocity_noise(var, np.clip(out[:, 4], -V.Z_UP_MAX, V.Z_UP_MAX), float(cfg.N0[2]))
        if cfg.velocity_start_from_first_window:
            y, noise = V.start_from_first_window(ends, y, noise, R_il, gyro_rad_s, 1.0 / c.rate_hz, c.window_samples)
        return ends, y, noise, R_il

    def velocity_outputs(self, imu_local: np.ndarray) -> np.ndarray:
        """Velocity mode: the network's raw outputs (E, 5) for windows (E, 6, window_samples) in L, in batches of
        ``ONNX_BATCH`` (no speed or noise scale applied); InputError on a wrong shape or non-finite outputs."""

        out = np.concatenate([self._run(imu_local[k : k + V.ONNX_BATCH]) for k in range(0, len(imu_local), V.ONNX_BATCH)]) if len(imu_local) else np.zeros((0, 5))
        if out.shape != (len(imu_local), 5):
            raise InputError(self.path, f"model output has shape {out.shape}, expected {(len(imu_local), 5)}")
        if not np.all(np.isfinite(out)):
            raise InputError(self.path, "model produced non-finite outputs")
        return out

    def z(self, imu_b6t: np.ndarray) -> np.ndarray:
        """Raw model output (B, T, 3) for IMU (B, 6, T), in chunks with receptive-field context."""
        B, C, T = imu_b6t.shape
        ctx = self.contract.receptive_field - 1
        if T <= self.chunk:
            z = self._run(imu_b6t)
        else:
            parts = []
            for s in range(0, T, self.chunk):
                a = max(0, s - ctx)
                e = min(T, s + self.chunk)
                parts.append(self._run(imu_b6t[:, :, a:e])[:, s - a :])
            z = np.concatenate(parts, axis=1)
        if z.shape != (B, T, 3):
            raise InputError(self.path, f"model output has shape {z.shape}, expected {(B, T, 3)}")
        if not np.all(np.isfinite(z)):
            raise InputError(self.path, "model produced non-finite outputs")
        return z

    def noise_diag(self, gyro_rad_s: np.ndarray, acc_lin_m_s2: np.ndarray, acc_m_s2: np.ndarray | None, cfg: FilterConfig, rate_hz: float | None = None) -> np.ndarray:
        """(B, N, 3) variances ``N0 * 10**z`` for IMU arrays (B, N, 3) (paper mode)."""
        if self.mode != "paper":
            raise InputError(self.path, f"is a {self.mode!r} model: it gives measurements, not noise scalings")
        self._check_rate(rate_hz)
        if self.contract.acc_input == "raw":
            if acc_m_s2 is None:
                raise InputError(self.path, "model needs the accelerometer with gravity (/imu/acc), which the recording lacks")
            acc = acc_m_s2
        else:
            acc = acc_lin_m_s2
        imu = np.concatenate([np.asarray(gyro_rad_s), np.asarray(acc)], axis=-1)  # (B, N, 6)
        z = self.z(np.ascontiguousarray(np.swapaxes(imu, 1, 2)))
        return cfg.N0 * 10.0 ** np.clip(z, -Z_MAX, Z_MAX)


SHIPPED_MODELS = Path(__file__).resolve().parents[2] / "models"  # models/ beside the package (a source checkout)
SHIPPED_MODEL_NAMES = {"velocity": "velocity.onnx", "paper": "paper.onnx"}  # per filter mode; the default first


def shipped_model(mode: str | None = None) -> Path | None:
    """The shipped model (``models/`` beside the package, or ``$PDR_MODEL_DIR``) of a filter mode, or for ``mode``
    None the default one (the velocity model, else the paper one), if present."""
    root = Path(os.environ.get("PDR_MODEL_DIR", SHIPPED_MODELS))
    for n in (SHIPPED_MODEL_NAMES[mode],) if mode else tuple(SHIPPED_MODEL_NAMES.values()):
        if (root / n).is_file():
            return root / n
    return None


def load_adapter(model: "str | os.PathLike[str] | None") -> "ConstantAdapter | OnnxAdapter":
    """An :class:`OnnxAdapter` for a model path, or the :class:`ConstantAdapter` for ``None``."""
    return ConstantAdapter() if model is None else OnnxAdapter(model)
