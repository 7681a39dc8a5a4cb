"""Importers: raw recordings of known layouts -> the sequence format.

Each source format is one module with ``find(root) -> list[Path]`` (recordings under a dataset root,
or ``[root]`` when root is one recording), ``name_for(rec, root) -> str`` and ``load(rec, rate_hz) ->
Sequence``. :data:`FORMATS` maps the names that ``pdr-import`` accepts to those modules.
"""

from __future__ import annotations

import importlib
from types import ModuleType

FORMAT_MODULES = {"inria": "inria", "oxiod": "oxiod", "ridi": "ridi", "ronin": "ronin", "xyz10": "xyz10", "gsd": "gsd", "sensorlogger": "sensorlogger"}


def get_importer(fmt: str) -> ModuleType:
    """The importer module for ``fmt`` (one of :data:`FORMAT_MODULES`)."""
    from pdr_core.errors import InputError

    if fmt not in FORMAT_MODULES:
        raise InputError(None, f"unknown format {fmt!r} (known: auto, {', '.join(FORMAT_MODULES)})")
    return importlib.import_module(f"pdr_core.io.importers.{FORMAT_MODULES[fmt]}")
