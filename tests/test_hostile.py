"""Hostile and broken inputs against the real command line: nothing escapes --out, no process
outlives its run, every bad input is one line and exit 2, and exit != 0 leaves no output."""

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from data_tools.shapes import ridged_sphere
from scanmatch import io
from scanmatch.cli import main
from scanmatch.mesh import Mesh, submesh

CLI = [sys.executable, "-m", "scanmatch"]


def _one_line_error(code: int, err: str, *words: str) -> None:
    assert code == 2, err
    assert err.count("\n") == 1 and err.startswith("scanmatch: error:") and "Traceback" not in err, err
    for word in words:
        assert word in err, err


def _files_under(folder: Path) -> set[Path]:
    return {p.relative_to(folder) for p in folder.rglob("*")}


# ---------------------------------------------------------------- names that try to leave --out

HOSTILE_NAMES = ["...ply", "..ply", ". .ply", "-rf.ply", "a b.ply", "x;rm.ply", "é.ply", ".hidden.ply"]


def test_hostile_scan_names_stay_inside_out(scan_inputs, tmp_path, capsys):
    scans = tmp_path / "batch"
    (scans / "subjA").mkdir(parents=True)
    (scans / "subjB").mkdir()
    for name in HOSTILE_NAMES:
        shutil.copy(scan_inputs["scan"], scans / name)
    # Equal names in different folders, and names that collide once made safe.
    for path in ("subjA/0001.ply", "subjB/0001.ply", "subjA/a?b.ply", "subjA/a_b.ply"):
        shutil.copy(scan_inputs["scan"], scans / path)
    out = tmp_path / "root" / "out"
    code = main(["run", "scan_to_template", "--dry-run", "--out", str(out),
                 "--set", f"inputs.scan={sorted(str(p) for p in scans.rglob('*.ply'))}",
                 "--set", f"inputs.template={scan_inputs['template']}"])
    lines = capsys.readouterr().out.splitlines()[:-1]
    assert code == 0 and len(lines) == len(HOSTILE_NAMES) + 4
    targets = [Path(line.split(" -> ")[1].rsplit(":", 1)[0]) for line in lines]
    assert len(set(targets)) == len(targets)  # no two scans share a folder
    for target in targets:
        assert target.resolve().is_relative_to(out.resolve()) and target.resolve() != out.resolve(), target
        assert not any(part.startswith(".") for part in target.relative_to(out).parts), target
    assert out / "subjA" / "0001" in targets and out / "subjB" / "0001" in targets


def test_a_batch_with_a_dot_dot_name_writes_nothing_outside_out(scan_inputs, small_run_sets, tmp_path, capsys):
    scans = tmp_path / "batch"
    scans.mkdir()
    shutil.copy(scan_inputs["scan"], scans / "...ply")
    shutil.copy(scan_inputs["scan"], scans / "b.ply")
    out = tmp_path / "root" / "out"
    out.parent.mkdir()
    before = _files_under(tmp_path)
    sets = [*small_run_sets, "--set", f"inputs.scan=[{scans / '...ply'}, {scans / 'b.ply'}]", "--set", "run.jobs=2"]
    assert main(["run", "scan_to_template", "--out", str(out), *sets]) == 0
    added = _files_under(tmp_path) - before
    assert added and all(p.is_relative_to(out.relative_to(tmp_path)) for p in added), sorted(added)
    assert (out / "_.." / "report.json").is_file() and (out / "b" / "report.json").is_file()


# ---------------------------------------------------------------- no process outlives its run

def _write_pair(root: Path, subdivisions: int) -> Path:
    """``root/full.ply`` (a ridged sphere) and ``root/part.ply`` (a cut of it)."""
    v, f = ridged_sphere(subdivisions)
    full = Mesh(v, f, name="full")
    io.write_mesh(root / "full.ply", full)
    io.write_mesh(root / "part.ply", submesh(full, v[:, 0] < 0.5))
    return root


@pytest.fixture(scope="module")
def big_pair(tmp_path_factory):
    """A pair whose shape preparation takes a few seconds, so the helper process lives long enough to be seen."""
    return _write_pair(tmp_path_factory.mktemp("big"), 6)


def _children(pid: int) -> list[int]:
    try:
        return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="needs Linux /proc")
