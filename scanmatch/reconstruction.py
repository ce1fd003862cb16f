"""Raw scan point cloud to a clean, matchable triangle mesh.

The stages of the scan front end, each a pure function (arrays in, arrays
out, no file I/O, no printing) that returns its result and a small dict of
JSON-friendly figures for the run report:

1. :func:`clean_points`: drop NaN rows, statistical and radius outliers,
   optional voxel downsampling, keep the largest DBSCAN cluster. Returns
   indices into the *input* points (and, per input point, the kept point it
   was merged into) so that every raw point can later get a match or -1.
2. :func:`estimate_normals`: PCA (or scanner) normals and a fast,
   consistent outward orientation (vectorised minimum-spanning-tree sign
   propagation whose cost penalises jumps between facing surfaces, then a
   per-component sign from the divergence theorem).
3. :func:`reconstruct_mesh`: screened Poisson (trimmed by density and by
   distance to the samples, since Poisson balloons over unseen soles and
   holes) or ball pivoting; keeps the largest component.
4. :func:`topology_report`: components, boundary loops, Euler
   characteristic, genus, non-manifold edges and vertices: how a user sees
   the topological merges (an arm glued to the torso adds a handle, genus 1).
5. :func:`repair_and_remesh`: pymeshlab clean-up and isotropic remeshing (or
   quadric decimation) to a target vertex count; one connected manifold.
6. :func:`point_to_vertex`: nearest mesh vertex per scan point, which turns a
   mesh-to-template map into a scan-to-template map.

Scale: every length parameter is relative to the median nearest-neighbour
spacing of the points (:func:`scale_estimate`), or to the mesh's own area and
edge length, so a scan in millimetres and the same scan in metres keep the
same points and yield the same topology.

Errors: bad or degenerate input raises :class:`~scanmatch.errors.InputError`
whose message starts with the stage name (``clean:``, ``normals:``,
``reconstruct:``, ``repair:``, ``point_to_vertex:``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import open3d as o3d
import scipy.sparse as sp
from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree
from scipy.spatial import cKDTree

from .errors import InputError
from .mesh import (
    Mesh,
    component_count,
    connected_component_labels,
    face_areas,
    largest_component_faces,
    non_manifold_edge_count,
    non_manifold_vertex_count,
    outward_sign,
    remove_unreferenced_vertices,
    unique_edges,
    validate_mesh,
)
from .options import CleanOptions, NormalsOptions, ReconstructOptions, RemeshOptions

__all__ = [
    "scale_estimate",
    "clean_points",
    "estimate_normals",
    "reconstruct_mesh",
    "topology_report",
    "repair_and_remesh",
    "point_to_vertex",
    "noise_estimate",
    "surface_variation",
]

# Open3D prints warnings and progress to the console; the CLI owns the console.
o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)

#: Queries used by :func:`scale_estimate` (a deterministic stride subset).
_SPACING_SAMPLES = 20_000

#: For uniform random sampling of a surface with median nearest-neighbour
#: distance ``s``, a ball of radius ``f * s`` holds about ``ln 2 * f**2``
#: samples (P(no neighbour within s) = exp(-rho pi s^2) = 1/2).
_LN2 = math.log(2.0)

#: Neighbourhood sizes (points) that :func:`noise_estimate` tries, smallest first.
_NOISE_SCALES = (20, 40, 80, 160, 320)

#: A neighbourhood resolves the noise once its radius is this many noise widths
#: (RMS distances to its plane): its thinnest axis is then the noisy layer.
_RESOLVED_WIDTHS = 4.0

#: Voxel edge, in noise widths, of the downsampling of a scan noisier than its
#: spacing: wide enough to span the noisy layer, so about one representative
#: stands per column of the layer and the spacing ends up above the noise.
_NOISE_VOXEL_WIDTHS = 3.0

#: The noise downsampling is skipped when it would leave fewer than this many
#: times ``min_points``: a scan that sparse keeps its points, and the widened
#: neighbourhoods of the surface test and of the normals cope with the noise.
_NOISE_VOXEL_MIN_POINTS = 5

#: The PCA radius cap of :func:`estimate_normals` is at least this many times the median
#: radius of the neighbourhood that resolves the noise, so that most points get all its neighbours.
_PCA_RADIUS_MARGIN = 1.5

#: Dropped clusters listed by size in the clean figures (the rest: debris, in the total only).
_DROPPED_LISTED = 10

#: The defaults of the stages' keyword options: one definition, in :mod:`scanmatch.options`.
_CLEAN = CleanOptions()
_NORMALS = NormalsOptions()
_RECONSTRUCT = ReconstructOptions()
_REMESH = RemeshOptions()


def _choices(options: type, name: str) -> tuple[str, ...]:
    """The allowed strings of option ``name`` of an options dataclass."""
    return options.__dataclass_fields__[name].metadata["choices"]


def _one_of(choices: tuple[str, ...]) -> str:
    """``'a' or 'b'`` / ``'a', 'b' or 'c'`` for error messages."""
    quoted = [repr(c) for c in choices]
    return quoted[0] if len(quoted) == 1 else f"{', '.join(quoted[:-1])} or {quoted[-1]}"


# --------------------------------------------------------------------------- #
# helpers
# --------------------------------------------------------------------------- #

def _as_points(points: Any, stage: str, what: str = "points") -> np.ndarray:
    """``points`` as a C-contiguous (n, 3) float64 array, or InputError."""
    try:
        arr = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{stage}: {what} are not numeric ({exc})") from None
    if arr.size == 0:
        arr = arr.reshape(0, 3)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InputError(f"{stage}: {what} must be an (n, 3) array, got shape {arr.shape}")
    return np.ascontiguousarray(arr)


def _cloud(points: np.ndarray, normals: np.ndarray | None = None) -> o3d.geometry.PointCloud:
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    if normals is not None:
        pcd.normals = o3d.utility.Vector3dVector(np.ascontiguousarray(normals, dtype=np.float64))
    return pcd


def _min_neighbours(factor: float) -> int:
    """Neighbour count (self included) a surface point should exceed at ``factor`` spacings.

    A quarter of the expected count on a uniformly sampled surface, at least 3:
    isolated points and specks of two fail, sparse but genuine surface passes.
    """
    return max(3, int(0.25 * _LN2 * factor * factor))


def _spacing(points: np.ndarray) -> float:
    """Median distance to the nearest *distinct* neighbour; 0.0 if undefined."""
    n = len(points)
    if n < 2:
        return 0.0
    tree = cKDTree(points)
    query = points[:: max(1, n // _SPACING_SAMPLES)]
    k = min(n, 5)
    d, _ = tree.query(query, k=k)
    d = d[:, 1:]
    # Scanners repeat points; the first positive distance ignores duplicates.
    d = np.where(d > 0, d, np.inf).min(axis=1)
    d = d[np.isfinite(d)]
    return float(np.median(d)) if len(d) else 0.0


def _voxel_groups(points: np.ndarray, size: float) -> tuple[np.ndarray, np.ndarray]:
    """Voxel-grid grouping with one representative *input* row per voxel.

    Open3D's ``voxel_down_sample`` returns averaged points, which index no
    input point; here each voxel is represented by its member nearest to the
    voxel centroid, so the result stays a subset of the input.

    Args:
        points: (n, 3) float, finite.
        size: voxel edge length, in the units of ``points``.

    Returns:
        ``(rep, group)``: (g,) int64 rows of the representatives, ascending,
        and (n,) int64 position in ``rep`` of each point's voxel.
    """
    n = len(points)
    keys = np.floor((points - points.min(axis=0)) / size).astype(np.int64)
    dims = keys.max(axis=0) + 1
    if float(np.prod(dims.astype(np.float64))) < 2.0 ** 62:
        _, inverse = np.unique(np.ravel_multi_index(tuple(keys.T), tuple(dims)), return_inverse=True)
    else:  # absurdly fine grid: fall back to row-wise unique
        _, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.ravel().astype(np.int64)
    g = int(inverse.max()) + 1
    counts = np.bincount(inverse, minlength=g).astype(np.float64)
    centroid = np.stack([np.bincount(inverse, weights=points[:, d], minlength=g) for d in range(3)],
                        axis=1) / counts[:, None]
    dist = ((points - centroid[inverse]) ** 2).sum(axis=1)
    order = np.lexsort((np.arange(n), dist, inverse))
    starts = np.r_[0, np.flatnonzero(np.diff(inverse[order])) + 1]
    rep = order[starts]  # representative of voxel 0..g-1
    by_row = np.argsort(rep, kind="stable")
    rank = np.empty(g, dtype=np.int64)
    rank[by_row] = np.arange(g)
    return rep[by_row].astype(np.int64), rank[inverse]


def _voxel_to_count(points: np.ndarray, target: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_voxel_groups` at the voxel edge that leaves about ``target`` representatives.

    On a surface the occupied voxels go as 1 / edge^2: the first edge is the one at which
    ``len(points)`` points at their spacing would fill ``target`` voxels, then it is corrected from
    the count reached, up to three times (the closest count is kept: isolated outliers fill a voxel
    each at any edge, so the count may stay a little above ``target``).

    Args:
        points: (n, 3) float, finite, n > target.
        target: wanted number of representatives.

    Returns:
        ``(rep, group)`` as :func:`_voxel_groups`.
    """
    edge = (_spacing(points) or 1.0) * math.sqrt(len(points) / target)
    best: tuple[np.ndarray, np.ndarray] | None = None
    for _ in range(4):
        rep, group = _voxel_groups(points, edge)
        if best is None or abs(len(rep) - target) < abs(len(best[0]) - target):
            best = rep, group
        if abs(len(rep) - target) <= 0.03 * target:
            break
        edge *= math.sqrt(len(rep) / target)
    assert best is not None
    return best


