"""Batches: every failure contained, a table kept current, resumed reruns, local and Dask executors alike."""

from __future__ import annotations

import json
import os
import shutil
import signal
import sys
import threading
import time
from pathlib import Path

import pytest
from conftest import SMALL_RUN

from scanmatch import parallel
from scanmatch.batch import (
    BATCH_COLUMNS,
    attempt_pids,
    read_batch_table,
    run_scan_task,
)
from scanmatch.cli import main
from scanmatch.executors import DIED_TWICE, DaskExecutor, LocalExecutor
from scanmatch.pipeline import ScanJob

# ---------------------------------------------------------------- executors, with tasks that cost nothing


def flaky_task(kind: str, marker: str) -> str:
    """``ok...``; ``raise``; ``die-once`` (kills its process on the first call only); ``die`` (always)."""
    if kind == "raise":
        raise ValueError("a bug")
    if kind == "die":
        # Not at once: a task its worker had already taken (die-once) must get to run its first
        # attempt before this death breaks the pool, or its retry would be that first attempt.
        time.sleep(1.0)
    if kind == "die" or (kind == "die-once" and not os.path.exists(marker)):
        Path(marker).touch()
        os.kill(os.getpid(), signal.SIGKILL)
    time.sleep(0.2)  # the others are still running when a worker dies
    return f"{kind} in {os.getpid()}"


def _run_flaky(executor, tmp_path: Path) -> dict[str, tuple]:
    kinds = ["ok0", "die-once", "raise", "die", "ok4"]
    items = [(kind, str(tmp_path / f"marker-{i}")) for i, kind in enumerate(kinds)]
    with executor:
        results = {kinds[r.index]: (r.value, r.error) for r in executor.run(flaky_task, items)}
    assert len(results) == len(kinds)
    return results


def _check_flaky(results: dict[str, tuple]) -> None:
    for name in ("ok0", "ok4", "die-once"):
        assert results[name][0] and results[name][1] is None, (name, results[name])
    assert results["die"] == (None, DIED_TWICE)
    assert results["raise"][0] is None and "ValueError: a bug" in results["raise"][1]


def test_local_workers_that_die_fail_only_their_task(tmp_path):
    _check_flaky(_run_flaky(LocalExecutor(2), tmp_path))


@pytest.mark.skipif(sys.version_info < (3, 11), reason="replacing workers needs Python 3.11's max_tasks_per_child")
def test_local_workers_are_replaced_after_their_share_of_tasks():
    with LocalExecutor(1, tasks_per_worker=2) as executor:
        pids = [r.value for r in sorted(executor.run(os.getpid, [()] * 5), key=lambda r: r.index)]
    assert len(set(pids[:2])) == 1 and len(set(pids)) == 3  # two tasks per process, then a fresh one


@pytest.fixture(scope="module")
def dask_ready():
    pytest.importorskip("distributed", reason="the dask executor needs dask and distributed (extra: cluster)")


def test_dask_workers_that_die_fail_only_their_task(dask_ready, tmp_path):
    _check_flaky(_run_flaky(DaskExecutor(2), tmp_path))


def test_a_task_bug_is_contained_in_its_outcome(scan_inputs, tmp_path, monkeypatch):
    from scanmatch import pipeline
    from scanmatch.config import load_pipeline

    monkeypatch.setattr(parallel, "_BATCH_WORKER", False)  # restored after: the task marks this process
    monkeypatch.setattr(pipeline, "run_scan", lambda job: {}["no such key"])
    config = load_pipeline("scan_to_template", [f"inputs.template={scan_inputs['template']}"])
    outcome = run_scan_task(ScanJob(config, scan_inputs["scan"], tmp_path / "out"), 7)
    assert outcome.status == "failed" and outcome.index == 7
    assert outcome.error.startswith("internal error: KeyError") and outcome.attempts == 0
    assert parallel.in_worker_process()  # a match in a batch task never forks a helper
    assert attempt_pids(tmp_path / "out") == [os.getpid()]


