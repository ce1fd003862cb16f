"""Left/right self-map of a template: intrinsic symmetry detection.

The pipeline's mirror test and limb-swap repair need the template's
left/right self-map, which most users do not have. :func:`detect_symmetry`
finds it from the mesh alone, for a body in any pose.

Method (measured on FAUST_r and the generated humanoid; see the function's
docstring for the figures):

1. **Spectral start** (Ovsjanikov, Sun, Guibas 2008, "Global intrinsic
   symmetries of shapes"). For an intrinsic symmetry T, the self functional
   map ``C = Phi^T M Phi[T]`` is block diagonal in the Laplace-Beltrami
   eigenbasis: +-1 on simple eigenvalues, a small orthogonal block on
   near-repeated ones. Which eigenfunctions are even (+1) and which odd (-1)
   is read off mirror-invariant descriptors: wave kernel signatures (WKS,
   Aubry et al. 2011) are intrinsic, so a reflection leaves them unchanged,
   and every function of them is even; an odd eigenfunction is orthogonal to
   all of them. Per cluster of near-equal eigenvalues, the directions that
   the span of the descriptors holds are the even ones, the rest odd, which
   makes ``C = V diag(+-1) V^T`` without any exponential sign search, and
   handles the eigenvalue multiplicities that make a per-eigenvalue sign
   fragile. Odd directions are what make the map differ from the identity.
2. **Extrinsic candidates**: the reflection through each principal plane of
   the vertices, aligned to the shape by ICP (rigid, point-to-point). For a
   T- or A-pose body this is nearly the exact answer; for a posed body it
   is a poor start that the refinement may or may not rescue.
3. **Refinement** of every start by ZoomOut (Melzi et al. 2019) on the self
   map, the spectral size growing step by step; after each step ``C`` is
   replaced by the nearest symmetric orthogonal matrix with the signs of its
   eigenvalues (an exact involution ``C^2 = I``), so the iteration stays an
   orientation-reversing involution instead of drifting to the identity.
   The finalists are also sharpened by geodesic landmark coordinates
   (:func:`landmark_refinement`), exact on isometric poses, worse on
   stretched ones; both versions compete.
4. **Selection and quality**: every candidate is scored on held-out
   geodesic sources by its trimmed distortion, its involution residual, its
   orientation score (:func:`scanmatch.correspondence.orientation_scorer`,
   -1 for a mirror) and the share of the surface it leaves in place (a
   mirror fixes only its midline; maps that flip each limb about its own
   axis are nearly isometric and orientation-reversing too, but fix a third
   of the body). The best one is returned with its figure in [0, 1].

Measured on ten FAUST_r shapes (tr_reg_000, 011, ..., 099: ten people in ten
poses) against the given ``.sym.vts`` map: mean geodesic error 0.040
sqrt(area) (0.025-0.078 per shape), 80 % of the vertices within 0.05
sqrt(area) (50-92 %), ~2.8 s CPU per 5k-vertex shape. The generated body
(rest A-pose, hands-on-hips pose) comes out exact.

Pure numerical core: arrays in, arrays out, no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from .correspondence import farthest_point_sampling, nearest_rows, orientation_scorer
from .errors import InputError
from .evaluation import heat_distance_solver
from .laplacian import Eigenbasis, cotangent_laplacian, eigenbasis
from .mesh import Mesh, rigid_fit, surface_area, validate_mesh

__all__ = ["SymmetryResult", "detect_symmetry", "wave_kernel_signature", "mirror_invariant_descriptors",
           "parity_directions", "sign_hypotheses", "zoomout_involution", "reflection_candidate",
           "map_distortion", "symmetry_quality"]

#: Distortion scale of the quality figure, in units of sqrt(area): a map whose
#: mean geodesic distortion reaches this scores exp(-1) on that term. Good
#: symmetries of FAUST_r shapes distort by 0.005-0.009, smooth asymmetric
#: blobs (data_tools.shapes.bumpy_sphere) by 0.012-0.015.
DISTORTION_SCALE = 0.01
#: Involution residual scale of the quality figure, in units of sqrt(area).
INVOLUTION_SCALE = 0.02
#: Orientation score (negated) that earns the full orientation term: the
#: ground-truth mirror of a FAUST_r shape scores only -0.51..-0.58, since a
#: mirror's images of tiny test triangles are noisy at the vertex scale.
ORIENTATION_FULL = 0.5
#: Radius (units of sqrt(area)) within which a vertex counts as left in place.
FIXED_RADIUS = 0.03
#: Fixed share of the surface (at FIXED_RADIUS) that keeps the full term, and
#: the share that zeroes it. A mirror fixes only its midline band: 5-6 % of
#: the area on FAUST_r and the generated body at 0.03 sqrt(area). Maps that
#: flip each limb about its own axis but leave it in place (orientation
#: reversing and nearly isometric, since limbs are near-round tubes) fix
#: a third of the body or more, and the identity all of it.
FIXED_SHARE = (0.1, 0.3)


@dataclass
class SymmetryResult:
    """A detected left/right self-map and how much to trust it.

    Attributes:
        map: (n,) int64, vertex -> its mirror vertex.
        quality: in [0, 1]; the product of an isometry term
            ``exp(-distortion / DISTORTION_SCALE)``, an involution term
            ``exp(-involution / INVOLUTION_SCALE)``, an orientation term
            ``clip(-orientation / ORIENTATION_FULL, 0, 1)`` and a term that
            falls from 1 to 0 as the ``fixed`` share grows over FIXED_SHARE.
            Measured: 0.98-0.99 on the generated body (rest pose, hands on
            hips), 0.40-0.64 on FAUST_r shapes whose map is right (within
            0.05 sqrt(area)) for 83-92 % of the vertices, 0.03-0.14 where it
            is right for 50-74 %, under 0.25 on asymmetric blobs; 0 for the
            identity and other orientation-preserving maps. Refuse maps
            below about 0.3.
        distortion: trimmed mean |d(s, x) - d(T s, T x)| over held-out
            sources s and all vertices x (:func:`map_distortion`), divided by
            sqrt(area).
        involution: mean geodesic d(s, T(T(s))) over the sources, divided by
            sqrt(area).
        orientation: orientation score of the map in [-1, 1] (-1: reverses
            orientation everywhere, as a mirror must).
        fixed: share of the area the map leaves within FIXED_RADIUS of
            itself (:func:`fixed_share`); a mirror fixes only its midline.
        method: which candidate won: ``"spectral-<i>"`` (i-th parity
            pattern) or ``"reflection-<axis>"``, with ``"+zoomout"`` and
            ``"+landmarks"`` for the refinement stages it went through.
        candidates: quality of every candidate tried, by name.
    """

    map: np.ndarray
    quality: float
    distortion: float
    involution: float
    orientation: float
    fixed: float
    method: str
    candidates: dict[str, float] = field(default_factory=dict)


# --------------------------------------------------------------- descriptors

def wave_kernel_signature(basis: Eigenbasis, count: int = 100, sigma_factor: float = 7.0) -> np.ndarray:
    """Wave kernel signature (Aubry, Schlickewei, Cremers 2011), (n, count) float.

    ``WKS(x, e) = sum_i phi_i(x)^2 exp(-(e - log l_i)^2 / 2 sigma^2)``, each
    column normalised to unit sum; the constant eigenfunction is skipped.
    Being a function of the eigenvalues and squared eigenfunctions only, it
    is intrinsic and the same at a point and at its mirror image.

    Args:
        basis: eigenbasis with at least 3 eigenpairs.
        count: number of log-energies, evenly spread over [log l_1, log l_k].
        sigma_factor: Gaussian width in energy steps.
    """
    evals = np.maximum(basis.evals[1:], 1e-12)
    log_l = np.log(evals)
    energies = np.linspace(log_l[0], log_l[-1], count)
    sigma = sigma_factor * (energies[1] - energies[0]) if count > 1 else 1.0
    weights = np.exp(-((energies[None, :] - log_l[:, None]) ** 2) / (2.0 * sigma ** 2))
    wks = (basis.evecs[:, 1:] ** 2) @ weights
    return wks / np.maximum(wks.sum(axis=0, keepdims=True), 1e-300)


def _linear_gram(basis: Eigenbasis, descriptors: np.ndarray, k: int, rank_tol: float = 3e-3) -> np.ndarray:
    """``Phi_k^T M P Phi_k`` (k, k), P the M-orthogonal projector on the descriptors' span.

    The span's numerical rank is cut at ``rank_tol`` times the largest
    singular value: the descriptors are only nearly even (meshes and bodies
    are not exactly symmetric), and their tiny components are the odd noise.
    """
    sq = np.sqrt(basis.mass)[:, None]
    f = descriptors - (basis.mass @ descriptors) / basis.mass.sum()
    u, s, _ = np.linalg.svd(sq * f, full_matrices=False)
    coords = u[:, s > rank_tol * s[0]].T @ (sq * basis.evecs[:, :k])
    return coords.T @ coords


def _neighbour_gram(basis: Eigenbasis, descriptors: np.ndarray, k: int, neighbours: int = 50,
                    dims: int = 12) -> np.ndarray:
    """``Phi_k^T M R Phi_k`` (k, k), symmetrised, R the average over descriptor-space neighbours.

    A non-linear complement of :func:`_linear_gram`: a vertex's nearest
    neighbours in descriptor space lie around it and around its mirror
    image, so averaging over them keeps even functions and cancels odd
    ones, where a linear span may be too poor to hold every even mode.
    """
    z = (descriptors - descriptors.mean(axis=0)) / np.maximum(descriptors.std(axis=0), 1e-300)
    # The signatures are smooth in energy and time, hence strongly correlated: their
    # leading principal components keep the neighbourhoods and make the tree fast.
    u, s, _ = np.linalg.svd(z, full_matrices=False)
    z = u[:, :dims] * s[:dims]
    _, nbr = cKDTree(z).query(z, k=min(neighbours, len(z)))
    phi = basis.evecs[:, :k]
    averaged = phi[nbr].mean(axis=1)
    gram = phi.T @ (basis.mass[:, None] * averaged)
    return 0.5 * (gram + gram.T)


def mirror_invariant_descriptors(basis: Eigenbasis) -> np.ndarray:
    """Log wave and heat kernel signatures, (n, 140) float: intrinsic, hence even.

    Logarithms spread the signatures' orders of magnitude, which makes their
    linear span hold many more even modes than the raw values.
    """
    wks = wave_kernel_signature(basis, 100)
    l1 = max(float(basis.evals[1]), 1e-12)
    times = np.geomspace(0.02 / l1, 2.0 / l1, 40)
    hks = (basis.evecs ** 2) @ np.exp(-np.outer(basis.evals, times))
    return np.log(np.maximum(np.hstack([wks, hks]), 1e-300))


def eigen_clusters(evals: np.ndarray, relative_gap: float = 0.05, max_size: int = 3) -> list[np.ndarray]:
    """Consecutive runs of near-equal eigenvalues, as lists of indices.

    A new cluster starts where ``(l_{i+1} - l_i) / l_{i+1} >= relative_gap``
    or the current one holds ``max_size`` eigenvalues: on a body, left/right
    limb modes often come in near-degenerate pairs that mix arbitrarily, and
    then only the pair's span, not each eigenfunction, has a parity.
    """
    clusters = [[0]]
    for i in range(1, len(evals)):
        close = evals[i] > 0 and (evals[i] - evals[i - 1]) / evals[i] < relative_gap
        if close and len(clusters[-1]) < max_size and clusters[-1][0] != 0:
            clusters[-1].append(i)
        else:
            clusters.append([i])
    return [np.asarray(c) for c in clusters]


def parity_directions(basis: Eigenbasis, descriptors: np.ndarray, k: int,
                      relative_gap: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Candidate even/odd directions of the first ``k`` eigenfunctions, and their evenness.

    For each cluster of near-equal eigenvalues (:func:`eigen_clusters`) the
    mean of the two Gram matrices (:func:`_linear_gram`, :func:`_neighbour_gram`)
    restricted to the cluster is diagonalised: its eigenvalues are near 1 on
    even directions, near 0 on odd ones.

    Returns:
        directions: (k, k) float orthogonal, block diagonal, one direction per column.
        evenness: (k,) float in about [0, 1] per direction; the constant is 1.
    """
    gram = 0.5 * (_linear_gram(basis, descriptors, k) + _neighbour_gram(basis, descriptors, k))
    directions = np.zeros((k, k))
    evenness = np.zeros(k)
    for cluster in eigen_clusters(basis.evals[:k], relative_gap):
        g, V = np.linalg.eigh(gram[np.ix_(cluster, cluster)])
        directions[np.ix_(cluster, cluster)] = V
        evenness[cluster] = g
    evenness[0] = 1.0  # the constant function is even whatever the descriptors say
    return directions, evenness