# --------------------------------------------------------------------------- #
# scale
# --------------------------------------------------------------------------- #

def scale_estimate(points: np.ndarray) -> float:
    """The length unit of this module: median nearest-neighbour spacing.

    Computed over the finite rows, on a deterministic subset of at most
    20 000 query points, ignoring exact duplicates. Every relative parameter
    (voxel size, radii, DBSCAN eps, trimming distance) is a multiple of it,
    so results do not depend on the scan's units.

    Args:
        points: (n, 3) float; rows with NaN/inf are ignored.

    Returns:
        The spacing, in the units of ``points`` (> 0).

    Raises:
        InputError: fewer than two distinct finite points.
    """
    pts = _as_points(points, "scale")
    pts = pts[np.isfinite(pts).all(axis=1)]
    s = _spacing(pts)
    if not s > 0:
        raise InputError(f"scale: need at least two distinct finite points, got {len(pts)}")
    return s


def _neighbourhood_scales(points: np.ndarray, ks: tuple[int, ...], sample: int,
                          seed: int) -> Iterator[tuple[int, float, float, float]]:
    """Local PCA of k-neighbourhoods, for each ``k`` of ``ks`` in turn (lazily).

    The same seeded subset of centres at every ``k``; each ``k`` is capped
    at the number of points.

    Yields:
        ``(k, variation, width, radius)``: the median surface variation
        ``l0 / (l0 + l1 + l2)``; the RMS distance of the neighbours to their
        least-squares plane, ``sqrt(median(l0 / k))`` (units of ``points``);
        and the median distance to the k-th neighbour (units of ``points``).
    """
    rng = np.random.default_rng(seed)
    centers = points[rng.choice(len(points), size=min(sample, len(points)), replace=False)]
    tree = cKDTree(points)
    for k in ks:
        k = min(int(k), len(points))
        dist, nbr = tree.query(centers, k=k)
        dist, nbr = dist.reshape(len(centers), k), nbr.reshape(len(centers), k)
        local = points[nbr] - points[nbr].mean(axis=1, keepdims=True)
        evals = np.linalg.eigvalsh(np.einsum("sni,snj->sij", local, local))
        variation = float(np.median(evals[:, 0] / np.maximum(evals.sum(axis=1), 1e-300)))
        width = math.sqrt(max(float(np.median(evals[:, 0])), 0.0) / k)
        yield k, variation, width, float(np.median(dist[:, -1]))


def surface_variation(points: np.ndarray, k: int = 20, sample: int = 2000, seed: int = 0) -> float:
    """Median local surface variation ``l0 / (l0 + l1 + l2)`` of k-neighbourhoods.

    ~0 for points on a surface, ~1/3 for points filling a volume: a cheap
    test that the input is a scan at all (and not, say, all outliers). A
    surface whose noise is wider than the neighbourhoods scores like a
    volume here; :func:`noise_estimate` widens them until they resolve it.

    Args:
        points: (n, 3) float, finite.
        k: neighbourhood size.
        sample: neighbourhoods evaluated (a random subset, seeded).
        seed: seed of that subset.

    Returns:
        The median ratio, in [0, 1/3].
    """
    return next(_neighbourhood_scales(points, (k,), sample, seed))[1]


def noise_estimate(points: np.ndarray, spacing: float | None = None, *, sample: int = 2000,
                   seed: int = 0) -> dict[str, Any]:
    """How far the points scatter off their surface, measured at a scale that resolves it.

    A k-neighbourhood narrower than the noisy layer of a scan is a blob of
    that layer: its thinnest axis measures the neighbourhood, not the noise,
    and its surface variation is that of a volume. So the neighbourhood
    grows (20, 40, ... 320 points) until it is at least four noise widths
    across (median k-th neighbour distance >= 4 x the RMS distance to the
    local plane); the width there is the noise. A cloud filling a volume
    never gets there: its width grows with the neighbourhood, and its
    variation stays high at every size.

    Args:
        points: (n, 3) float, finite, n >= 2.
        spacing: the point spacing (default: :func:`_spacing` of ``points``).
        sample: neighbourhoods evaluated per size (a seeded random subset).
        seed: seed of that subset.

    Returns:
        dict: ``noise`` (RMS distance to the local plane at the resolving
        size, units of ``points``), ``noise_to_spacing`` (the same in point
        spacings), ``scale_k`` and ``scale_radius`` (that neighbourhood size,
        and its median radius in units), ``resolved`` (False: no size up to
        the largest resolves the noise, the figures are the largest size's),
        ``variation`` (the smallest median surface variation over the sizes
        tried; ~0 on a surface, ~0.2-0.33 in a volume) and ``variation_k``
        (the size where it was found).
    """
    if spacing is None:
        spacing = _spacing(points)
    best = (math.inf, 0)
    for k, variation, width, radius in _neighbourhood_scales(points, _NOISE_SCALES, sample, seed):
        best = min(best, (variation, k))
        if radius >= _RESOLVED_WIDTHS * width:
            break
    return {"noise": width, "noise_to_spacing": width / spacing if spacing > 0 else math.inf,
            "scale_k": int(k), "scale_radius": radius, "resolved": bool(radius >= _RESOLVED_WIDTHS * width),
            "variation": best[0], "variation_k": int(best[1])}


# --------------------------------------------------------------------------- #
# 1. cleaning
# --------------------------------------------------------------------------- #

