"""Pictures of run folders: the files side of :mod:`scanmatch.render` and :mod:`scanmatch.view`.

Reads what a run wrote (see README "Output contract") and writes
``contact_sheet.png`` (one scan), ``tracks.mp4`` (a sequence) and
``view.html`` (either). A run folder is one of:

- a **single-scan folder**: ``mesh.ply``, ``mesh_to_template.map``,
  ``report.json`` (the template's path), optionally ``template_on_scan.npz``
  (``visible`` (V,) bool) and ``template_colored.ply``;
- a **sequence folder**: ``tracks.npz`` (``positions`` (F, V, 3) float32,
  ``visible`` (F, V) bool, optional ``confidence`` (F, V), ``frames`` (F,)
  names, ``faces`` (T, 3) template triangles) and one single-scan folder per
  frame, ``DIR/<frame name>/`` (or ``DIR/<name without extension>/``).
"""

from __future__ import annotations

import json
import os
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import io, render, view
from .errors import InputError
from .export import correspondence_colors
from .mesh import Mesh


def _read_report(folder: Path) -> dict:
    path = folder / "report.json"
    if not path.is_file():
        return {}
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: not a readable report ({exc})") from None


def find_template(folder: Path) -> Mesh | None:
    """The template a run folder was matched against, or None when it cannot be found.

    Tried in order: ``report.json``'s ``template_file`` (absolute, written by
    every run), its ``template`` (as given on the command line: relative to
    the current directory, then to the folder), and ``template_colored.ply``
    (the template's vertices and faces, in its own vertex order).
    """
    report = _read_report(folder)
    candidates = [report.get("template_file"), report.get("template")]
    for name in candidates:
        if not name:
            continue
        for path in (Path(name), folder / name) if not Path(name).is_absolute() else (Path(name),):
            if path.is_file():
                return io.read_mesh(path)
    colored = folder / "template_colored.ply"
    return io.read_mesh(colored) if colored.is_file() else None


def _template_visible(folder: Path, n_template: int) -> np.ndarray | None:
    """``template_on_scan.npz``'s ``visible`` (n,) bool when the folder holds it, else None."""
    path = folder / "template_on_scan.npz"
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            visible = np.asarray(data["visible"], dtype=bool)
    except (OSError, ValueError, KeyError, zipfile.BadZipFile) as exc:
        raise InputError(f"{path}: cannot read 'visible' ({exc})") from None
    if visible.shape != (n_template,):
        raise InputError(f"{path}: 'visible' has shape {visible.shape}, the template has {n_template} vertices")
    return visible


@dataclass
class ScanRun:
    """One single-scan run folder, read.

    Attributes:
        mesh: the scan mesh (``mesh.ply``).
        mesh_map: (v,) int64 template vertex of each mesh vertex.
        template: the template mesh.
        template_visible: (n,) bool from ``template_on_scan.npz``, or None.
        confidence: (v,) float from ``mesh_to_template.confidence``, or None.
    """

    mesh: Mesh
    mesh_map: np.ndarray
    template: Mesh
    template_visible: np.ndarray | None
    confidence: np.ndarray | None


