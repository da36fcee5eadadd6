"""Seeds in parallel: ``tasai bench NAME --seeds 0-39 --workers N`` (a local process pool) or
``--scheduler tcp://HOST:PORT`` (a Dask distributed cluster; the ``dask`` extra).

A benchmark that can spread its runs sets ``PARALLEL_SEEDS = True`` and sends its per-run work through
:func:`run_map`: a list of ``(fn, args)`` tasks, each one independent run (one policy, one seed), answered in
the order given.  ``fn`` is a module-level function (it is pickled by reference); what it returns is plain
data (rows, histories, events), and the benchmark computes its metrics, notes and summaries from those in
the calling process exactly as the serial path does.  Nothing about a run's randomness changes: each run
builds its own :class:`tasai.run.streams.RunStreams` from its seed (the ``SeedSequence.spawn()`` children
the serial run makes), and no generator is shared between runs, so the results are the serial run's in
every figure but the timings (``tests/test_bench_parallel.py`` checks serial, ``--workers 2`` and a Dask
``LocalCluster``).

Each worker pins BLAS to one thread (the ``*_NUM_THREADS`` variables for the process and
``threadpoolctl.threadpool_limits(1)`` around every task), so N workers use N cores, not N x the BLAS pool.

Workers of a Dask cluster must run the same tasai: before the first task every worker's code fingerprint
(a hash of the ``tasai`` and ``tasai_plugins`` sources) is compared with this process's, and a mismatch is
an error naming the workers (results from other code would not be these results).
"""
from __future__ import annotations

import contextlib
import contextvars
import hashlib
import os
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

from tasai.errors import UsageError

BLAS_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def pin_blas() -> None:
    """One BLAS/OpenMP thread in this process (environment for anything it starts, threadpoolctl for the
    libraries already loaded)."""
    for v in BLAS_VARS:
        os.environ[v] = "1"
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:          # the variables alone still pin a freshly spawned worker (set before numpy)
        return
    threadpool_limits(1)


def blas_threads() -> int:
    """The largest thread count of the BLAS/OpenMP pools loaded in this process (1 when pinned)."""
    from threadpoolctl import threadpool_info
    return max([int(p.get("num_threads", 1)) for p in threadpool_info()] or [1])


def _pinned(fn: Callable, args: tuple) -> Any:
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return fn(*args)
    with threadpool_limits(1):
        return fn(*args)


def code_fingerprint() -> str:
    """sha256 over the sources of ``tasai`` and ``tasai_plugins`` (paths relative to each package)."""
    import tasai
    import tasai_plugins
    h = hashlib.sha256()
    for pkg in (tasai, tasai_plugins):
        root = Path(pkg.__file__).resolve().parent
        for p in sorted(root.rglob("*")):
            if p.suffix in (".py", ".j2", ".toml") and "__pycache__" not in p.parts:
                h.update(f"{pkg.__name__}/{p.relative_to(root).as_posix()}\0".encode())
                h.update(p.read_bytes())
    return h.hexdigest()


class Serial:
    """Every task in this process, in order (the default)."""
    workers = 1

    def describe(self) -> dict[str, Any]:
        return {"mode": "serial", "workers": 1}

    def map(self, tasks: Sequence[tuple[Callable, tuple]]) -> Iterator[Any]:
        for fn, args in tasks:
            yield fn(*args)

    def close(self) -> None:
        pass


class LocalPool:
    """A pool of ``workers`` fresh processes (``spawn``: no state inherited from this one), BLAS pinned."""

    def __init__(self, workers: int):
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor
        self.workers = int(workers)
        saved = {v: os.environ.get(v) for v in BLAS_VARS}
        for v in BLAS_VARS:            # a spawned child reads these before it imports numpy
            os.environ[v] = "1"
        try:
            self._ex = ProcessPoolExecutor(max_workers=self.workers, mp_context=mp.get_context("spawn"),
                                           initializer=pin_blas)
            # start the workers now, while the variables are set
            list(self._ex.map(_noop, range(self.workers)))
        finally:
            for v, val in saved.items():
                if val is None:
                    os.environ.pop(v, None)
                else:
                    os.environ[v] = val

    def describe(self) -> dict[str, Any]:
        return {"mode": "process pool", "workers": self.workers, "blas_threads_per_worker": 1}

    def map(self, tasks: Sequence[tuple[Callable, tuple]]) -> Iterator[Any]:
        futs = [self._ex.submit(_pinned, fn, args) for fn, args in tasks]
        for f in futs:
            yield f.result()

    def close(self) -> None:
        self._ex.shutdown(wait=True, cancel_futures=True)


