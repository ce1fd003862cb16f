"""The self-contained HTML viewer page: arrays in, one HTML string out (no file I/O here).

The page embeds three.js (``viewer/three.min.js``, vendored from npm by
``scripts/vendor_three.sh``), the viewer's code (``viewer/viewer.js``) and the
data, so it opens offline from a single file. The data block is JSON whose
arrays are *packed*: little-endian bytes, deflated (zlib), base64; the
browser inflates them with its built-in ``DecompressionStream``. Positions
are quantised to uint16 over a box (``quant``: ``lo`` (3,), ``step`` (3,),
position = lo + q * step, so the error is at most half a step: 1/131070 of
the box), and the template's positions over a sequence are stored as
differences from the previous frame, which deflate packs far tighter than
the positions themselves because frames move little.

Layout (every ``blob`` is a packed array)::

    title, fps, radius (half the picture height in mesh units)
    camera: {up: (3,), toward: (3,)}            initial view (scanmatch.render.body_frame)
    centers: {template: (3,), scan: (3,)}       each side is drawn around its centre
    template: {n_vertices, faces: blob u16|u32 (T*3), faces_type, colors: blob u8 (V*3),
               quant, positions: [blob u16 (V*3) per frame, each the difference from the previous frame]}
    frames: [{name, visible: blob u8 (V), scan: null | {positions: blob u16, quant, faces: blob, faces_type,
              map: blob i32 (-1 = no match)},
              match (single scan only): {positions: blob u16 (V*3), quant, found: blob u8 (V)}}]

In a sequence the template's positions *are* its points on each frame's scan
(``tracks.npz``), so ``match`` is left out and the page uses them.
"""

from __future__ import annotations

import base64
import html
import importlib.resources
import json
import re
import zlib

import numpy as np


def pack(array: np.ndarray, dtype: str) -> str:
    """An array as base64 of its deflated little-endian bytes, in ``dtype`` (e.g. ``"<u2"``)."""
    raw = np.ascontiguousarray(array, dtype=np.dtype(dtype).newbyteorder("<")).tobytes()
    return base64.b64encode(zlib.compress(raw, 6)).decode("ascii")


def quant_box(points: np.ndarray) -> dict:
    """The uint16 quantisation of a box holding the finite rows of ``points`` (n, 3): ``{lo, step}``."""
    finite = points[np.isfinite(points).all(axis=1)]
    if not len(finite):
        return {"lo": [0.0, 0.0, 0.0], "step": [1.0, 1.0, 1.0]}
    lo, hi = finite.min(axis=0), finite.max(axis=0)
    step = np.maximum(hi - lo, 1e-12) / 65535.0
    return {"lo": lo.tolist(), "step": step.tolist()}


def quantise(points: np.ndarray, quant: dict) -> np.ndarray:
    """(n, 3) uint16 grid coordinates of ``points`` in ``quant`` (:func:`quant_box`); non-finite rows give 0."""
    q = np.rint((np.asarray(points, dtype=float) - quant["lo"]) / quant["step"])
    return np.clip(np.nan_to_num(q, nan=0.0), 0, 65535).astype(np.uint16)


def packed_faces(faces: np.ndarray) -> tuple[str, str]:
    """(blob, "u16" or "u32"): the smaller index type that holds the triangles."""
    faces = np.asarray(faces)
    small = len(faces) == 0 or int(faces.max()) < 65536
    return (pack(faces, "<u2"), "u16") if small else (pack(faces, "<u4"), "u32")


def scan_block(vertices: np.ndarray, faces: np.ndarray, mesh_map: np.ndarray) -> dict:
    """A frame's scan mesh for the page: (v, 3) positions, (f, 3) faces, (v,) template vertex or -1."""
    quant = quant_box(vertices)
    blob, kind = packed_faces(faces)
    return {"positions": pack(quantise(vertices, quant), "<u2"), "quant": quant, "faces": blob,
            "faces_type": kind, "map": pack(mesh_map, "<i4")}


def match_block(positions: np.ndarray, found: np.ndarray) -> dict:
    """A single scan's template-to-scan points for the page: (V, 3) positions on the scan, (V,) bool."""
    quant = quant_box(positions)
    return {"positions": pack(quantise(positions, quant), "<u2"), "quant": quant,
            "found": pack(np.asarray(found, bool), "u1")}


def template_on_scan_from_map(template_vertices: np.ndarray, scan_vertices: np.ndarray, mesh_map: np.ndarray,
                              radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Where each template vertex lies on the scan, from a scan-to-template map (many-to-one).

    A template vertex hit by the map goes to the one of its scan vertices
    nearest their centroid; any other to that of the nearest hit template
    vertex, if one lies within ``radius`` (template units); else nowhere.

    Args:
        template_vertices: (V, 3) float.
        scan_vertices: (v, 3) float.
        mesh_map: (v,) int template vertex of each scan vertex, -1 for none.
        radius: search radius for template vertices the map does not hit.

    Returns:
        positions (V, 3) float (NaN where not found) and found (V,) bool.
    """
    from scipy.spatial import cKDTree

    n = len(template_vertices)
    positions = np.full((n, 3), np.nan)
    found = np.zeros(n, bool)
    rows = np.flatnonzero(mesh_map >= 0)
    if not len(rows):
        return positions, found
    targets = mesh_map[rows]
    counts = np.bincount(targets, minlength=n)
    centroid = np.zeros((n, 3))
    np.add.at(centroid, targets, scan_vertices[rows])
    hit = np.flatnonzero(counts)
    centroid[hit] /= counts[hit, None]
    # Per hit template vertex, its scan vertex nearest the centroid: sort by (target, distance), keep firsts.
    distance = np.linalg.norm(scan_vertices[rows] - centroid[targets], axis=1)
    order = np.lexsort((distance, targets))
    first = order[np.r_[True, targets[order][1:] != targets[order][:-1]]]
    representative = np.full(n, -1)
    representative[targets[first]] = rows[first]
    dist, nearest = cKDTree(template_vertices[hit]).query(template_vertices, distance_upper_bound=radius)
    found = np.isfinite(dist)
    positions[found] = scan_vertices[representative[hit[nearest[found]]]]
    return positions, found


def page_html(data: dict) -> str:
    """The viewer page, with three.js, the viewer's code and ``data`` (the layout above) inlined."""
    files = importlib.resources.files("scanmatch") / "viewer"
    three = (files / "three.min.js").read_text(encoding="utf-8")
    viewer = (files / "viewer.js").read_text(encoding="utf-8")
    page = (files / "page.html").read_text(encoding="utf-8")
    # Inside <script>, only "</" could end the element early; JSON allows "<\/" for it.
    payload = json.dumps(data, separators=(",", ":")).replace("</", "<\\/")
    for name, text in (("three", three), ("viewer", viewer)):
        if "</script" in text.lower():
            raise AssertionError(f"viewer/{name} cannot be inlined: it holds '</script'")
    values = {"title": html.escape(data.get("title", "scanmatch")), "three": three, "data": payload,
              "viewer": viewer}
    # One pass, so that nothing inserted is searched for placeholders again.
    return re.sub(r"\{\{(\w+)\}\}", lambda m: values[m.group(1)], page)
