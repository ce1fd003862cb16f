"""Textures through the correspondence: UV charts, rasterising, baking, seam handling.

Pure numerics (arrays in, arrays out; files are read and written by
:mod:`scanmatch.io`). Conventions:

- UVs follow OBJ: ``u`` to the right, ``v`` up, ``(0, 0)`` the image's
  bottom-left corner; values outside [0, 1] repeat the image (as viewers do).
- Images are (H, W, C) uint8 arrays, row 0 at the top, C = 3 (RGB) or 4 (RGBA).
- Per-corner UVs are (m, 3, 2) float arrays: one UV per corner of every
  triangle, so seams (one vertex, several UVs) are kept exactly.
"""

from __future__ import annotations

import functools
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np


@dataclass
class MeshTexture:
    """A mesh's texture: per-corner UVs and (optionally) the image they index.

    Attributes:
        face_uv: (m, 3, 2) float64 UV of each corner of each triangle, in the
            mesh's face order.
        image: (H, W, C) uint8, C in (3, 4), row 0 at the top; None when the
            file has UVs but no image.
        image_path: the file the image was read from ("" when none); the
            exporter copies a PNG's bytes instead of encoding it again.
    """

    face_uv: np.ndarray
    image: np.ndarray | None = None
    image_path: str = ""


# --------------------------------------------------------------------------- #
# Images and UV rasters
# --------------------------------------------------------------------------- #