def read_scan_run(folder: str | os.PathLike, template: Mesh | None = None) -> ScanRun:
    """Read a single-scan run folder (``template``: use this one instead of looking it up).

    Raises:
        InputError: a file of the contract is missing or inconsistent.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: no such folder")
    for name in ("mesh.ply", "mesh_to_template.map"):
        if not (folder / name).is_file():
            raise InputError(f"{folder}: no {name}: not a scanmatch run folder")
    if template is None:
        template = find_template(folder)
    if template is None:
        raise InputError(f"{folder}: cannot find the template (report.json names none that exists, and there is "
                         f"no template_colored.ply)")
    mesh = io.read_mesh(folder / "mesh.ply")
    mesh_map = io.read_map(folder / "mesh_to_template.map", n_expected=mesh.n_vertices, n_target=template.n_vertices)
    conf_path = folder / "mesh_to_template.confidence"
    confidence = io.read_values(conf_path, n_expected=mesh.n_vertices) if conf_path.is_file() else None
    return ScanRun(mesh, mesh_map, template, _template_visible(folder, template.n_vertices), confidence)


def sheet_of_run(run: ScanRun, title: str | None = None) -> np.ndarray:
    """The contact sheet (:func:`scanmatch.render.contact_sheet`) of a read run."""
    return render.contact_sheet(run.mesh.vertices, run.mesh.faces, run.template.vertices, run.template.faces,
                                run.mesh_map, correspondence_colors(run.template.vertices),
                                template_visible=run.template_visible, title=title)


def write_contact_sheet(folder: str | os.PathLike, mesh: Mesh, mesh_map: np.ndarray, template: Mesh) -> Path:
    """Render and write ``folder/contact_sheet.png`` for a scan matched to ``template``; returns its path.

    Uses ``folder/template_on_scan.npz`` (the template vertices the scan
    covers) when it is there already.
    """
    folder = Path(folder)
    run = ScanRun(mesh, np.asarray(mesh_map), template, _template_visible(folder, template.n_vertices), None)
    path = folder / "contact_sheet.png"
    io.write_png(path, sheet_of_run(run, title=folder.name))
    return path


# ---------------------------------------------------------------- sequences

@dataclass
class Tracks:
    """The small arrays of a ``tracks.npz`` (the (F, V, 3) positions stay on disk: :func:`iter_track_positions`).

    Attributes:
        path: the file.
        n_frames, n_vertices: F and V.
        visible: (F, V) bool.
        confidence: (F, V) float32 or None.
        frames: (F,) str frame names.
        faces: (T, 3) int64 template triangles.
    """

    path: Path
    n_frames: int
    n_vertices: int
    visible: np.ndarray
    confidence: np.ndarray | None
    frames: list[str]
    faces: np.ndarray


def _npy_member(zf: zipfile.ZipFile, key: str, path: Path):
    try:
        return zf.open(f"{key}.npy")
    except KeyError:
        raise InputError(f"{path}: no array '{key}'") from None


def _npy_header(fh, path: Path, key: str) -> tuple[tuple[int, ...], np.dtype]:
    version = np.lib.format.read_magic(fh)
    reader = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
    shape, fortran, dtype = reader(fh)
    if fortran or dtype.hasobject:
        raise InputError(f"{path}: array '{key}' must be a C-ordered numeric array")
    return shape, dtype


def read_tracks(path: str | os.PathLike) -> Tracks:
    """Read and check a ``tracks.npz``, leaving ``positions`` on disk.

    Raises:
        InputError: missing file or array, or shapes that disagree.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    try:
        with zipfile.ZipFile(path) as zf:
            with _npy_member(zf, "positions", path) as fh:
                shape, dtype = _npy_header(fh, path, "positions")
        with np.load(path, allow_pickle=False) as data:
            small = {key: np.asarray(data[key]) for key in ("visible", "frames", "faces") if key in data}
            confidence = np.asarray(data["confidence"], dtype=np.float32) if "confidence" in data else None
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        raise InputError(f"{path}: not a readable tracks file ({exc})") from None
    if len(shape) != 3 or shape[2] != 3 or dtype.kind != "f":
        raise InputError(f"{path}: 'positions' must be (frames, vertices, 3) floats, got {shape} {dtype}")
    n_frames, n_vertices = shape[0], shape[1]
    for key in ("visible", "frames", "faces"):
        if key not in small:
            raise InputError(f"{path}: no array '{key}'")
    visible, faces = small["visible"].astype(bool), small["faces"]
    if visible.shape != (n_frames, n_vertices):
        raise InputError(f"{path}: 'visible' has shape {visible.shape}, expected {(n_frames, n_vertices)}")
    if confidence is not None and confidence.shape != (n_frames, n_vertices):
        raise InputError(f"{path}: 'confidence' has shape {confidence.shape}, expected {(n_frames, n_vertices)}")
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.dtype.kind not in "iu" or \
            (len(faces) and (faces.min() < 0 or faces.max() >= n_vertices)):
        raise InputError(f"{path}: 'faces' must be (T, 3) 0-based indices below {n_vertices}")
    frames = [str(f) for f in small["frames"].reshape(-1)]
    if len(frames) != n_frames:
        raise InputError(f"{path}: {len(frames)} frame names for {n_frames} frames")
    if n_frames == 0:
        raise InputError(f"{path}: no frames")
    return Tracks(path, n_frames, n_vertices, visible, confidence, frames, faces.astype(np.int64))


