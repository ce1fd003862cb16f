"""The sequence pipeline end to end on a short generated sequence (the embedded default, made small)."""

import json

import numpy as np
import pytest
from conftest import SMALL_RUN
from PIL import Image

from data_tools.sequence import generated_poses, make_generated
from scanmatch import io
from scanmatch.cli import main
from scanmatch.errors import InputError
from scanmatch.pointcache import read_pc2
from scanmatch.sequence import _frame_force, resolve_frames, sequence_config

FRAMES = 3


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    root = tmp_path_factory.mktemp("sequence")
    # The first frames of the default sequence's length: its steps between frames, three frames only.
    make_generated(root, n_frames=24, target_vertices=3000, resolution=(120, 180))
    return root


@pytest.fixture(scope="module")
def run_sequence(sequence):
    def run(out, *extra):
        frames = ", ".join(str(sequence / "frames" / f"frame_{t:04d}.ply") for t in range(FRAMES))
        sets = [f"inputs.frames=[{frames}]", f"inputs.template={sequence / 'template.ply'}",
                f"inputs.template_symmetry={sequence / 'template_symmetry.map'}", *SMALL_RUN, *extra]
        return main(["run", "sequence_to_template", "--out", str(out), *[a for s in sets for a in ("--set", s)]])
    return run


@pytest.fixture(scope="module")
def finished(run_sequence, tmp_path_factory):
    out = tmp_path_factory.mktemp("tracked")
    assert run_sequence(out, "sequence.workers=2") == 0  # the frames reconstructed in a second process
    return out


def test_tracks_follow_the_template_through_the_frames(finished, sequence):
    template = io.read_mesh(sequence / "template.ply")
    with np.load(finished / "tracks.npz") as tracks:
        positions, visible, confidence = tracks["positions"], tracks["visible"], tracks["confidence"]
        assert positions.shape == (FRAMES, template.n_vertices, 3) and positions.dtype == np.float32
        assert visible.shape == confidence.shape == (FRAMES, template.n_vertices) and visible.dtype == bool
        assert tracks["frames"].tolist() == [f"frame_{t:04d}" for t in range(FRAMES)]
        np.testing.assert_array_equal(tracks["faces"], template.faces)
    for t in range(FRAMES):
        truth = io.read_mesh(sequence / "truth" / f"frame_{t:04d}.ply").vertices
        error = np.linalg.norm(positions[t] - truth, axis=1)[visible[t]]
        # A right track lies within a few centimetres (the scan's noise, the remeshed scan's edges);
        # a left/right swap or a limb on the wrong limb puts much of the body tens of centimetres off.
        assert np.median(error) < 0.03 and np.mean(error > 0.15) < 0.02, t
        assert 0.7 < visible[t].mean() <= 1.0  # the soles and occluded folds are not seen
        on_scan = np.load(finished / "frames" / f"frame_{t:04d}" / "template_on_scan.npz")
        assert set(on_scan.files) == {"positions", "visible", "face", "barycentric", "confidence"}
        np.testing.assert_array_equal(on_scan["positions"], positions[t])
    cache, _, _ = read_pc2(finished / "tracks.pc2")
    np.testing.assert_array_equal(cache, positions)
    assert io.read_mesh(finished / "template_tracked.ply").n_vertices == template.n_vertices


def test_sequence_report(finished):
    report = json.loads((finished / "report.json").read_text())
    assert report["frames"] == FRAMES and report["frames_failed"] == 0
    rows = report["per_frame"]
    assert rows[0]["start"] == "cold"
    assert rows[1]["re_solved"]["why"] == "audit"  # frame 1 is checked against a cold solve
    assert rows[2]["start"] == "warm" and rows[2]["carried_gap"] < 0.05
    # A warm frame's map is zoomed out as a cold one's is (both compared at one resolution).
    warm = json.loads((finished / "frames" / "frame_0002" / "report.json").read_text())["stages"]["match"]
    assert warm["details"]["zoom_k"] > warm["k"]
    assert report["temporal_consistency"]["mean_jitter_x100"] > 0
    assert rows[2]["jitter"] is not None and rows[0]["speed"] is None
    assert report["peak_memory_mb"]["process"] > 0
    assert not (finished / ".tracks").exists() and not list(finished.rglob("*.tmp"))


def test_each_frame_is_textured_and_the_sequence_is_drawn(finished):
    for t in range(FRAMES):
        frame = finished / "frames" / f"frame_{t:04d}"
        mesh, face_uv, _, _ = io.read_obj_materials(frame / "mesh_textured.obj")
        assert mesh.n_vertices == io.read_mesh(frame / "mesh.ply").n_vertices and np.isfinite(face_uv).all()
        assert not (frame / "contact_sheet.png").exists()  # one for the sequence, not one per frame
    report = json.loads((finished / "report.json").read_text())
    assert set(report["pictures"]) == {"video_seconds", "viewer_seconds", "contact_sheet_seconds",
                                       "contact_sheet_frame"}
    scores = {row["frame"]: row["confidence_score"] for row in report["per_frame"]}
    assert scores[report["pictures"]["contact_sheet_frame"]] == min(scores.values())
    assert Image.open(finished / "contact_sheet.png").size[0] > 0
    assert (finished / "tracks.mp4").read_bytes()[4:8] == b"ftyp"  # an MP4 container
    page = (finished / "view.html").read_text()
    assert page.startswith("<!DOCTYPE html>") and "frame_0002" in page


