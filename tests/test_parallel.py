"""Side jobs in a forked child: values, errors and shared memory come back as if run here."""

import os
import signal
import time

import numpy as np
import pytest

from scanmatch.errors import InputError
from scanmatch.parallel import SideJob, shared_array, side_jobs_allowed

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


def test_workers_setting():
    assert side_jobs_allowed(2) and not side_jobs_allowed(1)