def clean_points(points: np.ndarray, normals: np.ndarray | None = None, *,
                 nb_neighbors: int = _CLEAN.nb_neighbors,
                 std_ratio: float = _CLEAN.std_ratio,
                 radius_factor: float = _CLEAN.radius_factor,
                 voxel_factor: float = _CLEAN.voxel_factor,
                 voxel: float | None = _CLEAN.voxel,
                 dbscan_factor: float = _CLEAN.dbscan_factor,
                 min_cluster_fraction: float = _CLEAN.min_cluster_fraction,
                 keep_largest: bool = _CLEAN.keep_largest,
                 reattach_factor: float = _CLEAN.reattach_factor,
                 min_points: int = _CLEAN.min_points,
                 max_noise_to_spacing: float = _CLEAN.max_noise_to_spacing,
                 max_points: int = _CLEAN.max_points,
                 ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Remove invalid rows, outliers and stray clusters; optionally downsample.

    Steps, in order: non-finite rows; with more than ``max_points`` of them,
    voxel downsampling to about ``max_points`` (:func:`_voxel_to_count`: the
    member nearest each voxel's centroid stands for it, and every later step
    sees the representatives only); Open3D statistical outlier removal
    (mean distance to ``nb_neighbors`` neighbours above the global mean by
    more than ``std_ratio`` standard deviations); Open3D radius outlier
    removal (too few neighbours within ``radius_factor`` spacings); the
    noise estimate (:func:`noise_estimate`); optional voxel downsampling
    (voxel edge ``voxel_factor`` spacings; the member nearest the voxel
    centroid represents it), coarsened to ``3 x noise`` when the noise
    exceeds ``max_noise_to_spacing`` spacings; Open3D DBSCAN (eps ``dbscan_factor``
    spacings of the remaining points) keeping the largest cluster, or every
    cluster holding at least ``min_cluster_fraction`` of the points when
    ``keep_largest`` is False. Finally, points the outlier filters removed
    but that lie within ``reattach_factor`` spacings of a kept point are
    *reattached*: they stay out of ``kept_index`` (reconstruction never sees
    them) but inherit that kept point's match, since the statistical test
    always removes a few percent of genuine surface samples too.
    Defaults: :class:`~scanmatch.options.CleanOptions`.

    Noise: a consumer depth sensor at 2-3 m scatters its samples farther
    off the surface (e.g. 0.25 % of the body height) than they are apart
    (0.1-0.2 %). Every neighbourhood of a few spacings is then a blob of
    the noisy layer: it looks like a volume (the surface test of the
    pipeline fails) and gives no normal direction. Voxels three noise widths
    across span the layer, so the representatives lie about one per column
    of it, their spacing is above the noise, and neighbourhoods of the usual
    size (in the new spacing) are wide enough. The reconstruction loses
    nothing: Poisson's octree cell is coarser than such a spacing. Not done
    when it would leave fewer than five times ``min_points`` (the wider
    neighbourhoods downstream then cope alone).

    Args:
        points: (n, 3) float raw scan, any units; NaN/inf rows allowed.
        normals: optional (n, 3) scanner normals. Only their shape is checked:
            the result is an index the caller applies to them as well.
        voxel_factor: voxel edge in spacings (on a randomly sampled surface
            3.0 keeps about 45% of the points, 4.0 30%, 6.0 15%); 0 keeps every
            surviving point.
        voxel: alias of ``voxel_factor`` (wins when given).
        nb_neighbors, std_ratio: statistical outlier removal parameters.
        radius_factor: radius of the radius outlier test, in spacings.
        dbscan_factor: DBSCAN eps, in spacings.
        min_cluster_fraction: smallest cluster kept when ``keep_largest`` is False.
        keep_largest: keep only the largest DBSCAN cluster (a scan of one body).
        reattach_factor: reattachment distance in spacings (0 disables); the
            default equals the DBSCAN eps: "connected to the kept surface".
        min_points: fewer kept points than this is an error.
        max_noise_to_spacing: noisier scans (noise over spacing, as measured
            by :func:`noise_estimate`) are downsampled to voxels of three
            noise widths, unless ``voxel_factor`` is coarser already; 0
            never adapts.
        max_points: a denser scan is downsampled to about this many points
            first (0: never). The reconstruction cannot use more: Poisson at
            depth 8 resolves cells of 1/230 of the scan's extent, and the
            matcher sees a remesh of a few thousand vertices. A voxel then
            spans a few raw spacings, far less than a limb, so a point the
            outlier tests would have dropped but that shares a voxel with
            the surface is on it at that resolution; ``spacing`` and every
            length in spacings refer to the representatives.

    Returns:
        ``(kept, figures)``; ``kept`` holds two arrays:

        - ``kept["kept_index"]`` (q,) int64: ascending rows of the input
          ``points`` that are kept (voxel representatives when downsampling).
        - ``kept["merged_into"]`` (n,) int64: for every input row, the
          position in ``kept_index`` of the kept point it is represented by
          (itself, its voxel's representative, or the nearest kept point
          when reattached), -1 if it was discarded (non-finite, outlier far
          from the surface, other cluster). A per-kept-point map ``m``
          (q,) extends to all input points as
          ``np.where(merged_into >= 0, m[merged_into], -1)``.

        ``figures``: counts per step; ``spacing`` (the length unit, scan
        units); the noise estimate (``noise`` in scan units,
        ``noise_to_spacing``, ``noise_scale_k``: the neighbourhood size that
        resolved it, ``noise_resolved``); what was done about it
        (``noise_adapted``: the voxel was coarsened for the noise;
        ``voxel_used``: the voxel edge in scan units, 0.0 without
        downsampling; ``voxel_factor_used``: the same in spacings;
        ``spacing_kept``: the spacing of the downsampled points); the
        clusters that ``keep_largest`` or ``min_cluster_fraction`` dropped
        (``dropped_clusters``: input points of each, largest first, at most
        10; ``dropped_cluster_fractions``: the same as fractions of the
        points that reached clustering; ``dropped_fraction``: all dropped
        clusters together, the same way); seconds.

    Raises:
        InputError: (``clean: ...``) empty input, all rows non-finite, every
            point removed as an outlier, or fewer than ``min_points`` left.
    """
    t0 = time.perf_counter()
    pts = _as_points(points, "clean")
    n = len(pts)
    if normals is not None:
        nrm = np.asarray(normals)
        if nrm.shape != pts.shape:
            raise InputError(f"clean: normals must have the shape of points {pts.shape}, got {nrm.shape}")
    if n == 0:
        raise InputError("clean: the point cloud is empty (0 points)")
    if nb_neighbors < 1 or not std_ratio > 0 or not radius_factor > 0 or not dbscan_factor > 0:
        raise InputError("clean: nb_neighbors, std_ratio, radius_factor and dbscan_factor must be > 0")
    rows = np.flatnonzero(np.isfinite(pts).all(axis=1))
    nan_removed = n - len(rows)
    if len(rows) == 0:
        raise InputError(f"clean: all {n} points have NaN or infinite coordinates")
    if len(rows) < min_points:
        raise InputError(f"clean: only {len(rows)} finite points (need at least {min_points})")
    finite_rows, presampled = rows, None
    if max_points and len(rows) > max(max_points, min_points):
        rep, presampled = _voxel_to_count(pts[rows], int(max(max_points, min_points)))
        rows = rows[rep]
    presampled_points = len(rows)

    # Statistical outliers: scale-free by construction.
    _, ind = _cloud(pts[rows]).remove_statistical_outlier(nb_neighbors=int(nb_neighbors),
                                                           std_ratio=float(std_ratio))
    stat_before = len(rows)
    rows = rows[np.asarray(ind, dtype=np.int64)]
    statistical_removed = stat_before - len(rows)
    if len(rows) == 0:
        raise InputError(f"clean: all {stat_before} finite points were removed as statistical outliers")

    # The spacing after the gross outliers are gone is the length unit.
    spacing = _spacing(pts[rows])
    if not spacing > 0:
        raise InputError("clean: all remaining points coincide (zero spacing)")
    _, ind = _cloud(pts[rows]).remove_radius_outlier(nb_points=_min_neighbours(radius_factor),
                                                     radius=float(radius_factor * spacing))
    radius_before = len(rows)
    rows = rows[np.asarray(ind, dtype=np.int64)]
    radius_removed = radius_before - len(rows)
    if len(rows) == 0:
        raise InputError(
            f"clean: all {stat_before} finite points were removed as outliers (statistical "
            f"{statistical_removed}, radius {radius_removed}): no dense surface within "
            f"{radius_factor:g} spacings")

    # Voxel downsampling: kept = representatives, group = which one each survivor maps to.
    if voxel is not None:
        voxel_factor = voxel
    edge = float(voxel_factor) * spacing if voxel_factor and voxel_factor > 0 else 0.0
    noise = noise_estimate(pts[rows], spacing)
    grouping = None
    noisy_edge = _NOISE_VOXEL_WIDTHS * noise["noise"]
    if 0 < max_noise_to_spacing < noise["noise_to_spacing"] and noisy_edge > edge:
        grouping = _voxel_groups(pts[rows], noisy_edge)
        if len(grouping[0]) >= _NOISE_VOXEL_MIN_POINTS * min_points:
            edge = noisy_edge
        else:
            grouping = None
    noise_adapted = grouping is not None
    if grouping is None and edge > 0:
        grouping = _voxel_groups(pts[rows], edge)
    if grouping is not None:
        rep, group = grouping
        kept = rows[rep]
        cluster_spacing = _spacing(pts[kept]) or spacing
    else:
        kept, group = rows, np.arange(len(rows), dtype=np.int64)
        cluster_spacing = spacing
    voxel_merged = len(rows) - len(kept)

    labels = np.asarray(_cloud(pts[kept]).cluster_dbscan(
        eps=float(dbscan_factor * cluster_spacing), min_points=_min_neighbours(dbscan_factor)),
        dtype=np.int64)
    sizes = np.bincount(labels[labels >= 0]) if (labels >= 0).any() else np.zeros(0, dtype=np.int64)
    if len(sizes) == 0:
        raise InputError(f"clean: all {stat_before} finite points were removed as outliers "
                         "(no DBSCAN cluster)")
    if keep_largest:
        keep_label = sizes == sizes.max()
        keep_label &= np.cumsum(keep_label) == 1  # ties: the first label only
    else:
        keep_label = sizes >= min_cluster_fraction * len(kept)
        keep_label[np.argmax(sizes)] = True
    keep_mask = np.zeros(len(kept), dtype=bool)
    keep_mask[labels >= 0] = keep_label[labels[labels >= 0]]
    # Dropped clusters in input points (a representative stands for its voxel's members).
    survivor_label = labels[group]
    members = np.bincount(survivor_label[survivor_label >= 0], minlength=len(sizes))
    dropped = np.sort(members[~keep_label])[::-1]
    cluster_removed = int((~keep_mask).sum())
    new_pos = np.where(keep_mask, np.cumsum(keep_mask) - 1, -1)
    kept = kept[keep_mask]

    merged_into = np.full(n, -1, dtype=np.int64)
    merged_into[rows] = new_pos[group]
    if presampled is not None:  # every finite point follows its voxel's representative (-1 if it was dropped)
        merged_into[finite_rows] = merged_into[finite_rows[rep]][presampled]
    reattached = 0
    if reattach_factor > 0 and len(kept):
        lost = np.flatnonzero(np.isfinite(pts).all(axis=1) & (merged_into < 0))
        if len(lost):
            dist, near = cKDTree(pts[kept]).query(pts[lost],
                                                  distance_upper_bound=float(reattach_factor * spacing))
            close = np.isfinite(dist)
            merged_into[lost[close]] = near[close]
            reattached = int(close.sum())
    if len(kept) < min_points:
        raise InputError(f"clean: only {len(kept)} points left after cleaning (need at least "
                         f"{min_points}); the scan is too sparse or mostly outliers")
    figures = {
        "points_in": int(n),
        "nan_removed": int(nan_removed),
        "presampled_points": int(presampled_points),
        "statistical_removed": int(statistical_removed),
        "radius_removed": int(radius_removed),
        "voxel_merged": int(voxel_merged),
        "clusters_found": int(len(sizes)),
        "cluster_removed": cluster_removed,
        "points_kept": int(len(kept)),
        "reattached": reattached,
        "input_points_discarded": int((merged_into < 0).sum()),
        "spacing": spacing,
        "noise": noise["noise"],
        "noise_to_spacing": round(noise["noise_to_spacing"], 3),
        "noise_scale_k": noise["scale_k"],
        "noise_resolved": noise["resolved"],
        "noise_adapted": noise_adapted,
        "voxel_used": edge,
        "voxel_factor_used": round(edge / spacing, 3),
        "spacing_kept": cluster_spacing,
        "dropped_clusters": [int(c) for c in dropped[:_DROPPED_LISTED]],
        "dropped_cluster_fractions": [round(float(c) / len(rows), 4) for c in dropped[:_DROPPED_LISTED]],
        "dropped_fraction": round(float(dropped.sum()) / len(rows), 4),
        "seconds": round(time.perf_counter() - t0, 3),
    }
    return {"kept_index": kept.astype(np.int64), "merged_into": merged_into}, figures


# --------------------------------------------------------------------------- #
# 2. normals
# --------------------------------------------------------------------------- #

def _orientation_signs(points: np.ndarray, normals: np.ndarray, spacing: float, *,
                       coarse_target: int, graph_k: int) -> tuple[np.ndarray, int, int]:
    """Signs (n,) of ``normals`` making them consistently outward.

    Hoppe-style propagation along a minimum spanning tree of the kNN graph
    (Open3D's consistent-tangent-plane does the same with a Python-level
    loop per point, several times slower on scan-sized clouds; this one is
    vectorised). The edge cost
    ``1 - |n_i.n_j| + |n_i.e| + |n_j.e|`` (``e`` the unit edge direction) is
    low along one smooth surface and higher between two facing surfaces (an
    arm close to the torso): their normals are parallel too, but the edge
    between them runs along the normals, so the tree prefers to stay on one
    sheet. Each tree component then gets the global sign that makes the flux
    ``sum (p - c).n`` positive (divergence theorem: 3 x volume for outward
    normals of a closed surface, whatever its shape).

    Clouds above ``coarse_target`` points are oriented on a voxel subset of
    about that size, and every point takes the sign of the subset normal
    nearest to its own tangent plane (not merely the nearest, which may lie
    on a facing sheet).

    Limit: where two sheets are closer than about two spacings plus the
    noise, no local cue tells them apart; measured on FAUST-like bodies,
    0.1-1% of the normals come out flipped, all in such near-contact zones,
    which Poisson then glues (extra genus, seen in :func:`topology_report`).

    Returns:
        (signs (n,) float +-1, subset size, tree components).
    """
    n = len(points)
    if n > coarse_target:
        # ~4.5 s^2 of area per sample; a surface crosses ~1.5 voxels per voxel area.
        size = spacing * math.sqrt(6.8 * n / coarse_target)
        rep, _ = _voxel_groups(points, size)
    else:
        rep = np.arange(n)
    q, m = points[rep], normals[rep].copy()
    nq = len(q)
    k = min(graph_k, nq - 1)
    tree = cKDTree(q)
    d, nb = tree.query(q, k=k + 1)
    i = np.repeat(np.arange(nq), k)
    j = nb[:, 1:].ravel()
    dd = d[:, 1:].ravel()
    ok = np.isfinite(dd) & (dd > 0)
    i, j, dd = i[ok], j[ok], dd[ok]
    e = (q[j] - q[i]) / dd[:, None]
    cost = (1.0 - np.abs(np.einsum("ij,ij->i", m[i], m[j]))
            + np.abs(np.einsum("ij,ij->i", m[i], e)) + np.abs(np.einsum("ij,ij->i", m[j], e)))
    cost += 1e-6  # csgraph treats zero weights as missing edges
    graph = sp.coo_matrix((cost, (i, j)), shape=(nq, nq)).tocsr()
    mst = minimum_spanning_tree(graph)
    mst = (mst + mst.T).tocsr()
    n_comp, comp = connected_components(mst, directed=False)
    # One BFS for the whole forest: a virtual root tied to a node of each tree.
    roots = np.unique(comp, return_index=True)[1]
    link = sp.coo_matrix((np.ones(n_comp), (np.full(n_comp, nq), roots)), shape=(nq + 1, nq + 1))
    forest = sp.bmat([[mst, None], [None, sp.csr_matrix((1, 1))]]).tocsr() + link.tocsr()
    _, pred = breadth_first_order(forest, nq, directed=False, return_predecessors=True)
    parent = pred[:nq].astype(np.int64)
    is_root = parent == nq
    parent[is_root] = np.flatnonzero(is_root)  # tree roots are their own parents
    sign = np.where(np.einsum("ij,ij->i", m, m[parent]) < 0, -1.0, 1.0)
    sign[is_root] = 1.0
    # sign(v) = product of the edge signs on v's path to its root, by pointer
    # jumping: log2(depth) vectorised steps instead of a Python loop.
    while True:
        grand = parent[parent]
        sign = sign * sign[parent]
        if np.array_equal(grand, parent):
            break
        parent = grand
    m *= sign[:, None]
    centre = points.mean(axis=0)
    flux = np.bincount(comp, weights=np.einsum("ij,ij->i", q - centre, m), minlength=n_comp)
    m *= np.where(flux < 0, -1.0, 1.0)[comp][:, None]
    if nq == n:
        return np.sign(np.einsum("ij,ij->i", m, normals)), nq, n_comp
    kk = min(4, nq)
    _, nb = tree.query(points, k=kk)
    nb = nb.reshape(n, kk)
    diff = q[nb] - points[:, None, :]
    plane = (np.abs(np.einsum("ikj,ij->ik", diff, normals))
             + np.abs(np.einsum("ikj,ikj->ik", diff, m[nb])))
    best = nb[np.arange(n), np.argmin(plane, axis=1)]
    return np.sign(np.einsum("ij,ij->i", m[best], normals)), nq, n_comp


def estimate_normals(points: np.ndarray, normals: np.ndarray | None = None, *,
                     k: int = _NORMALS.k,
                     radius_factor: float = _NORMALS.radius_factor,
                     orient: str = _NORMALS.orient,
                     coarse_target: int = _NORMALS.coarse_target,
                     graph_k: int = _NORMALS.graph_k) -> tuple[np.ndarray, dict[str, Any]]:
    """Unit normals with a consistent outward orientation.

    Directions: Open3D PCA over a hybrid search (at most ``k`` neighbours
    within ``radius_factor`` spacings, both widened to the neighbourhood
    that resolves the noise, see :func:`noise_estimate`, when that is
    larger: a narrower one is a blob of the noisy layer whose smallest axis
    points anywhere), or the given scanner ``normals``
    (normalised; rows that are zero or non-finite are re-estimated).
    Orientation ``'outward'``: minimum-spanning-tree sign propagation and a
    divergence-theorem global sign per connected piece (see
    :func:`_orientation_signs`);
    ``'keep'`` keeps the PCA / scanner signs. Defaults:
    :class:`~scanmatch.options.NormalsOptions`.

    Args:
        points: (q, 3) float, finite (cleaned points).
        normals: optional (q, 3) scanner normals, any length.
        k: neighbours for PCA.
        radius_factor: search radius cap, in spacings.
        orient: ``'outward'`` or ``'keep'``.
        coarse_target: larger clouds are oriented on a voxel subset of about
            this size (faster, slightly less accurate).
        graph_k: neighbours per node of the orientation graph.

    Returns:
        ``(normals (q, 3) float unit, figures)``; figures: seconds,
        noise_to_spacing, pca_k and pca_radius_factor (the neighbourhood
        used, widened for the noise or not), flipped_fraction (sign changes relative to the estimated or given
        normals), outward_fraction (share pointing away from the centroid,
        a sanity figure: ~1 on convex shapes, less on concave ones),
        orientation graph size and components.

    Raises:
        InputError: (``normals: ...``) bad shapes, non-finite or too few points.
    """
    t0 = time.perf_counter()
    pts = _as_points(points, "normals")
    if len(pts) < 10:
        raise InputError(f"normals: need at least 10 points, got {len(pts)}")
    if not np.isfinite(pts).all():
        raise InputError("normals: points contain NaN or infinite coordinates (run clean_points first)")
    # "none" is an old spelling of "keep", still accepted.
    if orient not in _choices(NormalsOptions, "orient") + ("none",):
        raise InputError(f"normals: orient must be {_one_of(_choices(NormalsOptions, 'orient'))}, "
                         f"got {orient!r}")
    spacing = _spacing(pts)
    if not spacing > 0:
        raise InputError("normals: all points coincide (zero spacing)")
    noise = noise_estimate(pts, spacing)
    pca_k = max(int(k), noise["scale_k"])
    # The radius cap must not cut the widened neighbourhood short (its median radius, with a margin).
    pca_radius = max(float(radius_factor), _PCA_RADIUS_MARGIN * noise["scale_radius"] / spacing)
    pcd = _cloud(pts)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=float(pca_radius * spacing),
                                                              max_nn=pca_k))
    est = np.asarray(pcd.normals).copy()
    given = 0
    if normals is not None:
        nrm = _as_points(normals, "normals", "normals")
        if nrm.shape != pts.shape:
            raise InputError(f"normals: normals must have shape {pts.shape}, got {nrm.shape}")
        length = np.linalg.norm(nrm, axis=1)
        ok = np.isfinite(length) & (length > 1e-12)
        est[ok] = nrm[ok] / length[ok, None]
        given = int(ok.sum())
    length = np.linalg.norm(est, axis=1)
    est = np.divide(est, length[:, None], out=np.tile([0.0, 0.0, 1.0], (len(est), 1)),
                    where=length[:, None] > 1e-12)
    n_sub, n_comp = 0, 0
    if orient == "outward":
        signs, n_sub, n_comp = _orientation_signs(pts, est, spacing, coarse_target=int(coarse_target),
                                                  graph_k=int(graph_k))
        signs[signs == 0] = 1.0
        out = est * signs[:, None]
        flipped = float((signs < 0).mean())
    else:
        out, flipped = est, 0.0
    outward = float((np.einsum("ij,ij->i", pts - pts.mean(axis=0), out) > 0).mean())
    figures = {
        "points": int(len(pts)),
        "scanner_normals_used": given,
        "noise_to_spacing": round(noise["noise_to_spacing"], 3),
        "pca_k": pca_k,
        "pca_radius_factor": round(pca_radius, 3),
        "flipped_fraction": round(flipped, 4),
        "outward_fraction": round(outward, 4),
        "orientation_subset": int(n_sub),
        "orientation_components": int(n_comp),
        "spacing": spacing,
        "seconds": round(time.perf_counter() - t0, 3),
    }
    return out, figures


# --------------------------------------------------------------------------- #
# 3. reconstruction
# --------------------------------------------------------------------------- #

def reconstruct_mesh(points: np.ndarray, normals: np.ndarray, *,
                     method: str = _RECONSTRUCT.method,
                     depth: int = _RECONSTRUCT.depth,
                     density_quantile: float = _RECONSTRUCT.density_quantile,
                     density_margin: float = _RECONSTRUCT.density_margin,
                     max_distance: float = _RECONSTRUCT.max_distance,
                     scale: float = _RECONSTRUCT.scale,
                     radii: tuple[float, ...] = _RECONSTRUCT.radii,
                     name: str = "reconstruction") -> tuple[Mesh, dict[str, Any]]:
    """Triangle mesh through oriented points, trimmed to where there is data.

    ``'poisson'``: Open3D screened Poisson at octree ``depth``. Poisson
    closes every hole with a smooth balloon (unseen soles, armpits), so
    faces are removed when all three vertices have a density below both the
    ``density_quantile`` quantile and the median density minus
    ``density_margin`` (Open3D's densities are log2-like, so the margin is a
    ratio of sample densities), or when the face centroid is farther than
    ``max_distance`` units from every sample (unit: the larger of the point
    spacing and the octree cell, ``scale * extent / 2**depth``).
    ``'ball_pivoting'``: Open3D BPA with ball radii ``radii`` spacings.
    The largest component (by face count) is kept. Defaults:
    :class:`~scanmatch.options.ReconstructOptions`.

    Args:
        points: (q, 3) float, finite.
        normals: (q, 3) float, consistently oriented (outward).
        method: ``'poisson'`` or ``'ball_pivoting'``.
        depth: Poisson octree depth (8: ~50k vertices for a body).
        density_quantile: Poisson density trimming quantile (0 disables).
        density_margin: how far below the median density (log2 units) a
            vertex must also be to be trimmed.
        max_distance: distance trimming threshold in units (0 disables).
        scale: Poisson bounding cube / sample bounding box ratio.
        radii: ball pivoting radii, in spacings.
        name: name of the returned mesh.

    Returns:
        ``(mesh, figures)``: faces oriented like the normals; figures:
        vertex/face counts, faces trimmed, components dropped, seconds.

    Raises:
        InputError: (``reconstruct: ...``) bad input, or an empty result.
    """
    t0 = time.perf_counter()
    pts = _as_points(points, "reconstruct")
    nrm = _as_points(normals, "reconstruct", "normals")
    if nrm.shape != pts.shape:
        raise InputError(f"reconstruct: normals must have shape {pts.shape}, got {nrm.shape}")
    if len(pts) < 10:
        raise InputError(f"reconstruct: need at least 10 points, got {len(pts)}")
    if not (np.isfinite(pts).all() and np.isfinite(nrm).all()):
        raise InputError("reconstruct: points or normals contain NaN or infinite values")
    length = np.linalg.norm(nrm, axis=1)
    ok = length > 1e-12  # Poisson rejects (and prints about) zero normals
    if ok.sum() < 10:
        raise InputError(f"reconstruct: only {int(ok.sum())} points have a non-zero normal")
    pts, nrm = pts[ok], nrm[ok] / length[ok, None]
    spacing = _spacing(pts)
    if not spacing > 0:
        raise InputError("reconstruct: all points coincide (zero spacing)")
    pcd = _cloud(pts, nrm)
    figures: dict[str, Any] = {"method": method, "points": int(len(pts)),
                               "zero_normals_dropped": int((~ok).sum())}
    if method == "poisson":
        # One thread: the multi-threaded solve is not bit-reproducible (run-to-run
        # differences the matcher then amplifies); measured ~20 % slower here.
        o3_mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
            pcd, depth=int(depth), scale=float(scale), linear_fit=False, n_threads=1)
        v = np.asarray(o3_mesh.vertices).copy()
        f = np.asarray(o3_mesh.triangles).astype(np.int64)
        dens = np.asarray(dens)
        if len(f) == 0:
            raise InputError(f"reconstruct: Poisson reconstruction (depth {depth}) produced an empty mesh")
        figures["raw_vertices"], figures["raw_faces"] = int(len(v)), int(len(f))
        drop = np.zeros(len(f), dtype=bool)
        if density_quantile > 0:
            # Densities are log2-like sample densities (unit-free). Below the
            # quantile *and* clearly below the typical level: a uniformly
            # sampled scan has a lowest 2% too, and cutting it punches pinholes.
            limit = min(np.quantile(dens, density_quantile), np.median(dens) - density_margin)
            low = dens < limit
            drop |= low[f].all(axis=1)  # all three corners: a lone low vertex makes no hole
        figures["faces_trimmed_density"] = int(drop.sum())
        if max_distance > 0:
            cell = scale * float((pts.max(axis=0) - pts.min(axis=0)).max()) / 2 ** depth
            limit = max_distance * max(spacing, cell)
            dist, _ = cKDTree(pts).query(v[f].mean(axis=1), distance_upper_bound=limit)
            far = ~np.isfinite(dist)
            figures["faces_trimmed_distance"] = int((far & ~drop).sum())
            drop |= far
        else:
            figures["faces_trimmed_distance"] = 0
        f = f[~drop]
    elif method == "ball_pivoting":
        o3_mesh = o3d.geometry.TriangleMesh.create_from_point_cloud_ball_pivoting(
            pcd, o3d.utility.DoubleVector([float(r * spacing) for r in radii]))
        v = np.asarray(o3_mesh.vertices).copy()
        f = np.asarray(o3_mesh.triangles).astype(np.int64)
        figures["raw_vertices"], figures["raw_faces"] = int(len(v)), int(len(f))
    else:
        raise InputError(f"reconstruct: method must be {_one_of(_choices(ReconstructOptions, 'method'))}, "
                         f"got {method!r}")
    if len(f) == 0:
        raise InputError(f"reconstruct: {method} reconstruction left no faces")
    keep, n_comp = largest_component_faces(len(v), f)
    v, f = remove_unreferenced_vertices(v, f[keep])
    if len(f) == 0 or not face_areas(v, f).sum() > 0:
        raise InputError(f"reconstruct: {method} reconstruction produced an empty mesh")
    figures.update({
        "components_dropped": int(n_comp - 1),
        "vertices": int(len(v)),
        "faces": int(len(f)),
        "spacing": spacing,
        "seconds": round(time.perf_counter() - t0, 3),
    })
    return Mesh(vertices=v, faces=f, name=name), figures


# --------------------------------------------------------------------------- #
# 4. topology
# --------------------------------------------------------------------------- #

def topology_report(mesh: Mesh) -> dict[str, Any]:
    """Topological figures of a triangle mesh, per component and in total.

    Components are the edge-connected pieces of the faces (unreferenced
    vertices are counted apart). Boundary loops are counted as the cycle
    rank ``E_b - V_b + C_b`` of the graph of boundary edges, which equals
    the number of holes, also when two holes touch at a vertex. The genus of
    a component is ``g = (2 - chi - b) / 2`` (``chi = V - E + F``; ``b``
    its boundary loops), so a sphere with holes is genus 0 and a body whose
    arm is glued to the torso is genus 1. On non-manifold meshes the genus
    is not well defined: it is still computed, and ``manifold`` is False.

    Args:
        mesh: the mesh (faces (m, 3) int).

    Returns:
        dict of plain ints/bools/lists: vertices, faces, edges,
        unreferenced_vertices, components, boundary_edges, boundary_loops,
        euler_characteristic, genus (sum over components; int when integral),
        genus_per_component (largest first), non_manifold_edges,
        non_manifold_vertices, manifold, closed, consistently_oriented.
    """
    v, f = mesh.vertices, mesh.faces
    nv, nf = len(v), len(f)
    if nf == 0:
        return {"vertices": nv, "faces": 0, "edges": 0, "unreferenced_vertices": nv,
                "components": 0, "boundary_edges": 0, "boundary_loops": 0,
                "euler_characteristic": 0, "genus": 0, "genus_per_component": [],
                "non_manifold_edges": 0, "non_manifold_vertices": 0, "manifold": True,
                "closed": True, "consistently_oriented": True}
    used = np.zeros(nv, dtype=bool)
    used[f.ravel()] = True
    edges, inverse, counts = unique_edges(f)
    # Consistent orientation: each interior edge is traversed once each way.
    forward = f.T.ravel() < f[:, [1, 2, 0]].T.ravel()
    n_forward = np.bincount(inverse, weights=forward, minlength=len(edges))
    interior = counts == 2
    oriented = bool((n_forward[interior] == 1).all())

    n_comp_all, labels = connected_component_labels(nv, f)
    comp_used = np.unique(labels[used])
    remap = np.full(n_comp_all, -1)
    remap[comp_used] = np.arange(len(comp_used))
    lab = remap[labels]
    nc = len(comp_used)
    vc = np.bincount(lab[used], minlength=nc)
    ec = np.bincount(lab[edges[:, 0]], minlength=nc)
    fc = np.bincount(lab[f[:, 0]], minlength=nc)
    bnd = edges[counts == 1]
    if len(bnd):
        bverts, binv = np.unique(bnd.ravel(), return_inverse=True)
        bg = sp.coo_matrix((np.ones(len(bnd)), (binv[0::2], binv[1::2])),
                           shape=(len(bverts), len(bverts)))
        n_bc, blab = connected_components(bg.tocsr(), directed=False)
        # Cycle rank per boundary-graph component, attributed to its mesh component.
        bc_comp = np.zeros(n_bc, dtype=np.int64)
        bc_comp[blab] = lab[bverts]
        be = np.bincount(blab[binv[0::2]], minlength=n_bc)
        bv = np.bincount(blab, minlength=n_bc)
        loops_c = np.bincount(bc_comp, weights=be - bv + 1, minlength=nc).astype(np.int64)
    else:
        loops_c = np.zeros(nc, dtype=np.int64)
    chi_c = vc - ec + fc
    genus_c = (2 - chi_c - loops_c) / 2.0
    order = np.argsort(-fc, kind="stable")
    genus_list = [int(g) if float(g).is_integer() else float(g) for g in genus_c[order]]
    total = float(genus_c.sum())
    nm_edges = int((counts > 2).sum())
    nm_verts = non_manifold_vertex_count(nv, f)
    return {
        "vertices": int(nv),
        "faces": int(nf),
        "edges": int(len(edges)),
        "unreferenced_vertices": int((~used).sum()),
        "components": int(nc),
        "boundary_edges": int(len(bnd)),
        "boundary_loops": int(loops_c.sum()),
        "euler_characteristic": int(chi_c.sum()),
        "genus": int(total) if total.is_integer() else total,
        "genus_per_component": genus_list,
        "non_manifold_edges": nm_edges,
        "non_manifold_vertices": nm_verts,
        "manifold": nm_edges == 0 and nm_verts == 0,
        "closed": len(bnd) == 0,
        "consistently_oriented": oriented,
    }


# --------------------------------------------------------------------------- #
# 5. repair and remesh
# --------------------------------------------------------------------------- #

def _ms_arrays(ms: Any) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) float64 vertices and (m, 3) int64 faces of the current mesh of a pymeshlab MeshSet."""
    cm = ms.current_mesh()
    return (np.asarray(cm.vertex_matrix(), dtype=np.float64).copy(),
            np.asarray(cm.face_matrix(), dtype=np.int64).copy())


def _meshset(vertices: np.ndarray, faces: np.ndarray) -> Any:
    """A pymeshlab MeshSet holding (n, 3) ``vertices`` and (m, 3) ``faces``."""
    # Imported here: loading pymeshlab's plugins takes ~0.2 s and only this stage needs it.
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=np.ascontiguousarray(vertices, dtype=np.float64),
                               face_matrix=np.ascontiguousarray(faces, dtype=np.int32)))
    return ms