def iter_track_positions(tracks: Tracks) -> Iterator[np.ndarray]:
    """Yield each frame's (V, 3) float64 tracked positions, reading one frame at a time (bounded memory)."""
    with zipfile.ZipFile(tracks.path) as zf, _npy_member(zf, "positions", tracks.path) as fh:
        shape, dtype = _npy_header(fh, tracks.path, "positions")
        row_bytes = int(np.prod(shape[1:])) * dtype.itemsize
        for _ in range(shape[0]):
            buf = fh.read(row_bytes)
            if len(buf) != row_bytes:
                raise InputError(f"{tracks.path}: 'positions' is truncated")
            yield np.frombuffer(buf, dtype=dtype).reshape(shape[1:]).astype(np.float64)


def frame_folder(root: Path, name: str) -> Path | None:
    """The per-frame run folder of frame ``name`` under a sequence folder, or None."""
    stem = Path(name).with_suffix("").as_posix()
    # A sequence run writes frames/<name>/ (scanmatch.sequence.frame_output_dirs); other folders hold them at the top.
    for candidate in (root / "frames" / name, root / "frames" / stem, root / name, root / stem):
        if (candidate / "mesh.ply").is_file():
            return candidate
    return None


def sequence_template_colors(root: Path, tracks: Tracks, first_positions: np.ndarray) -> np.ndarray:
    """(V, 3) colours of the template's vertices: from the template itself when it can be found.

    The template is looked up in ``root`` then in the first frame's folder
    (as for a single scan), so that the colours are those of the frames'
    coloured PLYs; without it they come from the first frame's tracked
    positions (consistent within the pictures, but not with the PLYs).
    """
    candidates = [root]
    first = frame_folder(root, tracks.frames[0])
    if first is not None:
        candidates.append(first)
    for folder in candidates:
        template = find_template(folder)
        if template is not None and template.n_vertices == tracks.n_vertices:
            return correspondence_colors(template.vertices)
    finite = np.isfinite(first_positions).all(axis=1)
    colors = np.full((tracks.n_vertices, 3), 0.5)
    if finite.any():
        colors[finite] = correspondence_colors(first_positions[finite])
    return colors


def _frame_run(root: Path, name: str, n_template: int) -> tuple[Mesh, np.ndarray] | None:
    """A frame's scan mesh and its (v,) map to the template, or None when the frame has no run folder."""
    folder = frame_folder(root, name)
    if folder is None or not (folder / "mesh_to_template.map").is_file():
        return None
    mesh = io.read_mesh(folder / "mesh.ply")
    return mesh, io.read_map(folder / "mesh_to_template.map", n_expected=mesh.n_vertices, n_target=n_template)


def _frame_scan(root: Path, name: str, template_colors: np.ndarray) -> tuple | None:
    """(vertices, faces, colours) of a frame's scan mesh coloured through its map, or None without one."""
    found = _frame_run(root, name, len(template_colors))
    if found is None:
        return None
    mesh, mesh_map = found
    return mesh.vertices, mesh.faces, template_colors[mesh_map]