# ---------------------------------------------------------------- whole batches of small scans


@pytest.fixture(scope="module")
def batch_inputs(scan_inputs, tmp_path_factory) -> list[Path]:
    """Two copies of the small scan with the same file name in two folders, and a file that is no scan."""
    root = tmp_path_factory.mktemp("batch")
    scans = []
    for folder in ("subjA", "subjB"):
        (root / folder).mkdir()
        scans.append(Path(shutil.copy(scan_inputs["scan"], root / folder / "0001.ply")))
    (root / "broken.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")
    return [*scans, root / "broken.ply"]


def _batch_args(scan_inputs, scans: list[Path], out: Path, *more: str) -> list[str]:
    sets = [f"inputs.template={scan_inputs['template']}", f"inputs.template_symmetry={scan_inputs['symmetry']}",
            *SMALL_RUN, f"inputs.scan=[{', '.join(map(str, scans))}]", "run.jobs=2"]
    return ["run", "scan_to_template", "--out", str(out), *[a for s in sets for a in ("--set", s)], *more]


def _final_outputs(folder: Path) -> dict[str, bytes]:
    return {name: (folder / name).read_bytes() for name in ("mesh.ply", "mesh_to_template.map",
                                                            "scan_to_template.map", "mesh_to_template.confidence")}


@pytest.fixture(scope="module")
def local_batch(batch_inputs, scan_inputs, tmp_path_factory):
    out = tmp_path_factory.mktemp("local") / "out"
    code = main(_batch_args(scan_inputs, batch_inputs, out))
    return out, code


def test_a_batch_contains_a_bad_scan_and_tables_every_scan(local_batch, batch_inputs):
    out, code = local_batch
    assert code == 2  # one scan failed
    rows = read_batch_table(out / "batch.csv")
    assert list(rows[0]) == list(BATCH_COLUMNS)
    assert [row["scan"] for row in rows] == [str(p) for p in batch_inputs]
    assert [row["status"] for row in rows] == ["done", "done", "failed"]
    assert rows[2]["error"] and "\n" not in rows[2]["error"] and rows[2]["confidence"] == ""
    for row, folder in zip(rows[:2], ("subjA/0001", "subjB/0001")):  # equal names, separate folders
        assert row["out"] == str(out / folder) and row["attempts"] == "1"
        assert 0 <= float(row["confidence"]) <= 1 and row["flagged"] in ("True", "False")
        assert 0 < float(row["coverage"]) <= 1 and float(row["seconds"]) > 0 and float(row["peak_rss_mb"]) > 0
    assert _final_outputs(out / "subjA" / "0001") == _final_outputs(out / "subjB" / "0001")


def test_a_dry_run_tells_what_a_rerun_would_skip(local_batch, batch_inputs, scan_inputs, capsys):
    out, _ = local_batch
    capsys.readouterr()
    assert main([*_batch_args(scan_inputs, batch_inputs, out), "--dry-run"]) == 0
    states = [line.split(": ", 1)[1] for line in capsys.readouterr().out.splitlines() if " -> " in line]
    assert states == ["finished before: skipped", "finished before: skipped", "to run"]
    # Another option is another result: the run would redo the scans, from their cached stages.
    assert main([*_batch_args(scan_inputs, batch_inputs, out, "--set", "export.corr=true"), "--dry-run"]) == 0
    states = [line.split(": ", 1)[1] for line in capsys.readouterr().out.splitlines() if " -> " in line]
    assert states[:2] == ["to run (cached stages reused)"] * 2


