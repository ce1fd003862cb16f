"""Pictures of meshes and correspondences, rendered headless into image arrays.

Pure functions: arrays in, (H, W, 3) uint8 RGB images out; nothing here
reads or writes files (the writers are in :mod:`scanmatch.pictures`).

Rendering is matplotlib's Agg canvas drawing each mesh's triangles as flat
shaded polygons, far ones first (the painter's algorithm), under an
orthographic camera. It needs no display, no OpenGL and no GPU; why not
Open3D's offscreen renderer is in docs/design.md ("Pictures").

Camera convention (:func:`body_frame`): the axis along which the template
is longest is "up", the one along which it is thinnest is the viewing axis;
"front" looks from the positive end of that axis (the generated body and
the SMPL/FAUST family face +z with y up), "back" from the other end. Scan and
template are drawn with the same camera, each centred on its own box, so a
scan in the template's frame is seen from the same side, and a left/right
flip of the map shows as mismatched colours instead of being rotated away.
"""

from __future__ import annotations

import numpy as np

#: Colour of surface that has no correspondence (unmatched or not visible), RGB in [0, 1].
UNMATCHED_GREY = np.array([0.72, 0.72, 0.72])
#: Background of every picture, RGB in [0, 1].
BACKGROUND = (1.0, 1.0, 1.0)
#: Frames per second at which a sequence is played (the tracking video and the viewer's "play").
SEQUENCE_FPS = 10


def body_frame(vertices: np.ndarray) -> np.ndarray:
    """(3, 3) rotation whose rows are the camera's right, up and toward-viewer axes ("front" view).

    Up is the coordinate axis of the largest extent of ``vertices`` (n, 3),
    toward-viewer the axis of the smallest (positive end), right completes a
    right-handed frame.
    """
    extent = np.ptp(np.asarray(vertices, dtype=float), axis=0)
    order = np.argsort(extent, kind="stable")
    up, toward = np.eye(3)[order[2]], np.eye(3)[order[0]]
    right = np.cross(up, toward)
    return np.stack([right, up, toward])


def back_frame(front: np.ndarray) -> np.ndarray:
    """The camera of :func:`body_frame` turned half a turn about its up axis."""
    return np.stack([-front[0], front[1], -front[2]])


