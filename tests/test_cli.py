"""The command line: contracts, one-line errors and exit codes."""

import json
import subprocess
import sys

import numpy as np
import pytest

from data_tools.shapes import ridged_sphere
from scanmatch import io
from scanmatch.cli import main
from scanmatch.mesh import Mesh, submesh


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    root = tmp_path_factory.mktemp("pair")
    v, f = ridged_sphere(3)
    full = Mesh(v, f)
    part = submesh(full, v[:, 0] < 0.5)
    io.write_mesh(root / "full.off", full)
    io.write_mesh(root / "part.ply", part)
    return root


def _run(args, capsys):
    code = main([str(a) for a in args])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_match_writes_map_corr_and_report(pair, capsys, tmp_path):
    out, corr, report = tmp_path / "m.map", tmp_path / "m.corr", tmp_path / "r.json"
    code, stdout, _ = _run(["match", pair / "part.ply", pair / "full.off", "--out", out, "--corr", corr,
                            "--report", report, "--k", 20, "--no-cache"], capsys)
    assert code == 0
    part = io.read_mesh(pair / "part.ply")
    full = io.read_mesh(pair / "full.off")
    m = io.read_map(out, n_expected=part.n_vertices, n_target=full.n_vertices)
    assert m.shape == (part.n_vertices,)
    rows = np.loadtxt(corr)
    assert rows.shape == (part.n_vertices, 4) and rows[:, 0].min() >= 1  # 1-based triangles
    rep = json.loads(report.read_text())
    for key in ("k", "rank", "iterations", "timings"):
        assert key in rep
    timings = rep["timings"]
    # A stage's seconds are summed over the two processes that may run it side by side (both shapes'
    # descriptors at once), so under load a stage can exceed the wall time, never twice it.
    for key in ("laplacian", "eigen", "descriptors", "solver", "refine", "map"):
        assert 0 < timings[key] < 2 * timings["total"], key


def _bad_inputs(pair, tmp_path):
    nan = tmp_path / "nan.off"
    nan.write_text("OFF\n3 1 0\n0 0 0\nnan 1 0\n0 1 1\n3 0 1 2\n")
    empty = tmp_path / "empty.off"
    empty.write_text("OFF\n0 0 0\n")
    onebased = tmp_path / "onebased.off"
    onebased.write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 1 2 3\n")
    garbage = tmp_path / "garbage.ply"
    garbage.write_text("not a ply file\n")
    return {"missing": tmp_path / "nope.off", "nan": nan, "empty": empty, "one-based": onebased,
            "garbage": garbage}


@pytest.mark.parametrize("case", ["missing", "nan", "empty", "one-based", "garbage"])
def test_bad_input_is_one_line_exit_2_and_no_output(pair, capsys, tmp_path, case):
    bad = _bad_inputs(pair, tmp_path)[case]
    out = tmp_path / "out.map"
    code, _, err = _run(["match", bad, pair / "full.off", "--out", out, "--no-cache"], capsys)
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("scanmatch: error:")
    assert not out.exists()
    assert not list(tmp_path.glob("*.tmp*"))


def test_unknown_option_exit_2(capsys):
    code, _, err = _run(["match", "a.off", "b.off", "--out", "m.map", "--bogus"], capsys)
    assert code == 2 and err.count("\n") == 1 and "--bogus" in err


def test_version_and_argument_parsing_load_no_numerical_library():
    # `scanmatch --version` and `--help` must answer at once: the matcher is imported lazily.
    code = ("import sys, scanmatch, scanmatch.cli; scanmatch.cli.build_parser(); "
            "print(sorted(m for m in ('numpy', 'scipy', 'open3d', 'pydantic') if m in sys.modules))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.stdout.strip() == "[]", proc.stdout + proc.stderr
    proc = subprocess.run([sys.executable, "-m", "scanmatch", "--version"], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0 and proc.stdout.startswith("scanmatch ")


def test_front_door_exports_resolve():
    import scanmatch

    for name in scanmatch.__all__:
        assert getattr(scanmatch, name) is not None, name
    with pytest.raises(AttributeError):
        scanmatch.no_such_name  # noqa: B018


def test_console_script_runs_as_a_process(pair, tmp_path):
    proc = subprocess.run([sys.executable, "-m", "scanmatch.cli", "match", str(pair / "nope.off"),
                           str(pair / "full.off"), "--out", str(tmp_path / "x.map")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and "nope.off" in proc.stderr


def test_match_process_prepares_on_two_cores_with_the_same_map(pair, capsys, tmp_path):
    # As a process, `match` prepares the shapes on two cores (a forked child); in-process
    # with --workers 1 everything runs here. The maps must agree bit for bit.
    args = [pair / "part.ply", pair / "full.off", "--k", "20", "--no-cache"]
    proc = subprocess.run([sys.executable, "-m", "scanmatch.cli", "match", *map(str, args),
                           "--out", str(tmp_path / "two.map")], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    code, _, _ = _run(["match", *args, "--out", tmp_path / "one.map", "--workers", "1"], capsys)
    assert code == 0
    assert (tmp_path / "two.map").read_text() == (tmp_path / "one.map").read_text()


def test_every_switch_can_be_turned_either_way_and_a_switch_not_given_keeps_the_callers_default():
    """A bench that runs with the pipeline's matcher settings (the orientation term on) must still
    be able to turn it off, and a command's own defaults must not be overridden by a switch
    nobody gave."""
    import argparse

    from scanmatch.cli import _match_options, add_option_flags
    from scanmatch.options import COMMAND_DEFAULTS, PIPELINE_MATCH_DEFAULTS, MatchOptions

    parser = argparse.ArgumentParser()
    add_option_flags(parser, MatchOptions, "matcher options", COMMAND_DEFAULTS)
    pipeline_on = PIPELINE_MATCH_DEFAULTS["refine_orientation"]
    assert pipeline_on and not MatchOptions().refine_orientation
    for given, command, pipeline in (([], False, True), (["--refine-orientation"], True, True),
                                     (["--no-refine-orientation"], False, False)):
        args = parser.parse_args(given)
        assert _match_options(args).refine_orientation is command
        assert _match_options(args, PIPELINE_MATCH_DEFAULTS).refine_orientation is pipeline
    assert _match_options(parser.parse_args(["--no-assess"])).assess is False
    assert _match_options(parser.parse_args(["--assess"])).assess is True