def _noop(_):
    return None


def _worker_fingerprint() -> str:
    return code_fingerprint()


class DaskPool:
    """Tasks on a Dask distributed cluster (``address``: its scheduler, e.g. ``tcp://host:8786``)."""

    def __init__(self, address: str):
        try:
            from distributed import Client
        except ImportError:
            raise UsageError("--scheduler needs Dask distributed, which is not installed: "
                             "pip install 'tasai[dask]'") from None
        self.address = address
        try:
            self._client = Client(address, set_as_default=False, timeout="20s")
        except (OSError, TimeoutError) as exc:
            raise UsageError(f"--scheduler {address}: cannot reach the Dask scheduler ({exc})") from None
        info = self._client.scheduler_info()
        self.workers = len(info.get("workers", {}))
        if self.workers == 0:
            self._client.close()
            raise UsageError(f"--scheduler {address}: the cluster has no workers")
        mine = code_fingerprint()
        theirs = self._client.run(_worker_fingerprint)
        bad = sorted(w for w, fp in theirs.items() if fp != mine)
        if bad:
            self._client.close()
            raise UsageError(f"--scheduler {address}: worker(s) {', '.join(bad)} run different tasai code than this "
                             f"process (code fingerprint differs); install the same commit on every worker")
        self._client.run(pin_blas)
        self.threads = sum(int(w.get("nthreads", 1)) for w in info["workers"].values())

    def describe(self) -> dict[str, Any]:
        return {"mode": "dask distributed", "scheduler": self.address, "workers": self.workers,
                "threads": self.threads, "blas_threads_per_worker": 1}

    def map(self, tasks: Sequence[tuple[Callable, tuple]]) -> Iterator[Any]:
        futs = [self._client.submit(_pinned, fn, args, pure=False) for fn, args in tasks]
        for f in futs:
            yield f.result()

    def close(self) -> None:
        self._client.close()


_CURRENT: contextvars.ContextVar = contextvars.ContextVar("tasai_bench_pool", default=None)


def make_pool(workers: int | None = None, scheduler: str | None = None):
    if scheduler and workers not in (None, 1):
        raise UsageError("--workers and --scheduler exclude each other (the cluster's workers are its own)")
    if scheduler:
        return DaskPool(scheduler)
    if workers is None or int(workers) == 1:
        return Serial()
    if int(workers) < 1:
        raise UsageError(f"--workers {workers}: need at least 1")
    return LocalPool(int(workers))


@contextlib.contextmanager
def using(pool) -> Iterator[Any]:
    """Make ``pool`` the one :func:`run_map` sends tasks to (and close it at the end)."""
    token = _CURRENT.set(pool)
    try:
        yield pool
    finally:
        _CURRENT.reset(token)
        pool.close()


def current():
    return _CURRENT.get() or Serial()


def run_map(tasks: Sequence[tuple[Callable, tuple]]) -> Iterator[Any]:
    """The results of ``tasks`` (``(fn, args)`` pairs), in order, from the active pool (serial by default)."""
    return current().map(list(tasks))


#: run keys that are timings (they differ between a serial and a parallel run; nothing else may)
TIMING_KEYS = ("wall_s", "llm_s_per_decision")


def figures(doc: dict[str, Any]) -> dict[str, Any]:
    """A result document without its timings and its provenance (date, wall time, how the seeds were run):
    what must be identical between a serial and a parallel run."""
    import json
    from tasai.data.runlog import _json_default
    d = json.loads(json.dumps(doc, default=_json_default))
    d.pop("provenance", None)
    for r in d.get("runs", []):
        for k in TIMING_KEYS:
            r.pop(k, None)
    for s in d.get("summary", {}).values():
        for k in TIMING_KEYS:
            s.pop(k, None)
    return d
