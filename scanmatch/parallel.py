"""Side jobs on the second core: one function in a forked child while this process goes on.

A match has independent pieces of work (the two shapes' eigenbases and SHOT
fields; a third solver start that may not be needed). A forked child
inherits the loaded modules and every input array (copy on write), so it
starts in milliseconds; small results come back through a pipe, large arrays
through :func:`shared_array` memory the child writes into (a SHOT field
through the pipe would be pickled and copied, a cost of the same order as
the work saved). Results are
the same bits as running the function here.

The matcher's entry points run on one BLAS thread (:func:`one_blas_thread`),
so a map is the same bits on one core or many.
"""

from __future__ import annotations

import functools
import mmap
import multiprocessing as mp
import os
import signal
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np

from .errors import InputError


def usable_cpu_count() -> int:
    """The CPUs this process may run on (at least 1).

    Its CPU affinity where the platform has one: a job scheduler's slot
    (Slurm, ``taskset``, a container's cpuset) restricts it to fewer CPUs
    than the machine has, and ``os.cpu_count()`` would count them all.
    """
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # no affinity on this platform (macOS, Windows)
        return max(1, os.cpu_count() or 1)


_F = TypeVar("_F", bound=Callable[..., Any])


def one_blas_thread(fn: _F) -> _F:
    """``fn`` run with BLAS limited to one thread.

    The matcher's dense algebra is small (k ~ 50 to 200 columns): threads
    gain nothing there, and they sum in another order than one thread does,
    so the round-off, and through a solver's and a refinement's iterations the
    map itself, would depend on how many cores the machine lets BLAS use.
    """
    @functools.wraps(fn)
    def wrapped(*args: Any, **kwargs: Any) -> Any:
        from threadpoolctl import threadpool_limits

        with threadpool_limits(limits=1, user_api="blas"):
            return fn(*args, **kwargs)

    return wrapped  # type: ignore[return-value]


_BATCH_WORKER = False


def mark_batch_worker() -> None:
    """Declare this process one of a batch's workers (a Dask worker started without
    :mod:`multiprocessing`, say): ``workers: 0`` then never forks a helper in it."""
    global _BATCH_WORKER
    _BATCH_WORKER = True


def in_worker_process() -> bool:
    """Whether this process is a batch worker: marked so (:func:`mark_batch_worker`), or started
    by :mod:`multiprocessing`."""
    return _BATCH_WORKER or mp.parent_process() is not None


def side_jobs_allowed(workers: int) -> bool:
    """Whether to run side jobs in a forked child.

    Args:
        workers: 2 asks for side jobs, 1 forbids them; 0 (auto) allows them
            when this process may use at least two CPUs
            (:func:`usable_cpu_count`) and is not itself a multiprocessing
            worker (a batch run already uses every core).

    Returns:
        The decision; always False without the ``fork`` start method (e.g.
        Windows), where a child would start from scratch.
    """
    if "fork" not in mp.get_all_start_methods():
        return False
    if workers:
        return workers >= 2
    return not in_worker_process() and usable_cpu_count() >= 2


def shared_array(shape: tuple[int, ...], dtype: Any = np.float64) -> np.ndarray:
    """A zeroed array of ``shape`` and ``dtype`` in anonymous shared memory:
    what a forked child writes into it, this process sees (no pickling, no copy)."""
    dtype = np.dtype(dtype)
    count = int(np.prod(shape))
    buffer = mmap.mmap(-1, max(1, count * dtype.itemsize))  # MAP_SHARED | MAP_ANONYMOUS
    return np.frombuffer(buffer, dtype=dtype, count=count).reshape(shape)


def run_pair(what: str, here: Callable[[], Any], there: Callable[[], Any], side_jobs: bool) -> tuple[Any, Any]:
    """``(here(), there())``, with ``there`` in a forked child while ``here`` runs
    in this process when ``side_jobs`` (see :func:`side_jobs_allowed`), else one
    after the other. Failures are raised as by :meth:`SideJob.result`."""
    if not side_jobs:
        return here(), there()
    with SideJob(what, there) as job:
        mine = here()
        return mine, job.result()


class SideJob:
    """``fn(*args)`` in a forked child; :meth:`result` waits for its value.

    An :class:`InputError` in the child is raised again here as it was; any
    other error becomes a ``RuntimeError`` naming the job (``what``, e.g.
    "preparing scan.ply"). Leaving a ``with`` block, or :meth:`cancel`,
    kills a child whose result was not collected.
    """

    def __init__(self, what: str, fn: Callable, *args: Any) -> None:
        self.what = what
        ctx = mp.get_context("fork")
        self._reader, writer = ctx.Pipe(duplex=False)
        self._process = ctx.Process(target=_side_job_body, args=(self._reader, writer, os.getpid(), what, fn, args),
                                    daemon=True)
        self._process.start()
        writer.close()  # the child holds the only write end: its death reads as EOF
        self._open = True

    def result(self) -> Any:
        """The function's return value (blocks until the child sends it)."""
        if not self._open:
            raise RuntimeError(f"the result of {self.what} was already collected or cancelled")
        try:
            ok, payload = self._reader.recv()
        except EOFError:
            self._close()
            raise RuntimeError(f"the process {self.what} died (exit code {self._process.exitcode})") from None
        except BaseException:  # interrupted while waiting: do not wait for the child as well
            self.cancel()
            raise
        self._close()
        if not ok:
            raise payload
        return payload

    def cancel(self) -> None:
        """Stop the child if it still runs (its result is not needed)."""
        if self._open:
            self._process.kill()
            self._close()

    def _close(self) -> None:
        self._open = False
        self._reader.close()
        self._process.join()

    def __enter__(self) -> SideJob:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.cancel()


def die_with_parent(parent_pid: int) -> None:
    """Make this (child) process end when its parent does, however the parent ends.

    On Linux the kernel sends SIGKILL to the child when the parent dies
    (``PR_SET_PDEATHSIG``); a parent already gone before that was set is
    caught by comparing the parent pid. Elsewhere this does nothing: the
    closed pipe still ends the child when it next writes.
    """
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL, 0, 0, 0)  # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() != parent_pid:
        os._exit(1)


def _side_job_body(reader: Any, conn: Any, parent_pid: int, what: str, fn: Callable, args: tuple) -> None:
    """The child of :class:`SideJob`: the value or the error, down the pipe."""
    die_with_parent(parent_pid)
    # The parent's end, inherited by the fork: with it closed here, a parent
    # gone makes this child's write fail instead of blocking forever.
    reader.close()
    try:
        conn.send((True, fn(*args)))
    except InputError as exc:
        conn.send((False, exc))
    except Exception as exc:  # noqa: BLE001 - reported by the parent as its own failure
        conn.send((False, RuntimeError(f"{what}: {type(exc).__name__}: {exc}")))
    finally:
        conn.close()
