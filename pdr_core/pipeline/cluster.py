"""The commands' tasks run in this process or on a Dask cluster (dask.distributed), with the same results.

``pdr-import``, ``pdr-run`` and ``pdr-eval`` cut their work into tasks: one per recording to import, one per batch of
short recordings that the filter runs in lockstep, one per long recording that it streams. An executor runs them:

- :class:`InProcess` here, one after another (the default: Dask is not even imported);
- :class:`DaskExecutor` on a ``dask.distributed`` cluster: a ``LocalCluster`` of N single-threaded worker processes
  (``--workers N``) or an existing scheduler (``--scheduler ADDRESS``, or ``$DASK_SCHEDULER_ADDRESS``), for example
  one started by ``dask-jobqueue`` on an HPC queue or by a Kubernetes deployer (``docs/cluster.md``).

A task carries file paths and a few settings, never recordings or estimates: the worker reads its own inputs, loads
the model once (:func:`cached_adapter`), writes its own outputs atomically and sends back only its small report (the
table's rows, the metrics, its error lines). The tasks are the same in both executors, so are the outputs, bit for
bit. A worker that dies has its tasks run again on another (the scheduler tries a task on up to
``distributed.scheduler.allowed-failures`` + 1 workers, 4 by default; after that :class:`Lost`); an output is
complete or absent, never partial (the sinks write to a temporary name and rename it,
:func:`pdr_core.io.sinks.remove_partial_outputs` removes the temporary files of a killed worker).
"""

from __future__ import annotations

import contextlib
import os
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

from pdr_core.about import __version__, install_hint
from pdr_core.errors import InputError
from pdr_core.io.sinks import remove_partial_outputs
from pdr_core.model.adapter import ONNX_THREADS, ConstantAdapter, OnnxAdapter

ENV_ADDRESS = "DASK_SCHEDULER_ADDRESS"  # the scheduler used when --scheduler is not given (and --workers is not)
CONNECT_TIMEOUT_S = 5.0  # an address that does not answer within this is an error, not a hang
WORKERS_TIMEOUT_S = 10.0  # a scheduler with no worker after this is an error
DASK_MISSING = f"--workers and --scheduler need Dask: {install_hint('dask')} (dask[distributed])"


@dataclass(frozen=True)
class Lost:
    """A task whose workers died every time it was tried (``reason``: what to tell about it)."""

    reason: str


class InProcess:
    """The tasks run in this process, one after another, in the order given."""

    remote = False

    def map(self, fn: Callable, tasks: Sequence[tuple]) -> Iterator[tuple[int, Any]]:
        """``(i, fn(*tasks[i]))`` for each task, as it completes."""
        for i, args in enumerate(tasks):
            yield i, fn(*args)

    def where(self, path: "str | os.PathLike[str]") -> Path:
        """A path as the tasks see it: here, as given."""
        return Path(path)

    def expect_outputs(self, paths) -> None:
        """(Nothing to do here: a task interrupted in this process removes its own temporary files.)"""

    def close(self) -> None:
        pass

    def __enter__(self) -> "InProcess":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class DaskExecutor:
    """Tasks on a dask.distributed cluster: ``client`` connected to it, ``cluster`` the LocalCluster this process
    started (None for an existing scheduler, whose workers may run elsewhere: paths are then made absolute)."""

    def __init__(self, client, cluster=None, address: str | None = None) -> None:
        self.client = client
        self.cluster = cluster
        self.address = address
        self.remote = cluster is None
        self._outputs: list[Path] = []

    def where(self, path: "str | os.PathLike[str]") -> Path:
        """A path as the workers see it: as given for a local cluster (its workers share this process's working
        folder), absolute for an existing scheduler (the same file system is assumed, not the same folder)."""
        return Path(os.path.abspath(path)) if self.remote else Path(path)

    def map(self, fn: Callable, tasks: Sequence[tuple]) -> Iterator[tuple[int, Any]]:
        """Submit ``fn(*task)`` for every task (earlier ones first) and yield ``(i, result)`` as they complete; a task
        that killed its workers yields :class:`Lost`. Stopping the iteration (an error, Ctrl-C) cancels the rest."""
        from distributed import KilledWorker, as_completed

        if not tasks:
            return
        tag = uuid.uuid4().hex[:10]
        keys = [f"{getattr(fn, '__name__', 'task')}-{tag}-{i}" for i in range(len(tasks))]
        futures = self.client.map(_apply, [fn] * len(tasks), list(tasks), key=keys, pure=False)
        index = {f.key: i for i, f in enumerate(futures)}
        try:
            for fut in as_completed(futures, loop=self.client.loop):
                i = index[fut.key]
                if fut.status == "error":
                    exc = fut.exception()
                    if isinstance(exc, KilledWorker):
                        yield i, Lost("its worker died each time it ran it (out of memory? see the workers' logs)")
                        continue
                    fut.result()  # raises the task's own error, with its traceback
                if fut.status == "cancelled":
                    raise InputError(self.address, "the Dask scheduler went away or cancelled the tasks")
                res = fut.result()
                fut.release()
                yield i, res
        finally:
            pending = [f for f in futures if not f.done()]
            if pending:
                with contextlib.suppress(Exception):
                    self.client.cancel(pending, force=True)

    def expect_outputs(self, paths) -> None:
        """Output files (as this process sees them) that the tasks write: :meth:`close` removes the temporary files
        that a killed worker left beside them (:func:`pdr_core.io.sinks.remove_partial_outputs`)."""
        self._outputs.extend(Path(p) for p in paths)

    def close(self) -> None:
        """Cancel what is left, close the client (and the local cluster, its workers with it), then remove the
        temporary files of killed writers beside the expected outputs. On an existing cluster a task already
        running when the tasks were cancelled (Ctrl-C) may still be writing: its output is then absent, not partial."""

        with contextlib.suppress(Exception):
            self.client.close(timeout=5)
        if self.cluster is not None:
            with contextlib.suppress(Exception):
                self.cluster.close(timeout=5)
        if self._outputs:
            remove_partial_outputs(self._outputs)
            self._outputs = []

    def __enter__(self) -> "DaskExecutor":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _apply(fn: Callable, args: tuple) -> Any:
    return fn(*args)


