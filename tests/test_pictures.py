"""Contact sheets and tracking videos: rendered headless, checked on meshes whose picture is known."""

from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np
import pytest

from data_tools.humanoid import named_pose, pose_body, rest_body, symmetry_map
from scanmatch import io, pictures, render
from scanmatch.cli import main
from scanmatch.errors import InputError
from scanmatch.export import correspondence_colors
from scanmatch.mesh import Mesh

REPO = Path(__file__).resolve().parents[1]


def _box(size=(1.0, 2.0, 0.5)) -> Mesh:
    """An axis-aligned box centred at the origin, 12 triangles."""
    sx, sy, sz = np.asarray(size) / 2
    v = np.array([[x, y, z] for x in (-sx, sx) for y in (-sy, sy) for z in (-sz, sz)])
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    faces = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))])
    return Mesh(v, faces)


@functools.cache
def small_body() -> tuple[Mesh, object]:
    """The generated body at rest (1500 vertices) and its skeleton, made once per test process."""
    return rest_body(target_vertices=1500)


@pytest.fixture(scope="module")
def body():
    return small_body()


def test_body_frame_looks_along_the_thinnest_axis_with_the_longest_up():
    frame = render.body_frame(_box((1.0, 2.0, 0.5)).vertices)
    np.testing.assert_allclose(frame, [[1, 0, 0], [0, 1, 0], [0, 0, 1]])
    frame = render.body_frame(_box((0.4, 1.0, 2.0)).vertices)  # z longest, x thinnest
    np.testing.assert_allclose(frame[1], [0, 0, 1])
    np.testing.assert_allclose(frame[2], [1, 0, 0])
    assert np.isclose(np.linalg.det(frame), 1.0)
    np.testing.assert_allclose(render.back_frame(frame)[2], [-1, 0, 0])


def test_front_and_back_show_the_faces_of_their_side():
    box = _box()
    colors = np.where(box.vertices[:, 2:3] > 0, [1.0, 0.0, 0.0], [0.0, 0.0, 1.0])  # +z corners red
    front = render.body_frame(box.vertices)
    for camera, channel in ((front, 0), (render.back_frame(front), 2)):
        image = render.render_mesh(box.vertices, box.faces, colors, camera, center=np.zeros(3), half_height=1.5,
                                   size=(120, 160))
        assert image.shape == (160, 120, 3) and image.dtype == np.uint8
        middle = image[70:90, 50:70].reshape(-1, 3).astype(int)
        # The face toward the camera has all four corners of one colour: pure at full light.
        assert (middle[:, channel] > 200).all() and (middle[:, 1] < 30).all(), camera
        assert (image[:5, :5] == 255).all()  # background


def _panel(sheet: np.ndarray, row: int, col: int, size=(120, 160), caption: int = 20) -> np.ndarray:
    """One panel of a contact sheet without its caption, as int."""
    w, h = size
    return sheet[row * h + caption:(row + 1) * h, col * w:(col + 1) * w].astype(int)


def _is_grey(pixels: np.ndarray) -> bool:
    return bool(np.abs(pixels - pixels.mean(axis=1, keepdims=True)).max() <= 2)


def test_contact_sheet_of_a_perfect_map_shows_twin_panels_and_a_flip_shows(body):
    template, _ = body
    colors = correspondence_colors(template.vertices)
    identity = np.arange(template.n_vertices)
    args = (template.vertices, template.faces, template.vertices, template.faces)
    sheet = render.contact_sheet(*args, identity, colors, panel_size=(120, 160))
    assert sheet.shape == (320, 240, 3)
    flipped = render.contact_sheet(*args, symmetry_map(template), colors, panel_size=(120, 160))
    for row in (0, 1):
        scan, tmpl = _panel(sheet, row, 0), _panel(sheet, row, 1)
        painted = (tmpl < 250).any(axis=2)
        assert 0.1 < painted.mean() < 0.9  # a body, not an empty or a filled frame
        assert np.abs(scan - tmpl).mean() < 0.5
        # The mirrored map (left <-> right) paints the scan with the other side's colours: it shows.
        assert np.abs(_panel(flipped, row, 0) - tmpl).mean() > 3
    # Template vertices the scan does not cover are grey.
    hidden = np.zeros(template.n_vertices, bool)
    grey = _panel(render.contact_sheet(*args, identity, colors, template_visible=hidden, panel_size=(120, 160)),
                  0, 1)
    assert _is_grey(grey[(grey < 250).any(axis=2)])


def test_unmatched_scan_vertices_are_grey(body):
    template, _ = body
    none = np.full(template.n_vertices, -1)
    sheet = render.contact_sheet(template.vertices, template.faces, template.vertices, template.faces, none,
                                 correspondence_colors(template.vertices), panel_size=(120, 160))
    scan = _panel(sheet, 0, 0)
    assert _is_grey(scan[(scan < 250).any(axis=2)])


# ---------------------------------------------------------------- the pipeline writes the sheet

def test_every_run_writes_its_contact_sheet_and_the_template_path(finished_scan_run, scan_inputs, tmp_path,
                                                                   monkeypatch):
    from PIL import Image

    run = finished_scan_run
    sheet = np.asarray(Image.open(run / "contact_sheet.png"))
    assert sheet.ndim == 3 and sheet.shape[0] > 600 and sheet.shape[1] >= 720
    report = json.loads((run / "report.json").read_text())
    assert Path(report["template_file"]).is_absolute()
    assert Path(report["template_file"]).samefile(scan_inputs["template"])
    # Re-rendered from the folder alone, from another directory, it is the same picture.
    monkeypatch.chdir(tmp_path)
    assert main(["render", str(run), "--out", str(tmp_path / "again.png")]) == 0
    again = np.asarray(Image.open(tmp_path / "again.png"))
    assert again.shape == sheet.shape and np.abs(again.astype(int) - sheet).mean() < 1.0


