"""Batches at volume: one task per scan, every failure contained, a table kept current.

The batch is the same under every executor (:mod:`scanmatch.executors`):
:func:`run_scan_task` is the one task function, a scan whose outputs are
complete from an earlier run with the same inputs, options and code is
skipped (:func:`finished_report`), and ``OUT/batch.csv`` holds one row per
scan, rewritten atomically as each scan finishes (:class:`BatchTable`).
"""

from __future__ import annotations

import csv
import hashlib
import json
import logging
import os
import resource
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

from . import io

log = logging.getLogger("scanmatch.batch")

#: The table of a batch, in its output folder.
BATCH_TABLE = "batch.csv"

#: The files every finished scan has (report.json is written last, so its presence dates the others).
REQUIRED_OUTPUTS = ("mesh.ply", "mesh_to_template.map", "scan_to_template.map", "report.json")

#: One row per scan; the figures are those a user sorts a study by (see :func:`outcome_row`).
BATCH_COLUMNS = ("scan", "out", "status", "error", "seconds", "attempts", "confidence", "flagged",
                 "objective", "orientation_score", "distortion", "coverage", "genus", "mesh_vertices",
                 "direct_error_x100", "cache_bytes", "peak_rss_mb")


@dataclass
class ScanOutcome:
    """What became of one scan of a batch.

    Attributes:
        index: the scan's position in the batch.
        status: ``done``, ``failed``, ``finished before`` (skipped: complete
            outputs from an earlier run) or ``pending``.
        report: the scan's report (``report.json``) when it has one.
        error: one line, when it failed.
        seconds: wall time of the last attempt.
        attempts: how many times it was started (a worker's death retries it once).
        peak_rss_mb: the worker process's peak resident memory so far, MB.
    """

    index: int
    scan: str
    out: str
    status: str
    report: dict | None = None
    error: str | None = None
    seconds: float = 0.0
    attempts: int = 0
    peak_rss_mb: float | None = None


def job_fingerprint(job) -> str:
    """A hash of everything a scan's outputs depend on: the scan's and the template's bytes, every
    option (but the batch's own: ``inputs.scan`` and ``run``) and the package's code.

    ``job`` is a :class:`scanmatch.pipeline.ScanJob`.
    """
    from .pipeline import code_version, file_digest

    config = job.config.model_dump(mode="json")
    config.pop("run", None)
    config["inputs"].pop("scan", None)
    files = {key: file_digest(Path(path)) for key, path in job.config.inputs.model_dump().items()
             if key in ("template", "template_symmetry", "scan_ground_truth") and path}
    text = json.dumps({"scan": file_digest(job.scan), "files": files, "config": config, "code": code_version()},
                      sort_keys=True)
    return hashlib.sha1(text.encode()).hexdigest()


