"""The template on the scan: one point of the scan's surface per template vertex.

The matcher's maps go scan -> template and are many-to-one: several scan
vertices may land on one template vertex and many template vertices are hit
by none. Tracking needs the other direction, one scan point per template
vertex, and an honest answer where the scan does not cover the template.

:func:`template_on_scan` inverts the map by a robust non-rigid registration
of the template onto the scan, in its linear form: each scan vertex ``i``
matched to template vertex ``m(i)`` says "template vertex m(i) moves by
``x_i - t_m(i)``". The template is first turned and moved onto the scan by a
robust rigid fit to these (so the placement does not depend on the frame the
scan was captured in: the smoothness term would hold back a turn of the whole
body). A smooth displacement field on the template is fitted to
all of these at once (weighted least squares with a cotangent-Laplacian
smoothness term), and correspondences whose displacement no smooth field
explains (a hand matched onto the thigh it touches, a stray clump) are
down-weighted and the field refitted (iteratively reweighted least squares).
The displaced template is then snapped onto the scan's surface (closest
point: face, barycentric coordinates, position). A many-to-one map lands on
no template vertex in whole regions where it is stretched or slid (a limb far
from the template's pose), though the scan covers them; so the field is then
fitted again to the placed template's own closest points on the scan (the
template vertices placed nearest to some scan vertex; a few rounds of
non-rigid ICP, point to surface), which leave no such holes where the scan
is.

:func:`read_back_map` reads a scan-to-template map back from the placed
template: each scan vertex takes the nearest visible placed template vertex
that faces its way. The placement is a smooth deformation fitted to the
whole map at once, so where the matcher's map slips locally (a patch slid
across the midline, a clump of stray matches) the placed template does not
follow it, and the map read back from it is the smoother, more accurate one.

A template vertex is *visible* when inlier correspondences land within a
few scan edge lengths of it on the template (the scan covers that part of
the body) and its displaced position lies on the scan's surface rather
than past one of its boundaries. Invisible vertices keep the field's
smooth extension as their position (useful to carry a point through a
short occlusion) but get no face, NaN barycentric coordinates and
confidence 0.

Pure: arrays in, arrays out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .laplacian import cotangent_laplacian
from .mesh import edge_length_graph, mean_edge_length, rigid_fit
from .options import OnScanOptions

_ON_SCAN = OnScanOptions()
#: Residuals are judged against this many robust standard deviations (Cauchy weights).
ROBUST_SCALE = 2.5


@dataclass
class TemplateOnScan:
    """Every template vertex placed on a scan's surface (V template vertices).

    Attributes:
        positions: (V, 3) float32 scan coordinates; on the surface where visible, the smooth
            extension of the fitted motion elsewhere.
        visible: (V,) bool, the scan covers this template vertex.
        face: (V,) int64 scan-mesh face holding the point, -1 where not visible.
        barycentric: (V, 3) float32 weights on that face's corners (in its vertex order),
            NaN where not visible.
        confidence: (V,) float32 in [0, 1]; 0 where not visible.
        inlier_fraction: the share of correspondences (scan vertices) the robust fit kept.
        turn_degrees: the angle of the rigid turn that first carried the template onto the scan
            (:func:`rigid_start`).
    """

    positions: np.ndarray
    visible: np.ndarray
    face: np.ndarray
    barycentric: np.ndarray
    confidence: np.ndarray
    inlier_fraction: float
    turn_degrees: float = 0.0

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays of ``template_on_scan.npz``."""
        return {"positions": self.positions, "visible": self.visible, "face": self.face,
                "barycentric": self.barycentric, "confidence": self.confidence}

    def report(self) -> dict:
        """Scalar figures for a report."""
        return {"visible_fraction": round(float(self.visible.mean()), 4),
                "inlier_fraction": round(self.inlier_fraction, 4), "turn_degrees": round(self.turn_degrees, 1),
                "mean_visible_confidence": round(float(self.confidence[self.visible].mean()), 4)
                if self.visible.any() else 0.0}


#: A scan vertex reads its template vertex back only from a placed template vertex whose surface faces
#: its way (cosine of the two normals above this): where two sheets of the placed template touch (a
#: hand glued to the hip, the thighs pressed together), the nearest placed vertex may lie on the other
#: sheet, which faces the other way.
READ_BACK_NORMAL_AGREEMENT = 0.5
#: ... looked for among this many nearest visible placed template vertices (else the map's own match).
READ_BACK_CANDIDATES = 16


