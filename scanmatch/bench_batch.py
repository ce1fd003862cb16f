"""``scanmatch bench batch``: a batch's throughput, memory, cache and recovery, measured end to end.

Every run is a separate ``scanmatch run`` process over the same scans, each
with its own output folder and its own empty eigenbasis/template cache (so
no run profits from another's work):

- 1 local worker, 2 local workers, a 2-worker Dask ``LocalCluster``: scans
  per second and their ratios;
- 2 local workers SIGKILLed as a whole (process group) once a third of the
  scans are finished, then resumed;
- a Dask batch one of whose workers is SIGKILLed mid-scan.

Every run's maps and meshes are compared byte for byte with those of the
2-worker run; the peak resident memory of each worker is followed scan by
scan (``batch.csv``), and the stage cache's bytes per scan are reported.
"""

from __future__ import annotations

import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from . import io
from .errors import InputError

#: The per-scan pipeline settings of the benchmark: small, so that 20 scans take minutes on two cores.
BATCH_BENCH_SETTINGS = ("remesh.target_vertices=2500", "match.k=30", "match.starts=1", "match.refine_rounds=2")
#: The files compared between runs.
COMPARED_OUTPUTS = ("mesh.ply", "mesh_to_template.map", "scan_to_template.map", "mesh_to_template.confidence")


def batch_inputs(data: Path, count: int) -> tuple[Path, Path, list[Path]]:
    """(template, symmetry map, the first ``count`` scans) of a folder made by ``data_tools.batch_scans``."""
    template, symmetry = data / "template.ply", data / "template_symmetry.map"
    scans = sorted(data.glob("subj*/*.ply"))[:count]
    if not template.is_file() or not symmetry.is_file() or not scans:
        raise InputError(f"{data}: expected template.ply, template_symmetry.map and subj*/*.ply (make them with "
                         f"`python -m data_tools.batch_scans --out {data} --count {count}`)")
    return template, symmetry, scans


class _Run:
    """One ``scanmatch run`` of the batch, in its own process group."""

    def __init__(self, out: Path, settings: list[str], *flags: str) -> None:
        self.out = out
        args = [a for s in settings for a in ("--set", s)]
        self.command = [sys.executable, "-m", "scanmatch", "run", "scan_to_template", "--out", str(out), *args,
                        *flags]
        # Its own caches: no run reuses the eigenbases or the prepared template of another.
        self.env = {**os.environ, "SCANMATCH_CACHE": str(out.parent / f"{out.name}-cache")}

    def start(self) -> subprocess.Popen:
        self.log = open(self.out.parent / f"{self.out.name}.log", "a")  # noqa: SIM115 - closed in wait()
        return subprocess.Popen(self.command, env=self.env, stdout=self.log, stderr=subprocess.STDOUT,
                                start_new_session=True)

    def run(self) -> tuple[float, int]:
        t0 = time.perf_counter()
        process = self.start()
        code = process.wait()
        self.log.close()
        return time.perf_counter() - t0, code


def _finished(out: Path, scans: list[Path]) -> int:
    return sum((folder / "report.json").is_file() for folder in _folders(out, scans))


def _folders(out: Path, scans: list[Path]) -> list[Path]:
    from .pipeline import scan_output_dirs

    return scan_output_dirs(scans, out)


def _wait_until(condition, timeout: float = 3600.0) -> None:
    t0 = time.monotonic()
    while not condition():
        if time.monotonic() - t0 > timeout:
            raise InputError("bench batch: a run did not get as far as expected in time")
        time.sleep(0.1)


def _outputs(folder: Path) -> dict[str, bytes]:
    return {name: (folder / name).read_bytes() for name in COMPARED_OUTPUTS if (folder / name).exists()}


def _identical(out: Path, reference: Path, scans: list[Path]) -> int:
    """How many scans of ``out`` have the very bytes of ``reference``'s outputs."""
    same = 0
    for mine, theirs in zip(_folders(out, scans), _folders(reference, scans)):
        a, b = _outputs(mine), _outputs(theirs)
        same += bool(a) and a == b and len(a) == len(COMPARED_OUTPUTS)
    return same


def _leftovers(out: Path) -> int:
    """Temporary files (half-written outputs) left in an output tree."""
    return sum(1 for _ in out.rglob("*.tmp"))


def _memory_by_worker(out: Path, scans: list[Path]) -> dict:
    """Each worker's peak resident memory after its first and after its last scan (MB)."""
    from .batch import attempt_pids, read_batch_table

    rows = {row["out"]: row for row in read_batch_table(out / "batch.csv")}
    by_pid: dict[int, list[tuple[float, float]]] = {}
    for folder in _folders(out, scans):
        pids, row = attempt_pids(folder), rows.get(str(folder))
        if pids and row and row["peak_rss_mb"]:
            finished = (folder / "report.json").stat().st_mtime
            by_pid.setdefault(pids[-1], []).append((finished, float(row["peak_rss_mb"])))
    workers = []
    for series in by_pid.values():
        series.sort()
        workers.append({"scans": len(series), "peak_mb_after_first": series[0][1],
                        "peak_mb_after_last": series[-1][1]})
    return {"workers": workers, "max_peak_mb": max((w["peak_mb_after_last"] for w in workers), default=None),
            "growth_first_to_last_mb": max((round(w["peak_mb_after_last"] - w["peak_mb_after_first"], 1)
                                            for w in workers), default=None)}


