"""The triangle-mesh container and its pure geometric/topological helpers.

Arrays in, arrays out: nothing here reads files or prints.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from .errors import InputError


@dataclass
class Mesh:
    """A triangle mesh (or a point cloud when ``faces`` is empty).

    Attributes:
        vertices: (n, 3) float64 positions, in the file's units.
        faces: (m, 3) int64 0-based vertex indices.
        name: label used in error messages (usually the file name).
        extras: optional per-vertex arrays read from the file
            (``"normals"`` (n, 3), ``"colors"`` (n, 3) in [0, 1], ``"uv"`` (n, 2)).
    """

    vertices: np.ndarray
    faces: np.ndarray
    name: str = "mesh"
    extras: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.vertices = np.ascontiguousarray(self.vertices, dtype=np.float64)
        faces = np.asarray(self.faces)
        if faces.size == 0:
            faces = np.zeros((0, 3), dtype=np.int64)
        self.faces = np.ascontiguousarray(faces, dtype=np.int64)

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Triangle areas, (m,) float, in squared units of ``vertices``."""
    e1 = vertices[faces[:, 1]] - vertices[faces[:, 0]]
    e2 = vertices[faces[:, 2]] - vertices[faces[:, 0]]
    return 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)


def surface_area(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Total surface area (squared units)."""
    return float(face_areas(vertices, faces).sum())


def vertex_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Lumped (barycentric) vertex areas, (n,) float: a third of each incident face."""
    a = face_areas(vertices, faces) / 3.0
    return np.bincount(faces.ravel(), weights=np.repeat(a, 3), minlength=len(vertices))


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals, (n, 3) float.

    Isolated vertices get a zero normal (callers decide what that means).
    """
    fn = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]],
                  vertices[faces[:, 2]] - vertices[faces[:, 0]])
    normals = np.zeros_like(vertices)
    for corner in range(3):
        np.add.at(normals, faces[:, corner], fn)
    norm = np.linalg.norm(normals, axis=1, keepdims=True)
    return np.divide(normals, norm, out=np.zeros_like(normals), where=norm > 0)


def mean_edge_length(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Mean length of the (undirected, with repeats) triangle edges."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return float(np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1).mean())


def vertex_adjacency(n_vertices: int, faces: np.ndarray) -> sp.csr_matrix:
    """Symmetric (n, n) 0/1 float adjacency of the edge graph of (m, 3) int ``faces``."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    a = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n_vertices, n_vertices))
    a = ((a + a.T) > 0).astype(np.float64)
    return a.tocsr()


# --------------------------------------------------------------------------- #
# topology: the one home of edges, components, manifoldness and orientation
# --------------------------------------------------------------------------- #

def unique_edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The unique undirected edges of the triangles, with their use counts.

    Integer keys instead of ``np.unique(axis=0)``, which is ~10x slower.

    Args:
        faces: (m, 3) int vertex indices.

    Returns:
        ``(edges, inverse, counts)``: edges (E, 2) int64 ``(lo, hi)`` pairs in
        lexicographic order; inverse (3m,) int64 edge of each half-edge, the
        half-edges ordered as ``faces[:, [0, 1]], faces[:, [1, 2]],
        faces[:, [2, 0]]`` stacked; counts (E,) int64 faces per edge.
    """
    faces = np.asarray(faces)
    a = faces.T.ravel()
    b = faces[:, [1, 2, 0]].T.ravel()
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    base = np.int64(max(int(hi.max()) + 1, 1)) if len(hi) else np.int64(1)
    keys, inverse, counts = np.unique(lo * base + hi, return_inverse=True, return_counts=True)
    return np.stack([keys // base, keys % base], axis=1), inverse.ravel(), counts


def edge_lengths(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The mesh's unique edges (E, 2) int64 (:func:`unique_edges`) and their lengths (E,) float."""
    edges, _, _ = unique_edges(faces)
    return edges, np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)


