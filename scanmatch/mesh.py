"""The triangle-mesh container and its pure geometric/topological helpers.

Arrays in, arrays out: nothing here reads files or prints.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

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
    """Symmetric (n, n) 0/1 adjacency of the edge graph."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    a = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n_vertices, n_vertices))
    a = ((a + a.T) > 0).astype(np.float64)
    return a.tocsr()


def connected_component_labels(n_vertices: int, faces: np.ndarray) -> tuple[int, np.ndarray]:
    """Number of face-connected components and the (n,) int label of each vertex.

    Vertices referenced by no face each form their own component.
    """
    n, labels = connected_components(vertex_adjacency(n_vertices, faces), directed=False)
    return int(n), labels


def boundary_edges(faces: np.ndarray) -> np.ndarray:
    """Edges used by exactly one face, (b, 2) int."""
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    uniq, counts = np.unique(e, axis=0, return_counts=True)
    return uniq[counts == 1]


def boundary_vertices(n_vertices: int, faces: np.ndarray) -> np.ndarray:
    """(n,) bool mask of vertices on a boundary edge."""
    mask = np.zeros(n_vertices, dtype=bool)
    mask[boundary_edges(faces).ravel()] = True
    return mask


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