def test_rerun_reuses_every_frame(finished, run_sequence):
    assert run_sequence(finished) == 0
    report = json.loads((finished / "report.json").read_text())
    assert all(row["match_cached"] for row in report["per_frame"])


def test_reconstruction_ahead_gives_what_one_process_gives(finished, run_sequence, tmp_path):
    report = json.loads((finished / "report.json").read_text())
    assert report["reconstructed_ahead"] == FRAMES
    assert all(row["reconstructed_ahead_cpu_seconds"] > 0 for row in report["per_frame"])
    assert report["median_interval_seconds"] > 0 and report["median_cpu_seconds_per_frame"] > 0
    stages = json.loads((finished / "frames" / "frame_0001" / "report.json").read_text())["stages"]
    assert stages["remesh"]["cached"] and stages["remesh"]["computed_cpu_seconds"] > 0
    assert run_sequence(tmp_path, "sequence.workers=1") == 0
    alone = json.loads((tmp_path / "report.json").read_text())
    assert alone["reconstructed_ahead"] == 0
    for t in range(FRAMES):
        frame = f"frames/frame_{t:04d}"
        assert (finished / frame / "mesh.ply").read_bytes() == (tmp_path / frame / "mesh.ply").read_bytes()
        np.testing.assert_array_equal(io.read_map(finished / frame / "scan_to_template.map"),
                                      io.read_map(tmp_path / frame / "scan_to_template.map"))


def test_frame_force_after_reconstruction_ahead():
    assert _frame_force({"clean"}, reconstructed=True) == {"match"}  # forcing clean forced what follows
    assert _frame_force({"match"}, reconstructed=True) == {"match"}
    assert _frame_force({"remesh", "export"}, reconstructed=True) == {"match", "export"}
    assert _frame_force({"clean"}, reconstructed=False) == {"clean"}
    assert _frame_force(set(), reconstructed=True) == set()


def test_sequence_frames_are_thinned_unless_the_pipeline_says_otherwise(capsys):
    from scanmatch.config import load_pipeline
    from scanmatch.options import SEQUENCE_CLEAN_DEFAULTS

    thinned = SEQUENCE_CLEAN_DEFAULTS["max_points"]
    assert thinned > 0
    assert sequence_config(load_pipeline("sequence_to_template")).clean.max_points == thinned
    assert sequence_config(load_pipeline("sequence_to_template", ["clean.max_points=0"])).clean.max_points == 0
    kept = sequence_config(load_pipeline("sequence_to_template", ["clean.min_points=500"])).clean
    assert (kept.max_points, kept.min_points) == (thinned, 500)
    assert load_pipeline("scan_to_template").clean.max_points == 0  # single scans keep every point
    assert main(["run", "sequence_to_template", "--print-config"]) == 0
    assert f"max_points: {thinned}" in capsys.readouterr().out


def test_frames_in_natural_order(tmp_path):
    for name in ("f10.ply", "f2.ply", "f1.ply"):
        (tmp_path / name).write_text("ply\n")
    assert [p.name for p in resolve_frames(str(tmp_path / "f*.ply"))] == ["f1.ply", "f2.ply", "f10.ply"]
    listed = [str(tmp_path / "f10.ply"), str(tmp_path / "f1.ply")]
    assert [p.name for p in resolve_frames(listed)] == ["f10.ply", "f1.ply"]  # a list keeps its order
    with pytest.raises(InputError, match="listed twice"):
        resolve_frames([*listed, listed[0]])
    with pytest.raises(InputError, match="matches no file"):
        resolve_frames(str(tmp_path / "none*.ply"))


def test_bad_frames_fail_with_one_line(tmp_path, capsys):
    code = main(["run", "sequence_to_template", "--out", str(tmp_path / "out"),
                 "--set", f"inputs.frames={tmp_path / 'missing*.ply'}", "--set", "inputs.template=t.ply"])
    assert code != 0
    assert "matches no file" in capsys.readouterr().err


def test_generated_poses_walk_then_touch():
    poses = generated_poses(24)  # the default length
    assert len(poses) == 24
    # Consecutive poses differ by small steps (a sequence, not a set of unrelated poses).
    zero = np.zeros(3)
    steps = [max(np.abs(a.get(j, zero) - b.get(j, zero)).max() for j in {*a, *b}) for a, b in zip(poses, poses[1:])]
    assert 0.02 < max(steps) < 0.35  # radians per frame: moving, in small steps