def _shade(vertices: np.ndarray, faces: np.ndarray, face_colors: np.ndarray) -> np.ndarray:
    """Face colours under a head light: flat Lambert shading of (f, 3) colours, both sides lit.

    ``vertices`` are in camera coordinates (z toward the viewer).
    """
    tri = vertices[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(normal, axis=1)
    facing = np.abs(normal[:, 2]) / np.maximum(length, 1e-30)
    # An ambient part keeps grazing faces readable; the rest follows the light.
    light = 0.35 + 0.65 * facing
    return np.clip(face_colors * light[:, None], 0.0, 1.0)


def render_mesh(vertices: np.ndarray, faces: np.ndarray, vertex_colors: np.ndarray, camera: np.ndarray, *,
                center: np.ndarray, half_height: float, size: tuple[int, int] = (360, 480),
                title: str | None = None) -> np.ndarray:
    """One mesh seen by an orthographic camera, as an image.

    Args:
        vertices: (n, 3) float positions; rows that are not finite hide their faces.
        faces: (f, 3) int triangles.
        vertex_colors: (n, 3) float RGB in [0, 1]; a face takes its corners' mean.
        camera: (3, 3) rotation, rows right, up, toward-viewer (:func:`body_frame`).
        center: (3,) point at the middle of the picture.
        half_height: distance from the middle to the top edge, in mesh units.
        size: (width, height) in pixels.
        title: optional caption drawn at the top.

    Returns:
        (height, width, 3) uint8 RGB.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.collections import PolyCollection
    from matplotlib.figure import Figure

    width, height = size
    dpi = 100
    fig = Figure(figsize=(width / dpi, height / dpi), dpi=dpi, facecolor=BACKGROUND)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.set_axis_off()
    aspect = width / height
    ax.set_xlim(-half_height * aspect, half_height * aspect)
    ax.set_ylim(-half_height, half_height)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(faces):
        cam = (np.asarray(vertices, dtype=float) - center) @ camera.T
        keep = np.isfinite(cam).all(axis=1)[faces].all(axis=1)
        faces = faces[keep]
        colors = _shade(cam, faces, np.asarray(vertex_colors, dtype=float)[faces].mean(axis=1))
        order = np.argsort(cam[faces, 2].mean(axis=1), kind="stable")  # far faces drawn first
        polys = cam[faces[order]][:, :, :2]
        # Edges in the face colour close the hairline cracks between neighbouring polygons.
        ax.add_collection(PolyCollection(polys, facecolors=colors[order], edgecolors=colors[order],
                                         linewidths=0.3, antialiaseds=False), autolim=False)
    if title:
        fig.text(0.5, 0.98, title, ha="center", va="top", fontsize=10, color="0.15")
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[:, :, :3].copy()


def axis_name(direction: np.ndarray) -> str:
    """``"+x"``, ``"-z"``...: the signed coordinate axis nearest a (3,) direction."""
    axis = int(np.argmax(np.abs(direction)))
    return f"{'+' if direction[axis] >= 0 else '-'}{'xyz'[axis]}"


def view_half_height(*vertex_sets: np.ndarray) -> float:
    """Half the picture height that shows every set whole, each centred on its box (10 % margin)."""
    half = 0.0
    for v in vertex_sets:
        v = v[np.isfinite(v).all(axis=1)]
        if len(v):
            half = max(half, 0.55 * float(np.ptp(v, axis=0).max()))
    return half or 1.0


def box_center(vertices: np.ndarray) -> np.ndarray:
    """(3,) middle of the bounding box of the finite rows of ``vertices`` (n, 3)."""
    v = vertices[np.isfinite(vertices).all(axis=1)]
    return (v.min(axis=0) + v.max(axis=0)) / 2 if len(v) else np.zeros(3)


def contact_sheet(scan_vertices: np.ndarray, scan_faces: np.ndarray, template_vertices: np.ndarray,
                  template_faces: np.ndarray, scan_to_template: np.ndarray, template_colors: np.ndarray, *,
                  template_visible: np.ndarray | None = None, panel_size: tuple[int, int] = (360, 480),
                  title: str | None = None) -> np.ndarray:
    """Scan and template side by side, front and back, corresponding points in the same colour.

    Args:
        scan_vertices: (v, 3) float scan mesh.
        scan_faces: (fs, 3) int.
        template_vertices: (n, 3) float template mesh (its box sets the camera, :func:`body_frame`).
        template_faces: (ft, 3) int.
        scan_to_template: (v,) int template vertex of each scan vertex, -1 for none (drawn grey).
        template_colors: (n, 3) float RGB in [0, 1], the colour of each template vertex.
        template_visible: optional (n,) bool, template vertices the scan covers; the others are
            drawn grey. None: the whole template in colour.
        panel_size: (width, height) of each of the four panels, in pixels.
        title: optional line above the panels.

    Returns:
        (2 * height (+ title band), 2 * width, 3) uint8 RGB: columns scan, template; rows front, back.
    """
    template_colors = np.asarray(template_colors, dtype=float)
    mapped = np.asarray(scan_to_template) >= 0
    scan_colors = np.where(mapped[:, None], template_colors[np.maximum(scan_to_template, 0)], UNMATCHED_GREY)
    shown_template = template_colors
    if template_visible is not None:
        shown_template = np.where(np.asarray(template_visible, bool)[:, None], template_colors, UNMATCHED_GREY)
    front = body_frame(template_vertices)
    half = view_half_height(scan_vertices, template_vertices)
    rows = []
    for name, camera in (("front", front), ("back", back_frame(front))):
        # The axis is named: "front" is a guess (see body_frame), the axis is a fact.
        seen = f"{name} (from {axis_name(camera[2])})"
        panels = [render_mesh(scan_vertices, scan_faces, scan_colors, camera, center=box_center(scan_vertices),
                              half_height=half, size=panel_size, title=f"scan, {seen}"),
                  render_mesh(template_vertices, template_faces, shown_template, camera,
                              center=box_center(template_vertices), half_height=half, size=panel_size,
                              title=f"template, {seen}")]
        rows.append(np.concatenate(panels, axis=1))
    sheet = np.concatenate(rows, axis=0)
    return with_title(sheet, title) if title else sheet


def with_title(image: np.ndarray, title: str, band: int = 28) -> np.ndarray:
    """``image`` (h, w, 3) uint8 with a white band of ``band`` pixels on top holding ``title``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    width = image.shape[1]
    fig = Figure(figsize=(width / 100, band / 100), dpi=100, facecolor=BACKGROUND)
    canvas = FigureCanvasAgg(fig)
    fig.text(0.5, 0.5, title, ha="center", va="center", fontsize=11, color="0.1")
    canvas.draw()
    head = np.asarray(canvas.buffer_rgba())[:, :, :3]
    return np.concatenate([head, image], axis=0)


def tracking_frame(template_positions: np.ndarray, template_faces: np.ndarray, template_colors: np.ndarray,
                   visible: np.ndarray, camera: np.ndarray, center: np.ndarray, half_height: float, *,
                   scan: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
                   panel_size: tuple[int, int] = (360, 480), title: str | None = None) -> np.ndarray:
    """One frame of a tracking video: the tracked template next to that frame's scan.

    Both panels share one fixed camera (``camera``, ``center``, ``half_height``:
    chosen once for the whole sequence, so motion shows as motion).

    Args:
        template_positions: (n, 3) float the template's vertices tracked onto this frame.
        template_faces: (f, 3) int.
        template_colors: (n, 3) float RGB in [0, 1].
        visible: (n,) bool, tracked vertices this frame's scan covers (others grey).
        scan: optional (vertices (v, 3), faces (fs, 3), colours (v, 3)) of this frame's scan mesh;
            None draws an empty panel marked "no scan mesh".
        panel_size: (width, height) of each panel.
        title: optional line above (the frame's name).

    Returns:
        (height (+ title band), 2 * width, 3) uint8 RGB.
    """
    colors = np.where(np.asarray(visible, bool)[:, None], template_colors, UNMATCHED_GREY)
    left = render_mesh(template_positions, template_faces, colors, camera, center=center, half_height=half_height,
                       size=panel_size, title="tracked template")
    if scan is None:
        right = render_mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros((0, 3)), camera, center=center,
                            half_height=half_height, size=panel_size, title="scan (no scan mesh)")
    else:
        right = render_mesh(scan[0], scan[1], scan[2], camera, center=center, half_height=half_height,
                            size=panel_size, title="scan")
    image = np.concatenate([left, right], axis=1)
    return with_title(image, title) if title else image