def open_executor(workers: int | None = None, scheduler: str | None = None) -> "InProcess | DaskExecutor":
    """The executor of the commands' ``--workers`` / ``--scheduler`` options.

    Neither (and no ``$DASK_SCHEDULER_ADDRESS``), or ``workers`` 0: :class:`InProcess`, without importing Dask.
    ``workers`` N >= 1: a ``LocalCluster`` of N single-threaded worker processes, closed with the executor.
    ``scheduler``: connect to it (an :class:`InputError` naming it when it does not answer within
    :data:`CONNECT_TIMEOUT_S`, has no worker, or its workers cannot run pdr).
    """
    if workers is not None and scheduler:
        raise InputError(None, "--workers and --scheduler exclude each other")
    if workers is not None and workers < 0:
        raise InputError(None, f"--workers must be 0 or more, not {workers}")
    if workers == 0:
        return InProcess()
    if workers is None and not scheduler:
        scheduler = os.environ.get(ENV_ADDRESS) or None
        if not scheduler:
            return InProcess()
    try:
        import distributed  # noqa: F401
    except ImportError:
        raise InputError(None, DASK_MISSING) from None
    if workers is not None:
        return _local_cluster(workers)
    return _connect(scheduler)


def _quiet_dask_logs() -> None:
    """Dask's own log lines (a worker restarted, a slow close) stay off the commands' stderr, which holds one line
    per problem; ``PDR_DEBUG=1`` keeps them."""
    import logging

    if not os.environ.get("PDR_DEBUG"):
        for name in ("distributed", "bokeh", "tornado"):
            logging.getLogger(name).setLevel(logging.ERROR)


# the environment of a local cluster's worker processes: one thread for NumPy's BLAS (as Dask's default), but not Dask's
# default MALLOC_TRIM_THRESHOLD_=65536, which turns off glibc's adaptive mmap threshold: every large temporary array
# is then mapped and unmapped, and pdr-import took twice its CPU time (half of it in the kernel) on the workers
WORKER_ENVIRON = {"OMP_NUM_THREADS": 1, "MKL_NUM_THREADS": 1, "OPENBLAS_NUM_THREADS": 1}


def _local_cluster(n: int) -> DaskExecutor:
    import signal
    import warnings

    import dask
    from distributed import Client, LocalCluster

    _quiet_dask_logs()
    # Ctrl-C is the command's to handle: the workers ignore SIGINT (set here while they start, inherited; and by the
    # preload on every worker started later, e.g. after one died), so a terminal's Ctrl-C reaches only this process.
    # (A Ctrl-C during these first seconds is therefore not seen; one after them is.)
    old = signal.getsignal(signal.SIGINT)
    with contextlib.suppress(ValueError):
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with warnings.catch_warnings(), dask.config.set({"distributed.nanny.pre-spawn-environ": WORKER_ENVIRON}):
            # the scheduler's small HTTP server (health checks; no dashboard) moves off a port in use, with a warning
            warnings.filterwarnings("ignore", message="Port .* is already in use")
            cluster = LocalCluster(
                n_workers=n,
                threads_per_worker=1,
                processes=True,
                dashboard_address=None,
                silence_logs=False if os.environ.get("PDR_DEBUG") else 50,  # logging.CRITICAL
                preload=[__name__],
            )
    finally:
        with contextlib.suppress(ValueError, TypeError):
            signal.signal(signal.SIGINT, old)
    _quiet_dask_logs()
    return DaskExecutor(Client(cluster, set_as_default=False), cluster)