def edge_length_graph(vertices: np.ndarray, faces: np.ndarray,
                      edges: tuple[np.ndarray, np.ndarray] | None = None) -> sp.csr_matrix:
    """(n, n) sparse graph of the mesh edges weighted by their lengths (undirected, each edge once);
    ``edges``: the mesh's :func:`edge_lengths` when the caller has them."""
    edges, lengths = edge_lengths(vertices, faces) if edges is None else edges
    n = len(vertices)
    return sp.coo_matrix((lengths, (edges[:, 0], edges[:, 1])), shape=(n, n)).tocsr()


def graph_distances(graph: sp.csr_matrix, sources: np.ndarray) -> np.ndarray:
    """(s, n) shortest-path lengths along mesh edges from each source (inf where unreachable).

    Edge paths overestimate surface geodesics by a few percent, alike on
    meshes of similar resolution, and unlike the heat method they stay
    exact-in-their-own-terms on badly shaped triangles and near boundaries.
    """
    from scipy.sparse.csgraph import dijkstra

    return dijkstra(graph, directed=False, indices=np.asarray(sources, dtype=np.int64))


def connected_component_labels(n_vertices: int, faces: np.ndarray) -> tuple[int, np.ndarray]:
    """Face-connected components of a mesh.

    Args:
        n_vertices: number of vertices n.
        faces: (m, 3) int vertex indices.

    Returns:
        ``(count, labels)``: the number of components and the (n,) int32
        component of each vertex, numbered in the order of their smallest
        vertex. Vertices referenced by no face each form their own component.
    """
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    # One direction per edge suffices: an undirected search follows both.
    adj = sp.coo_matrix((np.ones(len(e), dtype=np.float32), (e[:, 0], e[:, 1])),
                        shape=(n_vertices, n_vertices)).tocsr()
    n, labels = connected_components(adj, directed=False)
    return int(n), labels


def component_count(n_vertices: int, faces: np.ndarray) -> int:
    """Number of face-connected components holding at least one of the (m, 3) ``faces``."""
    if len(faces) == 0:
        return 0
    _, labels = connected_component_labels(n_vertices, faces)
    return int(len(np.unique(labels[faces[:, 0]])))


def largest_component_faces(n_vertices: int, faces: np.ndarray) -> tuple[np.ndarray, int]:
    """The faces of the face-richest component (the first one on ties).

    Args:
        n_vertices: number of vertices n.
        faces: (m, 3) int vertex indices.

    Returns:
        ``(mask, count)``: (m,) bool mask of its faces, and the number of
        components holding faces.
    """
    if len(faces) == 0:
        return np.zeros(0, dtype=bool), 0
    n_comp, labels = connected_component_labels(n_vertices, faces)
    face_label = labels[faces[:, 0]]
    sizes = np.bincount(face_label, minlength=n_comp)
    return face_label == int(np.argmax(sizes)), int((sizes > 0).sum())