def uv_to_pixel(uv: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """UVs -> continuous pixel coordinates (x right, y down) where texel (r, c) has its centre at (c, r)."""
    uv = np.asarray(uv, dtype=np.float64)
    return uv[..., 0] * width - 0.5, (1.0 - uv[..., 1]) * height - 0.5


def pixel_to_uv(x: np.ndarray, y: np.ndarray, height: int, width: int) -> np.ndarray:
    """The inverse of :func:`uv_to_pixel`: (..., 2) UVs."""
    return np.stack([(np.asarray(x) + 0.5) / width, 1.0 - (np.asarray(y) + 0.5) / height], axis=-1)


def sample_image(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup of ``image`` at UVs, the image repeating outside [0, 1] (as viewers do).

    Args:
        image: (H, W, C) uint8 or float.
        uv: (..., 2) float.

    Returns:
        (..., C) float64 in the image's value range.
    """
    h, w = image.shape[:2]
    x, y = uv_to_pixel(uv, h, w)
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
    c0, c1, r0, r1 = x0 % w, (x0 + 1) % w, y0 % h, (y0 + 1) % h
    img = np.asarray(image, dtype=np.float64)
    top = img[r0, c0] * (1 - fx) + img[r0, c1] * fx
    bottom = img[r1, c0] * (1 - fx) + img[r1, c1] * fx
    return top * (1 - fy) + bottom * fy


#: Rasterising works through the faces in batches of about this many candidate texels (bounded memory).
_RASTER_BATCH = 4_000_000


def rasterize_uv(face_uv: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Which triangle covers each texel centre, and where in it (the UV atlas inverted on a grid).

    Triangles outside [0, 1] cover the texels they repeat onto. Where
    triangles overlap, the later face wins.

    Args:
        face_uv: (m, 3, 2) float per-corner UVs.
        height, width: the texel grid.

    Returns:
        ``face`` (H, W) int64, -1 where no triangle covers the texel, and
        ``bary`` (H, W, 3) float64 barycentric weights of the texel centre in it.
    """
    face = np.full((height, width), -1, dtype=np.int64)
    bary = np.zeros((height, width, 3))
    for ids, r, c, w in covered_texels(face_uv, height, width):
        face[r, c] = ids
        bary[r, c] = w
    return face, bary


def covered_texels(face_uv: np.ndarray, height: int, width: int) -> Iterator[tuple[np.ndarray, ...]]:
    """Every (triangle, texel) pair where the texel centre is inside the triangle, in batches.

    Yields:
        ``(face, row, column, bary)``: (q,) int64 triangle indices in face
        order, (q,) texel rows and columns (repeats wrapped into the grid),
        (q, 3) barycentric weights of the texel centres.
    """
    face_uv = np.asarray(face_uv, dtype=np.float64)
    if len(face_uv) == 0:
        return
    px, py = uv_to_pixel(face_uv, height, width)                        # (m, 3) each
    x_lo, x_hi = np.ceil(px.min(1)).astype(np.int64), np.floor(px.max(1)).astype(np.int64)
    y_lo, y_hi = np.ceil(py.min(1)).astype(np.int64), np.floor(py.max(1)).astype(np.int64)
    nx, ny = np.maximum(x_hi - x_lo + 1, 0), np.maximum(y_hi - y_lo + 1, 0)
    # A triangle repeating over the whole image more than once covers every texel once already.
    nx, ny = np.minimum(nx, 2 * width), np.minimum(ny, 2 * height)
    area2 = _signed_area2(px, py)
    counts = np.where(np.abs(area2) > 1e-12, nx * ny, 0)
    cum = np.cumsum(counts)
    cuts = np.searchsorted(cum, np.arange(1, int(cum[-1]) // _RASTER_BATCH + 1) * _RASTER_BATCH, side="right")
    splits = np.unique(np.concatenate([[0], np.minimum(cuts + 1, len(counts)), [len(counts)]]))
    for start, stop in zip(splits[:-1].tolist(), splits[1:].tolist()):
        ids = np.repeat(np.arange(start, stop), counts[start:stop])
        if not len(ids):
            continue
        first = np.cumsum(counts[start:stop]) - counts[start:stop]
        local = np.arange(len(ids)) - np.repeat(first, counts[start:stop])
        x = x_lo[ids] + local % nx[ids]
        y = y_lo[ids] + local // nx[ids]
        w = _barycentric_2d(px[ids], py[ids], x.astype(np.float64), y.astype(np.float64), area2[ids])
        inside = np.all(w >= -1e-9, axis=1)
        yield ids[inside], y[inside] % height, x[inside] % width, w[inside]


def _signed_area2(px: np.ndarray, py: np.ndarray) -> np.ndarray:
    """(q,) twice the signed area of 2D triangles with corners (px, py) (q, 3)."""
    return (px[:, 1] - px[:, 0]) * (py[:, 2] - py[:, 0]) - (px[:, 2] - px[:, 0]) * (py[:, 1] - py[:, 0])


def _barycentric_2d(px: np.ndarray, py: np.ndarray, x: np.ndarray, y: np.ndarray, area2: np.ndarray) -> np.ndarray:
    """(q, 3) barycentric weights of points (x, y) in triangles with corners (px, py) (q, 3)."""
    w1 = ((x - px[:, 0]) * (py[:, 2] - py[:, 0]) - (px[:, 2] - px[:, 0]) * (y - py[:, 0])) / area2
    w2 = ((px[:, 1] - px[:, 0]) * (y - py[:, 0]) - (x - px[:, 0]) * (py[:, 1] - py[:, 0])) / area2
    return np.stack([1.0 - w1 - w2, w1, w2], axis=1)


def dilate_into_background(image: np.ndarray, covered: np.ndarray, texels: int) -> np.ndarray:
    """Copy the nearest covered texel into background texels up to ``texels`` away (a gutter).

    Bilinear filtering and mipmaps in viewers read texels just outside a
    chart; without the gutter they would blend in the background colour.
    """
    from scipy.ndimage import distance_transform_edt

    if covered.all() or not covered.any():
        return image
    dist, (rows, cols) = distance_transform_edt(~covered, return_indices=True)
    out = image.copy()
    fill = (~covered) & (dist <= texels)
    out[fill] = image[rows[fill], cols[fill]]
    return out


# --------------------------------------------------------------------------- #
# Closest points on a triangle mesh
# --------------------------------------------------------------------------- #

def closest_points_on_mesh(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray,
                           candidates: int = 8) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest surface point of each query point: its face, barycentric weights and distance.

    The exact point-triangle distance is taken over the ``candidates``
    faces whose centroids are nearest (enough on meshes of even triangles
    such as remeshed scans and templates; a point far from a long thin
    triangle may miss it).

    Args:
        vertices: (n, 3) float; faces: (m, 3) int; points: (p, 3) float.

    Returns:
        ``face`` (p,) int64, ``bary`` (p, 3) float64, ``distance`` (p,) float64.
    """
    from scipy.spatial import cKDTree

    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    points = np.asarray(points, dtype=np.float64)
    k = int(min(candidates, len(faces)))
    tri = vertices[faces]
    _, near = cKDTree(tri.mean(axis=1)).query(points, k=k)
    near = near.reshape(len(points), k)
    best_face = np.zeros(len(points), dtype=np.int64)
    best_bary = np.zeros((len(points), 3))
    best_dist = np.full(len(points), np.inf)
    for j in range(k):
        bary = _closest_on_triangles(points, tri[near[:, j]])
        foot = np.einsum("pi,pij->pj", bary, tri[near[:, j]])
        dist = np.linalg.norm(points - foot, axis=1)
        better = dist < best_dist
        best_face[better], best_bary[better], best_dist[better] = near[better, j], bary[better], dist[better]
    return best_face, best_bary, best_dist


def _closest_on_triangles(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """(q, 3) barycentric weights of the point of triangle ``tri[i]`` nearest ``p[i]`` (Ericson, ch. 5.1.5)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3, d4 = np.einsum("ij,ij->i", ab, bp), np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5, d6 = np.einsum("ij,ij->i", ab, cp), np.einsum("ij,ij->i", ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v, w = vb / denom, vc / denom
        out = np.stack([1 - v - w, v, w], axis=1)
        # Regions outside the face, most specific last so that they win.
        t_ab = d1 / (d1 - d3)
        t_ac = d2 / (d2 - d6)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        regions = [
            ((vc <= 0) & (d1 >= 0) & (d3 <= 0), np.stack([1 - t_ab, t_ab, 0 * t_ab], 1)),
            ((vb <= 0) & (d2 >= 0) & (d6 <= 0), np.stack([1 - t_ac, 0 * t_ac, t_ac], 1)),
            ((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0), np.stack([0 * t_bc, 1 - t_bc, t_bc], 1)),
            ((d1 <= 0) & (d2 <= 0), np.array([1.0, 0, 0])),
            ((d3 >= 0) & (d4 <= d3), np.array([0, 1.0, 0])),
            ((d6 >= 0) & (d5 <= d6), np.array([0, 0, 1.0])),
        ]
    for mask, value in regions:
        out[mask] = value[mask] if value.ndim == 2 else value
    # Degenerate triangles (zero area) whose formulas gave NaN: their first corner.
    bad = ~np.isfinite(out).all(axis=1)
    out[bad] = (1.0, 0.0, 0.0)
    return out


# --------------------------------------------------------------------------- #
# UV islands and wedges
# --------------------------------------------------------------------------- #

#: UVs closer than this are the same UV (files store them with about 6 decimals).
UV_TOLERANCE = 1e-6


@dataclass
class UVLayout:
    """A mesh's UV atlas organised for lookups (:func:`uv_layout`).

    Attributes:
        island: (m,) int64 UV island of each face: faces joined across
            edges whose two corners have the same UVs on both sides.
        wedge_uv: (w, 2) float64 the distinct (vertex, island, UV) triples' UVs.
        wedge_island: (w,) int64 their islands.
        vertex_wedges: (n, K) int64 each vertex's wedges, -1 padded (K: the
            most any vertex has).
        corner_wedge: (m, 3) int64 the wedge of each face corner.
        uv_per_length: (islands,) float64 median UV edge length per unit of
            3D edge length in each island (its scale in the atlas).
    """

    island: np.ndarray
    wedge_uv: np.ndarray
    wedge_island: np.ndarray
    vertex_wedges: np.ndarray
    corner_wedge: np.ndarray
    uv_per_length: np.ndarray


def uv_layout(vertices: np.ndarray, faces: np.ndarray, face_uv: np.ndarray) -> UVLayout:
    """Islands, wedges and scales of a per-corner UV atlas.

    Args:
        vertices: (n, 3) float; faces: (m, 3) int; face_uv: (m, 3, 2) float.
    """
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    faces = np.asarray(faces, dtype=np.int64)
    face_uv = np.asarray(face_uv, dtype=np.float64)
    m, n = len(faces), len(vertices)
    quantised = np.round(face_uv / UV_TOLERANCE).astype(np.int64)
    # Corners that share a vertex and a UV are one node; faces meeting at two such nodes share an edge.
    keys = np.concatenate([faces[..., None], quantised], axis=2).reshape(-1, 3)
    _, node = np.unique(keys, axis=0, return_inverse=True)
    node = node.reshape(m, 3)
    edges = np.concatenate([node[:, [0, 1]], node[:, [1, 2]], node[:, [2, 0]]])
    edges.sort(axis=1)
    owner = np.tile(np.arange(m), 3)
    order = np.lexsort((edges[:, 1], edges[:, 0]))
    e, o = edges[order], owner[order]
    same = np.all(e[1:] == e[:-1], axis=1)
    graph = sp.coo_matrix((np.ones(int(same.sum())), (o[:-1][same], o[1:][same])), shape=(m, m))
    _, island = connected_components(graph, directed=False)
    island = island.astype(np.int64)
    # Wedges: one per (vertex, island, UV).
    wkeys = np.concatenate([faces[..., None], np.repeat(island[:, None, None], 3, 1), quantised],
                           axis=2).reshape(-1, 4)
    unique, first, corner_wedge = np.unique(wkeys, axis=0, return_index=True, return_inverse=True)
    wedge_uv = face_uv.reshape(-1, 2)[first]
    wedge_vertex, wedge_island = unique[:, 0], unique[:, 1]
    per_vertex = np.bincount(wedge_vertex, minlength=n)
    k = max(int(per_vertex.max()) if n else 1, 1)
    vertex_wedges = np.full((n, k), -1, dtype=np.int64)
    rank = np.arange(len(unique)) - np.repeat(np.cumsum(per_vertex) - per_vertex, per_vertex)
    vertex_wedges[wedge_vertex, rank] = np.arange(len(unique))  # unique rows are sorted by vertex
    # Island scale: UV length per 3D length over the island's edges.
    xyz = np.asarray(vertices, dtype=np.float64)[faces]
    length_3d = np.linalg.norm(xyz - np.roll(xyz, -1, axis=1), axis=2)
    length_uv = np.linalg.norm(face_uv - np.roll(face_uv, -1, axis=1), axis=2)
    ok = length_3d > 0
    ratio = np.where(ok, length_uv / np.where(ok, length_3d, 1), np.nan)
    n_islands = int(island.max()) + 1 if m else 0
    return UVLayout(island, wedge_uv, wedge_island, vertex_wedges, corner_wedge.reshape(m, 3),
                    _grouped_nanmedian(ratio, island, n_islands))


def _grouped_nanmedian(values: np.ndarray, group: np.ndarray, n_groups: int) -> np.ndarray:
    """(n_groups,) median of each face group's finite values (rows of ``values`` per face)."""
    flat = values.ravel()
    g = np.repeat(group, values.shape[1])
    keep = np.isfinite(flat)
    flat, g = flat[keep], g[keep]
    order = np.lexsort((flat, g))
    flat, g = flat[order], g[order]
    counts = np.bincount(g, minlength=n_groups)
    start = np.cumsum(counts) - counts
    mid = start + np.maximum(counts - 1, 0) // 2
    out = np.zeros(n_groups)
    has = counts > 0
    out[has] = flat[mid[has]]
    return out


def face_raster(face_uv: np.ndarray, size: int, gutter: int = 2) -> np.ndarray:
    """(size, size) int64 face under each texel, -1 for background; faces grown by ``gutter`` texels.

    The growth forgives UVs on an island's border that fall a texel outside it.
    """
    from scipy.ndimage import distance_transform_edt

    face, _ = rasterize_uv(face_uv, size, size)
    covered = face >= 0
    if covered.any() and not covered.all():
        dist, (rows, cols) = distance_transform_edt(~covered, return_indices=True)
        grow = (~covered) & (dist <= gutter)
        face[grow] = face[rows[grow], cols[grow]]
    return face


def invert_atlas(face_uv: np.ndarray, raster: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The mesh point each UV names: its face and barycentric weights (the UV atlas inverted).

    Args:
        face_uv: (m, 3, 2) the mesh's per-corner UVs.
        raster: :func:`face_raster` of them.
        uv: (p, 2) float UVs (repeats allowed).

    Returns:
        ``face`` (p,) int64, -1 where the UV is on no face, and ``bary`` (p, 3) float64
        (clamped onto the face when the UV lies a texel outside it).
    """
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    face_uv = np.asarray(face_uv, dtype=np.float64)
    h, w = raster.shape
    px, py = uv_to_pixel(uv, h, w)
    x0, y0 = np.floor(px).astype(np.int64), np.floor(py).astype(np.int64)
    best_face = np.full(len(uv), -1, dtype=np.int64)
    best_bary = np.zeros((len(uv), 3))
    best_outside = np.full(len(uv), np.inf)
    # The four texels around the UV: the one whose face holds it (or misses it least) wins, which
    # also settles UVs on the image border (u = 1 is texel 0 of the next repeat, not of this face).
    for dx, dy in ((0, 0), (1, 0), (0, 1), (1, 1)):
        face = raster[(y0 + dy) % h, (x0 + dx) % w]
        tri = face_uv[np.maximum(face, 0)]                                         # (p, 3, 2)
        # The face may sit in another repeat of the image than the UV: move the UV next to it.
        shift = np.round(tri.mean(axis=1) - uv)
        moved = uv + shift
        with np.errstate(divide="ignore", invalid="ignore"):
            bary = _barycentric_2d(tri[..., 0], tri[..., 1], moved[:, 0], moved[:, 1],
                                   _signed_area2(tri[..., 0], tri[..., 1]))
        # On a tie (a UV on the image border), the face in the UV's own repeat wins.
        outside = np.where((face >= 0) & np.isfinite(bary).all(axis=1),
                           np.maximum(-np.nan_to_num(bary.min(axis=1)), 0) + 1e-9 * np.abs(shift).sum(axis=1),
                           np.inf)
        better = outside < best_outside
        best_face[better], best_bary[better], best_outside[better] = face[better], bary[better], outside[better]
    face, bary = best_face, best_bary
    bary = np.clip(bary, 0, None)
    bary /= np.maximum(bary.sum(axis=1, keepdims=True), 1e-12)
    bary[face < 0] = 0
    return face, bary


# --------------------------------------------------------------------------- #
# Scan faces in the template's atlas
# --------------------------------------------------------------------------- #

#: A chosen UV triangle is on the template's surface where it should be when the template points its
#: centroid and edge midpoints name (through the atlas) lie within this fraction of its longest 3D edge
#: of the same blend of its corners' template positions; a triangle across a seam names points on the
#: far side of the atlas.
MAX_PROBE_OFFSET = 0.5
#: Wedge combinations are searched over at most this many UVs per template vertex ...
MAX_WEDGES = 8
#: ... and the shortest this many UV triangles of them are tried.
MAX_CANDIDATES = 4


def scan_corner_uvs(scan_faces: np.ndarray, mesh_map: np.ndarray, template_vertices: np.ndarray,
                    template_faces: np.ndarray, template_face_uv: np.ndarray, layout: UVLayout,
                    raster: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-corner template UVs for every scan face, all three in one UV island.

    Each scan corner takes a UV of the template vertex it matches; of the
    combinations in one island the shortest UV triangle is kept (so a corner
    on a seam takes the side of its neighbours). A face is **straddling**
    when no combination is in one island, or when the kept triangle is not
    where its corners are on the template: the template points its centroid
    and edge midpoints name through the atlas (:func:`invert_atlas`) are
    farther than :data:`MAX_PROBE_OFFSET` of its longest edge from the same
    blend of the corners' template positions (a triangle across a seam, or
    across a gap or notch of the atlas). Drawn with template UVs it would
    smear across the atlas, so its texture is baked (:func:`bake_seam_faces`).

    Args:
        scan_faces: (ms, 3) int scan triangles.
        mesh_map: (vs,) int template vertex of each scan vertex.
        template_vertices: (n, 3) float; template_faces: (m, 3) int.
        template_face_uv: (m, 3, 2) the template's UVs.
        layout: :func:`uv_layout` of the template; raster: its :func:`face_raster`.

    Returns:
        ``corner_uv`` (ms, 3, 2) float64 (NaN on straddling faces) and
        ``ok`` (ms,) bool, False on straddling faces.
    """
    scan_faces = np.asarray(scan_faces, dtype=np.int64)
    template_vertices = np.asarray(template_vertices, dtype=np.float64)
    tv = np.asarray(mesh_map, dtype=np.int64)[scan_faces]                        # (ms, 3)
    xyz = template_vertices[tv]                                                   # (ms, 3, 3)
    longest = np.linalg.norm(xyz - np.roll(xyz, -1, axis=1), axis=2).max(axis=1)
    texel = 1.0 / (max(float(np.median(layout.uv_per_length)), 1e-12) * raster.shape[0])  # a texel in 3D
    # Probes: the centroid and the edge midpoints, as weights of the corners.
    weights = np.array([[1 / 3, 1 / 3, 1 / 3], [0.5, 0.5, 0], [0, 0.5, 0.5], [0.5, 0, 0.5]])
    expected = np.einsum("qi,fij->fqj", weights, xyz)                             # (ms, 4, 3)
    ok = np.zeros(len(scan_faces), dtype=bool)
    corner_uv = np.full((len(scan_faces), 3, 2), np.nan)
    wedges = layout.vertex_wedges[:, :MAX_WEDGES][tv]                             # (ms, 3, K)
    # Faces whose corners all have one wedge (off every seam: most faces) have one combination; the
    # K^3 combinations are formed only for the others.
    single = np.all(wedges[:, :, 1:] < 0, axis=(1, 2)) if wedges.shape[2] > 1 else np.ones(len(tv), bool)
    for faces_of_kind, k in ((np.flatnonzero(single), 1), (np.flatnonzero(~single), wedges.shape[2])):
        if not len(faces_of_kind):
            continue
        ia, ib, ic = (g.ravel() for g in np.meshgrid(np.arange(k), np.arange(k), np.arange(k), indexing="ij"))
        w = wedges[faces_of_kind]
        combo = np.stack([w[:, 0, ia], w[:, 1, ib], w[:, 2, ic]], axis=2)        # (f, k^3, 3)
        valid = np.all(combo >= 0, axis=2)
        safe = np.maximum(combo, 0)
        isl = layout.wedge_island[safe]
        valid &= (isl[..., 0] == isl[..., 1]) & (isl[..., 0] == isl[..., 2])
        uv = layout.wedge_uv[safe]                                                # (f, k^3, 3, 2)
        perimeter = np.where(valid, np.linalg.norm(uv - np.roll(uv, -1, axis=2), axis=3).sum(axis=2), np.inf)
        rows = np.arange(len(faces_of_kind))
        # The shortest few triangles in turn (a face whose corners all lie on cuts has several, some degenerate).
        ranked = np.argsort(perimeter, axis=1)[:, :MAX_CANDIDATES]
        found = np.zeros(len(faces_of_kind), dtype=bool)
        for choice in ranked.T:
            todo = np.flatnonzero(~found & np.isfinite(perimeter[rows, choice]))
            if not len(todo):
                break
            face = faces_of_kind[todo]
            candidate = uv[todo, choice[todo]]                                    # (t, 3, 2)
            probe_uv = np.einsum("qi,fij->fqj", weights, candidate).reshape(-1, 2)
            t_face, t_bary = invert_atlas(template_face_uv, raster, probe_uv)
            named = np.einsum("pi,pij->pj", t_bary, template_vertices[np.asarray(template_faces)[
                np.maximum(t_face, 0)]]).reshape(-1, 4, 3)
            offset = np.linalg.norm(named - expected[face], axis=2)
            on_face = (t_face >= 0).reshape(-1, 4)
            good = np.all(on_face & (offset <= MAX_PROBE_OFFSET * longest[face, None] + 2 * texel), axis=1)
            found[todo[good]] = True
            corner_uv[face[good]] = candidate[good]
        ok[faces_of_kind] = found
    corner_uv[~ok] = np.nan
    return corner_uv, ok


def template_points(scan_faces: np.ndarray, mesh_map: np.ndarray, template_vertices: np.ndarray,
                    template_faces: np.ndarray, face: np.ndarray, bary: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The template surface point a point inside a scan face corresponds to.

    The matched template vertices of the face's corners, blended with the
    point's barycentric weights in 3D, projected onto the template surface
    (continuous across UV seams, unlike a blend of UVs).

    Args:
        scan_faces: (ms, 3) int; mesh_map: (vs,) int template vertex per scan vertex.
        template_vertices: (n, 3); template_faces: (m, 3).
        face: (p,) int scan face of each point; bary: (p, 3) its weights.

    Returns:
        ``template_face`` (p,) int64 and ``template_bary`` (p, 3) float64.
    """
    tv = np.asarray(mesh_map, dtype=np.int64)[np.asarray(scan_faces, dtype=np.int64)[face]]
    blend = np.einsum("pi,pij->pj", np.asarray(bary, dtype=np.float64),
                      np.asarray(template_vertices, dtype=np.float64)[tv])
    # The blends lie within a fraction of an edge of the surface: a few candidate faces suffice.
    t_face, t_bary, _ = closest_points_on_mesh(template_vertices, template_faces, blend, candidates=4)
    return t_face, t_bary


@dataclass
class TemplateAtlas:
    """A template prepared for texturing scans (:func:`prepare_template_atlas`): computed once, reused per scan.

    Attributes:
        vertices: (n, 3), faces: (m, 3): the template.
        texture: its UVs and image (the file's, or generated).
        layout: :func:`uv_layout` of the UVs.
        raster: :func:`face_raster` of the UVs (inverts the atlas).
        generated: True when the atlas and image were generated (the template had none).
    """

    vertices: np.ndarray
    faces: np.ndarray
    texture: MeshTexture
    layout: UVLayout
    raster: np.ndarray
    generated: bool = False

    # Per-template constants of the bakes, computed at their first use and then kept with the atlas
    # (a batch worker or a sequence textures every scan with one atlas).
    @functools.cached_property
    def image_texels(self) -> tuple[np.ndarray, np.ndarray]:
        """:func:`rasterize_uv` of the template's UVs at its image's size: (h, w) face, (h, w, 3) weights."""
        h, w = self.texture.image.shape[:2]
        return rasterize_uv(self.texture.face_uv, h, w)

    @functools.cached_property
    def image_png(self) -> bytes:
        """The template's image encoded as PNG (every textured scan's folder gets a copy)."""
        from .io import png_bytes

        return png_bytes(self.texture.image)

    @functools.cached_property
    def raster_islands(self) -> np.ndarray:
        """(size, size) int64 the UV island under each texel of ``raster``, -1 off the atlas."""
        return np.where(self.raster >= 0, self.layout.island[np.maximum(self.raster, 0)], -1)


#: Side of the raster that inverts a template's atlas (a texel: about 1/1000 of the atlas' width).
ATLAS_RASTER_SIZE = 1024


def prepare_template_atlas(vertices: np.ndarray, faces: np.ndarray, texture: MeshTexture) -> TemplateAtlas:
    """Index a template's UV atlas for :func:`texture_scan` (``texture.image`` must be set)."""
    if texture.image is None:
        raise ValueError("prepare_template_atlas needs a texture image (see default_template_texture)")
    layout = uv_layout(vertices, faces, texture.face_uv)
    return TemplateAtlas(np.asarray(vertices, np.float64), np.asarray(faces, np.int64), texture, layout,
                         face_raster(texture.face_uv, ATLAS_RASTER_SIZE))


@dataclass
class ScanTexture:
    """A scan mesh textured through its map to the template (:func:`texture_scan`).

    Attributes:
        face_uv: (ms, 3, 2) float64 per-corner UVs: in the template's image
            (material 0) or, for straddling faces, in ``seam_image`` (material 1).
        face_material: (ms,) int64, 0 or 1.
        seam_image: (h, w, C) uint8 the straddling faces' own baked texels, None when there are none.
        straddling: how many faces cross a seam of the template's atlas (baked into ``seam_image``).
    """

    face_uv: np.ndarray
    face_material: np.ndarray
    seam_image: np.ndarray | None
    straddling: int


def texture_scan(scan_faces: np.ndarray, mesh_map: np.ndarray, atlas: TemplateAtlas) -> ScanTexture:
    """Texture a scan mesh with the template's texture through a scan->template vertex map.

    Faces whose corners fit in one UV island of the template get template
    UVs (exact: the template's image is reused texel for texel); the few
    that straddle a seam (:func:`scan_corner_uvs`, :func:`off_island`) get their own cell in a
    small second image, baked texel by texel from the template points they
    correspond to (:func:`template_points`), so that no face stretches
    across the atlas.

    The texture follows the map alone (not the scan's geometry): the same
    faces and map give the same UVs on every frame of a sequence.

    Args:
        scan_faces: (ms, 3) int scan triangles.
        mesh_map: (vs,) int template vertex of each scan vertex.
        atlas: :func:`prepare_template_atlas` of the template.
    """
    scan_faces = np.asarray(scan_faces, dtype=np.int64)
    corner_uv, ok = scan_corner_uvs(scan_faces, mesh_map, atlas.vertices, atlas.faces, atlas.texture.face_uv,
                                    atlas.layout, atlas.raster)
    # The probes miss a triangle that cuts across a notch of its island: all its texels are checked.
    rows = np.flatnonzero(ok)
    ok[rows[off_island(corner_uv[rows], atlas)]] = False
    material = (~ok).astype(np.int64)
    seam_image = None
    if (~ok).any():
        seam_uv, seam_image = bake_seam_faces(np.flatnonzero(~ok), scan_faces, mesh_map, atlas)
        corner_uv[~ok] = seam_uv
    return ScanTexture(corner_uv, material, seam_image, int((~ok).sum()))


def bake_seam_faces(rows: np.ndarray, scan_faces: np.ndarray, mesh_map: np.ndarray,
                    atlas: TemplateAtlas) -> tuple[np.ndarray, np.ndarray]:
    """Bake the template texture of some scan faces into a grid of cells, one face per cell.

    Each face is a right triangle in its cell; the texels around it (the
    cell's other half and border) hold the colours of the triangle's
    nearest points, so filtering in viewers never reaches a neighbour's cell.
    The cell size follows the template image's texel density on these faces.

    Args:
        rows: (q,) int the scan faces to bake.
        scan_faces, mesh_map, atlas: as for :func:`texture_scan`.

    Returns:
        ``face_uv`` (q, 3, 2) float64 their UVs in the new image, and the image (h, w, C) uint8.
    """
    image = atlas.texture.image
    cell = _seam_cell_size(rows, scan_faces, mesh_map, atlas)
    columns = int(np.ceil(np.sqrt(len(rows))))
    grid_rows = int(np.ceil(len(rows) / columns))
    height, width = grid_rows * cell, columns * cell
    slot = np.arange(len(rows))
    x0, y0 = (slot % columns) * cell, (slot // columns) * cell
    # Corners at texel centres, one texel in from the cell's edges: A (top left), B (right), C (down).
    inner = cell - 3
    corners_x = np.stack([x0 + 1, x0 + 1 + inner, x0 + 1], axis=1).astype(np.float64)
    corners_y = np.stack([y0 + 1, y0 + 1, y0 + 1 + inner], axis=1).astype(np.float64)
    face_uv = pixel_to_uv(corners_x, corners_y, height, width)
    # Every texel of every cell: its weights in the cell's triangle, clamped onto the triangle.
    ty, tx = np.mgrid[0:cell, 0:cell]
    wb = np.clip((tx.ravel() - 1) / inner, 0, 1)
    wc = np.clip((ty.ravel() - 1) / inner, 0, 1)
    over = wb + wc > 1
    wb[over], wc[over] = wb[over] / (wb + wc)[over], wc[over] / (wb + wc)[over]
    local_bary = np.stack([1 - wb - wc, wb, wc], axis=1)                         # (cell^2, 3)
    # Texels clamped onto the same triangle point share its colour: look each point up once.
    unique_bary, texel_point = np.unique(np.round(local_bary, 9), axis=0, return_inverse=True)
    face = np.repeat(rows, len(unique_bary))
    bary = np.tile(unique_bary, (len(rows), 1))
    t_face, t_bary = template_points(scan_faces, mesh_map, atlas.vertices, atlas.faces, face, bary)
    uv = np.einsum("pi,pij->pj", t_bary, atlas.texture.face_uv[t_face])
    colours = sample_image(image, uv).reshape(len(rows), len(unique_bary), -1)[:, texel_point.ravel()]
    out = np.zeros((height, width, image.shape[2]), dtype=np.uint8)
    ys = (np.repeat(y0, cell * cell) + np.tile(ty.ravel(), len(rows)))
    xs = (np.repeat(x0, cell * cell) + np.tile(tx.ravel(), len(rows)))
    out[ys, xs] = np.clip(np.rint(colours.reshape(len(ys), -1)), 0, 255).astype(np.uint8)
    return face_uv, out


def _seam_cell_size(rows: np.ndarray, scan_faces: np.ndarray, mesh_map: np.ndarray, atlas: TemplateAtlas) -> int:
    """Cell side in texels: a baked face gets about as many texels as the template image gives its area."""
    xyz = atlas.vertices[np.asarray(mesh_map)[scan_faces[rows]]]
    area = 0.5 * np.linalg.norm(np.cross(xyz[:, 1] - xyz[:, 0], xyz[:, 2] - xyz[:, 0]), axis=1)
    texels_per_length = float(np.median(atlas.layout.uv_per_length)) * max(atlas.texture.image.shape[:2])
    leg = np.sqrt(2 * max(float(np.median(area)), 1e-30)) * texels_per_length  # right triangle of that area
    return int(np.clip(np.ceil(leg) + 3, 6, 12))


# --------------------------------------------------------------------------- #
# Templates without a texture: a generated atlas and an image that shows the correspondence
# --------------------------------------------------------------------------- #

#: Gutter around every chart of a generated image, in texels (filtering never reads the background).
GUTTER_TEXELS = 4
#: Grid lines of the default texture: spacing as a fraction of the template's largest extent ...
GRID_SPACING = 0.05
#: ... and line width as a fraction of the spacing.
GRID_LINE_WIDTH = 0.04


def generated_atlas(vertices: np.ndarray, faces: np.ndarray, size: int) -> np.ndarray:
    """(m, 3, 2) per-corner UVs of an xatlas parametrisation packed for a ``size`` x ``size`` image.

    xatlas keeps the face order (it only splits vertices at the seams it cuts).
    """
    import xatlas

    atlas = xatlas.Atlas()
    atlas.add_mesh(np.asarray(vertices, dtype=np.float32), np.asarray(faces, dtype=np.uint32))
    pack = xatlas.PackOptions()
    pack.resolution = int(size)
    pack.padding = GUTTER_TEXELS
    atlas.generate(xatlas.ChartOptions(), pack)
    mapping, indices, uvs = atlas[0]
    if not np.array_equal(mapping[indices], faces):
        raise RuntimeError("xatlas changed the face order")  # a broken xatlas build, not a user error
    return uvs.astype(np.float64)[indices]


def default_texture_image(vertices: np.ndarray, faces: np.ndarray, face_uv: np.ndarray, size: int) -> np.ndarray:
    """(size, size, 3) uint8: the template's correspondence colours painted on its atlas, with grid lines.

    Colours are those of ``template_colored.ply`` (the normalised position, so
    matching points share a colour); dark lines every :data:`GRID_SPACING` of
    the template's extent along x, y and z show how the map stretches.
    """
    from .export import correspondence_colors

    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    face, bary = rasterize_uv(face_uv, size, size)
    covered = face >= 0
    point = np.einsum("pi,pij->pj", bary[covered], vertices[faces[face[covered]]])
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    colour = correspondence_colors(np.vstack([lo, hi, point]))[2:]
    spacing = GRID_SPACING * float((hi - lo).max())
    phase = np.abs((point - lo) / spacing - np.round((point - lo) / spacing))   # 0 on a grid plane
    line = np.any(phase < GRID_LINE_WIDTH / 2, axis=1)
    colour[line] *= 0.3
    image = np.zeros((size, size, 3), dtype=np.uint8)
    image[covered] = np.clip(np.rint(colour * 255), 0, 255).astype(np.uint8)
    return dilate_into_background(image, covered, GUTTER_TEXELS)


def cached_default_texture(vertices: np.ndarray, faces: np.ndarray, face_uv: np.ndarray | None, size: int,
                           cache_dir=None) -> MeshTexture:
    """The default texture of a template (on its own UVs, or on a generated atlas when ``face_uv`` is None),
    kept on disk by the mesh's content (a template is parametrised once).

    Args:
        cache_dir: folder of the cache (default: the eigenbasis cache's, ``$SCANMATCH_CACHE`` or
            ``~/.cache/scanmatch``).
    """
    from pathlib import Path

    from .io import atomic_write
    from .laplacian import default_cache_dir, mesh_hash

    uv_key = "generated" if face_uv is None else mesh_hash(np.asarray(face_uv).reshape(-1, 3), np.zeros((0, 3)))
    key = mesh_hash(vertices, faces, "texture-v2", int(size), uv_key)
    path = Path(cache_dir or default_cache_dir()) / f"texture-{key}.npz"
    try:
        with np.load(path, allow_pickle=False) as data:
            return MeshTexture(face_uv=data["face_uv"], image=data["image"])
    except (OSError, KeyError, ValueError):  # absent or unreadable: compute again
        pass
    if face_uv is None:
        face_uv = generated_atlas(vertices, faces, size)
    texture = MeshTexture(face_uv=np.asarray(face_uv, np.float64),
                          image=default_texture_image(vertices, faces, face_uv, size))
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_write(path, "wb") as fh:
            np.savez_compressed(fh, face_uv=texture.face_uv, image=texture.image)
    except OSError:  # a read-only cache folder costs a parametrisation next time, nothing more
        pass
    return texture


# --------------------------------------------------------------------------- #
# The other direction: the scanner's colours in the template's texture space
# --------------------------------------------------------------------------- #

#: Scanner colours are taken from points at most this many point spacings (median distance to the
#: 4th nearest point) from the scan surface point a texel shows; farther, the texel is unseen (the
#: scan has a hole there).
SCAN_COLOUR_REACH = 3.0


def bake_scan_colors(scan_vertices: np.ndarray, scan_faces: np.ndarray, face_uv: np.ndarray, use: np.ndarray,
                     points: np.ndarray, colors: np.ndarray, height: int, width: int,
                     max_distance: float | None = None, *, mesh_map: np.ndarray | None = None,
                     atlas: TemplateAtlas | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The scan's per-point colours baked into the template's texture space (one image per scan or frame).

    Every texel covered by a scan face (drawn at its template UVs, as
    :func:`texture_scan` gives them) shows the scan surface point under it;
    its colour is the inverse-distance blend of the nearest scanner points.
    With ``mesh_map`` and ``atlas``, the texels under seam-straddling faces
    (which have no template UVs) are filled too: a texel's template point
    is located on the straddling faces' template triangles (their corners'
    matched template vertices) and shows the scan point with the same
    weights. Texels still without a scan point (parts of the template the
    scan does not see, and gaps a many-to-one map leaves between its UV
    triangles) and texels whose nearest scanner point is farther than
    ``max_distance`` are unseen.

    Args:
        scan_vertices: (vs, 3) float; scan_faces: (ms, 3) int: the scan mesh.
        face_uv: (ms, 3, 2) float per-corner template UVs of its faces.
        use: (ms,) bool faces whose ``face_uv`` are in the template's atlas
            (``ScanTexture.face_material == 0``).
        points: (p, 3) float the scanner's points; colors: (p, 3) float RGB in [0, 1].
        height, width: the template texture's size in texels.
        max_distance: farthest scanner point used, in the scan's units
            (None: :data:`SCAN_COLOUR_REACH` point spacings).
        mesh_map: (vs,) int template vertex per scan vertex; atlas: the
            template's (both optional: the seam bands are filled with them).

    Returns:
        ``rgba`` (height, width, 4) uint8, alpha 0 on unseen texels, and
        ``seen`` (height, width) bool.
    """
    from scipy.spatial import cKDTree

    scan_vertices = np.asarray(scan_vertices, dtype=np.float64)
    scan_faces = np.asarray(scan_faces, dtype=np.int64)
    points = np.asarray(points, dtype=np.float64)
    colors = np.asarray(colors, dtype=np.float64)
    use = np.asarray(use, dtype=bool)
    rows = np.flatnonzero(use)
    face, bary = rasterize_uv(np.asarray(face_uv, dtype=np.float64)[rows], height, width)
    covered = face >= 0
    surface = np.full((height, width, 3), np.nan)
    surface[covered] = np.einsum("pi,pij->pj", bary[covered], scan_vertices[scan_faces[rows[face[covered]]]])
    if mesh_map is not None and atlas is not None and (~use).any():
        _fill_seam_bands(surface, covered, scan_vertices, scan_faces[~use], np.asarray(mesh_map), atlas)
        covered = np.isfinite(surface[..., 0])
    tree = cKDTree(points)
    if max_distance is None:
        # The 4th neighbour's distance: a spacing that tolerates the uneven sampling of real scanners.
        spacing = float(np.median(tree.query(points[:: max(1, len(points) // 20000)], k=5)[0][:, -1]))
        max_distance = SCAN_COLOUR_REACH * spacing
    k = int(min(4, len(points)))
    dist, near = tree.query(surface[covered], k=k)
    dist, near = dist.reshape(-1, k), near.reshape(-1, k)
    weight = 1.0 / np.maximum(dist, 1e-12)
    weight[dist > max_distance] = 0
    total = weight.sum(axis=1)
    colour = np.einsum("pk,pkc->pc", weight, colors[near]) / np.maximum(total, 1e-300)[:, None]
    seen = np.zeros((height, width), dtype=bool)
    seen[covered] = total > 0
    rgba = np.zeros((height, width, 4), dtype=np.uint8)
    texels = np.zeros((int(covered.sum()), 4))
    texels[:, :3] = colour
    texels[:, 3] = total > 0
    rgba[covered] = np.clip(np.rint(texels * 255), 0, 255).astype(np.uint8)
    rgba[~seen] = 0
    return rgba, seen


#: A template texel belongs to a straddling face when its template point lies within this fraction of the
#: face's longest template edge of the face's template triangle (the surface bends away from the chord).
SEAM_FILL_REACH = 0.25


def _fill_seam_bands(surface: np.ndarray, covered: np.ndarray, scan_vertices: np.ndarray, seam_faces: np.ndarray,
                     mesh_map: np.ndarray, atlas: TemplateAtlas) -> None:
    """Give the template texels under seam-straddling scan faces their scan point (``surface`` in place).

    Those faces have no template UVs: a texel no other face drew is located
    on their template triangles (their corners' matched template vertices,
    in 3D) and shows the scan point with the same weights.
    """
    h, w = covered.shape
    t_face, t_bary = atlas.image_texels if (h, w) == atlas.texture.image.shape[:2] else \
        rasterize_uv(atlas.texture.face_uv, h, w)
    todo = (t_face >= 0) & ~covered
    if not todo.any():
        return
    texel_point = np.einsum("pi,pij->pj", t_bary[todo], atlas.vertices[atlas.faces[t_face[todo]]])
    triangles = atlas.vertices[mesh_map[seam_faces]]                               # (q, 3, 3)
    soup = np.arange(3 * len(seam_faces)).reshape(-1, 3)
    which, weights, dist = closest_points_on_mesh(triangles.reshape(-1, 3), soup, texel_point, candidates=4)
    longest = np.linalg.norm(triangles - np.roll(triangles, -1, axis=1), axis=2).max(axis=1)
    near = dist <= SEAM_FILL_REACH * longest[which] + 1e-12
    rows, cols = np.nonzero(todo)
    surface[rows[near], cols[near]] = np.einsum("pi,pij->pj", weights[near], scan_vertices[seam_faces[which[near]]])


def exported_template_points(scan_faces: np.ndarray, mesh_map: np.ndarray, scan_texture: ScanTexture,
                             atlas: TemplateAtlas, face: np.ndarray, bary: np.ndarray) -> tuple[np.ndarray,
                                                                                                 np.ndarray]:
    """The template point the exported texture shows at points of the textured scan (the UV atlas inverted).

    On faces in the template's atlas: the interpolated UV, inverted through
    the template's atlas (:func:`invert_atlas`). On baked seam faces: the
    seam-image texel under the interpolated UV holds the colour of one
    template point (:func:`template_points` of the texel's centre), which is
    the one returned.

    Args:
        scan_faces, mesh_map: the scan mesh's faces and its map to the template.
        scan_texture: :func:`texture_scan` of it; atlas: the template's.
        face: (p,) int scan face of each point; bary: (p, 3) its weights.

    Returns:
        ``template_face`` (p,) int64 (-1 where the UV is on no template face) and ``template_bary`` (p, 3).
    """
    face = np.asarray(face, dtype=np.int64)
    uv = np.einsum("pi,pij->pj", np.asarray(bary, dtype=np.float64), scan_texture.face_uv[face])
    t_face = np.full(len(face), -1, dtype=np.int64)
    t_bary = np.zeros((len(face), 3))
    main = scan_texture.face_material[face] == 0
    t_face[main], t_bary[main] = invert_atlas(atlas.texture.face_uv, atlas.raster, uv[main])
    seam = ~main
    if seam.any():
        h, w = scan_texture.seam_image.shape[:2]
        x, y = uv_to_pixel(uv[seam], h, w)
        centre_uv = pixel_to_uv(np.rint(x), np.rint(y), h, w)
        tri = scan_texture.face_uv[face[seam]]
        texel_bary = np.clip(_barycentric_2d(tri[..., 0], tri[..., 1], centre_uv[:, 0], centre_uv[:, 1],
                                             _signed_area2(tri[..., 0], tri[..., 1])), 0, None)
        texel_bary /= texel_bary.sum(axis=1, keepdims=True)
        t_face[seam], t_bary[seam] = template_points(scan_faces, mesh_map, atlas.vertices, atlas.faces,
                                                     face[seam], texel_bary)
    return t_face, t_bary


def straddling_faces(scan_texture: ScanTexture, atlas: TemplateAtlas) -> np.ndarray:
    """(ms,) bool faces drawn with template UVs whose UV triangle covers texels off its own UV island.

    Every texel of the face's UV triangle (at the atlas raster's resolution)
    must lie on the island under its centroid: a background texel or another
    island's is a smear across the atlas. Baked seam faces never straddle.
    """
    rows = np.flatnonzero(scan_texture.face_material == 0)
    out = np.zeros(len(scan_texture.face_material), dtype=bool)
    out[rows] = off_island(scan_texture.face_uv[rows], atlas)
    return out


def off_island(corner_uv: np.ndarray, atlas: TemplateAtlas) -> np.ndarray:
    """(q,) bool UV triangles (q, 3, 2) covering a texel that is not on the island under their centroid."""
    size = atlas.raster.shape[0]
    islands = atlas.raster_islands
    centre_face, _ = invert_atlas(atlas.texture.face_uv, atlas.raster, corner_uv.mean(axis=1))
    own = np.where(centre_face >= 0, atlas.layout.island[np.maximum(centre_face, 0)], -1)
    out = own < 0  # a face whose centroid is on no island is off the atlas whatever its size
    for ids, r, c, _ in covered_texels(corner_uv, size, size):
        out[np.unique(ids[islands[r, c] != own[ids]])] = True
    return out
