"""The commands on a real Dask cluster (a LocalCluster of worker processes, ``--workers`` and ``--scheduler``): the
outputs of one process bit for bit, a bad recording reported and skipped, a worker killed in the middle of a run,
Ctrl-C, an address where no scheduler answers; and Dask never imported without those options."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from cli_helpers import REPO, assert_clean_error, run_cli

distributed = pytest.importorskip("distributed", reason="Dask is an optional extra (pip install 'pdr-iekf[dask]'; make test installs it)")
import psutil  # noqa: E402  (a dependency of distributed)

from pdr_core.io.sequence import write_sequence  # noqa: E402
from pdr_core.sim import SimConfig, simulate_walk  # noqa: E402

# every run of the comparisons: 2 batches of 2 recordings (the lockstep batch is the unit of work), all outputs
FLAGS = ("--batch", "2", "--tum", "--compress")


@pytest.fixture(scope="module")
def walks(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("walks")
    for i, (dur, pl) in enumerate([(22.0, "hand"), (25.0, "pocket"), (28.0, "swinging"), (31.0, "texting")]):
        s, _ = simulate_walk(SimConfig(duration_s=dur, placement=pl, n_turns=2, n_stops=0, seed=10 + i))
        s.name = f"walk{i}"
        write_sequence(s, d / f"walk{i}.h5")
    return d


@pytest.fixture(scope="module")
def cluster():
    """A local cluster the tests hold themselves (2 single-threaded worker processes): the commands reach it with
    --scheduler, the tests watch its workers and kill one."""
    from distributed import Client, LocalCluster

    cl = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None, silence_logs=logging.CRITICAL)
    client = Client(cl)
    yield cl, client
    client.close()
    cl.close()


@pytest.fixture(scope="module")
def serial_run(walks, tmp_path_factory):
    out = tmp_path_factory.mktemp("serial")
    res = run_cli("pdr-run", walks, *FLAGS, "--out-dir", out)
    assert res.returncode == 0, res.stderr
    return out, res


def assert_same_outputs(a: Path, b: Path) -> None:
    """The same files in ``a`` and ``b``: every HDF5 dataset and attribute equal, bit for bit; text files equal;
    no temporary file left in ``b``."""
    names = sorted(p.name for p in a.iterdir())
    assert names == sorted(p.name for p in b.iterdir())  # (a .NAME.*.part would show here)
    assert any(n.endswith(".h5") for n in names)
    for n in names:
        if not n.endswith(".h5"):
            assert (a / n).read_bytes() == (b / n).read_bytes(), n
            continue
        with h5py.File(a / n) as fa, h5py.File(b / n) as fb:
            keys = []
            fa.visit(keys.append)
            got = []
            fb.visit(got.append)
            assert keys == got, n
            for k in keys:
                if isinstance(fa[k], h5py.Dataset):
                    x, y = fa[k][()], fb[k][()]
                    assert x.dtype == y.dtype and x.shape == y.shape, (n, k)
                    assert np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), (n, k)
            assert dict(fa.attrs) == dict(fb.attrs), n


def _table(stdout: str, out: Path) -> str:
    return stdout.replace(str(out), "OUT")


def test_no_dask_without_the_options(walks, tmp_path):
    """pdr-run and pdr-eval in one process (no option, or --workers 0) do not import Dask."""
    code = (
        "import sys\n"
        "from pdr_core.cli import eval_cmd, run_cmd\n"
        "for cmd, args in ((run_cmd, [sys.argv[1], '--no-model', '-q', '--out-dir', sys.argv[2]]), (eval_cmd, [sys.argv[1], '--no-model', '-q', '--workers', '0'])):\n"
        "    try:\n"
        "        cmd(args)\n"
        "    except SystemExit as e:\n"
        "        assert not e.code, e.code\n"
        "print('DASK', sorted(m for m in sys.modules if m.split('.')[0] in ('dask', 'distributed')))\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "DASK_SCHEDULER_ADDRESS"}
    res = subprocess.run([sys.executable, "-c", code, str(walks / "walk0.h5"), str(tmp_path / "o")], capture_output=True, text=True, cwd=REPO, env=env, timeout=600)
    assert res.returncode == 0, res.stderr
    assert "DASK []" in res.stdout, res.stdout[-500:]


def test_workers_give_the_serial_outputs(walks, serial_run, cluster, tmp_path):
    """--workers 2 (a LocalCluster of its own) writes the files of the serial run, bit for bit, and prints its table;
    pdr-eval on an existing cluster gives the serial report, its per-dataset means included."""
    ser_out, ser = serial_run
    out = tmp_path / "dask"
    res = run_cli("pdr-run", walks, *FLAGS, "--workers", "2", "--out-dir", out)
    assert res.returncode == 0, res.stderr
    assert "Traceback" not in res.stderr and "error" not in res.stderr, res.stderr
    assert_same_outputs(ser_out, out)
    assert _table(res.stdout, out) == _table(ser.stdout, ser_out)
    assert sum(ln.startswith("| walk") for ln in res.stdout.splitlines()) == 4  # table rows

    cl, _ = cluster
    a = run_cli("pdr-eval", walks, "--batch", "2", "--format", "json")
    b = run_cli("pdr-eval", walks, "--batch", "2", "--format", "json", "--scheduler", cl.scheduler_address)
    assert a.returncode == 0 and b.returncode == 0, (a.stderr, b.stderr)
    assert a.stdout == b.stdout
    import json

    rep = json.loads(b.stdout)
    assert len(rep["recordings"]) == 4 * 5 and {m["method"] for m in rep["averages"]} == {"iekf", "inter", "still", "pdr", "ndi"}
    assert all(np.isfinite(m["ate"]) for m in rep["averages"])


def test_a_bad_recording_is_reported_and_skipped(walks, serial_run, cluster, tmp_path):
    """A corrupt file and a recording without a reference among good ones, on a cluster: one error line each, the
    others processed as in one process, exit 2."""
    cl, _ = cluster
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    for p in walks.glob("*.h5"):
        (mixed / p.name).symlink_to(p)
    (mixed / "broken.h5").write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 100)
    s, _ = simulate_walk(SimConfig(duration_s=20.0, n_turns=2, n_stops=0, seed=3))
    s.gt = None
    s.name = "noref"
    write_sequence(s, mixed / "noref.h5")

    out = tmp_path / "out"
    res = run_cli("pdr-run", mixed, *FLAGS, "--init", "auto", "--scheduler", cl.scheduler_address, "--out-dir", out)
    line = assert_clean_error(res, "broken.h5")
    assert "not an HDF5 file" in line
    assert len([ln for ln in res.stderr.splitlines() if "error:" in ln]) == 1, res.stderr
    assert sorted(p.name for p in out.glob("*.h5")) == ["noref.h5", "walk0.h5", "walk1.h5", "walk2.h5", "walk3.h5"]
    assert not list(out.glob(".*.part"))

    got = run_cli("pdr-eval", mixed, "--batch", "2", "--format", "json", "--scheduler", cl.scheduler_address)
    assert got.returncode == 2 and "Traceback" not in got.stderr, got.stderr
    errs = sorted(ln for ln in got.stderr.splitlines() if "error:" in ln)
    assert len(errs) == 2 and "broken.h5: not an HDF5 file" in errs[0] and "noref.h5: no reference to evaluate against" in errs[1], errs
    import json

    assert sorted({r["recording"] for r in json.loads(got.stdout)["recordings"]}) == ["walk0", "walk1", "walk2", "walk3"]


def test_a_killed_worker_has_its_recordings_run_again(walks, serial_run, cluster, tmp_path):
    """The worker writing an output is killed (SIGKILL) in the middle of the run: its tasks run again on a worker,
    the outputs are those of the serial run, complete, and no temporary file is left."""
    ser_out, _ = serial_run
    cl, client = cluster
    client.wait_for_workers(2, timeout=60)
    pids = client.run(os.getpid)
    out = tmp_path / "out"
    out.mkdir()
    cmd = [sys.executable, "-c", "from pdr_core.cli import run_cmd; run_cmd()", str(walks), *FLAGS, "--scheduler", cl.scheduler_address, "--out-dir", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    killed = None
    t0 = time.monotonic()
    try:
        while killed is None and proc.poll() is None and time.monotonic() - t0 < 300:
            parts = list(out.glob(".*.part"))  # an output being written: kill the worker that runs its task
            if not parts:
                time.sleep(0.005)
                continue
            stem = parts[0].name[1:].split(".")[0]  # .walkK.h5.XXXX.part
            k = int(stem.removeprefix("walk")) // 2  # the task of walk K: batches of 2, sorted by duration
            for w, keys in client.processing().items():
                if any(str(key).startswith("run_task-") and str(key).endswith(f"-{k}") for key in keys) and w in pids:
                    os.kill(pids[w], signal.SIGKILL)
                    killed = (w, parts[0].name)
                    break
        stdout, stderr = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert killed is not None, "no worker was caught writing an output"
    assert proc.returncode == 0, stderr
    assert "Traceback" not in stderr, stderr
    assert_same_outputs(ser_out, out)
    assert sum(ln.startswith("| walk") for ln in stdout.splitlines()) == 4  # table rows


def test_ctrl_c_cancels_cleanly(walks, tmp_path):
    """SIGINT to the command's process group (a terminal's Ctrl-C) while its local cluster works: one line, exit
    130, no temporary file, no worker process left."""
    out = tmp_path / "out"
    cmd = [sys.executable, "-c", "from pdr_core.cli import run_cmd; run_cmd()", str(walks), "--batch", "1", "--no-model", "--workers", "2", "--out-dir", str(out)]
    # SIGINT at its default in the command, as under a terminal: a shell that runs pytest in the background hands it
    # (and so the command) SIGINT ignored, and Python then installs no KeyboardInterrupt handler
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO, start_new_session=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    kids: list = []
    t0 = time.monotonic()
    try:
        while proc.poll() is None and time.monotonic() - t0 < 300:
            kids = psutil.Process(proc.pid).children(recursive=True)
            if out.exists() and any(out.iterdir()):  # the workers are at it
                break
            time.sleep(0.02)
        assert proc.poll() is None, "finished before it could be interrupted"
        os.killpg(proc.pid, signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130, stderr
    assert stderr.strip().splitlines() == ["pdr-run: error: interrupted"], stderr
    assert not list(out.glob(".*.part"))
    for name in os.listdir(out):  # what was written is complete
        with h5py.File(out / name) as fh:
            assert fh.attrs["status"] == "ok"
    time.sleep(1.0)
    assert len(kids) >= 2
    assert not [k for k in kids if k.is_running() and k.status() != psutil.STATUS_ZOMBIE]


def test_an_address_that_does_not_answer(walks, tmp_path):
    """No scheduler there: one line naming the address and exit 2 after the connect timeout, not a hang; the same
    from $DASK_SCHEDULER_ADDRESS; a malformed address and --workers with --scheduler are usage errors."""
    import socket

    with socket.socket() as s:  # a port where nothing listens
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    addr = f"tcp://127.0.0.1:{port}"
    res = run_cli("pdr-run", walks / "walk0.h5", "--no-model", "--scheduler", addr, "--out-dir", tmp_path / "o", timeout=120)
    line = assert_clean_error(res, addr)
    assert "no Dask scheduler answers there within 5 s" in line
    assert len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())

    # $DASK_SCHEDULER_ADDRESS is the default address (here a malformed one: refused at once)
    code = "from pdr_core.cli import eval_cmd; eval_cmd()"
    env = {**os.environ, "DASK_SCHEDULER_ADDRESS": "nowhere"}
    res = subprocess.run([sys.executable, "-c", code, str(walks / "walk0.h5"), "--no-model"], capture_output=True, text=True, cwd=REPO, env=env, timeout=120)
    assert_clean_error(res, "nowhere: not a Dask scheduler address")
    assert len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert_clean_error(run_cli("pdr-eval", walks / "walk0.h5", "--workers", "2", "--scheduler", addr), "--workers and --scheduler exclude each other")


def test_raw_recordings_import_and_run_on_a_cluster(raw_data_dir, cluster, tmp_path):
    """pdr-import on a cluster writes the files of the serial import; pdr-run on the raw recordings (each imported
    by the worker that runs it) gives the serial results."""
    cl, _ = cluster
    src = raw_data_dir / "xyz10-indoor" / "data" / "site1" / "B1" / "path_data_files"
    if not src.is_dir():
        pytest.skip(f"{src} not in the development data")
    smallest = sorted(src.glob("*.txt"), key=lambda p: p.stat().st_size)[:3]
    raw = tmp_path / "raw" / "site1" / "B1" / "path_data_files"
    raw.mkdir(parents=True)
    for p in smallest:
        (raw / p.name).symlink_to(p)
    a = run_cli("pdr-import", "xyz10", tmp_path / "raw", tmp_path / "imp_a", "-q")
    b = run_cli("pdr-import", "xyz10", tmp_path / "raw", tmp_path / "imp_b", "-q", "--scheduler", cl.scheduler_address)
    assert a.returncode == 0 and b.returncode == 0, (a.stderr, b.stderr)
    assert len(list((tmp_path / "imp_a").glob("*.h5"))) == 3
    assert_same_outputs(tmp_path / "imp_a", tmp_path / "imp_b")
    # an existing output is refused before any task (a task run again after a worker died overwrites)
    again = run_cli("pdr-import", "xyz10", tmp_path / "raw", tmp_path / "imp_b", "-q", "--scheduler", cl.scheduler_address)
    assert again.returncode == 2 and again.stderr.count("exists (use --force to overwrite)") == 3, again.stderr

    a = run_cli("pdr-run", tmp_path / "raw", "--no-model", "--batch", "2", "--out-dir", tmp_path / "run_a")
    b = run_cli("pdr-run", tmp_path / "raw", "--no-model", "--batch", "2", "--out-dir", tmp_path / "run_b", "--scheduler", cl.scheduler_address)
    assert a.returncode == 0 and b.returncode == 0, (a.stderr, b.stderr)
    assert_same_outputs(tmp_path / "run_a", tmp_path / "run_b")
    assert _table(a.stdout, tmp_path / "run_a") == _table(b.stdout, tmp_path / "run_b")


def test_a_lost_task_is_one_error_line_per_recording(monkeypatch):
    """A task whose workers all died (Dask's KilledWorker): each of its recordings gets an error line and counts."""
    from pdr_core.pipeline.tasks import run_tasks
    from pdr_core.pipeline.cluster import Lost

    class Fake:
        def map(self, fn, tasks):
            yield 0, Lost("its worker died each time it ran it")

    lines = []
    reps = list(run_tasks(Fake(), None, [("job", "batch", ["a.h5", "b.h5"], {})], lambda t: t[2], None, "pdr-run", echo=lines.append))
    assert reps[0].failures == 2 and reps[0].n == 2
    assert lines == ["pdr-run: error: a.h5: its worker died each time it ran it; skipped", "pdr-run: error: b.h5: its worker died each time it ran it; skipped"]


def test_train_validation_runs_on_the_cluster(walks, cluster):
    """pdr-train's validation runs of the NumPy filter (learned and constant adapter on whole recordings) on a
    cluster: the numbers of the run in this process, bit for bit."""
    from pdr_core.pipeline.inputs import load_config
    from pdr_core.pipeline.cluster import DaskExecutor
    from pdr_learn import data as D
    from pdr_learn.train import compare_on_validation

    cfg = load_config(None, None, "paper")
    val = D.load_recordings([walks / "walk0.h5", walks / "walk1.h5"], cfg, "linear")
    model = REPO / "models" / "paper.onnx"
    serial = compare_on_validation(model, val, cfg)
    _, client = cluster
    on_cluster = compare_on_validation(model, val, cfg, executor=DaskExecutor(client))
    assert [r["recording"] for r in serial] == ["walk0", "walk1"]
    assert on_cluster == serial
    assert all(np.isfinite(r["learned_ate"]) and np.isfinite(r["constant_ate"]) for r in serial)


def test_a_task_bad_input_error_reaches_the_command(cluster):
    """An InputError raised on a worker (a model the workers do not see) comes back as itself: one line, exit 2."""
    from pdr_core.errors import InputError
    from pdr_core.pipeline.cluster import DaskExecutor, cached_adapter

    _, client = cluster
    with pytest.raises(InputError) as e:
        list(DaskExecutor(client).map(cached_adapter, [("/nonexistent/model.onnx",)]))
    assert e.value.path == "/nonexistent/model.onnx" and e.value.problem.startswith("no such model file")


@pytest.mark.slow
def test_reports_on_a_cluster(walks, cluster, tmp_path):
    """pdr-run --report and pdr-eval --report on a cluster: the workers write the pages of the serial run, and
    pdr-eval's index (written by the command from the gathered rows) links every recording's page."""
    cl, _ = cluster
    for d, extra in (("serial", ()), ("dask", ("--scheduler", cl.scheduler_address))):
        res = run_cli("pdr-run", walks, "--batch", "2", "--report", "-q", "--out-dir", tmp_path / d / "run", *extra)
        assert res.returncode == 0, res.stderr
        res = run_cli("pdr-eval", walks, "--batch", "2", "--report", tmp_path / d / "eval", "-q", *extra)
        assert res.returncode == 0, res.stderr
    for sub in ("run", "eval"):
        a, b = tmp_path / "serial" / sub, tmp_path / "dask" / sub
        names = sorted(p.name for p in a.iterdir())
        assert names == sorted(p.name for p in b.iterdir())
        pages = [n for n in names if n.endswith(".html")]
        assert len(pages) == (4 if sub == "run" else 5), names
        for n in pages:
            assert (a / n).read_text() == (b / n).read_text(), (sub, n)
    index = (tmp_path / "dask" / "eval" / "index.html").read_text()
    assert all(f'<a href="walk{i}.html">walk{i}</a>' in index for i in range(4))