def read_back_map(scan_vertices: np.ndarray, scan_faces: np.ndarray, placement: TemplateOnScan,
                  template_faces: np.ndarray, scan_map: np.ndarray) -> np.ndarray:
    """The scan-to-template map read back from the template placed on the scan.

    Each scan vertex takes, of its :data:`READ_BACK_CANDIDATES` nearest visible placed template
    vertices (nearest first), the first whose placed normal agrees with its own by
    :data:`READ_BACK_NORMAL_AGREEMENT`; a vertex with none such (or with no visible template vertex
    at all) keeps its match in ``scan_map``.

    Args:
        scan_vertices: (v, 3) float and scan_faces: (f, 3) int the scan mesh.
        placement: :func:`template_on_scan` of this scan.
        template_faces: (F, 3) int the template's faces (for the placed template's normals).
        scan_map: (v,) int the map the placement was fitted to.

    Returns:
        (v,) int64 template vertex per scan vertex.
    """
    from scipy.spatial import cKDTree

    from .mesh import vertex_normals

    scan_vertices = np.asarray(scan_vertices, dtype=np.float64)
    fallback = np.asarray(scan_map, dtype=np.int64)
    visible = np.flatnonzero(placement.visible)
    if len(visible) == 0:
        return fallback.copy()
    count = min(READ_BACK_CANDIDATES, len(visible))
    placed = placement.positions.astype(np.float64)
    _, nearest = cKDTree(placed[visible]).query(scan_vertices, k=count)
    candidates = visible[nearest.reshape(len(scan_vertices), count)]
    placed_normals = vertex_normals(placed, template_faces)
    agreement = np.einsum("vkc,vc->vk", placed_normals[candidates], vertex_normals(scan_vertices, scan_faces))
    facing = agreement > READ_BACK_NORMAL_AGREEMENT
    first = np.argmax(facing, axis=1)
    return np.where(facing.any(axis=1), candidates[np.arange(len(candidates)), first], fallback).astype(np.int64)


