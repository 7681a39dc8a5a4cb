"""Shared fixtures. Real-data tests need ``../shared/data`` (or ``$PDR_SHARED``); without it they skip."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("PDR_SHARED", REPO.parent / "shared"))
UNPACK = SHARED / "data" / "unpack"
# unpacked raw recordings and imported sequences are cached here between runs (never inside shared/)
CACHE = Path(os.environ.get("PDR_TEST_CACHE", Path.home() / ".cache" / "pdr-tests"))

NO_DATA_REASON = f"development recordings not available ({UNPACK} not found; set PDR_SHARED to the shared/ folder)"


@pytest.fixture(scope="session")
def raw_data_dir() -> Path:
    """The development recordings unpacked (``inria-attitude/``, ``oxiod/``) into the test cache."""
    if not UNPACK.exists():
        pytest.skip(NO_DATA_REASON)
    dest = CACHE / "raw"
    dest.mkdir(parents=True, exist_ok=True)
    subprocess.run(["bash", str(UNPACK), str(dest)], check=True, stdout=subprocess.DEVNULL)
    return dest
