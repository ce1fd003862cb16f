"""The HTML viewer: its packed data decoded back, and the page driven in a real headless Chromium."""

from __future__ import annotations

import base64
import io as stdio
import os
import re
import shutil
import zlib
from pathlib import Path

import numpy as np
import pytest
from test_pictures import small_body, write_sequence

from data_tools.humanoid import named_pose, pose_body
from scanmatch import io, pictures, view
from scanmatch.cli import main
from scanmatch.errors import InputError
from scanmatch.mesh import Mesh


def unpack(blob: str, dtype: str) -> np.ndarray:
    """What the page's unpack() does, in Python."""
    return np.frombuffer(zlib.decompress(base64.b64decode(blob)), dtype=dtype)


def test_packed_arrays_and_quantised_positions_decode_to_what_was_packed():
    rng = np.random.default_rng(0)
    faces = rng.integers(0, 70000, size=(50, 3))
    blob, kind = view.packed_faces(faces)
    assert kind == "u32" and (unpack(blob, "<u4").reshape(-1, 3) == faces).all()
    blob, kind = view.packed_faces(faces % 1000)
    assert kind == "u16" and (unpack(blob, "<u2").reshape(-1, 3) == faces % 1000).all()
    points = rng.normal(size=(200, 3)) * [0.3, 1.0, 0.2]
    quant = view.quant_box(points)
    q = unpack(view.pack(view.quantise(points, quant), "<u2"), "<u2").reshape(-1, 3)
    back = np.asarray(quant["lo"]) + q * np.asarray(quant["step"])
    assert (np.abs(back - points) <= np.asarray(quant["step"]) / 2 + 1e-12).all()


def test_template_points_on_the_scan_from_a_many_to_one_map():
    template = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [10, 0, 0]])
    scan = np.array([[0.0, 0.1, 0], [0.0, -0.1, 0], [0.0, 0.02, 0], [1.0, 0.5, 0]])
    mesh_map = np.array([0, 0, 0, 1])
    positions, found = view.template_on_scan_from_map(template, scan, mesh_map, radius=1.5)
    assert found.tolist() == [True, True, True, False]
    np.testing.assert_allclose(positions[0], scan[2])  # of vertex 0's three, the one nearest their centroid
    np.testing.assert_allclose(positions[1], scan[3])
    np.testing.assert_allclose(positions[2], scan[3])  # not hit: that of the nearest hit vertex (1)
    assert np.isnan(positions[3]).all()  # nothing within the radius


def test_the_page_holds_everything_it_needs(tmp_path):
    template, skeleton = small_body()
    write_sequence(tmp_path, template, skeleton, n_frames=3, scans_for=(0,))
    page = pictures.write_viewer(tmp_path).read_text(encoding="utf-8")
    # Offline: nothing is loaded from elsewhere.
    assert not re.search(r"<(script|link|img)[^>]+(src|href)=", page)
    assert "three.js" in page and "scanmatchViewer" in page
    assert (Path(view.__file__).parent / "viewer" / "three.LICENSE").is_file()


# ---------------------------------------------------------------- in a real browser

def find_chromium() -> str | None:
    """The system's Chromium: ``$SCANMATCH_CHROMIUM``, else ``chromium`` or ``chromium-browser`` on the PATH."""
    env = os.environ.get("SCANMATCH_CHROMIUM")
    if env:
        return env
    return shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.fixture(scope="module")
def browser():
    executable = find_chromium()
    if executable is None:
        pytest.skip("no Chromium found (apt-get install chromium, or set SCANMATCH_CHROMIUM): viewer not tested "
                    "in a browser")
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as p:
        # SwiftShader: WebGL in software, as on a machine without a GPU or a display.
        b = p.chromium.launch(executable_path=executable, headless=True,
                              args=["--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--no-sandbox"])
        yield b
        b.close()


def open_page(browser, path: Path):
    """The page at ``path``, loaded and drawn; ``page.errors`` collects the script errors raised in it later."""
    page = browser.new_page(viewport={"width": 1000, "height": 600})
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.goto(path.resolve().as_uri())
    page.wait_for_function("window.scanmatchViewer && (window.scanmatchViewer.ready || window.scanmatchViewer.error)",
                           timeout=60_000)
    assert page.evaluate("window.scanmatchViewer.error || null") is None, errors
    assert not errors
    page.errors = errors
    return page


def screenshot(page) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(stdio.BytesIO(page.screenshot())).convert("RGB")).astype(int)