def finished_report(out: Path, fingerprint: str) -> dict | None:
    """The report of a scan finished before with the same fingerprint, when all its outputs are there."""
    try:
        report = json.loads((out / "report.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(report, dict) or report.get("fingerprint") != fingerprint:
        return None
    if not all((out / name).is_file() and (out / name).stat().st_size > 0 for name in REQUIRED_OUTPUTS):
        return None
    return report


def remove_stale_temporaries(out: Path) -> int:
    """Delete the temporary files a killed run left in ``out`` and its stage cache (never a final
    output: those are written under a temporary name and renamed); returns how many."""
    count = 0
    for folder in (out, out / ".stages"):
        for tmp in folder.glob(".*.tmp") if folder.is_dir() else ():
            tmp.unlink(missing_ok=True)
            count += 1
    return count


#: Counts the starts of a scan in this batch run, whichever process (or machine) makes them.
ATTEMPTS_FILE = ".attempts"


def attempt_pids(out: Path) -> list[int]:
    """The process id of each start of the scan of ``out`` in this batch run, in order."""
    try:
        return [int(line) for line in (out / ATTEMPTS_FILE).read_text().split()]
    except (OSError, ValueError):
        return []


def read_attempts(out: Path) -> int:
    """How many times the scan of ``out`` was started in this batch run."""
    return len(attempt_pids(out))


def count_attempt(out: Path) -> None:
    """Record one more start of the scan of ``out`` (by this process)."""
    out.mkdir(parents=True, exist_ok=True)
    pids = [*attempt_pids(out), os.getpid()]
    with io.atomic_write(out / ATTEMPTS_FILE, "w") as fh:
        fh.write("".join(f"{pid}\n" for pid in pids))


def peak_rss_mb() -> float:
    """This process's peak resident memory so far, MB (Linux reports kB, macOS bytes)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return round(peak / (1 << 20) if sys.platform == "darwin" else peak / 1024, 1)


def run_scan_task(job, index: int) -> ScanOutcome:
    """The task of one scan, the same under every executor: runs it in this process (no side jobs,
    BLAS on one thread) and contains every failure in the outcome.

    ``job`` is a :class:`scanmatch.pipeline.ScanJob`.
    """
    # Loaded after open3d, pymeshlab leaves the heap corrupted when a Dask worker process exits (glibc
    # aborts with "malloc_consolidate(): unaligned fastbin chunk"); loaded first, it does not.
    import pymeshlab  # noqa: F401
    from threadpoolctl import threadpool_limits

    from .errors import ScanmatchError
    from .parallel import mark_batch_worker
    from .pipeline import _run_log, run_scan

    mark_batch_worker()  # this process is one of many: a match must not fork a helper
    if read_attempts(job.out):  # a retry: what the dead attempt was writing is garbage
        remove_stale_temporaries(job.out)
    count_attempt(job.out)
    t0 = time.perf_counter()
    outcome = ScanOutcome(index, str(job.scan), str(job.out), "failed")
    with _run_log(job.out), threadpool_limits(limits=1):
        try:
            outcome.report, outcome.status = run_scan(job), "done"
        except ScanmatchError as exc:
            outcome.error = str(exc)
        except MemoryError:
            outcome.error = "out of memory"
        except Exception as exc:  # noqa: BLE001 - one scan's bug must not stop the batch
            log.exception("internal error")
            outcome.error = f"internal error: {type(exc).__name__}: {exc}"
    outcome.seconds = round(time.perf_counter() - t0, 3)
    outcome.peak_rss_mb = peak_rss_mb()
    return outcome


def _figure(report: dict | None, *path: str):
    node = report or {}
    for key in path:
        node = node.get(key) if isinstance(node, dict) else None
        if node is None:
            return None
    return node


def outcome_row(outcome: ScanOutcome) -> dict:
    """The ``batch.csv`` row of one scan (empty cells for figures it does not have)."""
    from .pipeline import map_confidence

    report = outcome.report
    hit = _figure(report, "stages", "export", "template_vertices_hit")
    n_template = _figure(report, "template_vertices")
    confidence = map_confidence(_figure(report, "stages") or {}) or {}
    row = {
        "scan": outcome.scan, "out": outcome.out, "status": outcome.status,
        "error": (outcome.error or "").splitlines()[0] if outcome.error else "",
        "seconds": outcome.seconds if outcome.status != "finished before" else _figure(report, "seconds"),
        "attempts": outcome.attempts,
        "confidence": confidence.get("score"), "flagged": confidence.get("flagged"),
        "objective": _figure(report, "stages", "match", "objective"),
        "orientation_score": confidence.get("orientation_score"),
        "distortion": confidence.get("distortion"),
        "coverage": round(hit / n_template, 4) if hit is not None and n_template else None,
        "genus": _figure(report, "stages", "remesh", "topology", "genus"),
        "mesh_vertices": _figure(report, "stages", "export", "mesh_vertices"),
        "direct_error_x100": _figure(report, "evaluation", "error_direct_x100"),
        "cache_bytes": _figure(report, "cache_bytes"),
        "peak_rss_mb": outcome.peak_rss_mb,
    }
    return {key: "" if value is None else value for key, value in row.items()}


class BatchTable:
    """``OUT/batch.csv``: one row per scan, rewritten atomically (temporary file, rename) as scans finish.

    A table of thousands of rows is not rewritten more often than its writing
    time allows (at most 5 % of the batch's time goes to it); :meth:`close`
    writes the final one.
    """

    def __init__(self, path: Path, outcomes: Iterable[ScanOutcome]) -> None:
        self.path = path
        self.outcomes = {o.index: o for o in outcomes}
        self._last_write = 0.0
        self._write_seconds = 0.0
        self.write()

    def update(self, outcome: ScanOutcome) -> None:
        self.outcomes[outcome.index] = outcome
        if time.monotonic() - self._last_write >= 20 * self._write_seconds:
            self.write()

    def write(self) -> None:
        t0 = time.monotonic()
        rows = [outcome_row(self.outcomes[i]) for i in sorted(self.outcomes)]
        with io.atomic_write(self.path, "w") as fh:
            writer = csv.DictWriter(fh, fieldnames=BATCH_COLUMNS)
            writer.writeheader()
            writer.writerows(rows)
        self._last_write = time.monotonic()
        self._write_seconds = self._last_write - t0

    def close(self) -> None:
        self.write()


def read_batch_table(path: Path) -> list[dict]:
    """The rows of a ``batch.csv`` (strings, as written)."""
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def run_batch(jobs: list, run_config, show_progress: bool = False,
              on_result: Callable[[ScanOutcome], None] | None = None, table_path: Path | None = None,
              resume: bool = True) -> list[ScanOutcome]:
    """Every scan of a batch through the configured executor; a failing or crashing scan fails alone.

    Args:
        jobs: :class:`scanmatch.pipeline.ScanJob` per scan (their ``fingerprint`` set).
        run_config: the pipeline's ``run`` section (executor, jobs, scheduler, cluster).
        show_progress: a progress bar on stderr.
        on_result: called with each outcome as it arrives (finished-before scans first).
        table_path: where ``batch.csv`` goes.
        resume: skip scans whose outputs are complete (:func:`finished_report`).

    Returns:
        The outcome of every scan, in input order.
    """
    from tqdm import tqdm

    from .executors import make_executor

    outcomes, todo = [], []
    for index, job in enumerate(jobs):
        report = finished_report(job.out, job.fingerprint) if resume else None
        if report is not None:
            outcomes.append(ScanOutcome(index, str(job.scan), str(job.out), "finished before", report=report))
        else:
            remove_stale_temporaries(job.out)
            (job.out / ATTEMPTS_FILE).unlink(missing_ok=True)
            outcomes.append(ScanOutcome(index, str(job.scan), str(job.out), "pending"))
            todo.append(index)
    table = BatchTable(table_path, outcomes) if table_path else None
    results = {o.index: o for o in outcomes}
    if on_result:
        for o in outcomes:
            if o.status == "finished before":
                on_result(o)
    bar = tqdm(total=len(todo), desc="batch", unit="scan", file=sys.stderr, disable=not show_progress)
    try:
        if todo:
            with make_executor(run_config, len(todo)) as executor:
                for result in executor.run(run_scan_task, [(jobs[i], i) for i in todo]):
                    outcome = result.value
                    if outcome is None:  # its worker died (twice), or the task could not be run
                        job = jobs[todo[result.index]]
                        outcome = ScanOutcome(todo[result.index], str(job.scan), str(job.out), "failed",
                                              error=result.error)
                    outcome.attempts = read_attempts(Path(outcome.out))
                    results[outcome.index] = outcome
                    if table:
                        table.update(outcome)
                    if on_result:
                        on_result(outcome)
                    bar.update(1)
    finally:
        bar.close()
        if table:
            table.close()
    return [results[i] for i in range(len(jobs))]