def _drop_duplicate_faces(faces: np.ndarray) -> tuple[np.ndarray, int]:
    """Faces without repeats: one copy of same-orientation repeats, none of opposite ones.

    Poisson emits zero-thickness membranes as pairs of oppositely oriented
    copies of the same triangles (where normals of two facing sheets
    disagree); keeping one copy, as pymeshlab's duplicate removal does,
    leaves a surface that cannot be oriented. Removing both opens a hole
    instead, which the hole filler may close.

    Returns:
        (kept faces, number of faces dropped).
    """
    if len(faces) == 0:
        return faces, 0
    srt = np.sort(faces, axis=1)
    base = np.int64(int(faces.max()) + 1)
    key = (srt[:, 0] * base + srt[:, 1]) * base + srt[:, 2] if base < 2 ** 21 else None
    if key is None:
        _, inv = np.unique(srt, axis=0, return_inverse=True)
    else:
        _, inv = np.unique(key, return_inverse=True)
    inv = inv.ravel()
    # Orientation parity: rotate each face so its smallest index comes first.
    r = np.argmin(faces, axis=1)
    rot = faces[np.arange(len(faces))[:, None], (r[:, None] + np.arange(3)) % 3]
    parity = (rot[:, 1] < rot[:, 2]).astype(np.int64)
    n_groups = int(inv.max()) + 1
    count = np.bincount(inv, minlength=n_groups)
    ones = np.bincount(inv, weights=parity, minlength=n_groups)
    mixed = (ones > 0) & (ones < count)
    first = np.zeros(len(faces), dtype=bool)
    first[np.unique(inv, return_index=True)[1]] = True
    keep = first & ~mixed[inv]
    return faces[keep], int(len(faces) - keep.sum())