def test_a_rerun_skips_finished_scans_and_force_reruns_them(local_batch, batch_inputs, scan_inputs, capsys):
    out, _ = local_batch
    finished = (out / "subjA" / "0001" / "report.json").stat().st_mtime_ns
    capsys.readouterr()
    assert main(_batch_args(scan_inputs, batch_inputs, out)) == 2
    rows = read_batch_table(out / "batch.csv")
    assert [row["status"] for row in rows] == ["finished before", "finished before", "failed"]
    assert (out / "subjA" / "0001" / "report.json").stat().st_mtime_ns == finished
    assert "1 of 3 scans failed" in capsys.readouterr().err
    # A changed option is another result: that scan runs again.
    sets = _batch_args(scan_inputs, batch_inputs[:2], out, "--set", "export.corr=true")
    assert main(sets) == 0
    assert [row["status"] for row in read_batch_table(out / "batch.csv")] == ["done", "done"]
    assert (out / "subjA" / "0001" / "mesh_to_template.corr").is_file()
    assert main(sets) == 0 and read_batch_table(out / "batch.csv")[0]["status"] == "finished before"
    assert main([*sets, "--force", "export"]) == 0  # --force: run again, even what was finished
    assert [row["status"] for row in read_batch_table(out / "batch.csv")] == ["done", "done"]


def _kill_first_attempt(folder: Path, stop: threading.Event) -> None:
    """SIGKILL the process that starts the scan of ``folder`` first, once its match is under way."""
    while not stop.is_set():
        pids = attempt_pids(folder)
        if pids and any(folder.glob(".stages/remesh-*")):
            os.kill(pids[0], signal.SIGKILL)
            return
        time.sleep(0.05)


def test_dask_batch_gives_the_local_maps_bit_for_bit_and_survives_a_killed_worker(
        dask_ready, local_batch, batch_inputs, scan_inputs, tmp_path):
    local_out, _ = local_batch
    out = tmp_path / "dask"
    stop = threading.Event()
    killer = threading.Thread(target=_kill_first_attempt, args=(out / "subjA" / "0001", stop), daemon=True)
    killer.start()
    try:
        code = main(_batch_args(scan_inputs, batch_inputs[:2], out, "--executor", "dask"))
    finally:
        stop.set()
        killer.join()
    assert code == 0
    rows = read_batch_table(out / "batch.csv")
    assert [row["status"] for row in rows] == ["done", "done"]
    assert rows[0]["attempts"] == "2"  # killed mid-scan, run again elsewhere
    for folder in ("subjA/0001", "subjB/0001"):
        assert _final_outputs(out / folder) == _final_outputs(local_out / folder)
        assert not list((out / folder).rglob("*.tmp"))


def test_prune_leaves_final_outputs_and_a_later_run_works(local_batch, batch_inputs, scan_inputs, tmp_path, capsys):
    out = tmp_path / "pruned"
    shutil.copytree(local_batch[0], out)
    scans = [out / "subjA" / "0001", out / "subjB" / "0001"]
    finals = [_final_outputs(folder) for folder in scans]
    rows = read_batch_table(local_batch[0] / "batch.csv")
    assert all(0 < int(row["cache_bytes"]) == sum(f.stat().st_size for f in (Path(row["out"]) / ".stages").iterdir())
               for row in rows[:2])
    assert main(["cache", "prune", str(out), "--older-than", "2000-01-01"]) == 0  # nothing that old
    assert main(["cache", "prune", str(out), "--keep-final"]) == 0
    assert sorted(p.name.split("-")[0] for p in (scans[0] / ".stages").iterdir()) == ["clean", "match", "remesh"]
    assert main(["cache", "show", str(out)]) == 0
    assert "2 scan folders" in capsys.readouterr().out
    args = _batch_args(scan_inputs, batch_inputs[:2], out)
    assert main([*args, "--force", "export"]) == 0  # everything from the kept stages: nothing recomputed
    for folder, final in zip(scans, finals):
        stages = json.loads((folder / "report.json").read_text())["stages"]
        assert _final_outputs(folder) == final and all(stages[s]["cached"] for s in ("clean", "remesh", "match"))
    assert main(["cache", "prune", str(out)]) == 0
    assert not any(scans[0].joinpath(".stages").iterdir())
    assert [_final_outputs(folder) for folder in scans] == finals
    assert main(args) == 0 and read_batch_table(out / "batch.csv")[0]["status"] == "finished before"
