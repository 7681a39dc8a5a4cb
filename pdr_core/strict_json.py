"""Strict JSON (RFC 8259) for everything the tools write: no bare ``NaN`` or ``Infinity``.

Python's ``json`` writes a non-finite float as ``NaN`` / ``Infinity``, which JSON does not have: strict parsers
(JavaScript's ``JSON.parse``, ``jq``, most other languages) refuse the whole document. A missing figure is written
as ``null`` instead. In a configuration (``FilterConfig``, which refuses NaN), ``null`` stands for an infinite value:
the setting's "off" (no gate, never, no aiding).
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np


def finite_or_none(obj: Any) -> Any:
    """``obj`` with every non-finite float (NaN, +-inf) replaced by None, recursively through dicts, lists, tuples
    and NumPy arrays; NumPy scalars and arrays become Python numbers and lists, tuples lists."""
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, dict):
        return {k: finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_or_none(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return finite_or_none(obj.tolist())
    return obj


def dumps(obj: Any, **kwargs: Any) -> str:
    """``json.dumps`` of :func:`finite_or_none` ``(obj)`` with ``allow_nan=False`` (a non-finite number that got
    through would raise, never be written); ``kwargs`` as ``json.dumps`` (``indent``, ``default``, ...)."""
    return json.dumps(finite_or_none(obj), allow_nan=False, **kwargs)