def _clean_meshset(ms: Any) -> int:
    """Duplicates, null faces, unreferenced vertices, then non-manifold repair until stable.

    Returns the number of duplicate faces dropped.
    """
    ms.meshing_remove_duplicate_vertices()
    v, f = _ms_arrays(ms)
    f2, dropped = _drop_duplicate_faces(f)
    if dropped:
        _replace_mesh(ms, v, f2)
    ms.meshing_remove_null_faces()
    ms.meshing_remove_unreferenced_vertices()
    for _ in range(4):
        _, f = _ms_arrays(ms)
        if len(f) == 0:
            break
        if non_manifold_edge_count(f) == 0 and non_manifold_vertex_count(ms.current_mesh().vertex_number(), f) == 0:
            break
        ms.meshing_repair_non_manifold_edges(method="Remove Faces")
        ms.meshing_repair_non_manifold_vertices(vertdispratio=0.0)
        ms.meshing_remove_null_faces()
        ms.meshing_remove_unreferenced_vertices()
    return dropped


def _replace_mesh(ms: Any, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Swap the current mesh of ``ms`` for the given arrays."""
    import pymeshlab

    ms.clear()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=np.ascontiguousarray(vertices, dtype=np.float64),
                               face_matrix=np.ascontiguousarray(faces, dtype=np.int32)))


def _keep_largest(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """The largest component of a mesh, compacted, and the number of components dropped."""
    keep, n_comp = largest_component_faces(len(vertices), faces)
    v, f = remove_unreferenced_vertices(vertices, faces[keep])
    return v, f, max(0, n_comp - 1)


def repair_and_remesh(mesh: Mesh, *,
                      target_vertices: int = _REMESH.target_vertices,
                      method: str = _REMESH.method,
                      close_holes_max_edges: int | None = _REMESH.close_holes_max_edges,
                      close_holes_max_perimeter: float = _REMESH.close_holes_max_perimeter,
                      min_component_fraction: float = _REMESH.min_component_fraction,
                      tolerance: float = _REMESH.tolerance,
                      iterations: int = _REMESH.iterations) -> tuple[Mesh, dict[str, Any]]:
    """Clean a reconstructed mesh and remesh it to about ``target_vertices``.

    pymeshlab, in order: merge duplicate vertices; drop repeated faces (both
    copies when oppositely oriented: a Poisson membrane); remove zero-area
    faces and unreferenced vertices; repair non-manifold edges (removing faces) and
    vertices (splitting them); remove components with fewer than
    ``min_component_fraction`` of the faces; close holes; orient faces
    coherently and outward; then isotropic explicit remeshing with target
    edge ``e = sqrt(2 A / (sqrt(3) N))`` (a regular triangulation of area
    ``A`` with edge ``e`` has ``A / (sqrt(3)/4 e^2)`` faces and about half
    as many vertices), re-aimed from the reached count when it misses by more
    than 5%; or quadric edge collapse to the target (``method='decimate'``).
    Finally the clean-up is repeated and the largest component kept.
    Defaults: :class:`~scanmatch.options.RemeshOptions`.

    Args:
        mesh: input mesh (e.g. from :func:`reconstruct_mesh`).
        target_vertices: wanted vertex count ``N``.
        method: ``'isotropic'`` or ``'decimate'``.
        close_holes_max_edges: largest hole closed, in boundary edges. Default
            (None): holes whose perimeter is at most
            ``close_holes_max_perimeter * sqrt(A)`` (pinholes of trimming,
            not a missing sole).
        close_holes_max_perimeter: see above, relative to ``sqrt(area)``.
        min_component_fraction: smaller components are deleted.
        tolerance: allowed relative deviation from ``target_vertices``.
        iterations: isotropic remeshing iterations per attempt.

    Returns:
        ``(mesh, figures)``: a single connected manifold mesh with no
        unreferenced vertices, faces oriented coherently and outward where
        the surface is orientable (``topology_after['consistently_oriented']``),
        and ``|n - N| <= tolerance * N``. Figures: counts before/after, holes
        closed, components removed, edge length, attempts, topology after.

    Raises:
        InputError: (``repair: ...``) empty input, nothing left after repair,
            or the result fails :func:`~scanmatch.mesh.validate_mesh` or the
            target count.
    """
    t0 = time.perf_counter()
    if method not in _choices(RemeshOptions, "method"):
        raise InputError(f"repair: method must be {_one_of(_choices(RemeshOptions, 'method'))}, got {method!r}")
    if target_vertices < 100:
        raise InputError(f"repair: target_vertices must be at least 100, got {target_vertices}")
    v0 = np.asarray(mesh.vertices, dtype=np.float64)
    f0 = np.asarray(mesh.faces, dtype=np.int64)
    if len(f0) == 0 or len(v0) == 0:
        raise InputError(f"repair: {mesh.name} has no faces")
    if not np.isfinite(v0).all():
        raise InputError(f"repair: {mesh.name} has NaN or infinite vertex coordinates")
    if f0.min() < 0 or f0.max() >= len(v0):
        raise InputError(f"repair: {mesh.name} has face indices out of range")
    import pymeshlab

    before = topology_report(mesh)
    ms = _meshset(v0, f0)
    _clean_meshset(ms)
    v, f = _ms_arrays(ms)
    if len(f) == 0:
        raise InputError(f"repair: nothing left of {mesh.name} after removing degenerate faces")
    n_comp_clean = component_count(len(v), f)
    ms.meshing_remove_connected_component_by_face_number(
        mincomponentsize=max(1, int(min_component_fraction * len(f))), removeunref=True)
    v, f = _ms_arrays(ms)
    small_removed = n_comp_clean - component_count(len(v), f)
    holes_before = topology_report(Mesh(v, f))["boundary_loops"]
    area = float(face_areas(v, f).sum())
    mean_edge = float(np.linalg.norm(v[f[:, [1, 2, 0]]] - v[f], axis=2).mean())
    if close_holes_max_edges is None:
        max_edges = max(3, int(close_holes_max_perimeter * math.sqrt(area) / mean_edge))
    else:
        max_edges = int(close_holes_max_edges)
    if max_edges > 0 and holes_before:
        try:
            ms.meshing_close_holes(maxholesize=max_edges, selfintersection=False, refinehole=False)
        except pymeshlab.PyMeshLabException:
            pass  # a hole filler refusing a tricky rim is not fatal: the remesher copes
        _clean_meshset(ms)
    v, f = _ms_arrays(ms)
    holes_after_fill = topology_report(Mesh(v, f))["boundary_loops"]
    try:
        ms.meshing_re_orient_faces_coherently()
    except pymeshlab.PyMeshLabException:
        pass  # non-orientable leftovers: topology_after reports it
    v, f = _ms_arrays(ms)
    if outward_sign(v, f) < 0:
        ms.meshing_invert_face_orientation(forceflip=True)
    v, f = _ms_arrays(ms)
    area = float(face_areas(v, f).sum())
    if not area > 0:
        raise InputError(f"repair: {mesh.name} has zero area after repair")

    N = int(target_vertices)
    edge = math.sqrt(2.0 * area / (math.sqrt(3.0) * N))
    attempts: list[int] = []
    best: tuple[np.ndarray, np.ndarray, int] | None = None
    method_used = method
    if method == "decimate" and len(v) < N * (1 + tolerance / 2):
        method_used = "isotropic"  # collapse cannot add vertices
    face_target = len(f) * N / len(v)  # collapses keep the faces-per-vertex ratio
    best_edge = edge
    for _attempt in range(4):
        work = _meshset(v, f)
        if method_used == "isotropic":
            work.meshing_isotropic_explicit_remeshing(
                iterations=int(iterations), adaptive=False, targetlen=pymeshlab.PureValue(edge),
                featuredeg=60.0, checksurfdist=False)  # the distance check is 8x slower
        else:
            work.meshing_decimation_quadric_edge_collapse(
                targetfacenum=int(max(4, face_target)), qualitythr=0.3, preservenormal=True,
                preservetopology=True, optimalplacement=True, planarquadric=True, autoclean=True)
        _clean_meshset(work)
        rv, rf = _ms_arrays(work)
        rv, rf, dropped = _keep_largest(rv, rf)
        attempts.append(int(len(rv)))
        if best is None or abs(len(rv) - N) < abs(len(best[0]) - N):
            best, best_edge = (rv, rf, dropped), edge
        if abs(len(rv) - N) <= 0.05 * N or len(rv) == 0:
            break
        if len(attempts) > 1 and attempts[-1] == attempts[-2]:
            break  # the filter does not respond to the correction
        # Re-aim from the count reached: vertices ~ 1 / edge^2 ~ faces.
        edge *= math.sqrt(len(rv) / N)
        face_target *= N / len(rv)
    assert best is not None
    rv, rf, comps_removed = best
    if outward_sign(rv, rf) < 0:
        rf = rf[:, [0, 2, 1]]
    out = Mesh(vertices=rv, faces=rf, name=mesh.name)
    try:
        validate_mesh(out)
    except InputError as exc:
        raise InputError(f"repair: {exc}") from None
    topo = topology_report(out)
    if not topo["manifold"]:
        raise InputError(f"repair: {mesh.name} still has {topo['non_manifold_edges']} non-manifold "
                         f"edges and {topo['non_manifold_vertices']} non-manifold vertices")
    if abs(len(rv) - N) > tolerance * N:
        raise InputError(f"repair: remeshing {mesh.name} reached {len(rv)} vertices, more than "
                         f"{tolerance:.0%} from the target {N}")
    figures = {
        "method": method_used,
        "vertices_before": int(len(v0)),
        "faces_before": int(len(f0)),
        "components_before": int(before["components"]),
        "genus_before": before["genus"],
        "holes_before": int(holes_before),
        "holes_closed": int(max(0, holes_before - holes_after_fill)),
        "close_holes_max_edges": int(max_edges),
        "components_removed": int(small_removed + comps_removed),
        "target_edge_length": float(best_edge) if method_used == "isotropic" else None,
        "attempts": attempts,
        "vertices_after": int(len(rv)),
        "faces_after": int(len(rf)),
        "topology_after": topo,
        "seconds": round(time.perf_counter() - t0, 3),
    }
    return out, figures


# --------------------------------------------------------------------------- #
# 6. scan points to mesh vertices
# --------------------------------------------------------------------------- #

def point_to_vertex(points: np.ndarray, mesh_vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest mesh vertex of every point (scipy cKDTree).

    Composed with a mesh-to-template vertex map, this gives the template
    match of every scan point.

    Args:
        points: (p, 3) float; rows with NaN/inf get index -1 and distance inf.
        mesh_vertices: (n, 3) float, finite, n >= 1, same units as ``points``.

    Returns:
        ``(index (p,) int64, distance (p,) float)`` in the units of ``points``.

    Raises:
        InputError: (``point_to_vertex: ...``) bad shapes or no vertices.
    """
    pts = _as_points(points, "point_to_vertex")
    mv = _as_points(mesh_vertices, "point_to_vertex", "mesh vertices")
    if len(mv) == 0:
        raise InputError("point_to_vertex: the mesh has no vertices")
    if not np.isfinite(mv).all():
        raise InputError("point_to_vertex: mesh vertices contain NaN or infinite coordinates")
    index = np.full(len(pts), -1, dtype=np.int64)
    dist = np.full(len(pts), np.inf)
    ok = np.isfinite(pts).all(axis=1)
    if ok.any():
        d, i = cKDTree(mv).query(pts[ok])
        index[ok], dist[ok] = i, d
    return index, dist