def test_a_folder_without_run_outputs_is_refused_in_one_line(tmp_path, capsys):
    assert main(["render", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not a scanmatch run folder" in err
    assert not list(tmp_path.iterdir())


# ---------------------------------------------------------------- sequences

def write_sequence(root: Path, template: Mesh, skeleton, n_frames: int = 4, scans_for=(0, 2)) -> np.ndarray:
    """A synthetic sequence folder: the body walking, tracked exactly; returns positions (F, V, 3).

    Frames in ``scans_for`` get a per-frame run folder whose scan mesh is the
    posed body itself (identity map); the others have none.
    """
    walk = named_pose("walk")
    positions = np.stack([pose_body(template, skeleton, {k: v * t / max(n_frames - 1, 1) for k, v in walk.items()}
                                    ).vertices for t in range(n_frames)]).astype(np.float32)
    visible = np.ones((n_frames, template.n_vertices), bool)
    visible[:, template.vertices[:, 2] < 0] = False  # the back is never seen
    frames = np.array([f"frame_{t:03d}" for t in range(n_frames)])
    np.savez(root / "tracks.npz", positions=positions, visible=visible, frames=frames, faces=template.faces,
             confidence=np.ones((n_frames, template.n_vertices), np.float32))
    io.write_mesh(root / "template.ply", template)
    io.write_json(root / "report.json", {"template_file": str(root / "template.ply")})
    for t in scans_for:
        folder = root / frames[t]
        folder.mkdir()
        io.write_mesh(folder / "mesh.ply", Mesh(positions[t].astype(float), template.faces))
        io.write_map(folder / "mesh_to_template.map", np.arange(template.n_vertices))
    return positions


def test_tracking_video_has_one_picture_per_frame_with_the_scans_beside(body, tmp_path):
    import imageio_ffmpeg

    template, skeleton = body
    write_sequence(tmp_path, template, skeleton)
    assert main(["render", str(tmp_path)]) == 0
    video = tmp_path / "tracks.mp4"
    reader = imageio_ffmpeg.read_frames(str(video))
    meta = reader.__next__()
    width, height = meta["size"]
    frames = [np.frombuffer(f, np.uint8).reshape(height, width, 3) for f in reader]
    assert len(frames) == 4 and width % 2 == 0 and height % 2 == 0
    left, right = frames[0][40:, : width // 2].astype(int), frames[0][40:, width // 2:].astype(int)
    assert (left < 200).any(axis=2).mean() > 0.05  # the tracked template is drawn
    # Frame 0 has a scan (the same body, identity map): its panel matches the template's, up to the
    # grey of the unseen back and the video's compression.
    assert (right < 200).any(axis=2).mean() > 0.05
    # Frame 1 has no scan folder: the right panel is empty.
    assert (frames[1][40:, width // 2:] > 230).all(axis=2).mean() > 0.99
    # The body moves: consecutive frames differ on the template side.
    assert np.abs(frames[0][40:, : width // 2].astype(int) - frames[3][40:, : width // 2]).mean() > 1
    assert not list(tmp_path.glob(".*tmp*"))


def test_tracks_are_streamed_frame_by_frame(body, tmp_path):
    template, skeleton = body
    positions = write_sequence(tmp_path, template, skeleton, n_frames=3, scans_for=())
    tracks = pictures.read_tracks(tmp_path / "tracks.npz")
    assert (tracks.n_frames, tracks.n_vertices) == (3, template.n_vertices)
    streamed = list(pictures.iter_track_positions(tracks))
    np.testing.assert_array_equal(np.stack(streamed), positions)


def test_a_malformed_tracks_file_is_refused_in_one_line(body, tmp_path, capsys):
    template, _ = body
    np.savez(tmp_path / "tracks.npz", positions=np.zeros((2, 5, 3), np.float32), visible=np.ones((2, 4), bool),
             frames=np.array(["a", "b"]), faces=np.array([[0, 1, 2]]))
    assert main(["render", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "'visible' has shape (2, 4)" in err
    assert not list(tmp_path.glob("*.mp4"))
    with pytest.raises(InputError, match="no array 'faces'"):
        np.savez(tmp_path / "t2.npz", positions=np.zeros((2, 5, 3), np.float32), visible=np.ones((2, 5), bool),
                 frames=np.array(["a", "b"]))
        pictures.read_tracks(tmp_path / "t2.npz")


def test_the_pipeline_option_turns_the_sheet_off():
    from scanmatch.config import load_pipeline

    config = load_pipeline(REPO / "pipelines" / "scan_to_template.yaml", ["export.contact_sheet=false"])
    assert config.export.contact_sheet is False
    assert load_pipeline(REPO / "pipelines" / "scan_to_template.yaml", []).export.contact_sheet is True




def test_render_refuses_an_output_name_of_the_wrong_kind(body, tmp_path, capsys):
    template, skeleton = body
    write_sequence(tmp_path, template, skeleton, n_frames=2, scans_for=())
    assert main(["render", str(tmp_path), "--out", str(tmp_path / "video.png")]) == 2
    assert "give a .mp4 file name" in capsys.readouterr().err
    assert not list(tmp_path.glob("video*"))