def _template_seconds(template: Path, settings: list[str]) -> dict:
    """Preparing the template (computed) against loading it prepared (the disk cache), seconds."""
    from threadpoolctl import threadpool_limits

    from . import template_cache
    from .config import load_pipeline

    config = load_pipeline("scan_to_template", [f"inputs.template={template}", *settings])
    options = config.match.matcher_options()
    mesh = io.read_mesh(template)
    with tempfile.TemporaryDirectory() as cache, threadpool_limits(limits=1, user_api="blas"):
        computed, loaded = [], []
        for _ in range(3):
            template_cache._memory.clear()
            for f in Path(cache).rglob("*.npz"):
                f.unlink()
            t0 = time.perf_counter()
            template_cache.prepare_template(mesh, options, cache_dir=Path(cache))
            computed.append(time.perf_counter() - t0)
            template_cache._memory.clear()
            t0 = time.perf_counter()
            template_cache.prepare_template(mesh, options, cache_dir=Path(cache))
            loaded.append(time.perf_counter() - t0)
    c, lo = statistics.median(computed), statistics.median(loaded)
    return {"template_vertices": mesh.n_vertices, "computed_seconds": round(c, 3), "loaded_seconds": round(lo, 4),
            "saved_seconds_per_scan": round(c - lo, 3)}


def run_batch_bench(data: str | None, out: str, count: int = 20, overrides: list[str] | None = None) -> int:
    """The ``batch`` suite (see the module docstring); writes ``OUT/summary.json``."""
    from .batch import attempt_pids, read_batch_table

    if not data:
        raise InputError("--data is required for batch (a folder made by python -m data_tools.batch_scans)")
    template, symmetry, scans = batch_inputs(Path(data), count)
    root = Path(out)
    root.mkdir(parents=True, exist_ok=True)
    settings = [f"inputs.template={template}", f"inputs.template_symmetry={symmetry}", *BATCH_BENCH_SETTINGS,
                f"inputs.scan=[{', '.join(str(s) for s in scans)}]", *(overrides or [])]
    summary: dict = {"scans": len(scans), "settings": list(BATCH_BENCH_SETTINGS) + list(overrides or []),
                     "cpus": os.cpu_count()}
    runs = {}
    for name, flags in (("local_1", ["--set", "run.jobs=1"]), ("local_2", ["--set", "run.jobs=2"]),
                        ("dask_2", ["--set", "run.jobs=2", "--executor", "dask"])):
        run_out = root / name
        seconds, code = _Run(run_out, settings, *flags).run()
        runs[name] = {"seconds": round(seconds, 2), "exit_code": code,
                      "scans_per_minute": round(60 * len(scans) / seconds, 2)}
        print(f"{name}: {seconds:.1f} s, exit code {code}", flush=True)
    reference = root / "local_2"
    summary["throughput"] = {
        **runs,
        "local_2_over_local_1": round(runs["local_1"]["seconds"] / runs["local_2"]["seconds"], 3),
        "dask_2_over_local_2": round(runs["local_2"]["seconds"] / runs["dask_2"]["seconds"], 3),
    }
    summary["identical_to_local_2"] = {name: _identical(root / name, reference, scans)
                                       for name in ("local_1", "dask_2")}

    # The whole run SIGKILLed (parent and workers) once a third of the scans are done, then resumed.
    killed = _Run(root / "killed_resumed", settings, "--set", "run.jobs=2")
    process = killed.start()
    _wait_until(lambda: _finished(killed.out, scans) >= len(scans) // 3 or process.poll() is not None)
    os.killpg(process.pid, signal.SIGKILL)
    process.wait()
    killed.log.close()
    done_before = _finished(killed.out, scans)
    leftovers = _leftovers(killed.out)
    seconds, code = killed.run()
    summary["killed_and_resumed"] = {
        "finished_when_killed": done_before, "temporary_files_left_by_the_kill": leftovers,
        "resume_seconds": round(seconds, 2), "exit_code": code,
        "identical_to_local_2": _identical(killed.out, reference, scans),
        "temporary_files_after_resume": _leftovers(killed.out)}

    # One Dask worker SIGKILLed in the middle of a scan.
    dask_run = _Run(root / "dask_worker_killed", settings, "--set", "run.jobs=2", "--executor", "dask")
    process = dask_run.start()
    victim = _folders(dask_run.out, scans)[len(scans) // 4]
    # Killed mid-scan: once the scan has finished its cleaning stage.
    _wait_until(lambda: (bool(attempt_pids(victim)) and any(victim.glob(".stages/clean-*")))
                or process.poll() is not None)
    killed_pid = None
    if attempt_pids(victim):
        killed_pid = attempt_pids(victim)[0]
        os.kill(killed_pid, signal.SIGKILL)
    code = process.wait()
    dask_run.log.close()
    rows = read_batch_table(dask_run.out / "batch.csv")
    summary["dask_worker_killed"] = {
        "killed_worker": killed_pid, "exit_code": code, "failed": sum(r["status"] != "done" for r in rows),
        "retried_scans": sum(r["attempts"] not in ("", "0", "1") for r in rows),
        "identical_to_local_2": _identical(dask_run.out, reference, scans),
        "temporary_files_left": _leftovers(dask_run.out)}

    summary["memory"] = _memory_by_worker(reference, scans)
    cache = [int(r["cache_bytes"]) for r in read_batch_table(reference / "batch.csv") if r["cache_bytes"]]
    summary["cache_bytes_per_scan"] = {"median": int(statistics.median(cache)), "max": max(cache)} if cache else None
    summary["template"] = _template_seconds(template, [s for s in settings if not s.startswith("inputs.scan=")])
    io.write_json(root / "summary.json", summary)
    print(json.dumps(summary, indent=1))
    return 0