def remove_unreferenced_vertices(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop the vertices no face uses and renumber the faces (orders preserved).

    Args:
        vertices: (n, 3) float; faces: (m, 3) int.

    Returns:
        ``(vertices (n', 3), faces (m, 3) int64)`` with every vertex referenced.
    """
    used = np.zeros(len(vertices), dtype=bool)
    used[faces.ravel()] = True
    new = np.cumsum(used) - 1
    return vertices[used], new[faces].astype(np.int64)


def boundary_edges(faces: np.ndarray) -> np.ndarray:
    """Edges used by exactly one of the (m, 3) ``faces``: (b, 2) ``(lo, hi)`` pairs, sorted,
    of the faces' integer type."""
    edges, _, counts = unique_edges(faces)
    return edges[counts == 1].astype(np.asarray(faces).dtype, copy=False)


def boundary_vertices(n_vertices: int, faces: np.ndarray) -> np.ndarray:
    """(n,) bool mask of vertices on a boundary edge of the (m, 3) ``faces``."""
    mask = np.zeros(n_vertices, dtype=bool)
    mask[boundary_edges(faces).ravel()] = True
    return mask


def non_manifold_edge_count(faces: np.ndarray) -> int:
    """Number of edges shared by more than two of the (m, 3) ``faces``."""
    return int((unique_edges(faces)[2] > 2).sum())


def non_manifold_vertex_count(n_vertices: int, faces: np.ndarray) -> int:
    """Vertices whose incident faces form more than one edge-connected fan.

    Nodes are the 3m face corners ("wedges"); two wedges at the same vertex
    are linked when their faces share an edge through that vertex. A vertex
    is manifold iff its wedges form one group.

    Args:
        n_vertices: number of vertices n.
        faces: (m, 3) int vertex indices.
    """
    m = len(faces)
    if m == 0:
        return 0
    # Half-edge h = c * m + f runs from corner c to corner c+1 of face f; its
    # wedges are (f, c) and (f, c+1), numbered corner * m + face.
    _, inverse, _ = unique_edges(faces)
    a = faces.T.ravel()
    b = faces[:, [1, 2, 0]].T.ravel()
    h = np.arange(3 * m)
    wa = h
    wb = ((h // m + 1) % 3) * m + h % m
    # Orient every half-edge's wedge pair by vertex so copies of an edge line up.
    w_lo = np.where(a < b, wa, wb)
    w_hi = np.where(a < b, wb, wa)
    order = np.argsort(inverse, kind="stable")
    e_sorted = inverse[order]
    w_lo, w_hi = w_lo[order], w_hi[order]
    same = e_sorted[1:] == e_sorted[:-1]  # consecutive copies of one edge
    src = np.concatenate([w_lo[:-1][same], w_hi[:-1][same]])
    dst = np.concatenate([w_lo[1:][same], w_hi[1:][same]])
    g = sp.coo_matrix((np.ones(len(src), dtype=np.float32), (src, dst)), shape=(3 * m, 3 * m))
    _, wl = connected_components(g.tocsr(), directed=False)
    vert = faces.T.ravel()  # vertex of wedge corner * m + face
    pairs = np.unique(vert * np.int64(3 * m) + wl)  # distinct (vertex, wedge group)
    return int((np.bincount(pairs // (3 * m), minlength=n_vertices) > 1).sum())


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Signed volume enclosed by the faces, about the vertex centroid (cubed units).

    Positive for outward-wound faces of a closed mesh (counter-clockwise seen
    from outside), and it stays so for a surface with holes or cut parts
    unless most of it is gone.

    Args:
        vertices: (n, 3) float; faces: (m, 3) int.
    """
    c = vertices.mean(axis=0)
    a, b, d = (vertices[faces[:, i]] - c for i in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, d)).sum() / 6.0)


def outward_sign(vertices: np.ndarray, faces: np.ndarray) -> float:
    """+1.0 if the (m, 3) faces are wound counter-clockwise about the outward normal, else -1.0.

    Decided by :func:`signed_volume` (>= 0: outward).
    """
    return 1.0 if signed_volume(vertices, faces) >= 0 else -1.0


#: Coordinates beyond this magnitude overflow float64 in areas and volumes (their squares and cubes).
MAX_COORDINATE = 1e30


def check_coordinate_range(points: np.ndarray, name: str) -> None:
    """Raise ``InputError`` when finite (n, 3) coordinates are too large to square without overflow."""
    finite = points[np.isfinite(points)]
    largest = float(np.abs(finite).max()) if finite.size else 0.0
    if largest > MAX_COORDINATE:
        raise InputError(f"{name}: coordinates reach {largest:.3g}, beyond {MAX_COORDINATE:.0e}: areas would "
                         f"overflow (rescale the file to metres or millimetres)")


def validate_mesh(mesh: Mesh, *, require_faces: bool = True, allow_disconnected: bool = False) -> None:
    """Raise ``InputError`` naming the first problem that would make matching garbage.

    Checks: non-empty, finite coordinates, face indices in range, positive
    area, no unreferenced vertices (they have no area and so no spectral
    meaning) and, unless ``allow_disconnected``, a single connected component.
    """
    name = mesh.name
    v, f = mesh.vertices, mesh.faces
    if v.ndim != 2 or v.shape[1] != 3:
        raise InputError(f"{name}: vertices must be an (n, 3) array, got shape {v.shape}")
    if len(v) == 0:
        raise InputError(f"{name}: mesh has no vertices")
    if not np.isfinite(v).all():
        bad = int((~np.isfinite(v)).any(axis=1).sum())
        raise InputError(f"{name}: {bad} vertices have NaN or infinite coordinates")
    check_coordinate_range(v, name)
    if not require_faces:
        return
    if f.ndim != 2 or f.shape[1] != 3:
        raise InputError(f"{name}: faces must be an (m, 3) array of triangles, got shape {f.shape}")
    if len(f) == 0:
        raise InputError(f"{name}: mesh has no faces (a point cloud cannot be matched as a mesh)")
    if f.min() < 0 or f.max() >= len(v):
        raise InputError(
            f"{name}: face indices span [{f.min()}, {f.max()}] but there are {len(v)} vertices "
            "(wrong index base?)")
    areas = face_areas(v, f)
    total = float(areas.sum())
    if not total > 0:
        raise InputError(f"{name}: mesh has zero surface area")
    used = np.zeros(len(v), dtype=bool)
    used[f.ravel()] = True
    if not used.all():
        raise InputError(f"{name}: {int((~used).sum())} vertices are referenced by no face")
    if not allow_disconnected:
        n_comp, labels = connected_component_labels(len(v), f)
        if n_comp > 1:
            sizes = np.bincount(labels)
            raise InputError(
                f"{name}: mesh has {n_comp} connected components (largest {sizes.max()} of "
                f"{len(v)} vertices); keep the largest one (e.g. `scanmatch run` repair stage)")


def canonical_coordinates(vertices: np.ndarray, unit: float, resolution: float = 1e-9) -> np.ndarray:
    """Positions in a canonical frame and unit, snapped to a fine grid.

    Centres on the centroid, rotates onto the principal axes (signs fixed by
    the third moment along each axis), divides by ``unit`` and rounds to
    ``resolution``. Everything downstream is intrinsic or rigid-invariant
    in exact arithmetic; this makes it so in floating point too: a rigidly
    moved or uniformly rescaled copy (``unit`` scaled alike) yields the
    same bits except where an axis or sign is genuinely ambiguous, so maps
    do not drift through the solver's sensitivity to round-off.

    Args:
        vertices: (n, 3) float.
        unit: length that becomes 1 (e.g. sqrt of the full shape's area).
        resolution: grid step in canonical units.

    Returns:
        (n, 3) float canonical positions (same vertex order).
    """
    centred = vertices - vertices.mean(axis=0)
    _, axes = np.linalg.eigh(centred.T @ centred)
    local = centred @ axes[:, ::-1]
    skew = np.sign((local ** 3).sum(axis=0))
    local *= np.where(skew == 0, 1.0, skew)
    if np.linalg.det(axes[:, ::-1] * np.where(skew == 0, 1.0, skew)) < 0:
        local[:, 2] = -local[:, 2]  # stay a proper rotation: SHOT is not mirror-invariant
    return np.round(local / (unit * resolution)) * resolution


def submesh(mesh: Mesh, keep_vertex: np.ndarray, name: str | None = None) -> Mesh:
    """The faces whose three vertices are all kept, re-indexed onto their vertices.

    Args:
        mesh: the source mesh.
        keep_vertex: (n,) bool, the vertices that may stay.
        name: the new mesh's name (default ``<name>-cut``).

    Returns:
        A mesh of the used kept vertices, in their original order.
    """
    faces = mesh.faces[keep_vertex[mesh.faces].all(axis=1)]
    used = np.unique(faces)
    remap = -np.ones(mesh.n_vertices, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return Mesh(mesh.vertices[used], remap[faces], name=name or f"{mesh.name}-cut")


def split_faces(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One 1-to-4 midpoint split of (n, 3) vertices and (m, 3) faces; the (e,) edge midpoints are
    appended after the old vertices, the 4m faces returned in blocks of m."""
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    uniq, inverse = np.unique(edges, axis=0, return_inverse=True)
    inverse = inverse.ravel()
    mids = 0.5 * (v[uniq[:, 0]] + v[uniq[:, 1]])
    m = len(f)
    e01, e12, e20 = (inverse[i * m:(i + 1) * m] + len(v) for i in range(3))
    f = np.concatenate([np.stack([f[:, 0], e01, e20], 1), np.stack([f[:, 1], e12, e01], 1),
                        np.stack([f[:, 2], e20, e12], 1), np.stack([e01, e12, e20], 1)])
    return np.vstack([v, mids]), f


def subdivide(vertices: np.ndarray, faces: np.ndarray, levels: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Midpoint subdivision (geometry unchanged, ~4x vertices per level).

    The original vertices keep their indices, so maps onto the coarse mesh
    remain valid on the fine one.
    """
    v, f = np.asarray(vertices, dtype=float), np.asarray(faces, dtype=np.int64)
    for _ in range(levels):
        v, f = split_faces(v, f)
    return v, f


def random_rigid_motion(seed: int = 0, translation_scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """A random proper rotation (3, 3) and translation (3,), reproducible from ``seed``."""
    rng = np.random.default_rng(seed)
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q *= np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q, rng.standard_normal(3) * translation_scale


def rigid_fit(source: np.ndarray, target: np.ndarray,
              weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The proper rotation and shift that best carry points onto others (Kabsch, least squares).

    Args:
        source: (p, 3) float points; target: (p, 3) float where each should go.
        weights: optional (p,) float >= 0 per pair (default: all alike).

    Returns:
        ``(R, shift)``: (3, 3) rotation (det +1, never a reflection) and (3,) shift, for row
        vectors: ``source @ R + shift`` is the fit to ``target``.
    """
    if weights is None:
        mu_a, mu_b = source.mean(axis=0), target.mean(axis=0)
        cross = (source - mu_a).T @ (target - mu_b)
    else:
        w = np.asarray(weights, dtype=np.float64) / float(np.sum(weights))
        mu_a, mu_b = w @ source, w @ target
        cross = ((source - mu_a) * w[:, None]).T @ (target - mu_b)
    U, _, Vt = np.linalg.svd(cross)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])  # a rotation, not another reflection
    R = U @ D @ Vt
    return R, mu_b - mu_a @ R


def reordered(vertices: np.ndarray, faces: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The same mesh with its vertices and faces in a random order (reproducible from ``seed``).

    Returns:
        (n, 3) vertices, (m, 3) faces, and (n,) int64 ``order``: new vertex i is old vertex
        ``order[i]``.
    """
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(vertices))
    new_index = np.empty_like(order)
    new_index[order] = np.arange(len(order))
    return np.asarray(vertices)[order], new_index[np.asarray(faces)][rng.permutation(len(faces))], order


def decimate(vertices: np.ndarray, faces: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
    """A copy of a mesh with about ``count`` vertices (quadric edge collapse, Open3D).

    Args:
        vertices: (n, 3) float; faces: (m, 3) int; count: the copy's vertex count (about).

    Returns:
        (c, 3) float64 vertices and (f, 3) int64 faces of the copy, unreferenced vertices dropped.
    """
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(vertices, dtype=np.float64)),
                                     o3d.utility.Vector3iVector(np.asarray(faces, dtype=np.int32)))
    coarse = mesh.simplify_quadric_decimation(target_number_of_triangles=2 * int(count))
    return remove_unreferenced_vertices(np.asarray(coarse.vertices), np.asarray(coarse.triangles).astype(np.int64))


#: Copy vertices a value is carried from by :func:`carry`.
CARRY_NEIGHBOURS = 4


def carry(values: np.ndarray, points: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """(t, q) values (s, q) known at ``points`` (s, 3) carried to ``targets`` (t, 3): the
    inverse-distance blend of the nearest :data:`CARRY_NEIGHBOURS` points.

    A blend rather than the nearest point's row: that row is constant over each point's cell and
    jumps between cells, while the field it samples varies continuously.
    """
    idx, w = carry_weights(points, targets)
    return np.einsum("tk,tkq->tq", w, values[idx])


def carry_weights(points: np.ndarray, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The blend of :func:`carry`: for each target (t, 3) its nearest :data:`CARRY_NEIGHBOURS`
    ``points`` (s, 3), nearest first, (t, k) int, and their inverse-distance weights (t, k) float."""
    k = min(CARRY_NEIGHBOURS, len(points))
    dist, idx = cKDTree(points).query(targets, k=k)
    dist, idx = dist.reshape(len(targets), k), idx.reshape(len(targets), k)
    w = 1.0 / np.maximum(dist, 1e-12 * max(float(dist.max()), 1e-300))
    w /= w.sum(axis=1, keepdims=True)
    return idx, w
