"""Where a batch's tasks run: local worker processes, or a Dask cluster.

Both executors take the same task function and its argument tuples and
yield a :class:`TaskResult` per task as it finishes, in completion order.
A worker process that dies (killed, out of memory, a crash in native code)
fails none of the batch by itself: the tasks it was running are run once
more in a fresh process (locally: each alone in a new pool, so that a task
that kills its worker cannot take an innocent neighbour down twice; on
Dask: the scheduler reruns them on another worker). A task whose worker
dies on the retry too is reported as failed.

Every worker runs one task at a time with BLAS on one thread (the pool's
processes are spawned with the thread variables set; a Dask
``LocalCluster`` gets one thread per worker).
"""

from __future__ import annotations

import contextlib
import importlib
import logging
import os
import sys
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any

from .errors import InputError

#: Variables that keep every worker's BLAS and OpenMP on one thread (set before the workers start).
THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")

#: What a task is told when its worker died on both attempts.
DIED_TWICE = "its worker process died twice (out of memory, or killed?)"


@dataclass
class TaskResult:
    """One finished task: ``index`` into the items given, its ``value`` or one ``error`` line."""

    index: int
    value: Any = None
    error: str | None = None


def pin_worker_threads() -> None:
    """One BLAS / OpenMP thread in every process started from here on (unless the user set them)."""
    for var in THREAD_VARIABLES:
        os.environ.setdefault(var, "1")


class LocalExecutor:
    """Tasks on local worker processes (``spawn``: nothing inherited but the arguments).

    At most ``workers`` tasks are submitted at a time, so a task whose
    future fails with a broken pool was running (not merely queued); the
    workers end with this process, however it ends. With
    ``tasks_per_worker`` > 0 (Python 3.11+) a worker process is replaced
    after that many tasks, so what the native libraries of a long batch
    fragment or keep is given back and a worker's memory stays bounded.
    """

    def __init__(self, workers: int, tasks_per_worker: int = 0) -> None:
        self.workers = max(1, workers)
        self.tasks_per_worker = tasks_per_worker if sys.version_info >= (3, 11) else 0
        self._pool = None

    def __enter__(self) -> LocalExecutor:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self._stop(kill=exc_info[0] is not None)

    def _new_pool(self, workers: int):
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        self._stop(kill=True)
        pin_worker_threads()
        recycle = {"max_tasks_per_child": self.tasks_per_worker} if self.tasks_per_worker else {}
        self._pool = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                         initializer=_worker_start, initargs=(os.getpid(),), **recycle)
        return self._pool

    def _stop(self, kill: bool) -> None:
        if self._pool is None:
            return
        if kill:  # stop, not wait for, running tasks
            for process in list((getattr(self._pool, "_processes", None) or {}).values()):
                process.kill()
        self._pool.shutdown(wait=not kill, cancel_futures=True)
        self._pool = None

    def run(self, task: Callable, items: Iterable[tuple]) -> Iterator[TaskResult]:
        from concurrent.futures import FIRST_COMPLETED, wait
        from concurrent.futures.process import BrokenProcessPool

        queue = deque(enumerate(items))
        suspects: list[tuple[int, tuple]] = []
        while queue:
            pool = self._new_pool(min(self.workers, len(queue)))
            running: dict = {}
            broken = False
            while queue or running:
                while queue and not broken and len(running) < self.workers:
                    index, args = queue.popleft()
                    running[pool.submit(task, *args)] = (index, args)
                if not running:
                    break
                done, _ = wait(running, return_when=FIRST_COMPLETED)
                for future in done:
                    index, args = running.pop(future)
                    try:
                        yield TaskResult(index, future.result())
                    except BrokenProcessPool:
                        suspects.append((index, args))
                        broken = True
                    except Exception as exc:  # noqa: BLE001 - e.g. arguments that cannot be pickled
                        yield TaskResult(index, error=f"internal error: {type(exc).__name__}: {exc}")
        for index, args in suspects:  # each alone in a fresh process
            pool = self._new_pool(1)
            try:
                yield TaskResult(index, pool.submit(task, *args).result())
            except BrokenProcessPool:
                yield TaskResult(index, error=DIED_TWICE)
            except Exception as exc:  # noqa: BLE001
                yield TaskResult(index, error=f"internal error: {type(exc).__name__}: {exc}")


