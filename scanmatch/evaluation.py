"""Correspondence quality by the Princeton protocol (Kim et al. 2011; SHREC'16).

For a source vertex x with predicted target point y and ground truth y*, the
error is ``d_N(y, y*) / sqrt(area(N))``: the geodesic distance on the full
target shape N, normalised by the square root of its surface area, so errors
are unitless and comparable across shapes. Results are reported as the mean
error and as the cumulative curve "fraction of correspondences with error <= t"
for t in [0, 0.25].

Geodesics come from the heat method (Crane et al. 2013) as implemented by
potpourri3d (geometry-central, intrinsic-Delaunay "robust" variant) with
t = mean_edge_length^2. One source costs ~2-3 ms on a 10k-vertex mesh, so the
all-pairs matrix of a SHREC'16 null shape takes ~20-30 s on one core (measured
22-31 s): fast enough that a batched re-implementation is not worth its
accuracy risk, and the result is cached on disk. The pure numerical
core (:func:`geodesic_from_sources`, :func:`geodesic_matrix`) is separate from
the on-disk cache (:func:`cached_geodesic_matrix`).

Missing data are NaN: rows without ground truth (gt < 0) and unmatched
predictions (pred < 0) get NaN errors, are excluded from means and medians,
and are counted by :func:`summarize` (``n`` vs ``n_scored``);
:func:`cumulative_curve` can count them as failures (``nan_as_failure=True``).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from .errors import InputError
from .io import atomic_write
from .laplacian import default_cache_dir, mesh_hash
from .mesh import connected_component_labels

__all__ = [
    "geodesic_from_sources",
    "geodesic_matrix",
    "cached_geodesic_matrix",
    "default_cache_dir",
    "point_errors",
    "vertex_gt_errors",
    "symmetric_best",
    "cumulative_curve",
    "summarize",
    "plot_cumulative_curves",
    "DEFAULT_THRESHOLDS",
]

#: Error thresholds of the standard cumulative curve, (101,) float.
DEFAULT_THRESHOLDS = np.linspace(0.0, 0.25, 101)

# Bump when the geodesic computation changes so stale cache files are ignored.
_GEODESIC_VERSION = b"heat-pp3d-robust-t1-sym-v1"


# --------------------------------------------------------------------------- #
# Geodesic distances
# --------------------------------------------------------------------------- #

def _heat_solver(vertices: np.ndarray, faces: np.ndarray, allow_disconnected: bool):
    """potpourri3d heat solver and the (n,) component label of each vertex."""
    import potpourri3d as pp3d  # imported lazily: only geodesics need it

    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise InputError(f"geodesics need (n, 3) vertices and (m, 3) faces, got {v.shape} and {f.shape}")
    if f.min() < 0 or f.max() >= len(v):
        raise InputError(f"face indices span [{f.min()}, {f.max()}] but there are {len(v)} vertices")
    if not np.isfinite(v).all():
        raise InputError("geodesics need finite vertex coordinates")
    used = np.zeros(len(v), dtype=bool)
    used[f.ravel()] = True
    if not used.all():
        # potpourri3d silently drops such vertices, which would shift every column.
        raise InputError(f"geodesics need every vertex in a face; {int((~used).sum())} vertices "
                         "are referenced by no face")
    n_comp, labels = connected_component_labels(len(v), f)
    if n_comp > 1 and not allow_disconnected:
        raise InputError(f"geodesics need a connected mesh, this one has {n_comp} components "
                         "(keep the largest, or pass allow_disconnected=True)")
    # t = t_coef * mean_edge_length^2 inside geometry-central.
    solver = pp3d.MeshHeatMethodDistanceSolver(v, f, t_coef=1.0, use_robust=True)
    return solver, (labels if n_comp > 1 else None)


def heat_distance_solver(vertices: np.ndarray, faces: np.ndarray):
    """A prefactored heat-method solver: ``solver.compute_distance(source) -> (n,)``.

    Plain cotangent operators (no intrinsic Delaunay), for repeated cheap
    queries on a valid, connected mesh, e.g. ranking candidate maps.
    """
    import potpourri3d as pp3d

    return pp3d.MeshHeatMethodDistanceSolver(np.asarray(vertices, dtype=np.float64),
                                             np.asarray(faces, dtype=np.int64), t_coef=1.0, use_robust=False)


def geodesic_from_sources(vertices: np.ndarray, faces: np.ndarray, sources: np.ndarray, *,
                          allow_disconnected: bool = False) -> np.ndarray:
    """Heat-method geodesic distances from a few source vertices.

    Args:
        vertices: (n, 3) float positions.
        faces: (m, 3) int triangles; every vertex must be in a face.
        sources: (s,) int source vertex indices.
        allow_disconnected: accept several connected components; distances
            between components are then +inf (otherwise: InputError).

    Returns:
        (s, n) float32: row i holds distances from ``sources[i]`` to every
        vertex, in the units of ``vertices``; the source itself is 0. Rows are
        not symmetrised (the heat method is slightly asymmetric).
    """
    src = np.asarray(sources, dtype=np.int64).ravel()
    n = len(vertices)
    if src.size and (src.min() < 0 or src.max() >= n):
        raise InputError(f"geodesic sources span [{src.min()}, {src.max()}], outside [0, {n})")
    out = np.empty((len(src), n), dtype=np.float32)
    if src.size == 0:
        return out
    solver, labels = _heat_solver(vertices, faces, allow_disconnected)
    for i, s in enumerate(src.tolist()):
        out[i] = solver.compute_distance(s)
        if labels is not None:
            # The heat method decouples components but leaves them an arbitrary offset.
            out[i, labels != labels[s]] = np.inf
    return out


def geodesic_matrix(vertices: np.ndarray, faces: np.ndarray, *, block: int = 1024,
                    allow_disconnected: bool = False) -> np.ndarray:
    """All-pairs heat-method geodesic distances, symmetrised.

    Args:
        vertices: (n, 3) float positions.
        faces: (m, 3) int triangles.
        block: rows per block when symmetrising (bounds temporary memory).
        allow_disconnected: as in :func:`geodesic_from_sources`.

    Returns:
        (n, n) float32, ``(D + D.T) / 2`` with a zero diagonal, in the units of
        ``vertices``. Memory: 4 n^2 bytes (400 MB for 10k vertices). Time:
        ~2-3 ms per vertex for a 10k-vertex mesh (~30 s in all).
    """
    n = len(vertices)
    d = geodesic_from_sources(vertices, faces, np.arange(n), allow_disconnected=allow_disconnected)
    # In-place (D + D.T) / 2 block by block: no second n x n temporary.
    for i0 in range(0, n, block):
        i1 = min(i0 + block, n)
        for j0 in range(i0, n, block):
            j1 = min(j0 + block, n)
            avg = 0.5 * (d[i0:i1, j0:j1] + d[j0:j1, i0:i1].T)
            d[i0:i1, j0:j1] = avg
            d[j0:j1, i0:i1] = avg.T
    np.fill_diagonal(d, 0.0)
    return d


def cached_geodesic_matrix(vertices: np.ndarray, faces: np.ndarray,
                           cache_dir: str | os.PathLike | None = None) -> np.ndarray:
    """:func:`geodesic_matrix`, memoised on disk.

    The key is a sha1 of the vertex (float64) and face (int64) bytes plus a
    method version, so any change to the mesh or the method recomputes. Files
    are ``<cache_dir>/geodesic_<sha1>.npy`` (float32), written atomically; an
    unreadable or wrongly shaped cache file is recomputed and replaced.

    Args:
        cache_dir: directory (created if needed); default
            :func:`default_cache_dir`.

    Returns:
        (n, n) float32 distances, as :func:`geodesic_matrix`.
    """
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    n = len(vertices)
    file = cache / f"geodesic_{mesh_hash(vertices, faces, _GEODESIC_VERSION)}.npy"
    if file.is_file():
        try:
            d = np.load(file, allow_pickle=False)
            if d.shape == (n, n) and d.dtype == np.float32:
                return d
        except (OSError, ValueError):
            pass  # corrupt or foreign file: recompute below
    d = geodesic_matrix(vertices, faces)
    try:
        cache.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create geodesic cache directory {cache}: {exc.strerror or exc}") from exc
    with atomic_write(file, "wb") as f:
        np.save(f, d, allow_pickle=False)
    return d


# --------------------------------------------------------------------------- #
# Per-correspondence errors
# --------------------------------------------------------------------------- #

def _row_lookup(geo: np.ndarray, pred: np.ndarray, geo_sources: np.ndarray | None) -> np.ndarray:
    """Row of ``geo`` holding distances from each predicted vertex, (p,) int (-1 = none)."""
    n_rows = geo.shape[0]
    if geo_sources is None:
        if geo.shape[0] != geo.shape[1]:
            raise InputError(f"geo must be (n, n) without geo_sources, got {geo.shape}")
        if pred.size and pred.max() >= n_rows:
            raise InputError(f"predicted vertex {int(pred.max())} >= {n_rows} target vertices")
        return np.where(pred >= 0, pred, -1)
    src = np.asarray(geo_sources, dtype=np.int64).ravel()
    if len(src) != n_rows:
        raise InputError(f"geo has {n_rows} rows but geo_sources has {len(src)} entries")
    row_of = np.full(int(max(src.max(initial=-1), pred.max(initial=-1))) + 1, -1, np.int64)
    row_of[src] = np.arange(len(src))
    rows = np.where(pred >= 0, row_of[np.maximum(pred, 0)], -1)
    missing = (pred >= 0) & (rows < 0)
    if np.any(missing):
        raise InputError(f"{int(missing.sum())} predicted vertices (e.g. {int(pred[missing][0])}) "
                         "have no row in geo (add them to geo_sources)")
    return rows


def _check_area(full_area: float) -> None:
    if not full_area > 0:
        raise InputError(f"full_area must be positive, got {full_area}")


def point_errors(geo: np.ndarray, full_faces: np.ndarray, pred_vertex: np.ndarray,
                 gt_face: np.ndarray, gt_bary: np.ndarray, full_area: float, *,
                 geo_sources: np.ndarray | None = None) -> np.ndarray:
    """Princeton errors against barycentric ground truth (SHREC'16 ``.baryc_gt``).

    The geodesic distance from a vertex y to the point sum_j w_j v_j is
    approximated by sum_j w_j D[y, v_j] (exact at the corners, within one
    edge length inside the triangle).

    Args:
        geo: (n, n) float geodesic matrix of the full shape, or (s, n) rows for
            the vertices in ``geo_sources``.
        full_faces: (m, 3) int triangles of the full shape.
        pred_vertex: (p,) int predicted full-shape vertex per partial vertex;
            < 0 = unmatched.
        gt_face: (p,) int 0-based ground-truth triangle; < 0 = no ground truth.
        gt_bary: (p, 3) float barycentric weights in that triangle.
        full_area: surface area of the full shape (squared units of ``geo``).
        geo_sources: (s,) int, the source vertex of each row of ``geo`` when
            only some rows were computed (see :func:`geodesic_from_sources`);
            every matched ``pred_vertex`` must be among them.

    Returns:
        (p,) float64 unitless errors; NaN where gt_face < 0 or pred_vertex < 0.
    """
    pred = np.asarray(pred_vertex, dtype=np.int64).ravel()
    gf = np.asarray(gt_face, dtype=np.int64).ravel()
    gb = np.asarray(gt_bary, dtype=np.float64)
    faces = np.asarray(full_faces, dtype=np.int64)
    if len(gf) != len(pred) or gb.shape != (len(pred), 3):
        raise InputError(f"pred_vertex {pred.shape}, gt_face {gf.shape} and gt_bary {gb.shape} "
                         "must describe the same p points")
    if gf.size and gf.max() >= len(faces):
        raise InputError(f"ground-truth triangle {int(gf.max())} >= {len(faces)} full-shape faces")
    _check_area(full_area)
    rows = _row_lookup(geo, pred, geo_sources)
    ok = (rows >= 0) & (gf >= 0)
    err = np.full(len(pred), np.nan)
    corners = faces[gf[ok]]                                  # (q, 3) vertex ids
    d = np.asarray(geo[rows[ok][:, None], corners], dtype=np.float64)  # (q, 3)
    err[ok] = np.sum(gb[ok] * d, axis=1) / np.sqrt(full_area)
    return err


def vertex_gt_errors(geo: np.ndarray, pred: np.ndarray, gt_vertex: np.ndarray,
                     full_area: float, *, geo_sources: np.ndarray | None = None) -> np.ndarray:
    """Princeton errors against vertex ground truth (FAUST ``.vts``, TOPKIDS).

    Args:
        geo: (n, n) float geodesic matrix of the target shape, or (s, n) rows
            for ``geo_sources``.
        pred: (p,) int predicted target vertex; < 0 = unmatched.
        gt_vertex: (p,) int ground-truth target vertex; < 0 = no ground truth.
        full_area: target surface area.
        geo_sources: as in :func:`point_errors`.

    Returns:
        (p,) float64 ``D[pred, gt] / sqrt(area)``; NaN where either is < 0.
    """
    pr = np.asarray(pred, dtype=np.int64).ravel()
    gt = np.asarray(gt_vertex, dtype=np.int64).ravel()
    if len(pr) != len(gt):
        raise InputError(f"pred {pr.shape} and gt_vertex {gt.shape} must have the same length")
    if gt.size and gt.max() >= geo.shape[1]:
        raise InputError(f"ground-truth vertex {int(gt.max())} >= {geo.shape[1]} target vertices")
    _check_area(full_area)
    rows = _row_lookup(geo, pr, geo_sources)
    ok = (rows >= 0) & (gt >= 0)
    err = np.full(len(pr), np.nan)
    err[ok] = np.asarray(geo[rows[ok], gt[ok]], dtype=np.float64) / np.sqrt(full_area)
    return err


def symmetric_best(err_direct: np.ndarray,
                   err_sym: np.ndarray | None) -> tuple[np.ndarray, bool]:
    """Score a shape against the better of its direct and symmetric ground truth.

    Princeton protocol: an intrinsically symmetric solution (left/right flip)
    is not penalised. The choice is per shape, by the lower mean error (NaN
    excluded); ties keep the direct ground truth.

    Returns:
        (errors (p,) float, used_symmetric).
    """
    direct = np.asarray(err_direct, dtype=np.float64)
    if err_sym is None:
        return direct, False
    sym = np.asarray(err_sym, dtype=np.float64)
    if sym.shape != direct.shape:
        raise InputError(f"direct {direct.shape} and symmetric {sym.shape} errors differ in shape")
    md, ms = _nanmean(direct), _nanmean(sym)
    if np.isfinite(ms) and (not np.isfinite(md) or ms < md):
        return sym, True
    return direct, False


def _nanmean(x: np.ndarray) -> float:
    finite = x[np.isfinite(x)]
    return float(finite.mean()) if finite.size else float("nan")


# --------------------------------------------------------------------------- #
# Summaries and curves
# --------------------------------------------------------------------------- #

def cumulative_curve(errors: np.ndarray, thresholds: np.ndarray | None = None, *,
                     nan_as_failure: bool = False) -> np.ndarray:
    """Fraction of correspondences with error <= each threshold.

    Args:
        errors: (p,) float errors (NaN = not scored).
        thresholds: (t,) increasing; default ``linspace(0, 0.25, 101)``.
        nan_as_failure: count NaN rows in the denominator (as never correct)
            instead of dropping them, e.g. to penalise unmatched vertices.

    Returns:
        (t,) float in [0, 1], non-decreasing; NaN everywhere if nothing is scored.
    """
    th = DEFAULT_THRESHOLDS if thresholds is None else np.asarray(thresholds, dtype=np.float64)
    e = np.asarray(errors, dtype=np.float64).ravel()
    finite = np.sort(e[np.isfinite(e)])
    total = e.size if nan_as_failure else finite.size
    if total == 0:
        return np.full(th.shape, np.nan)
    return np.searchsorted(finite, th, side="right") / total


def summarize(errors: np.ndarray) -> dict:
    """Summary statistics of (p,) errors (NaN rows are not scored).

    Returns:
        dict with ``n`` (rows), ``n_scored`` (finite rows), ``mean``,
        ``mean_x100`` (the mean x 100, as papers tabulate it), ``median``,
        ``frac_le_0.05`` and ``frac_le_0.10`` (fractions of scored rows with
        error <= 0.05 / 0.10). Plain Python numbers; NaN when nothing is scored.
    """
    e = np.asarray(errors, dtype=np.float64).ravel()
    f = e[np.isfinite(e)]
    nan = float("nan")
    return {
        "n": int(e.size),
        "n_scored": int(f.size),
        "mean": float(f.mean()) if f.size else nan,
        "mean_x100": float(100.0 * f.mean()) if f.size else nan,
        "median": float(np.median(f)) if f.size else nan,
        "frac_le_0.05": float(np.mean(f <= 0.05)) if f.size else nan,
        "frac_le_0.10": float(np.mean(f <= 0.10)) if f.size else nan,
    }


def plot_cumulative_curves(curves: Mapping[str, tuple[np.ndarray, np.ndarray]],
                           path: str | os.PathLike, title: str = "", *,
                           means: Mapping[str, float] | None = None) -> None:
    """Plot cumulative error curves (FSPM paper, Fig. 10 style) to an image file.

    Args:
        curves: label -> (thresholds (t,), fractions (t,) in [0, 1]).
        path: output image; format from the extension (``.png``, ``.pdf``,
            ``.svg``), written atomically.
        title: figure title.
        means: optional label -> mean error, shown in the legend.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    # Figure + Agg canvas directly: no pyplot global state, no display needed.
    fig = Figure(figsize=(5.0, 4.0), dpi=150)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    for label, (th, frac) in curves.items():
        th = np.asarray(th, dtype=np.float64)
        frac = np.asarray(frac, dtype=np.float64)
        if th.shape != frac.shape:
            raise InputError(f"curve {label!r}: thresholds {th.shape} and fractions {frac.shape} differ")
        text = label
        if means is not None and label in means and np.isfinite(means[label]):
            text = f"{label} (mean {means[label]:.3f})"
        ax.plot(th, 100.0 * frac, linewidth=2.0, label=text)
    ax.set_xlim(0.0, 0.25)
    ax.set_ylim(0.0, 100.0)
    ax.set_xlabel("Geodesic error")
    ax.set_ylabel("% Correspondences")
    if title:
        ax.set_title(title)
    ax.grid(True, alpha=0.3)
    if curves:
        ax.legend(loc="lower right", fontsize="small")
    fig.tight_layout()
    path = Path(path)
    fmt = path.suffix.lstrip(".").lower() or "png"
    with atomic_write(path, "wb") as f:
        fig.savefig(f, format=fmt)


def surface_point_distances(vertices: np.ndarray, geo: np.ndarray, geo_sources: np.ndarray,
                            p_corners: np.ndarray, p_bary: np.ndarray, q_corners: np.ndarray,
                            q_bary: np.ndarray) -> np.ndarray:
    """Geodesic distances between pairs of surface points given as triangle corners + weights.

    The shortest of the paths point -> a corner of its triangle -> (geodesic)
    -> a corner of the other's triangle -> the other point, straight inside
    the triangles; for points on triangles that share a vertex, the straight
    3D distance when shorter (exact for two points of one flat triangle,
    where the corner paths overestimate by up to an edge). A vertex is the
    point with corners (v, v, v).

    Args:
        vertices: (n, 3); geo: (s, n) rows of geodesic distances from ``geo_sources`` (s,),
            sorted, holding every vertex of ``p_corners``.
        p_corners, q_corners: (k, 3) int; p_bary, q_bary: (k, 3) float.

    Returns:
        (k,) float64 distances in the units of ``vertices``.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    p = np.einsum("ki,kij->kj", p_bary, vertices[p_corners])
    q = np.einsum("ki,kij->kj", q_bary, vertices[q_corners])
    to_p = np.linalg.norm(vertices[p_corners] - p[:, None], axis=2)                  # (k, 3)
    to_q = np.linalg.norm(vertices[q_corners] - q[:, None], axis=2)
    between = np.asarray(geo[np.searchsorted(geo_sources, p_corners)[:, :, None], q_corners[:, None, :]],
                         dtype=np.float64)                                          # (k, 3, 3)
    path = (to_p[:, :, None] + between + to_q[:, None, :]).reshape(len(p), -1).min(axis=1)
    shared = (p_corners[:, :, None] == q_corners[:, None, :]).any(axis=(1, 2))
    straight = np.linalg.norm(p - q, axis=1)
    return np.where(shared, np.minimum(path, straight), path)


def texture_fidelity(template_vertices: np.ndarray, template_faces: np.ndarray, scan_vertices: np.ndarray,
                     scan_faces: np.ndarray, mesh_map: np.ndarray, scan_texture, atlas, points: np.ndarray,
                     gt_face: np.ndarray, gt_bary: np.ndarray, point_map: np.ndarray, *, samples: int = 5000,
                     seed: int = 0) -> dict:
    """Does the textured scan show the template point the map says, at no extra error?

    Scanner points with ground truth are put on the textured scan mesh
    (nearest surface point); the texture there names a template point
    (:func:`scanmatch.texture.exported_template_points`: the UV atlas
    inverted). Its geodesic distance to the ground-truth point is compared
    with the map's own error at the same points (``point_map``: the
    template vertex the map gives each point, as ``scan_to_template.map``),
    both measured by :func:`surface_point_distances` (the pipeline's score
    interpolates distances over the ground-truth triangle instead, which
    overestimates the distance of a point inside a triangle to itself).

    Args:
        template_vertices, template_faces: the template.
        scan_vertices, scan_faces, mesh_map: the scan mesh and its vertex map.
        scan_texture: :func:`scanmatch.texture.texture_scan` of it; atlas: the template's.
        points: (p, 3) scanner points; gt_face, gt_bary: (p,) / (p, 3) their ground truth
            (template face, -1 = none); point_map: (p,) template vertex per point (-1 = unmatched).
        samples: at most this many points are scored (a seeded random subset).

    Returns:
        ``texture_error_x100`` and ``map_error_x100`` (mean geodesic error x100, units of
        sqrt(template area)), their ``ratio``, ``samples``, ``off_atlas`` (samples whose UV names
        no template face), ``straddling_faces`` (template-UV faces covering texels off their
        island: :func:`scanmatch.texture.straddling_faces`) and ``baked_faces``.
    """
    from . import texture as tx
    from .mesh import surface_area

    template_faces = np.asarray(template_faces, dtype=np.int64)
    point_map = np.asarray(point_map, dtype=np.int64)
    gt_face = np.asarray(gt_face, dtype=np.int64)
    candidates = np.flatnonzero((gt_face >= 0) & (point_map >= 0))
    rng = np.random.default_rng(seed)
    rows = np.sort(rng.choice(candidates, size=min(samples, len(candidates)), replace=False))
    s_face, s_bary, _ = tx.closest_points_on_mesh(scan_vertices, scan_faces, np.asarray(points)[rows])
    t_face, t_bary = tx.exported_template_points(scan_faces, mesh_map, scan_texture, atlas, s_face, s_bary)
    on = t_face >= 0
    corners = template_faces[np.maximum(t_face, 0)]
    sources = np.unique(np.concatenate([corners[on].ravel(), point_map[rows]]))
    geo = geodesic_from_sources(template_vertices, template_faces, sources)
    area = surface_area(template_vertices, template_faces)
    gf, gb = gt_face[rows], np.asarray(gt_bary, dtype=np.float64)[rows]
    truth = template_faces[gf]
    # The map's point (a vertex) and the texture's are measured the same way (surface_point_distances).
    map_vertex = np.repeat(point_map[rows][:, None], 3, axis=1)
    map_err = surface_point_distances(template_vertices, geo, sources, map_vertex, np.full((len(rows), 3), 1 / 3),
                                      truth, gb) / np.sqrt(area)
    tex_err = np.full(len(rows), np.nan)
    tex_err[on] = surface_point_distances(template_vertices, geo, sources, corners[on], t_bary[on], truth[on],
                                          gb[on]) / np.sqrt(area)
    straddling = tx.straddling_faces(scan_texture, atlas)
    texture_mean, map_mean = float(np.nanmean(tex_err)), float(np.nanmean(map_err))
    return {"samples": int(len(rows)), "off_atlas": int((~on).sum()),
            "texture_error_x100": round(100 * texture_mean, 3), "map_error_x100": round(100 * map_mean, 3),
            "ratio": round(texture_mean / map_mean, 4) if map_mean > 0 else None,
            "straddling_faces": int(straddling.sum()), "baked_faces": int(scan_texture.straddling),
            "faces": int(len(scan_texture.face_material))}