def dask_setup(worker) -> None:
    """Dask preload (:func:`_local_cluster`'s workers): a worker of a local cluster ignores SIGINT."""
    import signal

    with contextlib.suppress(ValueError):  # not the main thread: nothing to do
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def _probe(address: str, timeout_s: float) -> None:
    """Open and close one connection to ``address`` with Dask's own comm layer (its handshake included), in a thread
    of its own (this process may already run an event loop); raises what the connection raised."""
    import asyncio
    import threading

    from distributed.comm import connect

    async def go():
        comm = await connect(address, timeout=timeout_s)
        await comm.close()

    err: list[BaseException] = []

    def run():
        try:
            asyncio.run(go())
        except BaseException as e:  # noqa: BLE001 - handed to the caller
            err.append(e)

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(timeout_s + 5.0)
    if t.is_alive():
        raise OSError(f"Timed out trying to connect to {address} after {timeout_s:g} s")
    if err:
        raise err[0]


def _connect(address: str) -> DaskExecutor:
    from distributed import Client

    _quiet_dask_logs()
    try:
        # first a bare connection: a failed Client leaves an object whose clean-up prints a traceback seconds later
        _probe(address, CONNECT_TIMEOUT_S)
        client = Client(address, timeout=CONNECT_TIMEOUT_S, set_as_default=False)
    except ValueError as e:
        raise InputError(address, f"not a Dask scheduler address ({e}; e.g. tcp://host:8786)") from None
    except Exception as e:  # noqa: BLE001 - OSError (refused, timed out), or garbage from something else listening
        if isinstance(e, OSError) and "Timed out" in str(e):
            why = f"no Dask scheduler answers there within {CONNECT_TIMEOUT_S:g} s (is it running? is the address right?)"
        else:
            why = f"does not answer as a Dask scheduler ({type(e).__name__}: {str(e).splitlines()[0][:120] if str(e) else ''})"
        raise InputError(address, why) from None
    ex = DaskExecutor(client, None, address)
    try:
        try:
            client.wait_for_workers(1, timeout=WORKERS_TIMEOUT_S)
        except Exception:  # noqa: BLE001 - TimeoutError, or the scheduler went away
            raise InputError(address, f"the Dask scheduler has no worker (none joined within {WORKERS_TIMEOUT_S:g} s)") from None
        try:
            version = client.submit(_pdr_version, pure=False).result(timeout=60)
        except Exception as e:  # noqa: BLE001 - the function cannot be unpickled there: no pdr_core
            raise InputError(address, f"the workers cannot run pdr ({type(e).__name__}: {str(e)[:120]}); install the same pdr on them") from None

        if version != __version__:
            raise InputError(address, f"the workers run pdr {version}, this is {__version__}; install the same version on them")
    except BaseException:
        ex.close()
        raise
    return ex


def _pdr_version() -> str:

    return __version__


# --- the model, once per worker ----------------------------------------------------------------------------------

_ADAPTERS: dict[tuple, Any] = {}
_ADAPTERS_MAX = 4


def cached_adapter(model: "str | os.PathLike[str] | None", threads: int | None = ONNX_THREADS):
    """The adapter of ``model`` (None: the constant adapter), loaded once per process and kept for the next tasks
    (keyed by the file's path, size and modification time: a rewritten model is loaded again). ``threads``:
    onnxruntime's intra-op threads (:data:`~pdr_core.model.adapter.ONNX_THREADS`, one; None: onnxruntime's own
    default; its results do not depend on it)."""

    if model is None:
        return ConstantAdapter()
    p = Path(model)
    try:
        st = p.stat()
        key = (str(p.resolve()), st.st_size, st.st_mtime_ns, threads)
    except OSError:
        raise InputError(p, "no such model file (the workers must see it at the same path)") from None
    ad = _ADAPTERS.get(key)
    if ad is None:
        ad = OnnxAdapter(p, threads=threads)
        if len(_ADAPTERS) >= _ADAPTERS_MAX:
            _ADAPTERS.pop(next(iter(_ADAPTERS)))
        _ADAPTERS[key] = ad
    return ad


def model_of(adapter) -> str | None:
    """The model file of an adapter (None for the constant adapter): what a task names to load it again."""
    p = getattr(adapter, "path", None)
    return None if p is None else str(p)
