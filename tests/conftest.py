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


def _importer_fingerprint() -> str:
    import hashlib

    h = hashlib.sha1()
    io = REPO / "pdr_core" / "io"
    for p in sorted(io.glob("importers/*.py")) + [io / "sequence.py", io / "importing.py"]:
        h.update(p.read_bytes())
    return h.hexdigest()[:12]


# the motion-capture datasets that dev_import imports (the waypoint sets, about 1000 walks, have tests of their own
# that import only a few of their recordings, to keep a cold test run short)
DENSE_DATASETS = ("inria-attitude", "oxiod")


@pytest.fixture(scope="session")
def dev_import(raw_data_dir):
    """The motion-capture development recordings imported by ONE command, ``pdr-import auto RAW OUT``, as a user
    runs it (RAW: a folder holding :data:`DENSE_DATASETS`).

    Returns ``(out_folder, completed_process)``; cached in the test cache per version of the importers."""
    from cli_helpers import run_cli

    dense_root = CACHE / "raw-dense"
    dense_root.mkdir(parents=True, exist_ok=True)
    for name in DENSE_DATASETS:
        link = dense_root / name
        if not link.exists():
            link.symlink_to(raw_data_dir / name, target_is_directory=True)
    raw_data_dir = dense_root
    out = CACHE / f"seqs-{_importer_fingerprint()}"
    log = out.with_suffix(".log")
    if not (out.is_dir() and log.exists()):
        tmp = out.with_name(out.name + ".tmp")
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)
        res = run_cli("pdr-import", "auto", raw_data_dir, tmp)
        if res.returncode != 0:
            pytest.fail(f"pdr-import auto failed ({res.returncode}): {res.stderr[-2000:]}")
        shutil.rmtree(out, ignore_errors=True)
        tmp.rename(out)
        log.write_text(res.stdout + "\n--- stderr ---\n" + res.stderr)
    return out, log.read_text()


@pytest.fixture(scope="module")
def one_torch_thread():
    """One torch thread for a test module: 18 x 18 products gain nothing from intra-op threads, and on a busy
    2-core machine they spin and stall."""
    torch = pytest.importorskip("torch")
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def pytest_collection_modifyitems(config, items):
    """Every test that reads the development recordings (through :func:`raw_data_dir` or :func:`dev_import`) is
    marked ``realdata``, so that ``-m "not realdata"`` (``make test-fast``) leaves them out."""
    for item in items:
        if {"raw_data_dir", "dev_import"} & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.realdata)