def halves(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The template (left) and scan (right) halves of the drawing area (below the bar and captions)."""
    area = image[70:]
    return area[:, : area.shape[1] // 2], area[:, area.shape[1] // 2:]


def front_vertex(vertices: np.ndarray, x: float, y: float) -> int:
    """The vertex nearest the viewer (largest z) among those near (x, y): a point a click there hits."""
    near = np.flatnonzero(np.hypot(vertices[:, 0] - x, vertices[:, 1] - y) < 0.04)
    return int(near[np.argmax(vertices[near, 2])])


def red_pixels(image: np.ndarray) -> int:
    """Pixels of the match marker's red."""
    return int(((image[..., 0] > 200) & (image[..., 1] < 60) & (image[..., 2] < 60)).sum())


def test_a_single_scan_page_draws_both_meshes_and_a_pick_marks_the_match(browser, tmp_path):
    template, skeleton = small_body()
    posed = pose_body(template, skeleton, named_pose("walk"))
    # The scan: the posed body, matched exactly.
    single_scan_folder(tmp_path, template, posed, np.arange(template.n_vertices))
    assert main(["view", str(tmp_path)]) == 0
    page = open_page(browser, tmp_path / "view.html")
    before = screenshot(page)
    for half in halves(before):
        drawn = (half < 240).any(axis=2)
        assert 0.03 < drawn.mean() < 0.8  # a body on each side, not a blank or a filled canvas
    assert red_pixels(before) == 0
    # Click the chest of the template: the marker appears on the scan at the same body point.
    chest = template.vertices[front_vertex(template.vertices, 0.05, 1.25)]
    x, y = page.evaluate("p => window.scanmatchViewer.project('template', p)", chest.tolist())
    page.mouse.click(x, y)
    picked = page.evaluate("window.scanmatchViewer.pick")
    state = page.evaluate("window.scanmatchViewer.markerState()")
    vertex = picked["templateVertex"]
    assert np.linalg.norm(template.vertices[vertex] - chest) < 0.05
    np.testing.assert_allclose(state["scan"]["match"], posed.vertices[vertex], atol=2e-3)
    after = screenshot(page)
    assert red_pixels(halves(after)[1]) > 20 and red_pixels(halves(after)[0]) == 0
    # The other way: a click on the scan marks its template vertex on the template.
    belly = posed.vertices[front_vertex(posed.vertices, -0.05, 1.0)]
    x, y = page.evaluate("p => window.scanmatchViewer.project('scan', p)", belly.tolist())
    page.mouse.click(x, y)
    picked = page.evaluate("window.scanmatchViewer.pick")
    assert picked["side"] == "scan"
    np.testing.assert_allclose(page.evaluate("window.scanmatchViewer.markerState()")["template"]["match"],
                               template.vertices[picked["scanVertex"]], atol=2e-3)
    assert red_pixels(halves(screenshot(page))[0]) > 20
    assert not page.errors
    page.close()


def test_a_sequence_page_steps_through_frames_and_follows_the_pick(browser, tmp_path):
    template, skeleton = small_body()
    positions = write_sequence(tmp_path, template, skeleton, n_frames=4, scans_for=(0, 1, 3))
    assert main(["view", str(tmp_path), "--out", str(tmp_path / "page.html")]) == 0
    page = open_page(browser, tmp_path / "page.html")
    assert page.text_content("#frame-label").startswith("frame_000 (1/4)")
    shoulder = positions[0, front_vertex(positions[0], -0.2, 1.35)]
    x, y = page.evaluate("p => window.scanmatchViewer.project('template', p)", shoulder.tolist())
    page.mouse.click(x, y)
    vertex = page.evaluate("window.scanmatchViewer.pick")["templateVertex"]
    first = screenshot(page)
    page.click("#next")
    page.click("#next")
    assert page.evaluate("window.scanmatchViewer.frame") == 2
    assert "no scan mesh" in page.text_content("#frame-label")  # frame 2 has no scan folder
    x, y = page.evaluate("p => window.scanmatchViewer.project('scan', p)", shoulder.tolist())
    page.mouse.click(x, y)  # where the last frame's scan was: nothing to pick, the pick stays
    assert page.evaluate("window.scanmatchViewer.pick")["templateVertex"] == vertex and not page.errors
    page.keyboard.press("ArrowRight")
    assert page.text_content("#frame-label").startswith("frame_003 (4/4)")
    # The pick follows its template vertex: the marker sits at the vertex' track in this frame.
    state = page.evaluate("window.scanmatchViewer.markerState()")
    np.testing.assert_allclose(state["scan"]["match"], positions[3, vertex], atol=2e-3)
    np.testing.assert_allclose(state["template"]["picked"], positions[3, vertex], atol=2e-3)
    last = screenshot(page)
    assert np.abs(halves(last)[0] - halves(first)[0]).mean() > 0.5  # the template moved
    assert not page.errors
    page.close()


def test_a_pick_where_the_scan_has_nothing_says_so(browser, tmp_path):
    template, _ = small_body()
    upper = np.flatnonzero(template.vertices[:, 1] > 1.0)  # the scan: the upper body only
    keep = np.zeros(template.n_vertices, bool)
    keep[upper] = True
    faces = template.faces[keep[template.faces].all(axis=1)]
    renumber = np.cumsum(keep) - 1
    io.write_mesh(tmp_path / "mesh.ply", Mesh(template.vertices[keep], renumber[faces]))
    io.write_map(tmp_path / "mesh_to_template.map", upper)
    io.write_mesh(tmp_path / "template.ply", template)
    io.write_json(tmp_path / "report.json", {"template": "template.ply"})  # relative to the folder
    pictures.write_viewer(tmp_path)
    page = open_page(browser, tmp_path / "view.html")
    foot = template.vertices[front_vertex(template.vertices, 0.1, 0.3)]
    x, y = page.evaluate("p => window.scanmatchViewer.project('template', p)", foot.tolist())
    page.mouse.click(x, y)
    assert "not seen on this scan" in page.text_content("#info")
    assert page.evaluate("window.scanmatchViewer.markerState()")["scan"]["match"] is None
    assert not page.errors
    page.close()


def single_scan_folder(root: Path, template: Mesh, scan: Mesh, mesh_map: np.ndarray) -> Path:
    io.write_mesh(root / "template.ply", template)
    io.write_json(root / "report.json", {"template_file": str(root / "template.ply")})
    io.write_mesh(root / "mesh.ply", scan)
    io.write_map(root / "mesh_to_template.map", mesh_map)
    return root


def test_a_template_on_scan_file_gives_the_template_side_its_points_and_coverage(tmp_path):
    template, _ = small_body()
    single_scan_folder(tmp_path, template, template, np.arange(template.n_vertices))
    # Points deliberately off the map's answer (shifted), so that the page can only have them from the file.
    on_scan = template.vertices + [0.0, 0.0, 0.01]
    visible = template.vertices[:, 1] > 0.9
    on_scan[~visible] = np.nan
    np.savez(tmp_path / "template_on_scan.npz", positions=on_scan.astype(np.float32), visible=visible,
             face=np.zeros(template.n_vertices, np.int64), barycentric=np.full((template.n_vertices, 3), 1 / 3),
             confidence=np.ones(template.n_vertices))
    data = pictures._scan_viewer_data(tmp_path)
    frame = data["frames"][0]
    found = unpack(frame["match"]["found"], "u1").astype(bool)
    assert (found == visible).all()
    q = unpack(frame["match"]["positions"], "<u2").reshape(-1, 3)
    back = np.asarray(frame["match"]["quant"]["lo"]) + q * np.asarray(frame["match"]["quant"]["step"])
    np.testing.assert_allclose(back[visible], on_scan[visible], atol=1e-4)
    assert (unpack(frame["visible"], "u1").astype(bool) == visible).all()
    # The contact sheet greys what the scan does not cover; a file for another template is refused.
    pictures.write_contact_sheet(tmp_path, template, np.arange(template.n_vertices), template)
    np.savez(tmp_path / "template_on_scan.npz", visible=np.ones(5, bool))
    with pytest.raises(InputError, match="'visible' has shape"):
        pictures.write_contact_sheet(tmp_path, template, np.arange(template.n_vertices), template)


def test_view_of_a_folder_that_is_no_run_fails_in_one_line(tmp_path, capsys):
    assert main(["view", str(tmp_path / "missing")]) == 2
    assert main(["view", str(tmp_path)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert "no such folder" in err[0] and "not a scanmatch run folder" in err[1]
    assert not list(tmp_path.iterdir())


def test_the_viewer_reads_a_real_pipeline_run(finished_scan_run, tmp_path):
    page_path = pictures.write_viewer(finished_scan_run, tmp_path / "run.html")
    data = pictures._scan_viewer_data(finished_scan_run)
    frame = data["frames"][0]
    mesh = io.read_mesh(finished_scan_run / "mesh.ply")
    mesh_map = io.read_map(finished_scan_run / "mesh_to_template.map")
    assert (unpack(frame["scan"]["map"], "<i4") == mesh_map).all()
    # The scan covers the front of the body, whose template vertices find a point on it.
    found = unpack(frame["match"]["found"], "u1").astype(bool)
    assert 0.3 < found.mean() <= 1.0
    face_dtype = {"u16": "<u2", "u32": "<u4"}[frame["scan"]["faces_type"]]
    assert len(unpack(frame["scan"]["faces"], face_dtype)) == 3 * len(mesh.faces)
    assert page_path.stat().st_size < 5 * 2**20