def _worker_start(parent_pid: int) -> None:
    """A local worker's set-up: end with the parent, however it ends."""
    from .parallel import die_with_parent

    die_with_parent(parent_pid)


class DaskExecutor:
    """Tasks on a Dask cluster: a scheduler's address (or scheduler file), a cluster class
    (``dask_jobqueue.SLURMCluster``, ...) started here and scaled to ``jobs`` workers, or
    without either a ``LocalCluster`` of ``jobs`` worker processes with one thread each.

    Results come back with :func:`distributed.as_completed`. A worker that
    dies has its task rerun elsewhere by the scheduler; a ``LocalCluster``
    (or a cluster class) started here allows one such retry per task
    (``distributed.scheduler.allowed-failures``); a remote scheduler's own
    setting applies to it.
    """

    def __init__(self, workers: int, scheduler: str | None = None, cluster: str | None = None,
                 cluster_options: dict | None = None) -> None:
        try:
            import dask
            from distributed import Client, LocalCluster
        except ImportError:
            raise InputError("run.executor dask needs dask and distributed: pip install 'scanmatch[cluster]'") \
                from None
        logging.getLogger("distributed").setLevel(logging.WARNING)
        self._cluster = None
        self._exit = contextlib.ExitStack()
        if scheduler:
            kind = "scheduler_file" if scheduler.endswith(".json") else "address"
            try:
                self.client = Client(**{kind: scheduler}, timeout="30s")
            except (OSError, TimeoutError, ValueError) as exc:
                raise InputError(f"run.scheduler {scheduler}: cannot connect ({exc})") from None
            return
        # One task per worker thread at a time: a worker's death then makes only the task it was running
        # suspect (queued ones would count a failure too), and that task gets one retry.
        self._exit.enter_context(dask.config.set({"distributed.scheduler.allowed-failures": 1,
                                                  "distributed.scheduler.worker-saturation": 1.0}))
        pin_worker_threads()
        if cluster:
            self._cluster = _cluster_class(cluster)(**(cluster_options or {}))
            self._cluster.scale(workers)
        else:
            self._cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                         dashboard_address=None, **(cluster_options or {}))
        self.client = Client(self._cluster)

    def __enter__(self) -> DaskExecutor:
        return self

    def __exit__(self, *exc_info: object) -> None:
        with contextlib.suppress(Exception):  # a cluster already gone has nothing to close
            self.client.close()
        if self._cluster is not None:
            with contextlib.suppress(Exception):
                self._cluster.close()
        self._exit.close()

    def run(self, task: Callable, items: Iterable[tuple]) -> Iterator[TaskResult]:
        from distributed import as_completed

        futures = {self.client.submit(task, *args, pure=False): index for index, args in enumerate(items)}
        try:
            for future in as_completed(futures):
                index = futures[future]
                try:
                    yield TaskResult(index, future.result())
                except Exception as exc:  # noqa: BLE001 - KilledWorker, or the task's own failure
                    if type(exc).__name__ == "KilledWorker":
                        yield TaskResult(index, error=DIED_TWICE)
                    else:
                        yield TaskResult(index, error=f"internal error: {type(exc).__name__}: {exc}")
                future.release()
        finally:
            self.client.cancel(list(futures))


def _cluster_class(dotted: str) -> type:
    """The class a dotted name (``dask_jobqueue.SLURMCluster``) names."""
    module, _, name = dotted.rpartition(".")
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError, ValueError):
        raise InputError(f"run.cluster {dotted}: no such class (is its package installed? dask_jobqueue for "
                         f"SLURMCluster or PBSCluster)") from None


def make_executor(run_config: Any, n_tasks: int) -> LocalExecutor | DaskExecutor:
    """The executor ``run_config`` (the pipeline's ``run`` section) asks for, sized for ``n_tasks``.

    ``run.jobs`` is the number of workers; 0 means the CPUs this process may
    use (:func:`scanmatch.parallel.usable_cpu_count`).
    """
    from .parallel import usable_cpu_count

    workers = min(run_config.jobs or usable_cpu_count(), max(1, n_tasks))
    if run_config.executor == "dask":
        return DaskExecutor(workers, run_config.scheduler, run_config.cluster, run_config.cluster_options)
    return LocalExecutor(workers, run_config.worker_scans)
