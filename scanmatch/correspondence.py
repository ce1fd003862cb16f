"""From a spectral solution to a point-wise map, and the paper's refinement.

Map recovery is a nearest-neighbour search in the aligned r-dimensional
spectral embedding: row x of ``Phi_M[:, :r]`` against rows of ``Psi_N Q``.
Refinement turns a sparse, well-spread subset of the current matches into
localised smooth functions (heat kernels, built directly in the spectral
domain, so no vertex-sized work is needed) and re-solves with them as the
data term. Arrays in, arrays out.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.spatial import cKDTree


def nearest_rows(query: np.ndarray, reference: np.ndarray, chunk: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """Euclidean nearest neighbour of each query row among reference rows.

    Up to 4e8 query x reference pairs (20k x 20k rows): brute force in
    float32 matrix products, so the cost is predictable whatever the
    alignment (a KD-tree in the embedding's 20-50 dimensions is faster on
    well-aligned embeddings but several times slower on poorly aligned ones,
    as SHREC'16 showed); float32 can only confuse near-ties, whose distances
    differ in the last digits float32 keeps. Beyond that: an exact KD-tree
    query.

    Args:
        query: (p, d) float.
        reference: (n, d) float.

    Returns:
        index (p,) int64 into reference, distance (p,) float.
    """
    if len(query) * len(reference) > 4e8:
        # Brute force is quadratic: on ~100k-vertex meshes the tree wins whatever the alignment.
        dist, idx = cKDTree(reference).query(query, k=1)
        return idx.astype(np.int64), dist
    ref32 = np.ascontiguousarray(reference, dtype=np.float32)
    half_sq = 0.5 * np.einsum("ij,ij->i", ref32, ref32)
    query32 = np.asarray(query, dtype=np.float32)
    idx = np.empty(len(query), dtype=np.int64)
    # Small chunks keep the (chunk, n) score block in cache; large ones spill it to memory.
    block = np.empty((min(chunk, len(query)), len(ref32)), dtype=np.float32)
    for start in range(0, len(query), chunk):
        qb = query32[start:start + chunk]
        scores = block[:len(qb)]
        np.matmul(qb, ref32.T, out=scores)
        np.subtract(half_sq, scores, out=scores)
        idx[start:start + len(qb)] = scores.argmin(axis=1)
    dist = np.linalg.norm(np.asarray(query, dtype=np.float64) - np.asarray(reference, dtype=np.float64)[idx], axis=1)
    return idx, dist


def spectral_map(phi_partial: np.ndarray, psi_full: np.ndarray, Q: np.ndarray,
                 rows: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Point-wise map from the partial to the full shape.

    Args:
        phi_partial: (p, k) float partial eigenvectors (only the first r used).
        psi_full: (n, k) float full eigenvectors.
        Q: (k, r) float solver output.
        rows: optional partial vertex subset to map (default all); the
            outputs then have its length.

    Returns:
        match (p,) int64 full-vertex index per partial vertex, and the
        embedding distance (p,) float of each match (a fit residual).
    """
    r = Q.shape[1]
    query = phi_partial[:, :r] if rows is None else phi_partial[rows, :r]
    return nearest_rows(query, psi_full @ Q)


def spectral_map_dense(phi_partial: np.ndarray, psi_full: np.ndarray, Q: np.ndarray, full_positions: np.ndarray,
                       reference: np.ndarray, candidates: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """:func:`spectral_map` for meshes too large to compare every pair: coarse, then local.

    Each part vertex is first matched among the ``reference`` full vertices
    (brute force), then among the ``candidates`` full vertices nearest in
    space to that coarse match. The aligned embedding varies smoothly over
    the surface, so its nearest row lies next to the coarse one; a single
    search of every full row costs a KD-tree in r dimensions minutes on
    ~100k-vertex meshes, where the unmatched part of the full shape, shrunk
    towards the origin of the embedding, crowds the tree.

    Args:
        phi_partial, psi_full, Q: as in :func:`spectral_map`.
        full_positions: (n, 3) float full-shape vertex positions.
        reference: (m,) int the full vertices of the coarse search.
        candidates: full vertices of each local search.

    Returns:
        match (p,) int64 and the embedding distance (p,) float of each match.
    """
    r = Q.shape[1]
    query = phi_partial[:, :r]
    embedded = psi_full @ Q
    coarse, _ = nearest_rows(query, embedded[reference])
    _, local = cKDTree(full_positions).query(full_positions[reference[coarse]], k=candidates)
    distance = np.linalg.norm(embedded[local] - query[:, None, :], axis=2)
    best = distance.argmin(axis=1)
    rows = np.arange(len(query))
    return local[rows, best].astype(np.int64), distance[rows, best]


def map_disagreement(images: np.ndarray) -> np.ndarray:
    """Mean distance between where every two candidate maps send the same samples.

    Args:
        images: (c, s, 3) float, where c candidate maps send the same s part
            samples on the full shape.

    Returns:
        (c, c) float, symmetric with a zero diagonal, in the units of ``images``.

    Raises:
        ValueError: empty or non-finite images.
    """
    images = np.asarray(images, dtype=np.float64)
    if images.ndim != 3 or images.shape[0] == 0 or images.shape[1] == 0 or not np.isfinite(images).all():
        raise ValueError(f"candidate images (map_disagreement, medoid_candidate) must be finite (c, s, 3) "
                         f"with c, s >= 1, got shape {images.shape}")
    c = len(images)
    disagreement = np.zeros((c, c))
    for a in range(c):
        for b in range(a + 1, c):
            disagreement[a, b] = disagreement[b, a] = np.linalg.norm(images[a] - images[b], axis=1).mean()
    return disagreement


def medoid_candidate(images: np.ndarray) -> int:
    """The candidate map that agrees best with the others (their medoid).

    Args:
        images: (c, s, 3) float, as for :func:`map_disagreement`.

    Returns:
        Index of the candidate with the least summed mean distance to the
        others: when most candidates agree, one of them, whatever the energy
        of a lone outlier (a part laid on its mirror image can score lower).
    """
    return int(np.argmin(map_disagreement(images).sum(axis=1)))


def farthest_point_sampling(points: np.ndarray, count: int, first: int = 0) -> np.ndarray:
    """Indices of ``count`` well-spread points (greedy farthest-point sampling).

    Args:
        points: (p, d) float, any embedding (3D positions work for a mesh).
        count: samples wanted (clipped to p).
        first: index of the first sample. The default, vertex 0, depends only
            on the vertex order, so the samples are invariant to rigid
            motions and scaling of ``points``.

    Returns:
        (count,) int64 indices into ``points``, in sampling order.
    """
    count = int(min(count, len(points)))
    if count <= 0:
        return np.zeros(0, dtype=np.int64)
    chosen = np.empty(count, dtype=np.int64)
    chosen[0] = first
    # Squared distances pick the same points and skip a square root per point and step;
    # one contiguous array per coordinate and preallocated buffers spare each step the
    # allocation of a (p, d) difference array (the same sums, in the same order).
    coords = np.ascontiguousarray(np.asarray(points, dtype=np.float64).T)  # (d, p)
    dist, step, scratch = np.empty(coords.shape[1]), np.empty(coords.shape[1]), np.empty(coords.shape[1])
    _squared_distances_to(coords, first, dist, scratch)
    for i in range(1, count):
        chosen[i] = int(np.argmax(dist))
        _squared_distances_to(coords, chosen[i], step, scratch)
        np.minimum(dist, step, out=dist)
    return chosen


def _squared_distances_to(coords: np.ndarray, index: int, out: np.ndarray, scratch: np.ndarray) -> None:
    """``out[j] = |x_j - x_index|^2`` for coordinates (d, p), summed axis by axis."""
    for axis, coord in enumerate(coords):
        np.subtract(coord, coord[index], out=scratch)
        if axis:
            np.multiply(scratch, scratch, out=scratch)
            out += scratch
        else:
            np.multiply(scratch, scratch, out=out)


def heat_kernel_coefficients(evecs: np.ndarray, evals: np.ndarray, centers: np.ndarray, t: float) -> np.ndarray:
    """Spectral coefficients of heat kernels ``k_t(x, c) = sum_i e^{-t l_i} phi_i(x) phi_i(c)``.

    Their coefficients in the (M-orthonormal) basis are ``e^{-t l_i} phi_i(c)``:
    localised smooth 'delta' functions at no vertex-sized cost.

    Args:
        evecs: (n, k) float.
        evals: (k,) float.
        centers: (c,) int vertex indices.
        t: diffusion time, in the units of 1/evals.

    Returns:
        (k, c) float coefficient matrix, columns scaled to unit norm.
    """
    coef = np.exp(-t * evals)[:, None] * evecs[centers].T
    return coef / np.maximum(np.linalg.norm(coef, axis=0, keepdims=True), 1e-300)


def select_anchors(sample_order: np.ndarray, sample_residual: np.ndarray, keep_best: float) -> np.ndarray:
    """Partial vertices whose matches become the next data term.

    ``sample_order`` is a fixed farthest-point sample of the part (computed
    once, so anchors do not jump between rounds or under tiny input
    perturbations); the samples whose match is among the worst-fitting
    ``1 - keep_best`` (largest embedding residual) are dropped.

    Args:
        sample_order: (s,) int partial vertex indices, well spread.
        sample_residual: (s,) float embedding distance of each sample's match.
        keep_best: fraction of matches trusted (reference code: ~0.9).

    Returns:
        (a,) int64 positions into ``sample_order`` of the trusted samples.
    """
    # A fixed count (not a threshold) so that candidates refined side by side
    # have data terms of the same size.
    count = max(1, int(np.ceil(keep_best * len(sample_order))))
    return np.sort(np.argsort(sample_residual, kind="stable")[:count])


def procrustes_stiefel(X: np.ndarray, Y: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """argmin over Q^T Q = I of sum_x w_x ||X[x] Q - Y[x]||^2: the polar factor of X^T W Y.

    Args:
        X: (p, k) float, Y: (p, r) float, weights: (p,) float.

    Returns:
        (k, r) float with orthonormal columns.
    """
    U, _, Vt = np.linalg.svd(X.T @ (weights[:, None] * Y), full_matrices=False)
    return U @ Vt


def orientation_scorer(part_vertices: np.ndarray, part_faces: np.ndarray, full_vertices: np.ndarray,
                       full_faces: np.ndarray, samples: int = 400, seed: int = 0) -> Callable[[np.ndarray], float]:
    """A function ``match -> score`` in [-1, 1]: how orientation-preserving a map is.

    Intrinsic quantities cannot tell a body from its mirror image: a
    left/right flip is as good as the true map for the spectral energy.
    Orientation can: small triangles spread over the part, wound
    counter-clockwise around the part's outward normal, are pushed through
    the map; on an orientation-preserving map their images wind
    counter-clockwise around the full shape's normal as well (+1), on a
    mirrored one clockwise (-1). The score is their mean. The triangles and
    normals are built once, so scoring many maps of the same shapes is cheap.

    Args:
        part_vertices: (p, 3) float; part_faces: (f, 3) int, outward wound.
        full_vertices: (n, 3) float; full_faces: (g, 3) int, outward wound.
        samples: about this many test triangles per 1/4 of the part's vertices.
    """
    return mean_orientation(orientation_signs(part_vertices, part_faces, full_vertices, full_faces, samples, seed)[1])


def mean_orientation(signs: Callable[[np.ndarray], np.ndarray]) -> Callable[[np.ndarray], float]:
    """The score ``match -> float`` in [-1, 1] of per-triangle ``signs`` (:func:`orientation_signs`): their mean."""
    def score(match: np.ndarray) -> float:
        values = signs(match)
        return float(values.mean()) if len(values) else 0.0

    return score


def orientation_signs(part_vertices: np.ndarray, part_faces: np.ndarray, full_vertices: np.ndarray,
                      full_faces: np.ndarray, samples: int = 400, seed: int = 0
                      ) -> tuple[np.ndarray, Callable[[np.ndarray], np.ndarray]]:
    """The test triangles of :func:`orientation_scorer`, one by one.

    Returns:
        ``anchors`` (t,) int, the part vertex each test triangle is built around, and a function
        ``match -> (t,)`` float: +1 where the triangle's image winds as it does, -1 where it is
        reversed, 0 where it cannot be told (a degenerate triangle or image).
    """
    from .mesh import vertex_normals

    part_n = vertex_normals(part_vertices, part_faces)
    full_n = vertex_normals(full_vertices, full_faces)
    centers = farthest_point_sampling(part_vertices, min(samples * 4, len(part_vertices)))
    _, nbr = cKDTree(part_vertices[centers]).query(part_vertices[centers], k=min(7, len(centers)))
    rng = np.random.default_rng(seed)
    pick = rng.integers(1, nbr.shape[1], size=(len(centers), 2))
    a = centers
    b, c = centers[nbr[np.arange(len(a)), pick[:, 0]]], centers[nbr[np.arange(len(a)), pick[:, 1]]]
    keep = b != c
    a, b, c = a[keep], b[keep], c[keep]
    pv, fv = part_vertices, full_vertices
    wind = np.einsum("ij,ij->i", np.cross(pv[b] - pv[a], pv[c] - pv[a]), part_n[a])
    b, c = np.where(wind > 0, b, c), np.where(wind > 0, c, b)
    usable = wind != 0

    def signs(match: np.ndarray) -> np.ndarray:
        ma, mb, mc = match[a], match[b], match[c]
        image = np.einsum("ij,ij->i", np.cross(fv[mb] - fv[ma], fv[mc] - fv[ma]),
                          full_n[ma] + full_n[mb] + full_n[mc])
        valid = usable & (ma != mb) & (mb != mc) & (ma != mc)
        return np.where(valid, np.sign(image), 0.0)

    return a, signs


def orientation_score(part_vertices: np.ndarray, part_faces: np.ndarray, full_vertices: np.ndarray,
                      full_faces: np.ndarray, match: np.ndarray, samples: int = 400, seed: int = 0) -> float:
    """How orientation-preserving one map is, in [-1, 1] (see :func:`orientation_scorer`)."""
    return orientation_scorer(part_vertices, part_faces, full_vertices, full_faces, samples, seed)(match)


def resolve_orientation(match: np.ndarray, symmetry: np.ndarray,
                        score: Callable[[np.ndarray], float]) -> tuple[np.ndarray, dict]:
    """Keep ``match`` or its whole-body mirror ``symmetry[match]``, whichever preserves orientation.

    Local swaps (one limb on its mirror limb) are :func:`repair_symmetric_swaps`'s job.

    Args:
        match: (p,) int full vertex per part vertex.
        symmetry: (n,) int the full shape's left/right self-map.
        score: the :func:`orientation_scorer` of the two shapes.

    Returns:
        The chosen (p,) map and figures for the report.
    """
    mirrored = symmetry[match]
    kept, flipped = score(match), score(mirrored)
    info = {"score": round(kept, 4), "mirrored_score": round(flipped, 4), "flipped": bool(flipped > kept)}
    return (mirrored if flipped > kept else match), info


def geodesic_distortion(part_distances: np.ndarray, full_distances: np.ndarray, match: np.ndarray) -> float:
    """Mean |d_M(s, x) - d_N(pi(s), pi(x))| over sources s and part vertices x.

    The classic isometry test, restricted to a few sources so it is cheap:
    a map with a swapped or folded limb stretches some distances a lot,
    the right map keeps them. Same length unit in, same unit out.

    Args:
        part_distances: (s, p) float geodesics on the part from s sources.
        full_distances: (s, n) float geodesics on the full shape from the
            sources' images.
        match: (p,) int the map (of the same p part vertices).
    """
    diff = np.abs(part_distances - full_distances[:, match])
    finite = np.isfinite(diff)  # disconnected pieces have infinite distances
    return float(diff[finite].mean()) if finite.any() else float("inf")


#: The orientation score a swap repair may give up (see :func:`repair_symmetric_swaps`).
ORIENTATION_SLACK = 0.1

#: A pair whose distance on the part is below this fraction of the distance between its images
#: looks like a topological shortcut (see :func:`shortcut_free_distortions`). Off (0, every pair
#: counts) in the swap repair: leaving such pairs out (0.5) helped on the TOPKIDS kids it was
#: chosen on and on a generated body with glued knees, but on the hold-out kids it let mirrors of
#: correctly mapped regions through, since a wrong mirror also compresses the pairs between the
#: mirrored region and its own side, and those were the evidence against it.
SHORTCUT_RATIO = 0.0


def shortcut_free_distortions(part_distances: np.ndarray, full_a: np.ndarray, match_a: np.ndarray,
                              full_b: np.ndarray, match_b: np.ndarray,
                              ratio: float) -> tuple[float, float]:
    """:func:`geodesic_distortion` of two maps over the same pairs: those neither shows as a shortcut.

    Touching parts glued together (a hand merged into the hip, knees fused)
    add surface, so they only ever shorten distances on the part: a pair
    whose part distance is far below the distance between its images
    (``d_M < ratio * d_N``) is the signature of such a glue, for any map
    that keeps the limbs apart on the template. Those pairs say more about
    the glue than about the map, and they tilt a comparison of two maps
    towards whichever lays the glued limbs closer together. Pairs that are
    stretched (holes, cuts) or mildly compressed (the evidence of a limb on
    its mirror limb, off by about a hip or shoulder width against limbs
    much longer) are kept. Both maps are measured over the pairs that
    neither shows as a shortcut, so the comparison is fair.

    Args:
        part_distances: (s, p) float geodesics on the part from s sources.
        full_a, full_b: (s, n) float geodesics on the full shape from the sources' images
            under each map.
        match_a, match_b: (p,) int the two maps.
        ratio: the shortcut threshold (0 keeps every pair).

    Returns:
        The two mean distortions (the inputs' unit); inf when no pair is left.
    """
    da, db = full_a[:, match_a], full_b[:, match_b]
    keep = np.isfinite(part_distances) & np.isfinite(da) & np.isfinite(db)
    if ratio > 0:  # (heat-method distances can dip just below 0: ratio 0 must keep every pair)
        keep &= (part_distances >= ratio * da) & (part_distances >= ratio * db)
    if not keep.any():
        return float("inf"), float("inf")
    return (float(np.abs(part_distances - da)[keep].mean()), float(np.abs(part_distances - db)[keep].mean()))


def repair_symmetric_swaps(part_vertices: np.ndarray, part_distances: np.ndarray, sources: np.ndarray,
                           full_distance_rows, match: np.ndarray, symmetry: np.ndarray,
                           granularities: tuple[int, ...] = (6, 12, 24, 48, 96),
                           orientation: Callable[[np.ndarray], float] | None = None,
                           orientation_slack: float = ORIENTATION_SLACK,
                           shortcut_ratio: float = SHORTCUT_RATIO) -> tuple[np.ndarray, dict]:
    """Undo limb swaps: mirror a region of the map wherever that lowers geodesic distortion.

    A body part laid on its mirror part (left leg on the right leg) keeps
    the map locally isometric and, if the limb is also turned about its
    axis, orientation-preserving; but distances from that limb to the rest
    of the body come out wrong by about the hip or shoulder width. The part
    is split into regions around farthest-point seeds (coarse to fine); a
    region's map is replaced by its mirror ``symmetry[match]`` when that
    lowers :func:`geodesic_distortion`. Regions holding most of the part are
    left alone: a global mirror is isometric, so only orientation can judge it.

    Nor may the regions add up to one: with ``orientation`` (an
    :func:`orientation_scorer`), a mirror is refused when it would leave the
    map's orientation score more than ``orientation_slack`` below the
    starting map's, the one the whole-body test chose. Mirroring a correctly
    mapped region reverses its triangles, so the score falls by about twice
    the region's share of them times the score; undoing a real swap leaves
    it about level or raises it. Without the floor, mirrors of correctly
    mapped regions can follow each other, each lowering the distortion a
    little, until the map is largely mirrored; on FAUST scans real repairs
    stayed well inside the slack while such a run fell far below it.

    A trial is compared with the current map over the pairs neither shows
    as a topological shortcut (:func:`shortcut_free_distortions` with
    ``shortcut_ratio``); by default every pair counts (see
    :data:`SHORTCUT_RATIO` for why).

    Args:
        part_vertices: (p, 3) float.
        part_distances: (s, p) float geodesics on the part from ``sources``.
        sources: (s,) int part vertices.
        full_distance_rows: callable (m,) int full vertices -> (m, n) geodesics.
        match: (p,) int current map.
        symmetry: (n,) int the full shape's left/right self-map.
        granularities: region counts tried, in order.
        orientation: optional ``match -> score`` of the same shapes.
        orientation_slack: the largest fall of that score allowed.
        shortcut_ratio: see :func:`shortcut_free_distortions` (0: every pair counts).

    Returns:
        The repaired (p,) map and figures (distortion before/after, regions
        mirrored, mirrors refused for orientation).
    """
    rows: dict[int, np.ndarray] = {}

    def source_rows(m: np.ndarray) -> np.ndarray:
        need = [int(v) for v in np.unique(m[sources]) if int(v) not in rows]
        if need:
            for v, row in zip(need, full_distance_rows(np.asarray(need))):
                rows[v] = row
        return np.array([rows[int(v)] for v in m[sources]])

    current = match.copy()
    current_rows = source_rows(current)
    before = geodesic_distortion(part_distances, current_rows, current)
    floor = orientation(current) - orientation_slack if orientation is not None else -np.inf
    mirrored = refused = 0
    for count in granularities:
        seeds = farthest_point_sampling(part_vertices, min(count, len(part_vertices)))
        _, region = cKDTree(part_vertices[seeds]).query(part_vertices)
        for patch in range(len(seeds)):
            inside = region == patch
            if inside.mean() > 0.4:  # a mirror of most of the body is the global test's call
                continue
            trial = current.copy()
            trial[inside] = symmetry[current[inside]]
            trial_rows = source_rows(trial)
            kept, value = shortcut_free_distortions(part_distances, current_rows, current, trial_rows, trial,
                                                    shortcut_ratio)
            if value < kept * 0.995:
                if orientation is not None and orientation(trial) < floor:
                    refused += 1
                    continue
                current, current_rows, mirrored = trial, trial_rows, mirrored + 1
    best = geodesic_distortion(part_distances, current_rows, current)
    return current, {"distortion_before": round(before, 6), "distortion_after": round(best, 6),
                     "regions_mirrored": mirrored, "mirrors_refused": refused}


def geodesic_cells(vertices: np.ndarray, faces: np.ndarray, count: int, graph=None) -> np.ndarray:
    """Geodesic Voronoi cells around ``count`` farthest-point seeds (edge-path distances).

    Args:
        vertices: (p, 3) float; faces: (f, 3) int.
        count: cells (clipped to p).
        graph: the mesh's :func:`~scanmatch.mesh.edge_length_graph` when the caller has it.

    Returns:
        (p,) int64 cell of each vertex in [0, count), -1 on pieces no seed reaches.
    """
    from scipy.sparse.csgraph import dijkstra

    from .mesh import edge_length_graph

    graph = edge_length_graph(vertices, faces) if graph is None else graph
    seeds = farthest_point_sampling(vertices, min(count, len(vertices)))
    _, _, nearest_seed = dijkstra(graph, directed=False, indices=seeds, min_only=True, return_predecessors=True)
    seed_region = np.full(len(vertices), -1, dtype=np.int64)
    seed_region[seeds] = np.arange(len(seeds))
    return np.where(nearest_seed >= 0, seed_region[np.maximum(nearest_seed, 0)], -1)


#: The most parts :func:`relabel_mirrored_parts` labels jointly: it tries every labelling,
#: 2^(parts - 1) of them, which stays well under a second at this count.
MAX_LABELLED_PARTS = 18


def relabel_mirrored_parts(part_vertices: np.ndarray, part_faces: np.ndarray, full_vertices: np.ndarray,
                           full_faces: np.ndarray, match: np.ndarray, symmetry: np.ndarray, parts: int = 18,
                           samples_per_part: int = 6,
                           orientation: Callable[[np.ndarray], float] | None = None,
                           orientation_slack: float = ORIENTATION_SLACK,
                           second_look: Callable[[np.ndarray, np.ndarray], bool] | None = None,
                           ) -> tuple[np.ndarray, dict]:
    """Choose, for all parts of the map at once, whether each lies on its own side or its mirror side.

    :func:`repair_symmetric_swaps` mirrors one region at a time, judged by
    distances from sources whose own images may be on the wrong side, so it
    cannot undo swaps that only make sense together (both arms, or a thigh
    and the shin below it). Here the part is cut into ``parts`` regions
    (geodesic Voronoi cells around farthest-point seeds) and every region
    gets a label, 0 (keep its map) or 1 (mirror it through ``symmetry``).
    The labels are chosen jointly: a pair of regions is consistent when the
    edge-path distances between their samples on the part equal the
    distances between the samples' (possibly mirrored) images on the full
    shape; a limb on the wrong side is off by about a hip or shoulder width
    against every region on the right side. All labellings are tried (the
    first region's label fixed: mirroring every region is a whole-body
    mirror, which distances cannot tell apart, so the orientation score
    chooses between the labelling and its complement).

    Args:
        part_vertices: (p, 3) float, part_faces: (f, 3) int - the part mesh.
        full_vertices: (n, 3) float, full_faces: (g, 3) int - the full shape.
        match: (p,) int full vertex per part vertex.
        symmetry: (n,) int the full shape's left/right self-map.
        parts: regions labelled (at most :data:`MAX_LABELLED_PARTS`).
        samples_per_part: samples per region the distances are measured between.
        orientation: optional ``match -> score`` (:func:`orientation_scorer`);
            a relabelling that lowers it by more than ``orientation_slack``
            below the starting map's is refused.
        orientation_slack: see ``orientation``.
        second_look: optional ``(match, relabelled) -> keep the relabelling?``, asked
            when the orientation test would refuse it. The test triangles span a few
            vertex spacings, where a solver's raw map of a thin limb is often not
            smooth, so their orientation is noise there; a caller that can refine both
            maps can judge them again once they are smooth.

    Returns:
        The relabelled (p,) map and figures: the mean inconsistency before
        and after (in units of sqrt(full area)), the fraction of part
        vertices mirrored, whether a relabelling was refused, and whether
        ``second_look`` kept one the orientation test refused.
    """
    from scipy.sparse.csgraph import dijkstra

    from .mesh import edge_length_graph, surface_area

    parts = int(min(parts, MAX_LABELLED_PARTS, len(part_vertices)))
    part_graph = edge_length_graph(part_vertices, part_faces)
    region = geodesic_cells(part_vertices, part_faces, parts, part_graph)

    samples, owner = [], []
    for r in range(parts):
        members = np.flatnonzero(region == r)
        picked = members[farthest_point_sampling(part_vertices[members], samples_per_part)]
        samples.append(picked)
        owner.append(np.full(len(picked), r))
    samples, owner = np.concatenate(samples), np.concatenate(owner)
    n = len(samples)
    part_d = dijkstra(part_graph, directed=False, indices=samples)[:, samples]
    images = np.concatenate([match[samples], symmetry[match[samples]]])
    full_d = dijkstra(edge_length_graph(full_vertices, full_faces), directed=False, indices=images)[:, images]
    unit = float(np.sqrt(surface_area(full_vertices, full_faces)))

    # pair_cost[i, j, a, b]: mean |d_part - d_full| between samples of regions i and j with labels a and b.
    one_hot = (owner[:, None] == np.arange(parts)[None, :]).astype(float)  # (n, parts)
    pair_cost = np.zeros((parts, parts, 2, 2))
    for a in (0, 1):
        for b in (0, 1):
            diff = np.abs(part_d - full_d[a * n:(a + 1) * n, b * n:(b + 1) * n]) / unit
            finite = np.isfinite(diff)
            sums = one_hot.T @ np.where(finite, diff, 0.0) @ one_hot
            counts = one_hot.T @ finite.astype(float) @ one_hot
            pair_cost[:, :, a, b] = np.where(counts > 0, sums / np.maximum(counts, 1), 0.0)

    labellings = ((np.arange(2 ** (parts - 1))[:, None] >> np.arange(parts - 1)[None, :]) & 1).astype(np.int8)
    labellings = np.concatenate([np.zeros((len(labellings), 1), np.int8), labellings], axis=1)
    cost = np.zeros(len(labellings))
    for i in range(parts):
        for j in range(i + 1, parts):
            cost += pair_cost[i, j][labellings[:, i], labellings[:, j]]
    pairs = parts * (parts - 1) / 2
    best = int(np.argmin(cost))
    figures = {"inconsistency_before": round(float(cost[0]) / pairs, 6),
               "inconsistency_after": round(float(cost[0]) / pairs, 6), "mirrored_fraction": 0.0,
               "relabelling_refused": False}
    if best == 0 or cost[best] >= cost[0] * 0.995:
        return match, figures
    flipped = np.isin(region, np.flatnonzero(labellings[best] == 1))
    relabelled = match.copy()
    relabelled[flipped] = symmetry[match[flipped]]
    if orientation is not None:
        complement = match.copy()
        kept = (~flipped) & (region >= 0)
        complement[kept] = symmetry[match[kept]]
        start, score, complement_score = orientation(match), orientation(relabelled), orientation(complement)
        if complement_score > score:
            relabelled, flipped, score = complement, kept, complement_score
        if score < start - orientation_slack:
            if second_look is None or not second_look(match, relabelled):
                figures["relabelling_refused"] = True
                return match, figures
            figures["kept_on_second_look"] = True
    figures["inconsistency_after"] = round(float(cost[best]) / pairs, 6)
    figures["mirrored_fraction"] = round(float(flipped.mean()), 4)
    return relabelled, figures


#: A cell of the part is mirrored in place when its own test triangles come out reversed on average
#: by more than this (a right map's cells score about +0.7 to +0.9), and only if mirroring it makes
#: them come out right by as much.
REVERSED_CELL = 0.5
#: ... and only a cell holding at least this many test triangles is judged (fewer are noise).
REVERSED_CELL_TRIANGLES = 20
#: A cell is mirrored *in place* when mirroring moves the centroid of its images by less than this
#: many times their spread (root-mean-square distance from that centroid): a region on the symmetry
#: plane swaps its sides and stays where it is, while one off the plane moves across the body.
IN_PLACE_SHIFT = 1.0
#: A cell mirrored in place is kept mirrored when its triangles then come out right by more than
#: this on average (more of them right than wrong), not :data:`REVERSED_CELL`: in place, the
#: orientation is the only evidence between the two, and on the plane the template's symmetry map
#: is least exact (a face's left and right are not mirror images vertex for vertex), so a head
#: mirrored back comes out less clearly right than a limb does.
REVERSED_CELL_IN_PLACE = 0.0


def mirror_reversed_cells(cells: np.ndarray, anchors: np.ndarray, signs: Callable[[np.ndarray], np.ndarray],
                          match: np.ndarray, symmetry: np.ndarray,
                          accept: Callable[[np.ndarray, np.ndarray], bool] | None = None,
                          full_positions: np.ndarray | None = None) -> tuple[np.ndarray, dict]:
    """Mirror, cell by cell, the regions of a map whose own surface is laid on its mirror image.

    A region on the symmetry plane (the head, the middle of the torso)
    mirrored through the full shape's symmetry stays where it is: its
    distances to the rest of the body change by less than its own width, so
    on a real map (another person's body, a noisy scan) the distance tests
    of the swap repair and the joint relabelling miss it, and it is too
    small a share of the test triangles to move the whole map's orientation
    score. Its own test triangles do see it: their images
    wind the wrong way. So each cell whose triangles come out reversed (mean
    below -:data:`REVERSED_CELL`) is mirrored, and kept mirrored only if its
    triangles then come out right (above +:data:`REVERSED_CELL`, or above
    :data:`REVERSED_CELL_IN_PLACE` for a cell mirrored in place, see
    :data:`IN_PLACE_SHIFT`, when ``full_positions`` are given) and ``accept``
    agrees.

    Args:
        cells: (p,) int cell per part vertex (:func:`geodesic_cells`; -1: none).
        anchors: (t,) int the part vertex of each test triangle; signs: ``match -> (t,)``
            their orientations (both from :func:`orientation_signs`).
        match: (p,) int full vertex per part vertex.
        symmetry: (n,) int the full shape's left/right self-map.
        accept: optional ``(match, mirrored) -> keep?`` for each cell's change (the caller's
            distortion test: a mirrored cell off the symmetry plane moves to the other side).
        full_positions: optional (n, 3) float the full shape's vertices, to tell the cells
            mirrored in place; without them every cell needs +:data:`REVERSED_CELL`.

    Returns:
        The (p,) map and figures: the cells tested, those of them in place, and the fraction of
        part vertices mirrored.
    """
    out = np.array(match, copy=True)
    anchor_cell = cells[anchors]
    before = signs(out)
    mirrored = np.zeros(len(out), dtype=bool)
    reversed_cells = in_place_cells = 0
    for cell in np.unique(anchor_cell[anchor_cell >= 0]):
        own = anchor_cell == cell
        if own.sum() < REVERSED_CELL_TRIANGLES or before[own].mean() >= -REVERSED_CELL:
            continue
        reversed_cells += 1
        trial = out.copy()
        members = cells == cell
        trial[members] = symmetry[out[members]]
        in_place = full_positions is not None and mirrored_in_place(full_positions[out[members]],
                                                                     full_positions[trial[members]])
        in_place_cells += int(in_place)
        needed = REVERSED_CELL_IN_PLACE if in_place else REVERSED_CELL
        if signs(trial)[own].mean() > needed and (accept is None or accept(out, trial)):
            out, mirrored = trial, mirrored | members
    return out, {"reversed_cells": reversed_cells, "in_place_cells": in_place_cells,
                 "mirrored_fraction": round(float(mirrored.mean()), 4)}


def mirrored_in_place(images: np.ndarray, mirrored_images: np.ndarray) -> bool:
    """Whether a region's (m, 3) images and their (m, 3) mirror images lie in one place: the
    centroid moves by less than :data:`IN_PLACE_SHIFT` times the images' spread."""
    centre = images.mean(axis=0)
    spread = float(np.sqrt(np.mean(np.sum((images - centre) ** 2, axis=1))))
    return bool(np.linalg.norm(mirrored_images.mean(axis=0) - centre) < IN_PLACE_SHIFT * spread)


#: A limb-swap hypothesis mirrors the cells of the part most of whose vertices map into the limb
#: pair: whole cells, so the seam between limb and torso is carried along with the limb.
LIMB_CELL_SHARE = 0.5


def limb_swap_candidates(cells: np.ndarray, match: np.ndarray, limb_pairs: list[np.ndarray]) -> list[np.ndarray]:
    """Part vertices to mirror for each hypothesis "this limb pair lies on the wrong side, both limbs together".

    Two swapped limbs (both legs on each other, the lower body laid turned
    under a right upper body) are what region-by-region repairs cannot undo:
    mirroring one limb alone puts both on the same side, and before a
    refinement the distances of a swapped-and-turned limb are no better on
    its own side than on the mirror side. A hypothesis names the cells of
    the part that the map lays mostly on one limb pair of the template.

    Args:
        cells: (p,) int cell of each part vertex (:func:`geodesic_cells`; -1 none).
        match: (p,) int full vertex per part vertex.
        limb_pairs: (n,) bool masks of the full shape, one per limb pair
            (:func:`scanmatch.symmetry.symmetric_limbs`).

    Returns:
        One (p,) bool mask per limb pair that the map reaches (distinct, non-empty).
    """
    count = int(cells.max()) + 1 if len(cells) else 0
    sizes = np.bincount(cells[cells >= 0], minlength=count)
    out: list[np.ndarray] = []
    for pair in limb_pairs:
        hits = np.bincount(cells[cells >= 0], weights=pair[match][cells >= 0].astype(float), minlength=count)
        chosen = np.flatnonzero(hits > LIMB_CELL_SHARE * np.maximum(sizes, 1))
        mask = np.isin(cells, chosen)
        if mask.any() and not any(np.array_equal(mask, m) for m in out):
            out.append(mask)
    return out