def involution_from_signs(directions: np.ndarray, signs: np.ndarray) -> np.ndarray:
    """``C = V diag(signs) V^T`` (k, k): the self functional map with these parities."""
    return (directions * signs) @ directions.T


def sign_hypotheses(evenness: np.ndarray, flips: int = 4, threshold: float = 0.5) -> list[np.ndarray]:
    """Parity patterns worth refining: the thresholded one, then single and double flips
    of the ``flips`` directions nearest the threshold.

    Exhaustive sign search is exponential and mostly wasted: the clear
    directions are right; only a few ambiguous ones (evenness near the
    threshold) need a second opinion, which the refinement and the quality
    figure give. Patterns without any odd direction (the identity) are dropped.
    """
    base = np.where(evenness > threshold, 1.0, -1.0)
    base[0] = 1.0
    order = np.argsort(np.abs(evenness[1:] - threshold))[:flips] + 1
    patterns = [base]
    for i, a in enumerate(order):
        for b in [None, *order[i + 1:i + 2]]:
            p = base.copy()
            p[a] *= -1
            if b is not None:
                p[b] *= -1
            patterns.append(p)
    return [p for p in patterns if (p < 0).any()]


# ------------------------------------------------------------------ refinement

def nearest_involution(C: np.ndarray) -> np.ndarray:
    """The symmetric orthogonal matrix ``V sign(D) V^T`` nearest to ``(C + C^T) / 2``.

    For an isometric involution the self functional map is orthogonal and
    its own inverse, hence symmetric with eigenvalues +-1.
    """
    d, V = np.linalg.eigh(0.5 * (C + C.T))
    return (V * np.where(d >= 0, 1.0, -1.0)) @ V.T


