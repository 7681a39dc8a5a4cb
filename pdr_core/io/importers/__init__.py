"""Importers: raw recordings of known layouts -> the sequence format.

Each source format is one module with ``find(root) -> list[Path]`` (recordings under a dataset root,
or ``[root]`` when root is one recording), ``name_for(rec, root) -> str`` and ``load(rec, rate_hz) ->
Sequence``. :data:`FORMATS` maps the names that ``pdr-import`` accepts to those modules.
"""

from __future__ import annotations

import importlib
from types import ModuleType

FORMAT_MODULES = {"inria": "inria", "oxiod": "oxiod", "ridi": "ridi", "ronin": "ronin", "xyz10": "xyz10", "gsd": "gsd", "sensorlogger": "sensorlogger"}
# the suffixes of the single files that a format's recording can be (a Sensor Logger export's zip, a path file, a
# GetSensorData log, an OxIOD imuN.csv, a RIDI data.csv): a file of such a suffix that no importer recognises is
# explained by these importers' own messages (pdr_core.io.importing.why_not_a_recording)
FILE_SUFFIXES = {"sensorlogger": (".zip",), "xyz10": (".txt",), "gsd": (".txt",), "oxiod": (".csv",), "ridi": (".csv",)}


def get_importer(fmt: str) -> ModuleType:
    """The importer module for ``fmt`` (one of :data:`FORMAT_MODULES`)."""
    from pdr_core.errors import InputError

    if fmt not in FORMAT_MODULES:
        raise InputError(None, f"unknown format {fmt!r} (known: auto, {', '.join(FORMAT_MODULES)})")
    return importlib.import_module(f"pdr_core.io.importers.{FORMAT_MODULES[fmt]}")