@pytest.mark.parametrize("signum", [signal.SIGKILL, signal.SIGTERM])
def test_killing_match_leaves_no_process_behind(big_pair, tmp_path, signum):
    out = tmp_path / "x.map"
    proc = subprocess.Popen([*CLI, "match", big_pair / "part.ply", big_pair / "full.ply", "--out", out, "--no-cache",
                             "--workers", "2"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    children: list[int] = []
    while not children and time.monotonic() < deadline and proc.poll() is None:
        children = _children(proc.pid)
        time.sleep(0.02)
    assert children, "the forked helper never showed up"
    os.kill(proc.pid, signum)
    # Whoever reads the command's output gets EOF: no orphan holds the pipes open.
    _, err = proc.communicate(timeout=30)
    time.sleep(0.5)
    assert not any(_alive(c) for c in children), "a helper process outlived its parent"
    assert not out.exists()
    if signum == signal.SIGTERM:
        assert proc.returncode == 128 + signal.SIGTERM and err.count("\n") == 1, err


# ---------------------------------------------------------------- bad input: one line, exit 2, no output

@pytest.fixture(scope="module")
def small_pair(tmp_path_factory):
    return _write_pair(tmp_path_factory.mktemp("pair"), 3)


@pytest.mark.parametrize("case", ["out-is-folder", "report-is-folder", "corr-no-folder", "report-no-folder",
                                  "shot-radius", "mu-nan"])
def test_match_refuses_bad_outputs_and_options_before_the_work(small_pair, tmp_path, capsys, case):
    out = tmp_path / "m.map"
    extra = {"out-is-folder": ["--out", str(tmp_path)], "report-is-folder": ["--out", str(out), "--report",
                                                                              str(tmp_path)],
             "corr-no-folder": ["--out", str(out), "--corr", str(tmp_path / "no" / "c.corr")],
             "report-no-folder": ["--out", str(out), "--report", str(tmp_path / "no" / "r.json")],
             "shot-radius": ["--out", str(out), "--shot-radius=-1"], "mu-nan": ["--out", str(out), "--mu", "nan"]}
    t0 = time.perf_counter()
    code = main(["match", str(small_pair / "part.ply"), str(small_pair / "full.ply"), "--no-cache", *extra[case]])
    _one_line_error(code, capsys.readouterr().err)
    assert time.perf_counter() - t0 < 5, "refused only after the match"  # a generous bound: no solve ran
    assert not out.exists() and not list(tmp_path.glob("*.tmp*"))


def _pipeline_error(args: list[str], capsys) -> str:
    code = main(["run", "scan_to_template", *args])
    err = capsys.readouterr().err
    _one_line_error(code, err)
    return err


def test_run_refuses_bad_files_before_the_work(scan_inputs, tmp_path, capsys):
    base = ["--set", f"inputs.template={scan_inputs['template']}"]
    bad_yaml = tmp_path / "p.yaml"
    bad_yaml.write_bytes(b"name: \xff\xfe\n")
    code = main(["run", str(bad_yaml)])
    _one_line_error(code, capsys.readouterr().err, "UTF-8")
    bad_list = tmp_path / "scans.txt"
    bad_list.write_bytes(b"\xff\xfescan.ply\n")
    assert "UTF-8" in _pipeline_error(["--set", f"inputs.scan=@{bad_list}", *base, "--out", str(tmp_path / "o")],
                                      capsys)
    a_file = tmp_path / "taken"
    a_file.write_text("x")
    assert "not a folder" in _pipeline_error(["--set", f"inputs.scan={scan_inputs['scan']}", *base,
                                              "--out", str(a_file)], capsys)
    short_gt = tmp_path / "short.gt.txt"
    short_gt.write_text("".join((scan_inputs["gt"].read_text().splitlines(keepends=True))[:100]))
    t0 = time.perf_counter()
    err = _pipeline_error(["--set", f"inputs.scan={scan_inputs['scan']}", *base, "--set",
                           f"inputs.scan_ground_truth={short_gt}", "--out", str(tmp_path / "gt")], capsys)
    assert "rows" in err and time.perf_counter() - t0 < 20  # before clean, reconstruct and match
    assert not (tmp_path / "gt" / "mesh.ply").exists()


@pytest.mark.parametrize("shape", ["line", "plane", "huge"])
def test_degenerate_or_overflowing_scans_are_refused(scan_inputs, tmp_path, capsys, shape):
    rng = np.random.default_rng(0)
    t = rng.uniform(0, 1.7, 20000)
    points = {"line": np.stack([t, 0.001 * rng.standard_normal(len(t)), 0 * t], 1),
              "plane": np.stack([t, rng.uniform(0, 1.0, len(t)), 0 * t], 1),
              "huge": io.read_mesh(scan_inputs["scan"]).vertices * 1e160}[shape]
    scan = tmp_path / f"{shape}.ply"
    io.write_mesh(scan, Mesh(points, np.zeros((0, 3), dtype=np.int64)))
    err = _pipeline_error(["--set", f"inputs.scan={scan}", "--set", f"inputs.template={scan_inputs['template']}",
                           "--out", str(tmp_path / "o")], capsys)
    assert {"line": "line", "plane": "plane", "huge": "overflow"}[shape] in err
    assert not (tmp_path / "o" / "mesh.ply").exists()


# ---------------------------------------------------------------- concurrent runs, quiet stderr

def test_a_second_run_into_the_same_folder_stops_and_stderr_stays_quiet(small_run_sets, tmp_path):
    out = tmp_path / "o"
    first = subprocess.Popen([*CLI, "run", "scan_to_template", "--out", out, *small_run_sets],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lock = out / ".scanmatch.lock"
    deadline = time.monotonic() + 60
    while not (lock.exists() and lock.read_text().strip()) and time.monotonic() < deadline:
        time.sleep(0.05)
    second = subprocess.run([*CLI, "run", "scan_to_template", "--out", out, *small_run_sets],
                            capture_output=True, text=True, timeout=60)
    _one_line_error(second.returncode, second.stderr, "another scanmatch run")
    _, err = first.communicate(timeout=600)
    assert first.returncode == 0
    assert err == "", err  # no progress bars when stderr is not a terminal, no third-party chatter
    assert f"pid {first.pid}" in (out / "run.log").read_text()