def point_map(evecs: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Pointwise self map of a (k, k) self functional map: (n,) int64.

    ``Phi[T] ~ Phi C`` row by row, so ``T(x)`` is the vertex whose spectral
    embedding is nearest to ``Phi[x] C``.
    """
    k = C.shape[0]
    emb = evecs[:, :k]
    return nearest_rows(emb @ C, emb)[0]


def functional_map(basis: Eigenbasis, T: np.ndarray, k: int) -> np.ndarray:
    """``C = Phi_k^T M Phi_k[T]``, (k, k): the pull-back of the point map ``T``."""
    phi = basis.evecs[:, :k]
    return phi.T @ (basis.mass[:, None] * phi[T])


def zoomout_involution(basis: Eigenbasis, C0: np.ndarray, k_max: int, step: int = 4,
                       rows: np.ndarray | None = None) -> np.ndarray:
    """ZoomOut refinement (Melzi et al. 2019) of a self functional map, kept an involution.

    Alternates point map recovery and functional map estimation while the
    size grows from ``C0``'s to ``k_max``; each map is projected on the
    involutions (:func:`nearest_involution`), which keeps the odd part
    (orientation reversal) from fading into the identity.

    Args:
        basis: eigenbasis with at least ``k_max`` eigenpairs.
        C0: (k0, k0) float starting map.
        k_max: final size.
        step: growth per iteration.
        rows: optional (s,) int vertices whose images fit the maps (default
            all); a well-spread sample of ~1000 gives nearly the same map at a
            fraction of the nearest-neighbour cost, as in ZoomOut's paper.

    Returns:
        (k_max, k_max) float symmetric orthogonal map.
    """
    phi = basis.evecs
    rows = np.arange(len(phi)) if rows is None else np.asarray(rows)
    weight = np.sqrt(basis.mass[rows])[:, None]
    C = nearest_involution(C0)
    k = C.shape[0]
    while k < k_max:
        image = nearest_rows(phi[rows, :k] @ C, phi[:, :k])[0]
        k = min(k + step, k_max)
        # Mass-weighted least squares: on all rows this is exactly Phi^T M Phi[T].
        C = np.linalg.lstsq(weight * phi[rows, :k], weight * phi[image, :k], rcond=None)[0]
        C = nearest_involution(C)
    return C


def reflection_candidate(vertices: np.ndarray, axis: np.ndarray, iterations: int = 30,
                         rows: np.ndarray | None = None) -> np.ndarray:
    """Extrinsic mirror map: reflect through the plane normal to ``axis``, then ICP.

    The plane passes through the centroid. The reflected copy is rigidly
    aligned (Kabsch, point-to-point, nearest neighbours) to the original, so
    a body whose plane of symmetry is not exactly principal still lands on
    itself.

    Args:
        vertices: (n, 3) float.
        axis: (3,) float unit normal of the reflection plane.
        iterations: ICP iterations.
        rows: optional (s,) int well-spread vertices that drive the ICP
            (default all): the rigid fit needs few points, the final map
            takes every vertex.

    Returns:
        (n,) int64: each vertex -> the vertex nearest its aligned mirror image.
    """
    centre = vertices.mean(axis=0)
    x = vertices - centre
    mirrored = x - 2.0 * np.outer(x @ axis, axis)
    fit = mirrored if rows is None else mirrored[rows]
    tree = cKDTree(x)
    R, shift = np.eye(3), np.zeros(3)
    for _ in range(iterations):
        _, idx = tree.query(fit @ R + shift)
        new_R, new_shift = rigid_fit(fit, x[idx])
        converged = np.allclose(new_R, R, atol=1e-10) and np.allclose(new_shift, shift, atol=1e-10 * np.abs(x).max())
        R, shift = new_R, new_shift
        if converged:
            break
    return tree.query(mirrored @ R + shift)[1].astype(np.int64)


def landmark_refinement(source_rows: np.ndarray, image_rows: np.ndarray) -> np.ndarray:
    """Sharpen a self map with geodesic landmark coordinates: (n,) int64.

    An isometric involution T with sources s and images T s satisfies
    ``d(s, T x) = d(T s, x)`` and ``d(T s, T x) = d(s, x)``: the distances
    of ``T x`` to (sources, images) are those of x to (images, sources).
    So ``T x`` is the vertex whose landmark coordinates are nearest to x's
    swapped ones. Unlike a band-limited spectral map this is exact to the
    vertex on an isometry, and the swap makes the result an involution
    wherever the nearest neighbours are mutual.

    Args:
        source_rows: (s, n) float geodesics from the sources.
        image_rows: (s, n) float geodesics from the sources' current images.
    """
    own = np.hstack([source_rows.T, image_rows.T])
    swapped = np.hstack([image_rows.T, source_rows.T])
    return nearest_rows(swapped, own)[0]


# --------------------------------------------------------------------- quality

class _Geodesics:
    """Heat-method distance rows, computed once per source vertex and memoised."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        self._solver = heat_distance_solver(vertices, faces)
        self._rows: dict[int, np.ndarray] = {}

    def rows(self, sources: np.ndarray) -> np.ndarray:
        for s in np.unique(sources).tolist():
            if s not in self._rows:
                self._rows[s] = np.asarray(self._solver.compute_distance(int(s)), dtype=np.float64)
        return np.array([self._rows[int(s)] for s in sources])


#: Share of the worst-kept distances each source's distortion ignores: a hand
#: glued to a hip in a remeshed scan (or a self-contact) shortcuts geodesics
#: on one side only, and would otherwise dominate the mean.
DISTORTION_TRIM = 0.1


def map_distortion(source_rows: np.ndarray, image_rows: np.ndarray, T: np.ndarray,
                   columns: np.ndarray | None = None, trim: float = DISTORTION_TRIM) -> float:
    """Trimmed mean of |d(s, x) - d(T s, T x)| over sources s and vertices x.

    Args:
        source_rows: (s, n) float geodesics from the sources.
        image_rows: (s, n) float geodesics from the sources' images.
        T: (n,) int map, or (c,) images of ``columns``.
        columns: optional (c,) int vertices x to use (default all).
        trim: share of the largest differences dropped per source.

    Returns:
        The distortion, in the units of the geodesics.
    """
    cols = np.arange(source_rows.shape[1]) if columns is None else columns
    diff = np.abs(source_rows[:, cols] - image_rows[:, T])
    keep = max(1, int(np.ceil((1.0 - trim) * diff.shape[1])))
    return float(np.partition(diff, keep - 1, axis=1)[:, :keep].mean())


def fixed_share(source_rows: np.ndarray, T: np.ndarray, columns: np.ndarray | None = None,
                weights: np.ndarray | None = None, radius: float = 0.0) -> float:
    """Share of the surface that ``T`` leaves (nearly) in place.

    ``max_s |d(s, x) - d(s, T x)|`` is a lower bound on the geodesic
    ``d(x, T x)`` (triangle inequality) and, with well-spread sources, a
    tight one; x counts as fixed when it is below ``radius``. Geodesic, not
    Euclidean: thighs or arms that touch bring a point and its true mirror
    close in space.

    Args:
        source_rows: (s, n) float geodesics from the sources.
        T: (n,) int map, or (c,) images of ``columns``.
        columns: optional (c,) int vertices x (default all).
        weights: optional (c,) float areas of those vertices (default equal).
        radius: in the units of the geodesics.
    """
    cols = np.arange(source_rows.shape[1]) if columns is None else columns
    bound = np.abs(source_rows[:, cols] - source_rows[:, T]).max(axis=0)
    w = np.ones(len(cols)) if weights is None else np.asarray(weights, dtype=np.float64)
    return float(w[bound < radius].sum() / w.sum())


def symmetry_quality(distortion: float, involution: float, orientation: float, fixed: float) -> float:
    """Quality in [0, 1] of a self map from its four figures (see :class:`SymmetryResult`)."""
    iso = np.exp(-distortion / DISTORTION_SCALE)
    inv = np.exp(-involution / INVOLUTION_SCALE)
    orient = float(np.clip(-orientation / ORIENTATION_FULL, 0.0, 1.0))
    lo, hi = FIXED_SHARE
    moving = float(np.clip((hi - fixed) / (hi - lo), 0.0, 1.0))
    return float(np.clip(iso * inv * orient * moving, 0.0, 1.0))


# ---------------------------------------------------------------------- public

def _check_input(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(vertices)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise InputError(f"vertices must be an (n, 3) array, got shape {v.shape}")
    if not np.issubdtype(v.dtype, np.number) or np.issubdtype(v.dtype, np.complexfloating):
        raise InputError(f"vertices must be real numbers, got dtype {v.dtype}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise InputError(f"faces must be an (m, 3) array of triangles, got shape {f.shape}")
    if f.size and not np.issubdtype(f.dtype, np.integer):
        raise InputError(f"faces must hold integer vertex indices, got dtype {f.dtype}")
    mesh = Mesh(v, f, name="symmetry input")
    validate_mesh(mesh)  # finite, in range, positive area, no stray vertices, connected
    return mesh.vertices, mesh.faces


def detect_symmetry(vertices: np.ndarray, faces: np.ndarray, *, k: int = 60, k_start: int = 12,
                    k_screen: int = 30, samples: int = 1000, sources: int = 32, finalists: int = 3,
                    landmark_rounds: int = 2, basis: Eigenbasis | None = None) -> SymmetryResult:
    """Left/right self-map of a shape, intrinsic (any pose), with a quality figure.

    Candidates (see the module docstring): parity patterns of the first
    ``k_start`` eigenfunctions from mirror-invariant descriptors
    (:func:`sign_hypotheses`), and the ICP-aligned reflection through each of
    the three principal planes. Every start is refined by involution-kept
    ZoomOut on ``samples`` well-spread vertices to ``k_screen`` eigenfunctions
    and screened by geodesic distortion on those samples; the ``finalists``
    best go on to ``k`` and are scored in full (:func:`symmetry_quality`).
    The unrefined reflections compete too: on an extrinsically symmetric body
    (T/A-pose) they are exact to the vertex, where a spectral map is only
    exact to a vertex spacing or so.

    Args:
        vertices: (n, 3) float.
        faces: (m, 3) int, 0-based, consistently (outward) wound; the mesh
            must be connected, with every vertex in a face.
        k: eigenfunctions of the final map (more: finer map, slower).
        k_start: eigenfunctions whose parity the descriptors settle.
        k_screen: eigenfunctions of the screening stage.
        samples: vertices that fit the ZoomOut maps and screen candidates.
        sources: geodesic sources of the quality figures.
        finalists: candidates refined to ``k`` and scored in full.
        basis: optional precomputed eigenbasis of the cotangent Laplacian
            with at least ``k`` eigenpairs (e.g. the matcher's cached one).

    Returns:
        :class:`SymmetryResult`.

    Raises:
        InputError: malformed or degenerate mesh, too few vertices for ``k``,
            or inconsistent sizes.
    """
    v, f = _check_input(vertices, faces)
    n = len(v)
    if not 3 <= k_start <= k_screen <= k:
        raise InputError(f"need 3 <= k_start <= k_screen <= k, got {k_start}, {k_screen}, {k}")
    if basis is None:
        basis = eigenbasis(*cotangent_laplacian(v, f), k)  # raises InputError for too small meshes
    elif basis.k < k or basis.evecs.shape[0] != n:
        raise InputError(f"basis has {basis.k} eigenpairs on {basis.evecs.shape[0]} vertices, "
                         f"need {k} on {n}")
    phi = basis.evecs
    unit = np.sqrt(surface_area(v, f))
    geo = _Geodesics(v, f)
    rows = farthest_point_sampling(v, min(max(samples, sources), n))
    src = rows[:sources]  # farthest-point order: the first samples are themselves well spread
    source_rows = geo.rows(src)

    starts: dict[str, np.ndarray] = {}
    directions, evenness = parity_directions(basis, mirror_invariant_descriptors(basis), k_start)
    for i, signs in enumerate(sign_hypotheses(evenness)):
        starts[f"spectral-{i}"] = involution_from_signs(directions, signs)
    raw: dict[str, np.ndarray] = {}
    _, _, axes = np.linalg.svd(v - v.mean(axis=0), full_matrices=False)
    for i, axis in enumerate(axes):
        T = reflection_candidate(v, axis, rows=rows)
        raw[f"reflection-{i}"] = T
        starts[f"reflection-{i}"] = functional_map(basis, T, k_start)

    # Screening: every start to k_screen, judged on the samples only.
    screened = {}
    for name, C0 in starts.items():
        C = zoomout_involution(basis, C0, k_screen, rows=rows)
        image = nearest_rows(phi[rows, :k_screen] @ C, phi[:, :k_screen])[0]
        d = map_distortion(source_rows, geo.rows(image[:sources]), image, columns=rows) / unit
        fixed = fixed_share(source_rows, image, columns=rows, radius=FIXED_RADIUS * unit)
        # The orientation and involution terms need the full map; these two do not.
        screened[name] = (symmetry_quality(d, 0.0, -1.0, fixed), C)
    best = sorted(screened, key=lambda name: -screened[name][0])[:finalists]

    maps = dict(raw)
    for name in best:
        T = point_map(phi, zoomout_involution(basis, screened[name][1], k, rows=rows))
        maps[f"{name}+zoomout"] = T
        for _ in range(landmark_rounds):
            T = landmark_refinement(source_rows, geo.rows(T[src]))
        maps[f"{name}+zoomout+landmarks"] = T
    # The final figures use sources held out from the landmark refinement, which
    # fits distances from the first ones and would otherwise grade its own work.
    held = rows[sources:2 * sources] if len(rows) >= 2 * sources else src
    held_rows = geo.rows(held)
    orientation = orientation_scorer(v, f, v, f)
    scored = {}
    for name, T in maps.items():
        d = map_distortion(held_rows, geo.rows(T[held]), T) / unit
        inv = float(held_rows[np.arange(len(held)), T[T[held]]].mean()) / unit
        o = orientation(T)
        fixed = fixed_share(held_rows, T, weights=basis.mass, radius=FIXED_RADIUS * unit)
        scored[name] = (symmetry_quality(d, inv, o, fixed), d, inv, o, fixed)
    winner = max(scored, key=lambda name: scored[name][0])
    q, d, inv, o, fixed = scored[winner]
    return SymmetryResult(map=maps[winner].astype(np.int64), quality=q, distortion=d, involution=inv,
                          orientation=o, fixed=fixed, method=winner,
                          candidates={name: round(s[0], 4) for name, s in scored.items()})


def cached_symmetry(vertices: np.ndarray, faces: np.ndarray, cache_dir: Path | None = None) -> SymmetryResult:
    """:func:`detect_symmetry`, kept on disk by the mesh's content (a template is detected once).

    Args:
        cache_dir: folder of the cache (default: the eigenbasis cache's,
            ``$SCANMATCH_CACHE`` or ``~/.cache/scanmatch``).
    """
    import json

    from .io import atomic_write
    from .laplacian import default_cache_dir, mesh_hash

    path = Path(cache_dir or default_cache_dir()) / f"symmetry-{mesh_hash(vertices, faces, 'v1')}.npz"
    try:
        with np.load(path, allow_pickle=False) as data:
            return SymmetryResult(map=data["map"], **json.loads(str(data["figures"])))
    except (OSError, KeyError, ValueError, TypeError):  # absent or unreadable: detect again
        pass
    result = detect_symmetry(vertices, faces)
    figures = {k: getattr(result, k) for k in ("quality", "distortion", "involution", "orientation", "fixed",
                                               "method", "candidates")}
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_write(path, "wb") as fh:
            np.savez(fh, map=result.map, figures=np.array(json.dumps(figures, default=float)))
    except OSError:  # a read-only cache folder costs a detection next time, nothing more
        pass
    return result


# --------------------------------------------------------------- limbs of a symmetric shape

#: Where a limb starts, as a fraction of the side coordinate's maximum (:func:`symmetric_limbs`).
#: The coordinate grows from 0 on the midline along each side; a body's torso spans about a
#: quarter of its range (its half-width against a limb's length), so above about a third the set
#: falls apart into the limbs (arms and legs), and the seam between limb and torso is left to the
#: refinement that follows any repair.
LIMB_LEVEL = 0.35
#: Pieces smaller than this share of the vertices are not limbs (a finger tip, a stray bump).
LIMB_MIN_SHARE = 0.02


def side_coordinate(vertices: np.ndarray, faces: np.ndarray, symmetry: np.ndarray, seeds: int = 2,
                    samples: int = 128) -> np.ndarray:
    """A signed coordinate across the left/right symmetry: 0 on the midline, + on one side, - on the other.

    For a seed vertex s far from its mirror image T(s), ``d(x, T s) - d(x, s)``
    (edge-path distances) is positive on s's side, negative on the other and
    zero on the midline, for any pose, since only distances enter it. One seed
    separates the limbs it lies on best (a foot seed barely tells the hands
    apart), so ``seeds`` are combined: each next seed is the sample farthest
    from its own mirror and from the seeds chosen so far, each term is
    normalised to [-1, 1] and signed to agree with the first.

    Args:
        vertices: (n, 3) float; faces: (f, 3) int.
        symmetry: (n,) int the shape's left/right self-map.
        seeds: seed vertices combined.
        samples: about this many vertices are candidates for the seeds.

    Returns:
        (n,) float in [-1, 1].
    """
    from .mesh import edge_length_graph, graph_distances

    graph = edge_length_graph(vertices, faces)
    pool = np.arange(0, len(vertices), max(1, len(vertices) // samples))
    gap = graph_distances(graph, pool)[np.arange(len(pool)), symmetry[pool]]  # each sample to its mirror
    coordinate, chosen = np.zeros(len(vertices)), []
    for _ in range(seeds):
        spread = graph_distances(graph, np.array(chosen + [symmetry[c] for c in chosen]))[:, pool].min(axis=0) \
            if chosen else np.inf
        seed = int(pool[np.argmax(np.minimum(gap, spread))])
        pair = graph_distances(graph, np.array([seed, symmetry[seed]]))
        term = pair[1] - pair[0]
        term = np.where(np.isfinite(term), term, 0.0)
        if chosen and np.dot(np.sign(coordinate), term) < 0:
            term, seed = -term, int(symmetry[seed])
        coordinate += term / max(float(np.abs(term).max()), 1e-300)
        chosen.append(seed)
    return coordinate / seeds


def symmetric_limbs(vertices: np.ndarray, faces: np.ndarray, symmetry: np.ndarray,
                    level: float = LIMB_LEVEL) -> list[np.ndarray]:
    """The shape's limb pairs: the pieces far out on one side, each with its mirror piece.

    The vertices whose :func:`side_coordinate` exceeds ``level`` times its
    maximum fall apart into connected pieces, one per limb on that side (for
    a body, an arm and a leg); each is joined with its image under
    ``symmetry``, so a pair holds a limb and its mirror limb.

    Args:
        vertices: (n, 3) float; faces: (f, 3) int.
        symmetry: (n,) int the shape's left/right self-map.
        level: in (0, 1), see :data:`LIMB_LEVEL`.

    Returns:
        One (n,) bool mask per limb pair (both limbs), largest first; empty when
        no piece holds :data:`LIMB_MIN_SHARE` of the vertices.
    """
    from .mesh import connected_component_labels

    coordinate = side_coordinate(vertices, faces, symmetry)
    outer = coordinate > level * coordinate.max()
    kept = faces[outer[faces].all(axis=1)]
    _, labels = connected_component_labels(len(vertices), kept)
    pairs = []
    for piece in np.unique(labels[outer]):
        members = np.flatnonzero(outer & (labels == piece))
        if len(members) >= LIMB_MIN_SHARE * len(vertices):
            mask = np.zeros(len(vertices), dtype=bool)
            mask[members] = True
            mask[symmetry[members]] = True
            pairs.append(mask)
    return sorted(pairs, key=lambda m: -int(m.sum()))
