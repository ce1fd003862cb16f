"""Side jobs in a forked child: values, errors and shared memory come back as if run here."""

import os
import signal
import time

import numpy as np
import pytest

from scanmatch import parallel
from scanmatch.errors import InputError
from scanmatch.parallel import SideJob, in_worker_process, shared_array, side_jobs_allowed, usable_cpu_count

pytestmark = pytest.mark.skipif(not side_jobs_allowed(2), reason="needs the fork start method")


def _fill(out: np.ndarray, value: float) -> int:
    out[:] = value
    return os.getpid()


def _fail(kind: type) -> None:
    raise kind("no good")


def test_value_and_shared_array_come_back():
    out = shared_array((4, 3))
    assert out.shape == (4, 3) and out.dtype == np.float64 and not out.any()
    with SideJob("filling", _fill, out, 7.0) as job:
        child = job.result()
    assert child != os.getpid()
    np.testing.assert_array_equal(out, np.full((4, 3), 7.0))  # written by the child, seen here
    with pytest.raises(RuntimeError, match="already collected"):
        job.result()


@pytest.mark.parametrize("kind, expected", [(InputError, InputError), (ZeroDivisionError, RuntimeError)])
def test_errors_are_raised_here(kind, expected):
    with pytest.raises(expected, match="no good") as info:
        SideJob("dividing", _fail, kind).result()
    if expected is RuntimeError:
        assert "dividing: ZeroDivisionError" in str(info.value)


def test_a_dead_child_is_reported_and_a_cancelled_one_killed():
    with pytest.raises(RuntimeError, match=r"the process killing itself died \(exit code -9\)"):
        SideJob("killing itself", lambda: os.kill(os.getpid(), signal.SIGKILL)).result()
    job = SideJob("sleeping", time.sleep, 60)
    started = time.perf_counter()
    job.cancel()
    job.cancel()  # idempotent
    assert time.perf_counter() - started < 5
    assert job._process.exitcode == -signal.SIGKILL


def test_workers_setting_explicit():
    # 2 and 1 are orders, whatever the machine.
    assert side_jobs_allowed(2) and not side_jobs_allowed(1)


@pytest.mark.parametrize("cpus, worker, expected", [
    (2, False, True),    # a multi-core machine or slot: fork a helper
    (64, False, True),
    (1, False, False),   # a one-CPU slot: two processes would only take turns
    (8, True, False),    # inside a batch worker: the batch already uses every core
])
def test_workers_auto_rule(monkeypatch, cpus, worker, expected):
    monkeypatch.setattr(parallel, "usable_cpu_count", lambda: cpus)
    monkeypatch.setattr(parallel, "in_worker_process", lambda: worker)
    assert side_jobs_allowed(0) is expected
    assert side_jobs_allowed(2) and not side_jobs_allowed(1)  # explicit settings ignore both


def test_no_side_jobs_without_fork(monkeypatch):
    monkeypatch.setattr(parallel.mp, "get_all_start_methods", lambda: ["spawn"])
    assert not side_jobs_allowed(2) and not side_jobs_allowed(0)


def test_usable_cpus_follow_the_affinity_not_the_machine(monkeypatch):
    # A job scheduler's one-CPU slot on a 64-core machine: no fork.
    monkeypatch.setattr(parallel.os, "cpu_count", lambda: 64)
    monkeypatch.setattr(parallel.os, "sched_getaffinity", lambda pid: {5}, raising=False)
    monkeypatch.setattr(parallel, "in_worker_process", lambda: False)
    assert usable_cpu_count() == 1 and not side_jobs_allowed(0)
    monkeypatch.setattr(parallel.os, "sched_getaffinity", lambda pid: {5, 6}, raising=False)
    assert usable_cpu_count() == 2 and side_jobs_allowed(0)
    # Without an affinity call (macOS, Windows): the machine's count, at least 1.
    monkeypatch.delattr(parallel.os, "sched_getaffinity", raising=False)
    assert usable_cpu_count() == 64
    monkeypatch.setattr(parallel.os, "cpu_count", lambda: None)
    assert usable_cpu_count() == 1


def test_a_forked_child_knows_it_is_a_worker():
    # The real worker detection, in a real child: auto never forks from a fork.
    assert not in_worker_process()
    assert SideJob("asking", in_worker_process).result() is True
    assert SideJob("deciding", side_jobs_allowed, 0).result() is False


def test_the_matchers_entry_points_run_on_one_blas_thread():
    """Threads would sum in another order than one thread does: a map would then depend on how many
    cores BLAS may use (a TOPKIDS kid came out 7.4 on one core and 16.6 on two)."""
    from threadpoolctl import threadpool_info, threadpool_limits

    from scanmatch.matching import match_from_map, match_partial, match_prepared, refine_from_map
    from scanmatch.methods import match_baseline
    from scanmatch.mirrors import finish_match, settle_mirrors
    from scanmatch.parallel import one_blas_thread

    @one_blas_thread
    def blas_threads():
        return {pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"}

    with threadpool_limits(limits=2, user_api="blas"):
        assert blas_threads() <= {1}
    for entry in (match_partial, match_prepared, match_from_map, refine_from_map, match_baseline,
                  settle_mirrors, finish_match):
        assert entry.__wrapped__ is not None, entry.__name__