def sequence_camera(tracks: Tracks) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
    """One camera for the whole sequence: (rotation (3, 3), centre (3,), half height, first frame (V, 3)).

    The box is that of every tracked position over all frames (one streamed
    pass), so nothing leaves the picture.
    """
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    first = None
    for positions in iter_track_positions(tracks):
        if first is None:
            first = positions
        finite = positions[np.isfinite(positions).all(axis=1)]
        if len(finite):
            lo, hi = np.minimum(lo, finite.min(axis=0)), np.maximum(hi, finite.max(axis=0))
    if not np.isfinite(lo).all():
        raise InputError(f"{tracks.path}: no finite tracked position in any frame")
    finite_first = first[np.isfinite(first).all(axis=1)]
    camera = render.body_frame(finite_first if len(finite_first) > 2 else np.stack([lo, hi]))
    return camera, (lo + hi) / 2, 0.55 * float((hi - lo).max()), first


def _even(image: np.ndarray) -> np.ndarray:
    """Pad an image with white to even width and height (the video's chroma subsampling needs them)."""
    h, w = image.shape[:2]
    return np.pad(image, ((0, h % 2), (0, w % 2), (0, 0)), constant_values=255)


def write_tracking_video(root: str | os.PathLike, out: str | os.PathLike | None = None, *,
                         fps: int = render.SEQUENCE_FPS) -> Path:
    """Write the MP4 of a sequence folder: the tracked template next to each frame's scan.

    Frames are read, rendered and encoded one at a time (memory does not grow
    with the sequence). The file appears only when complete.

    Args:
        root: the sequence folder (holds ``tracks.npz``).
        out: the video's path (default ``root/tracks.mp4``).
        fps: frames per second.

    Returns:
        The video's path.
    """
    import imageio_ffmpeg

    root = Path(root)
    tracks = read_tracks(root / "tracks.npz")
    out = Path(out) if out is not None else root / "tracks.mp4"
    if not out.parent.is_dir():
        raise InputError(f"cannot write {out}: directory {out.parent} does not exist")
    camera, center, half, first = sequence_camera(tracks)
    colors = sequence_template_colors(root, tracks, first)
    tmp = out.with_name(f".{out.name}.tmp.mp4")
    writer = None
    try:
        for index, positions in enumerate(iter_track_positions(tracks)):
            name = tracks.frames[index]
            image = _even(render.tracking_frame(positions, tracks.faces, colors, tracks.visible[index], camera,
                                                center, half, scan=_frame_scan(root, name, colors),
                                                title=f"{name}  ({index + 1}/{tracks.n_frames})"))
            if writer is None:
                writer = imageio_ffmpeg.write_frames(str(tmp), (image.shape[1], image.shape[0]), fps=fps,
                                                     codec="libx264", pix_fmt_out="yuv420p", macro_block_size=2,
                                                     quality=7)
                writer.send(None)
            writer.send(np.ascontiguousarray(image))
        writer.close()
        writer = None
        os.replace(tmp, out)
    finally:
        if writer is not None:
            writer.close()
        tmp.unlink(missing_ok=True)
    return out


# ---------------------------------------------------------------- the viewer page

#: A template vertex the map does not hit is shown at the match of a hit one at most this far away, as a
#: fraction of the template's largest extent (a few vertex spacings of a remeshed body); farther, it is
#: "not seen on the scan".
MATCH_SEARCH_FRACTION = 0.02


