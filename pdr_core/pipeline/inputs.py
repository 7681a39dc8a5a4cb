"""What a command's run starts from: its inputs (sequence files and raw recordings), the filter configuration, the
adapter, and the output folders and files it may write.

Library code under the commands (``pdr_core.cli``, ``pdr-train``): it raises :class:`InputError` and reports its
lines through an ``echo`` callable (a line to stderr by default), never through click.
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
from pathlib import Path

import h5py
import numpy as np

from pdr_core.errors import InputError
from pdr_core.io.importing import find_recordings, load_recording, recording_notices, why_not_a_recording
from pdr_core.io.sequence import REPAIR_MAX_S, check_creatable, read_sequence, sequence_files
from pdr_core.model.adapter import load_adapter, shipped_model
from pdr_core.model.modes import mode_class, mode_of
from pdr_core.pipeline.track import filter_config


def echo_stderr(line: str) -> None:
    """One line on stderr (the default ``echo`` of the pipeline's tasks)."""
    print(line, file=sys.stderr)


def notice_line(prog: str, text: str) -> str:
    """A notice as every command prints it: ``PROG: notice: TEXT``."""
    return f"{prog}: notice: {text}"


def default_model(mode: str | None = None) -> Path | None:
    """The shipped model of a filter mode, or the default one (:func:`pdr_core.model.adapter.shipped_model`)."""
    return shipped_model(mode)


class Inputs(list):
    """The inputs of a command: sequence files, and raw recordings (``raw[path] = (format, name)``) that an
    importer recognises, imported in memory when read."""

    def __init__(self, files=()) -> None:
        super().__init__(files)
        self.raw: dict[Path, tuple[str, str]] = {}
        self.notices: list[str] = []

    def stem(self, f: Path) -> str:
        """The name the outputs of input ``f`` take."""
        return self.raw[f][1] if f in self.raw else f.stem

    def subset(self, files: list[Path]) -> "Inputs":
        """The inputs ``files`` (some of these), with their raw entries."""
        g = Inputs(files)
        g.raw = {f: self.raw[f] for f in files if f in self.raw}
        return g


def expand_inputs(inputs: tuple[Path, ...]) -> Inputs:
    """Sequence files as given; folders of them -> the ``*.h5`` files inside, sorted; any other file or folder
    that an importer recognises (``pdr-import auto``) -> its raw recordings. Missing paths are an InputError."""
    out = Inputs()
    for p in map(Path, inputs):
        if not p.exists():
            raise InputError(p, "no such file or folder")
        if p.suffix.lower() in (".h5", ".hdf5") or (p.is_dir() and any(x.is_file() for x in p.glob("*.h5"))):
            out.extend(sequence_files([p]))
            continue
        found, notes = find_recordings(p)
        if not found:
            if p.is_dir():
                raise InputError(p, "folder holds no .h5 sequence file and no raw recording of a known format")
            out.append(p)  # read_sequence says what is wrong with it
            continue
        out.notices.extend(n for n in notes if n not in out.notices)
        for fmt, rec, name in found:
            out.append(rec)
            out.raw[rec] = (fmt, name)
    return out


def floor_plan_for(seq, src: Path, plan_root: Path | None = None):
    """``(png_path, width_m, height_m)`` of the recording's floor plan, or None: the importer's attributes
    ``floor_image`` (relative to the dataset root) and ``floor_plan_size_m``; the root is ``plan_root`` when
    given, else found from the raw recording ``src`` and its ``original_files`` entry (a sequence file does not
    know where its dataset lies: give ``--floor-plans DATASET_ROOT``)."""
    image, size = seq.attrs.get("floor_image"), seq.attrs.get("floor_plan_size_m")
    if not image or size is None or len(size) != 2:
        return None
    roots = [plan_root] if plan_root is not None else []
    orig = seq.attrs.get("original_files") or []
    if orig:
        parts = len(Path(orig[0]).parts)
        src = Path(src).resolve()
        if src.suffix.lower() not in (".h5", ".hdf5") and len(src.parents) >= parts:
            roots.append(src.parents[parts - 1])
    for root in roots:
        png = Path(root) / image
        if png.is_file():
            return (png, float(size[0]), float(size[1]))
    return None


def read_config(reader, config: Path):
    """``reader(config)`` (a ``from_toml``), with a file that is not UTF-8 text reported as bad input."""
    try:
        return reader(config)
    except UnicodeDecodeError:
        raise InputError(config, "not valid TOML (not UTF-8 text)") from None


def load_config(config: Path | None, acc_mode: str | None, mode="paper", echo=echo_stderr):
    """The filter configuration: the defaults of the filter ``mode`` (a name, or a mode of
    :mod:`pdr_core.model.modes`), then the keys of the ``config`` file, then ``acc_mode``."""
    cls = mode_class(mode)
    cfg = read_config(lambda p: filter_config(p, cls), config) if config is not None else filter_config(None, cls)
    if acc_mode is not None:
        cfg = cfg.replace(acc_mode=acc_mode)
    if not cls.fuses_heading and np.isfinite(cfg.yaw_aid_std_deg):
        echo(f"notice: {config}: yaw_aid_std_deg applies to the velocity mode only; the {cls.name} mode runs without yaw aiding")
    return cfg


def pick_adapter(model: Path | None, no_model: bool, quiet: bool, mode: str | None = None, echo=echo_stderr):
    """The adapter of ``--model`` / ``--no-model`` / the shipped default, checked against ``--mode`` (a mode's name,
    :data:`pdr_core.model.modes.MODES`; None: the model's own)."""
    if model is not None and no_model:
        raise InputError(None, "--model and --no-model exclude each other")
    wanted = None if mode is None else mode_class(mode)
    if no_model:
        if wanted is not None and wanted.needs_model:
            raise InputError(None, f"--mode {wanted.name} needs a {wanted.name} model; --no-model runs the paper mode")
        return load_adapter(None)
    if model is None:
        model = default_model(None if wanted is None else wanted.name)
        if model is None:
            if wanted is not None and wanted.needs_model:
                raise InputError(None, f"--mode {wanted.name}: no shipped {wanted.name} model found (give --model)")
            if not quiet:
                echo("notice: no shipped model found; running with the constant adapter (N = N0)")
            return load_adapter(None)
    adapter = load_adapter(model)  # a file onnxruntime cannot load: one plain sentence (OnnxAdapter)
    got = mode_of(adapter)
    if wanted is not None and not isinstance(got, wanted):
        raise InputError(model, f"is a {got.name} model but --mode {wanted.name} was asked for")
    return adapter


def read_inputs(files: list[Path], prog: str, quiet: bool = False, echo=echo_stderr) -> tuple[list, list[str]]:
    """Read sequence files, and import raw recordings in memory (``files`` from :func:`expand_inputs`, with the
    importers' defaults); bad ones are reported (a line to ``echo``) and skipped.

    Runs of non-finite IMU samples up to :data:`pdr_core.io.sequence.REPAIR_MAX_S` are interpolated, with a
    notice naming the file, the dataset and the samples (unless ``quiet``).
    """
    raw = getattr(files, "raw", {})
    seqs, errors = [], []
    for f in files:
        try:
            if f in raw:
                s = load_recording(raw[f][0], f, raw[f][1])
            else:
                s = read_sequence(f, repair_max_s=REPAIR_MAX_S)
            s.attrs["_path"] = str(f)
            seqs.append(s)
        except InputError as e:
            if f not in raw:
                e = _not_a_sequence(f, e)
            errors.append(str(e))
            echo(f"{prog}: error: {e}")
            continue
        if not quiet:
            if f in raw:  # imported in memory: what pdr-import would have said of it
                for n in recording_notices(s):
                    echo(notice_line(prog, n))
            for rep in s.repairs:
                echo(notice_line(prog, f"{f}: {rep.describe()}"))
    return seqs, errors


def _not_a_sequence(f: Path, e: InputError) -> InputError:
    """The error of a file that is neither a sequence file nor a recording an importer recognised: for a file that is
    no HDF5 file at all, the importers' own message where one reads files of its suffix (a ``.zip``: "not a Sensor
    Logger export (...)"), else ``e`` (read_sequence's)."""
    if f.suffix.lower() in (".h5", ".hdf5") or not f.is_file():
        return e
    try:
        if h5py.is_hdf5(f):
            return e
    except OSError:
        return e
    return why_not_a_recording(f) or e


def check_output_dir(out_dir: Path) -> None:
    """Make sure files can be written in ``out_dir`` (:class:`InputError` if not) without creating it: the writers
    create it with their first file (:func:`pdr_core.io.sequence.atomic_output`), so a command that writes nothing
    leaves no new folder. A missing ``out_dir`` is checked at its nearest existing ancestor."""
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(out_dir, "exists and is not a folder")
    anc = out_dir
    while not anc.exists() and anc != anc.parent:
        anc = anc.parent
    if anc != out_dir:
        if not anc.is_dir():
            raise InputError(out_dir, f"cannot create the output folder ({anc} is a file, not a folder)")
        if not os.access(anc, os.W_OK | os.X_OK):
            raise InputError(out_dir, f"cannot create the output folder ({anc} is not writable)")
    elif not os.access(out_dir, os.W_OK):
        raise InputError(out_dir, "output folder is not writable")
    try:  # os.access says yes to root even on a read-only mount: try for real
        with tempfile.TemporaryFile(dir=anc):
            pass
    except OSError as e:
        why = e.strerror or e
        raise InputError(out_dir, f"output folder is not writable ({why})" if anc == out_dir else f"cannot create the output folder ({anc} is not writable: {why})") from None


@contextlib.contextmanager
def remove_if_left_empty(*folders: "Path | None"):
    """The folders a command may create (its output folders and their missing parents, as they are at the start):
    whichever of them it created and leaves empty (nothing written: every input refused, a failed write, Ctrl-C)
    is removed when it ends, deepest first. A folder that existed before is never touched."""
    new: list[Path] = []
    for f in folders:
        p = None if f is None else Path(f).absolute()
        while p is not None and not p.exists() and not p.is_symlink() and p != p.parent:
            new.append(p)
            p = p.parent
    try:
        yield
    finally:
        for p in sorted(set(new), key=lambda q: len(q.parts), reverse=True):
            with contextlib.suppress(OSError):
                p.rmdir()  # an empty folder only


def check_output_file(path: Path, force: bool) -> None:
    """An output file that may be written: not a folder, not existing unless ``force``, in a usable folder."""
    if path.is_dir():
        raise InputError(path, "is a folder; give a file name")
    if path.exists() and not force:
        raise InputError(path, "exists (use --force to overwrite)")
    check_creatable(path)