def closest_points(vertices: np.ndarray, faces: np.ndarray,
                   queries: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The closest point of a triangle mesh to each query.

    Args:
        vertices: (n, 3) float; faces: (m, 3) int; queries: (q, 3) float.

    Returns:
        points (q, 3) float64 on the surface, face (q,) int64, barycentric (q, 3) float64
        (weights of the face's corners in its vertex order, summing to 1).
    """
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, dtype=np.float32)),
                        o3d.core.Tensor(np.asarray(faces, dtype=np.uint32)))
    found = scene.compute_closest_points(o3d.core.Tensor(np.asarray(queries, dtype=np.float32)))
    face = found["primitive_ids"].numpy().astype(np.int64)
    uv = found["primitive_uvs"].numpy().astype(np.float64)
    # Open3D's (u, v) weight corners 1 and 2; corner 0 gets the rest.
    bary = np.clip(np.column_stack([1.0 - uv.sum(axis=1), uv]), 0.0, 1.0)
    bary /= bary.sum(axis=1, keepdims=True)
    points = np.einsum("qj,qja->qa", bary, np.asarray(vertices, dtype=np.float64)[faces[face]])
    return points, face, bary


def _fit_field(system_data: sp.spmatrix, smooth: sp.spmatrix, weights: np.ndarray, targets: np.ndarray,
               matched: np.ndarray) -> np.ndarray:
    """The (V, c) field minimising sum_i w_i |f[m(i)] - y_i|^2 + f^T smooth f.

    Args:
        system_data: (V, p) sparse incidence of correspondences (row m(i), column i).
        smooth: (V, V) sparse PSD smoothness matrix (scaled).
        weights: (p,) correspondence weights; targets: (p, c) values y_i.
        matched: (p,) template vertex m(i).
    """
    from scipy.sparse.linalg import splu

    n = smooth.shape[0]
    per_vertex = np.bincount(matched, weights=weights, minlength=n)
    lhs = sp.diags(per_vertex + 1e-9 * max(per_vertex.mean(), 1e-12)) + smooth
    rhs = system_data @ (weights[:, None] * targets)
    return splu(lhs.tocsc()).solve(np.asarray(rhs))


def template_on_scan(scan_vertices: np.ndarray, scan_faces: np.ndarray, scan_map: np.ndarray,
                     template_vertices: np.ndarray, template_faces: np.ndarray,
                     scan_confidence: np.ndarray | None = None, *,
                     smoothness: float = _ON_SCAN.smoothness, coverage_radius: float = _ON_SCAN.coverage_radius,
                     surface_tolerance: float = _ON_SCAN.surface_tolerance,
                     rounds: int = _ON_SCAN.rounds, closest_rounds: int = _ON_SCAN.closest_rounds) -> TemplateOnScan:
    """Place every template vertex on the scan's surface (see the module docstring).

    Args:
        scan_vertices: (v, 3) float scan mesh; scan_faces: (f, 3) int.
        scan_map: (v,) int template vertex of each scan vertex (the matcher's map).
        template_vertices: (V, 3) float; template_faces: (F, 3) int.
        scan_confidence: optional (v,) float in [0, 1] per scan vertex (the map's confidence):
            weighs the correspondences and is carried to the template points.
        smoothness: weight of the displacement field's smoothness (dimensionless; 1 smooths
            over about one ring of template vertices).
        coverage_radius: template vertices farther than this many scan edge lengths (along
            the template's edges) from every inlier correspondence are not visible.
        surface_tolerance: ... nor those whose displaced position is farther than this many scan
            edge lengths from the scan's surface (past a boundary of the scan).
        rounds: reweighting rounds of the robust fit (0: plain least squares).
        closest_rounds: after the fit to ``scan_map``, this many fits to the placed template's
            closest points on the scan (of the template vertices placed nearest to some scan
            vertex); 0: the fit to ``scan_map`` alone.

    Returns:
        :class:`TemplateOnScan` (its ``inlier_fraction``: that of the fit to ``scan_map``).
    """
    from scipy.spatial import cKDTree

    scan_vertices = np.asarray(scan_vertices, dtype=np.float64)
    template_vertices = np.asarray(template_vertices, dtype=np.float64)
    n_scan = len(scan_vertices)
    prior = np.ones(n_scan) if scan_confidence is None else \
        np.clip(np.nan_to_num(np.asarray(scan_confidence, dtype=np.float64)), 0.0, 1.0)
    # A correspondence of confidence 0 still says where the scan is; it only counts less.
    prior = 0.2 + 0.8 * prior
    edge = mean_edge_length(scan_vertices, scan_faces)
    stiffness, _ = cotangent_laplacian(template_vertices, template_faces)
    graph = edge_length_graph(template_vertices, template_faces)

    scan_map = np.asarray(scan_map, dtype=np.int64)
    # The smoothness term holds back a turn of the whole body (a rotation's displacement is not
    # harmonic on a curved surface), so a scan captured turned against the template would be placed
    # with a smooth bias everywhere. The template is first turned and moved onto the scan by a robust
    # rigid fit to the matches: the field then carries only the change of pose and shape, and the
    # placement does not depend on the frame the scan was captured in.
    rotation, shift = rigid_start(template_vertices[scan_map], scan_vertices, prior, edge, rounds)
    turned = template_vertices @ rotation + shift

    def place(matched: np.ndarray, targets: np.ndarray, weights: np.ndarray) -> TemplateOnScan:
        # The data term carries about one correspondence per template vertex: scaling by their count
        # makes ``smoothness`` mean the same for any pair of resolutions.
        smooth = smoothness * (len(matched) / len(template_vertices)) * stiffness
        return _place(scan_vertices, scan_faces, matched, targets, weights, turned, graph, smooth, edge,
                      coverage_radius, surface_tolerance, rounds)

    result = place(scan_map, scan_vertices, prior)
    inlier_fraction = result.inlier_fraction
    # A many-to-one map leaves template regions no scan vertex lands on, most where the map is
    # stretched or slid (a limb far from the template's pose), although the scan covers them and the
    # fitted template lies on the scan there. The placed template's own closest points fill them (ICP):
    # a template vertex placed nearest to some scan vertex moves to its closest point on the scan's
    # surface; where the scan does not reach, no scan vertex claims a template vertex, so those stay
    # unsupported. These targets only move a vertex across the surface, so the position along it
    # stays that of the fit to the map.
    # Each claim weighs what the fit to the map made of its vertex (the map's confidence times the
    # robust weight, carried): closest points agree with any smooth placement by construction, so
    # weights of their own would call a misplaced region as sure as a right one.
    map_fit_confidence = result.confidence.astype(np.float64)
    for _ in range(closest_rounds):
        moved = result.positions.astype(np.float64)
        _, nearest = cKDTree(moved).query(scan_vertices)
        claimed = np.unique(nearest)
        on_surface, _, _ = closest_points(scan_vertices, scan_faces, moved[claimed])
        result = place(claimed, on_surface, 0.2 + 0.8 * map_fit_confidence[claimed])
    result.inlier_fraction = inlier_fraction
    result.turn_degrees = float(np.degrees(np.arccos(np.clip((np.trace(rotation) - 1.0) / 2.0, -1.0, 1.0))))
    return result


def rigid_start(source: np.ndarray, target: np.ndarray, prior: np.ndarray, edge: float,
                rounds: int) -> tuple[np.ndarray, np.ndarray]:
    """The rigid motion that best carries matched template points onto their scan points, robustly.

    A weighted Kabsch fit (:func:`~scanmatch.mesh.rigid_fit`), refitted ``rounds`` times with the
    matches' residuals down-weighted as :func:`template_on_scan`'s field fit does (a limb in another
    pose or a wrong match does not pull the whole body round).

    Args:
        source: (p, 3) float the matched template vertices; target: (p, 3) float their scan vertices.
        prior: (p,) float > 0 the matches' weights; edge: the scan's mean edge length.
        rounds: reweighting rounds.

    Returns:
        ``(R, shift)`` as :func:`~scanmatch.mesh.rigid_fit`: template points ``@ R + shift`` lie on the scan.
    """
    if len(source) < 3:
        return np.eye(3), np.zeros(3)
    weights = prior
    for _ in range(rounds + 1):
        R, shift = rigid_fit(source, target, weights)
        weights = prior * _robust_weights(np.linalg.norm(source @ R + shift - target, axis=1), edge)
    return R, shift


def _robust_weights(residual: np.ndarray, edge: float) -> np.ndarray:
    """(p,) Cauchy weights of the fits' residuals (p,): 1/2 at :data:`ROBUST_SCALE` robust
    standard deviations."""
    # The spread of a correct map's residuals is about the scan's edge length (many-to-one
    # clumps); a floor keeps an almost exact map from rejecting its own small steps.
    sigma = max(1.4826 * float(np.median(residual)), 0.5 * edge)
    return 1.0 / (1.0 + (residual / (ROBUST_SCALE * sigma)) ** 2)


def _place(scan_vertices: np.ndarray, scan_faces: np.ndarray, matched: np.ndarray, targets: np.ndarray,
           prior: np.ndarray, template_vertices: np.ndarray, graph: sp.spmatrix, smooth: sp.spmatrix, edge: float,
           coverage_radius: float, surface_tolerance: float, rounds: int) -> TemplateOnScan:
    """One robust fit of the displacement field to p correspondences "template vertex ``matched``
    (p,) goes to ``targets`` (p, 3)", weighted by ``prior`` (p,), and the template placed with it
    (see :func:`template_on_scan`; ``graph``: the template's edge graph, ``smooth``: the scaled
    smoothness matrix, ``edge``: the scan's mean edge length)."""
    from scipy.sparse.csgraph import dijkstra

    n_template, n = len(template_vertices), len(matched)
    scan_map = matched
    incidence = sp.csr_matrix((np.ones(n), (scan_map, np.arange(n))), shape=(n_template, n))
    displacement = targets - template_vertices[scan_map]

    weights = prior.copy()
    robust = np.ones(n)
    field = np.zeros_like(template_vertices)
    for _ in range(rounds + 1):
        # Each round fits the smooth field to what the last one left (iterated Tikhonov): a smooth
        # field that is not constant (a turned limb moves its points differently) is not shrunk
        # towards a constant by the smoothness term, while noise is still averaged out.
        field = field + _fit_field(incidence, smooth, weights, displacement - field[scan_map], scan_map)
        robust = _robust_weights(np.linalg.norm(field[scan_map] - displacement, axis=1), edge)
        weights = prior * robust
    inlier = robust >= 0.5

    # The carried confidence: the same smooth fit of (prior x robust weight) values.
    carried = _fit_field(incidence, smooth, np.ones(n), (prior * robust)[:, None], scan_map)[:, 0]
    moved = template_vertices + field
    on_surface, face, bary = closest_points(scan_vertices, scan_faces, moved)
    off_surface = np.linalg.norm(on_surface - moved, axis=1)

    supported = np.zeros(n_template, dtype=bool)
    supported[scan_map[inlier]] = True
    if supported.any():
        reach = dijkstra(graph, directed=False, indices=np.flatnonzero(supported), min_only=True,
                         limit=coverage_radius * edge)
    else:
        reach = np.full(n_template, np.inf)
    visible = np.isfinite(reach) & (off_surface <= surface_tolerance * edge)

    positions = np.where(visible[:, None], on_surface, moved).astype(np.float32)
    confidence = np.where(visible, np.clip(carried, 0.0, 1.0), 0.0).astype(np.float32)
    return TemplateOnScan(
        positions=positions, visible=visible, face=np.where(visible, face, -1),
        barycentric=np.where(visible[:, None], bary, np.nan).astype(np.float32), confidence=confidence,
        inlier_fraction=float(inlier.mean()) if n else 0.0)


def nearest_inverse(scan_vertices: np.ndarray, scan_map: np.ndarray, template_vertices: np.ndarray) -> np.ndarray:
    """The plain inverse of a many-to-one map, for comparison: (V, 3) float positions.

    A template vertex hit by the map gets the mean of the scan vertices on it; one hit by none
    gets that of the hit template vertex nearest to it (in the template's space).
    """
    from scipy.spatial import cKDTree

    n_template = len(template_vertices)
    counts = np.bincount(scan_map, minlength=n_template)
    sums = np.stack([np.bincount(scan_map, weights=scan_vertices[:, a], minlength=n_template) for a in range(3)], 1)
    hit = np.flatnonzero(counts)
    means = sums[hit] / counts[hit, None]
    _, nearest = cKDTree(template_vertices[hit]).query(template_vertices)
    return means[nearest]


def carry_map(previous_vertices: np.ndarray, previous_map: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """The previous frame's map carried onto this frame's scan mesh: (v,) int64.

    Each vertex takes the template vertex of the nearest vertex of the previous frame's scan
    mesh. Between consecutive frames of a sequence a body moves by a few centimetres, so the
    carried map is right up to that motion: a start in the right basin (left stays left, each
    limb on its own), which the matcher's refinement then fits to this frame.

    Args:
        previous_vertices: (u, 3) float previous scan mesh; previous_map: (u,) int its map.
        vertices: (v, 3) float this frame's scan mesh.
    """
    from scipy.spatial import cKDTree

    _, nearest = cKDTree(np.asarray(previous_vertices, dtype=np.float64)).query(np.asarray(vertices, np.float64))
    return np.asarray(previous_map, dtype=np.int64)[nearest]


def map_gap(map_a: np.ndarray, map_b: np.ndarray, template_vertices: np.ndarray, unit: float) -> float:
    """Mean distance between where two maps (v,) of one scan send its vertices on the template,
    in units of ``unit`` (sqrt of the template's area)."""
    return float(np.linalg.norm(template_vertices[map_a] - template_vertices[map_b], axis=1).mean() / unit)


class TemporalConsistency:
    """Frame-to-frame figures of tracked points, accumulated frame by frame (two frames kept).

    Speed: mean distance a template point moves between consecutive frames where it is visible
    in both. Jitter: mean length of its second difference ``p[t+1] - 2 p[t] + p[t-1]`` where it
    is visible in all three: steady motion cancels, what is left is acceleration plus the
    tracking's frame-to-frame noise. Both in units of ``unit`` (sqrt of the template's area).
    """

    def __init__(self, unit: float) -> None:
        self.unit = unit
        self._last: list[tuple[np.ndarray, np.ndarray]] = []
        self.speed: list[float] = []
        self.jitter: list[float] = []

    def add(self, positions: np.ndarray, visible: np.ndarray) -> dict:
        """Add frame t's (V, 3) positions and (V,) visible mask; returns its speed and jitter (None
        when the frames before it are missing or share no visible point)."""
        positions = np.asarray(positions, dtype=np.float64)
        figures: dict[str, float | None] = {"speed": None, "jitter": None}
        if self._last:
            p1, v1 = self._last[-1]
            both = visible & v1
            if both.any():
                figures["speed"] = float(np.linalg.norm(positions[both] - p1[both], axis=1).mean() / self.unit)
                self.speed.append(figures["speed"])
            if len(self._last) == 2:
                p0, v0 = self._last[0]
                three = both & v0
                if three.any():
                    second = positions[three] - 2 * p1[three] + p0[three]
                    figures["jitter"] = float(np.linalg.norm(second, axis=1).mean() / self.unit)
                    self.jitter.append(figures["jitter"])
        self._last = [*self._last[-1:], (positions, np.asarray(visible, dtype=bool))]
        return figures

    def report(self) -> dict:
        """Means over the frames (x100, like the error figures)."""
        return {"mean_speed_x100": round(100 * float(np.mean(self.speed)), 4) if self.speed else None,
                "mean_jitter_x100": round(100 * float(np.mean(self.jitter)), 4) if self.jitter else None}