def _scan_viewer_data(folder: Path) -> dict:
    run = read_scan_run(folder)
    template, mesh = run.template, run.mesh
    camera = render.body_frame(template.vertices)
    on_scan = folder / "template_on_scan.npz"
    if on_scan.is_file() and run.template_visible is not None:
        with np.load(on_scan, allow_pickle=False) as npz:
            positions = np.asarray(npz["positions"], dtype=float)
        if positions.shape != (template.n_vertices, 3):
            raise InputError(f"{on_scan}: 'positions' has shape {positions.shape}, expected "
                             f"{(template.n_vertices, 3)}")
        found = run.template_visible & np.isfinite(positions).all(axis=1)
    else:
        radius = MATCH_SEARCH_FRACTION * float(np.ptp(template.vertices, axis=0).max())
        positions, found = view.template_on_scan_from_map(template.vertices, mesh.vertices, run.mesh_map, radius)
    quant = view.quant_box(template.vertices)
    visible = run.template_visible if run.template_visible is not None else np.ones(template.n_vertices, bool)
    frame = {"name": folder.resolve().name, "visible": view.pack(visible, "u1"),
             "scan": view.scan_block(mesh.vertices, mesh.faces, run.mesh_map),
             "match": view.match_block(positions, found)}
    return _page_data(folder, render.view_half_height(template.vertices, mesh.vertices), camera,
                      (render.box_center(template.vertices), render.box_center(mesh.vertices)), template.faces,
                      correspondence_colors(template.vertices), quant,
                      [view.pack(view.quantise(template.vertices, quant), "<u2")], [frame])


def _page_data(folder: Path, radius: float, camera: np.ndarray, centers: tuple[np.ndarray, np.ndarray],
               faces: np.ndarray, colors: np.ndarray, quant: dict, positions: list[str], frames: list[dict]) -> dict:
    """The viewer's data block (layout in :mod:`scanmatch.view`) from its parts."""
    blob, kind = view.packed_faces(faces)
    return {
        "title": folder.resolve().name, "fps": render.SEQUENCE_FPS, "radius": radius,
        "camera": {"up": camera[1].tolist(), "toward": camera[2].tolist()},
        "centers": {"template": centers[0].tolist(), "scan": centers[1].tolist()},
        "template": {"n_vertices": len(colors), "faces": blob, "faces_type": kind,
                     "colors": view.pack(np.rint(255 * colors), "u1"), "quant": quant, "positions": positions},
        "frames": frames,
    }


def _sequence_viewer_data(root: Path) -> dict:
    tracks = read_tracks(root / "tracks.npz")
    camera, center, half, first = sequence_camera(tracks)
    colors = sequence_template_colors(root, tracks, first)
    quant = {"lo": (center - half * 1.5).tolist(), "step": [3 * half / 65535.0] * 3}
    previous = np.full((tracks.n_vertices, 3), 32768, np.uint16)  # the box's middle, for never-seen points
    blobs, frames = [], []
    zero = np.zeros_like(previous)
    for index, positions in enumerate(iter_track_positions(tracks)):
        finite = np.isfinite(positions).all(axis=1)
        # A point without a position keeps its last one, so that its triangles do not fly off.
        current = np.where(finite[:, None], view.quantise(positions, quant), previous)
        blobs.append(view.pack(current - (previous if index else zero), "<u2"))
        previous = current
        name = tracks.frames[index]
        found = _frame_run(root, name, tracks.n_vertices)
        scan = None if found is None else view.scan_block(found[0].vertices, found[0].faces, found[1])
        frames.append({"name": name, "visible": view.pack(tracks.visible[index] & finite, "u1"), "scan": scan})
    return _page_data(root, half, camera, (center, center), tracks.faces, colors, quant, blobs, frames)


def write_viewer(folder: str | os.PathLike, out: str | os.PathLike | None = None) -> Path:
    """Write the HTML viewer of a run folder (one scan, or a sequence with ``tracks.npz``); returns its path.

    Args:
        folder: the run folder.
        out: the page's path (default ``folder/view.html``).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: no such folder")
    data = _sequence_viewer_data(folder) if (folder / "tracks.npz").is_file() else _scan_viewer_data(folder)
    path = Path(out) if out is not None else folder / "view.html"
    with io.atomic_write(path, "w") as fh:
        fh.write(view.page_html(data))
    return path
