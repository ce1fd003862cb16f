"""SHOT local shape descriptors (Tombari, Salti, Di Stefano, ECCV 2010).

"Unique Signatures of Histograms for Local Surface Description": for every
vertex, a local reference frame (LRF) is built from the neighbours within a
radius ``R``; the support sphere is split into 32 sectors (8 azimuth x 2
elevation x 2 radial) and each sector holds an 11-bin histogram of
``cos(angle(neighbour normal, LRF z))``. The 352-vector is L2-normalised.

Vectorised over flat (point, neighbour) pair lists: one KD-tree query per
chunk of points, then ``np.bincount`` for every per-point sum. No Python loop
runs over points, only over chunks of points.

Layout of a descriptor row (as in PCL's ``SHOTEstimation``)::

    row[(azimuth * 4 + radial * 2 + elevation) * 11 + cos_bin]

with ``azimuth`` in 0..7 (sector k spans ``[-pi + k*pi/4, -pi + (k+1)*pi/4]``
around the LRF z axis, measured from x), ``radial`` 1 for ``d > R/2``,
``elevation`` 1 for a positive LRF z coordinate, and ``cos_bin`` 0..10 with
bin centres at ``cos = -1 + k/5``.

Interpolation follows PCL/the authors' code, which is *additive*, not a
product of weights: each neighbour votes along each of the four dimensions
separately with linear weights ``1 - |t|`` for its own bin and ``|t|`` for the
nearest adjacent bin (``t`` = offset from its bin centre in bin widths); all
four own-bin weights go to the one own cell, the adjacent-bin weights go to
the cell that differs in that dimension only. Azimuth wraps around; radius and
elevation do not, so beyond the outermost/innermost bin centres the remainder
is dropped (as PCL does). One deliberate difference from PCL: PCL wraps the
cosine neighbour modulo 10, sending part of the vote for ``cos`` in (0.8,
0.9) to the ``cos = -1`` bin (a bug: cosine is not periodic); here the
neighbour bin is simply the adjacent one (bins 0..10, never out of range).
A second one: LRF sign ties are broken by a weighted projection sum instead
of PCL's 5 neighbours around the median distance (see ``shot_lrf``).

The cosine bins use the normals' orientation: both shapes of a match need
consistently oriented (e.g. outward) normals, or the histograms mirror.

Degenerate points: a vertex with fewer than ``min_neighbors`` neighbours
(other than coincident points) within ``R`` has no reliable LRF. Its row is
all zeros, and ``return_valid=True`` returns the ``(n,) bool`` mask of valid
rows. Every valid row has unit norm, so ``np.any(desc, axis=1)`` recovers the
mask too.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from .errors import InputError
from .mesh import carry, decimate, surface_area, vertex_areas, vertex_normals

N_AZIMUTH = 8
N_ELEVATION = 2
N_RADIAL = 2
N_SECTORS = N_AZIMUTH * N_ELEVATION * N_RADIAL  # 32
N_COS_BINS = 11
SHOT_DIM = N_SECTORS * N_COS_BINS  # 352

#: Default support radius, as a fraction of sqrt(surface area).
DEFAULT_RELATIVE_RADIUS = 0.04
#: Default minimum support radius, in mean vertex spacings sqrt(area / n).
#: A disc of radius 4 spacings holds about pi * 4**2 ~ 50 vertices; it makes
#: 10k-vertex meshes use 0.04 sqrt(A) and coarser ones more (5k: 0.057,
#: 2.5k: 0.08), so the histograms never starve on low-resolution shapes.
DEFAULT_SPACING_FACTOR = 4.0

# Pairs per chunk: small enough that the ~30 per-pair temporaries stay in
# cache and are recycled by the allocator (measured ~2x faster than one big
# chunk on 10k vertices), large enough to amortise the per-chunk overhead.
_CHUNK_PAIRS = 1 << 15


class LocalFrames(NamedTuple):
    """SHOT local reference frames of a point set.

    Attributes:
        frames: (n, 3, 3) float, rows are the unit x, y, z axes (right-handed,
            ``y = z x x``); NaN for invalid points.
        eigenvalues: (n, 3) float, weighted covariance eigenvalues in
            decreasing order (x, y, z); NaN for invalid points. Near-equal
            values mean an ill-defined (rotation-unstable) frame.
        valid: (n,) bool, at least ``min_neighbors`` neighbours.
    """

    frames: np.ndarray
    eigenvalues: np.ndarray
    valid: np.ndarray


# ---------------------------------------------------------------- validation

def _check_vertices(vertices: np.ndarray) -> np.ndarray:
    v = np.asarray(vertices)
    if v.ndim != 2 or v.shape[1] != 3:
        raise InputError(f"vertices must be an (n, 3) array, got shape {v.shape}")
    if len(v) == 0:
        raise InputError("vertices is empty")
    if not np.issubdtype(v.dtype, np.number) or np.issubdtype(v.dtype, np.complexfloating):
        raise InputError(f"vertices must be real numbers, got dtype {v.dtype}")
    v = np.ascontiguousarray(v, dtype=np.float64)
    if not np.isfinite(v).all():
        bad = int((~np.isfinite(v)).any(axis=1).sum())
        raise InputError(f"{bad} vertices have NaN or infinite coordinates")
    return v


def _check_faces(faces: np.ndarray | None, n_vertices: int) -> np.ndarray:
    if faces is None:
        raise InputError("faces are required to compute vertex normals (or pass normals=)")
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise InputError(f"faces must be a non-empty (m, 3) array, got shape {f.shape}")
    if not np.issubdtype(f.dtype, np.integer):
        if not np.issubdtype(f.dtype, np.floating) or not np.all(f == np.round(f)):
            raise InputError(f"faces must hold integer vertex indices, got dtype {f.dtype}")
    f = f.astype(np.int64)
    if f.min() < 0 or f.max() >= n_vertices:
        raise InputError(f"face indices span [{f.min()}, {f.max()}] but there are "
                         f"{n_vertices} vertices (wrong index base?)")
    return f


def _check_radius(radius: float) -> float:
    try:
        r = float(radius)
    except (TypeError, ValueError):
        raise ValueError(f"radius must be a number, got {radius!r}") from None
    if not np.isfinite(r) or r <= 0:
        raise ValueError(f"radius must be finite and > 0, got {radius!r}")
    return r


def _check_min_neighbors(min_neighbors: int) -> int:
    if isinstance(min_neighbors, bool) or int(min_neighbors) != min_neighbors:
        raise ValueError(f"min_neighbors must be an integer, got {min_neighbors!r}")
    if min_neighbors < 2:
        # One neighbour gives a rank-1 covariance: y and z would be arbitrary.
        raise ValueError(f"min_neighbors must be >= 2, got {min_neighbors}")
    return int(min_neighbors)


def _unit_normals(vertices: np.ndarray, faces: np.ndarray | None,
                  normals: np.ndarray | None) -> np.ndarray:
    """(n, 3) unit normals; zero rows where no normal exists."""
    if normals is None:
        return vertex_normals(vertices, _check_faces(faces, len(vertices)))
    nrm = np.asarray(normals, dtype=np.float64)
    if nrm.shape != vertices.shape:
        raise InputError(f"normals must have shape {vertices.shape}, got {nrm.shape}")
    if not np.isfinite(nrm).all():
        raise InputError("normals contain NaN or infinite values")
    length = np.linalg.norm(nrm, axis=1, keepdims=True)
    return np.divide(nrm, length, out=np.zeros_like(nrm), where=length > 0)


def _check_point_weights(point_weights: np.ndarray | None, n: int) -> np.ndarray | None:
    if point_weights is None:
        return None
    w = np.asarray(point_weights, dtype=np.float64)
    if w.shape != (n,) or not np.isfinite(w).all() or (w < 0).any():
        raise InputError(f"point_weights must be ({n},) finite and >= 0, got shape {w.shape}")
    return w


# ------------------------------------------------------------------ radius

def shot_radius(vertices: np.ndarray, faces: np.ndarray, relative: float | None = None, *,
                reference_area: float | None = None,
                spacing_factor: float = DEFAULT_SPACING_FACTOR) -> float:
    """Absolute SHOT support radius scaled with the shape and its resolution.

    ``R = max(relative * sqrt(A_ref), spacing_factor * sqrt(A / n))``

    where ``A_ref`` is ``reference_area`` (default: this mesh's area ``A``)
    and ``sqrt(A / n)`` is the mean vertex spacing of *this* mesh (``n``
    vertices). The first term makes the radius a fixed fraction of the shape;
    the second keeps enough vertices (~``pi * spacing_factor**2``) in the
    support on coarse meshes. With the defaults (0.04, 4.0): 10k vertices give
    0.04 sqrt(A), 5k give 0.057 sqrt(A), 2.5k give 0.08 sqrt(A).

    For a partial shape matched against a full one, pass the full shape's
    area as ``reference_area`` so both radii measure the same physical size
    (the resolution term still uses the partial mesh's own spacing). To force
    identical radii, compute the radius on the full shape and use it for both.

    Args:
        vertices: (n, 3) float.
        faces: (m, 3) int, 0-based.
        relative: fraction of ``sqrt(A_ref)``; default 0.04.
        reference_area: area defining the shape scale (squared units of
            ``vertices``); default this mesh's surface area.
        spacing_factor: minimum radius in vertex spacings; 0 disables it.

    Returns:
        The radius, in the units of ``vertices``.
    """
    v = _check_vertices(vertices)
    f = _check_faces(faces, len(v))
    rel = DEFAULT_RELATIVE_RADIUS if relative is None else float(relative)
    if not np.isfinite(rel) or rel <= 0:
        raise ValueError(f"relative must be finite and > 0, got {relative!r}")
    if not np.isfinite(spacing_factor) or spacing_factor < 0:
        raise ValueError(f"spacing_factor must be finite and >= 0, got {spacing_factor!r}")
    area = surface_area(v, f)
    if not area > 0:
        raise InputError("mesh has zero surface area")
    if reference_area is None:
        ref = area
    else:
        ref = float(reference_area)
        if not np.isfinite(ref) or ref <= 0:
            raise ValueError(f"reference_area must be finite and > 0, got {reference_area!r}")
    return float(max(rel * np.sqrt(ref), spacing_factor * np.sqrt(area / len(v))))


# ------------------------------------------------------------ neighbourhoods

def _pair_chunks(vertices: np.ndarray, radius: float,
                 chunk_pairs: int = _CHUNK_PAIRS) -> Iterator[tuple[int, int, np.ndarray, np.ndarray, np.ndarray]]:
    """Yield ``(start, stop, i, j, d)``: all pairs with ``0 < |v_i - v_j| <= radius``.

    ``i`` is local to the chunk of points ``[start, stop)``, ``j`` global.
    Coincident points (``d == 0``, the point itself included) are dropped, as
    in PCL. ``sparse_distance_matrix`` between two trees is the fastest
    flat-pair query scipy offers (~3x faster than ``query_ball_point`` lists).
    """
    n = len(vertices)
    tree = cKDTree(vertices)
    # Chunk size from the neighbour count of an evenly spaced sample.
    sample = vertices[:: max(1, n // 256)]
    mean_count = max(1.0, float(tree.query_ball_point(sample, radius, return_length=True).mean()))
    chunk = int(np.clip(chunk_pairs / mean_count, 64, 1 << 15))
    for start in range(0, n, chunk):
        stop = min(start + chunk, n)
        sub = tree if (start == 0 and stop == n) else cKDTree(vertices[start:stop])
        s = sub.sparse_distance_matrix(tree, radius, output_type="ndarray")
        keep = s["v"] > 0
        yield (start, stop, s["i"][keep].astype(np.int64), s["j"][keep].astype(np.int64),
               s["v"][keep])


def _rows_of(a: np.ndarray, index: np.ndarray) -> np.ndarray:
    """``a[index]`` for a narrow (n, 3) array: ``np.take`` copies such rows ~6x faster
    than fancy indexing does (numpy 2.4; the same values)."""
    return np.take(a, index, axis=0)


def _lrf(diff: np.ndarray, d: np.ndarray, i: np.ndarray, m: int, radius: float,
         min_neighbors: int, pair_weight: np.ndarray | None = None,
         ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """SHOT LRF of ``m`` points from their pairs.

    ``diff`` (p, 3) = neighbour - centre, ``d`` (p,) its length, ``i`` (p,)
    the centre (0..m-1). Returns frames (m, 3, 3) (rows x, y, z), eigenvalues
    (m, 3) decreasing, valid (m,) and, for reuse by the histogram, the
    pairs' local x and z coordinates (p,). ``pair_weight`` (p,): the
    neighbour's surface share (None: every neighbour counts 1).
    """
    w = radius - d  # closer neighbours weigh more; 0 at the sphere
    if pair_weight is not None:
        w = w * pair_weight
    count = np.bincount(i, minlength=m)
    votes = count if pair_weight is None else np.bincount(i, weights=pair_weight, minlength=m)
    wsum = np.bincount(i, weights=w, minlength=m)
    valid = (count >= min_neighbors) & (wsum > 0)
    wd = diff * w[:, None]
    cov = np.empty((m, 3, 3))
    for a in range(3):
        for b in range(a, 3):
            c = np.bincount(i, weights=wd[:, a] * diff[:, b], minlength=m)
            cov[:, a, b] = c
            cov[:, b, a] = c
    cov /= np.where(valid, wsum, 1.0)[:, None, None]
    cov[~valid] = np.eye(3)  # keep eigh well-posed; these rows are discarded
    evals, evecs = np.linalg.eigh(cov)  # ascending
    x = evecs[:, :, 2]
    z = evecs[:, :, 0]

    # Sign disambiguation: the axis points towards the majority of the
    # neighbours. Exact ties (common with even counts) fall back to the sign
    # of the weighted mean projection, which is rigid-invariant too (PCL uses
    # the 5 neighbours around the median distance instead).
    local = []
    for axis in (x, z):
        proj = np.einsum("pk,pk->p", diff, _rows_of(axis, i))
        above = proj >= 0 if pair_weight is None else (proj >= 0) * pair_weight
        score = 2 * np.bincount(i, weights=above, minlength=m) - votes
        tie = np.bincount(i, weights=w * proj, minlength=m)
        # A relative tolerance: area weights make an exact balance come out as round-off.
        balanced = np.abs(score) <= 1e-9 * votes
        flip = ((score < 0) & ~balanced) | (balanced & (tie < 0))
        axis[flip] *= -1.0
        proj *= np.where(flip, -1.0, 1.0)[i]
        local.append(proj)
    y = np.cross(z, x)
    frames = np.stack([x, y, z], axis=1)
    return frames, evals[:, ::-1].copy(), valid, local[0], local[1]


def _histograms(lx: np.ndarray, ly: np.ndarray, lz: np.ndarray, d: np.ndarray,
                cos: np.ndarray, i: np.ndarray, m: int, radius: float,
                pair_weight: np.ndarray | None = None) -> np.ndarray:
    """Un-normalised SHOT histograms, (m, 352), of pairs with centre ``i`` (p,).

    ``lx, ly, lz`` (p,) are the neighbour's coordinates in the centre's LRF,
    ``d`` (p,) its distance and ``cos`` (p,) the cosine between its normal
    and the centre's LRF z axis.
    """
    p = len(i)
    # Cosine: 11 bin centres at integer positions 0..10 of (1 + cos) * 5.
    pos = np.clip(cos, -1.0, 1.0)
    pos += 1.0
    pos *= 0.5 * (N_COS_BINS - 1)
    step = np.floor(pos + 0.5).astype(np.int64)
    np.clip(step, 0, N_COS_BINS - 1, out=step)
    tc = pos - step
    cos_nb = step + np.where(tc > 0, 1, -1)
    np.clip(cos_nb, 0, N_COS_BINS - 1, out=cos_nb)

    # Radial: shells split at R/2, centres at R/4 and 3R/4.
    outer = d > 0.5 * radius
    tr = d * (2.0 / radius) - np.where(outer, 1.5, 0.5)
    has_rn = outer != (tr > 0)  # the adjacent shell exists on that side
    rad_off = np.where(outer, -2 * N_COS_BINS, 2 * N_COS_BINS)
    rad_off *= has_rn

    # Elevation: hemispheres split at z = 0, centres at 45 and 135 degrees.
    upper = lz > 0
    te = np.arccos(np.clip(lz / d, -1.0, 1.0))
    te *= 2.0 / np.pi
    te -= np.where(upper, 0.5, 1.5)
    has_en = upper == (te > 0)
    elev_off = np.where(upper, -N_COS_BINS, N_COS_BINS)
    elev_off *= has_en

    # Azimuth: 8 sectors of 45 degrees, circular.
    az_ok = (lx != 0) | (ly != 0)
    az = np.arctan2(ly, lx)
    az += np.pi
    az *= N_AZIMUTH / (2.0 * np.pi)  # in sector widths, 0..8
    sector = np.floor(az).astype(np.int64)
    np.clip(sector, 0, N_AZIMUTH - 1, out=sector)
    ta = az - sector
    ta -= 0.5
    np.clip(ta, -0.5, 0.5, out=ta)
    az_shift = np.where(ta > 0, 4 * N_COS_BINS, -4 * N_COS_BINS)
    # Wrap sector 7 -> 0 and 0 -> 7 (a shift of the whole 32-sector ring).
    az_shift[(sector == N_AZIMUTH - 1) & (ta > 0)] = -(N_AZIMUTH - 1) * 4 * N_COS_BINS
    az_shift[(sector == 0) & (ta <= 0)] = (N_AZIMUTH - 1) * 4 * N_COS_BINS

    # Cell of the own bin: point offset + sector offset + cosine step.
    own = i * SHOT_DIM
    own += (sector * 4 + outer * 2 + upper) * N_COS_BINS
    atc = np.abs(tc)
    atr = np.abs(tr)
    ate = np.abs(te)
    ata = np.abs(ta)
    ata *= az_ok
    w_own = 3.0 - atc - atr - ate
    w_own += az_ok
    w_own -= ata

    idx = np.empty(5 * p, dtype=np.int64)
    wts = np.empty(5 * p)
    np.add(own, step, out=idx[:p])
    np.add(own, cos_nb, out=idx[p:2 * p])
    np.add(idx[:p], rad_off, out=idx[2 * p:3 * p])
    np.add(idx[:p], elev_off, out=idx[3 * p:4 * p])
    np.add(idx[:p], az_shift, out=idx[4 * p:])
    wts[:p] = w_own
    wts[p:2 * p] = atc
    np.multiply(atr, has_rn, out=wts[2 * p:3 * p])
    np.multiply(ate, has_en, out=wts[3 * p:4 * p])
    wts[4 * p:] = ata
    if pair_weight is not None:
        wts.reshape(5, p)[:] *= pair_weight
    # astype: bincount of zero pairs returns int64.
    hist = np.bincount(idx, weights=wts, minlength=m * SHOT_DIM).astype(np.float64, copy=False)
    return hist.reshape(m, SHOT_DIM)


def _shot_block(vertices: np.ndarray, normals: np.ndarray, normal_ok: np.ndarray,
                start: int, stop: int, i: np.ndarray, j: np.ndarray, d: np.ndarray,
                radius: float, min_neighbors: int,
                point_weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Normalised descriptors (m, 352) and validity (m,) of points ``start..stop-1``."""
    m = stop - start
    diff = _rows_of(vertices, j) - _rows_of(vertices, start + i)
    pw = None if point_weights is None else point_weights[j]
    frames, _, valid, lx, lz = _lrf(diff, d, i, m, radius, min_neighbors, pw)
    use = valid[i] & normal_ok[j]  # neighbours without a normal cannot vote
    if not use.all():
        diff, d, i, j, lx, lz = diff[use], d[use], i[use], j[use], lx[use], lz[use]
        pw = None if pw is None else pw[use]
    ly = np.einsum("pk,pk->p", diff, _rows_of(frames[:, 1], i))
    cos = np.einsum("pk,pk->p", _rows_of(normals, j), _rows_of(frames[:, 2], i))
    hist = _histograms(lx, ly, lz, d, cos, i, m, radius, pw)
    norm = np.linalg.norm(hist, axis=1)
    valid &= norm > 0
    hist[valid] /= norm[valid, None]
    hist[~valid] = 0.0
    return hist, valid


# ------------------------------------------------------------------ public

def shot_lrf(vertices: np.ndarray, radius: float, min_neighbors: int = 5) -> LocalFrames:
    """SHOT local reference frames of every vertex.

    Weighted covariance about the point itself (not the centroid),
    ``C = sum_i (R - d_i) (p_i - p)(p_i - p)^T / sum_i (R - d_i)`` over the
    neighbours with ``0 < d_i <= R``; x, y, z are the eigenvectors of
    decreasing eigenvalue; x and z point towards the majority of the
    neighbours (ties: the sign of ``sum_i (R - d_i) (p_i - p) . axis``);
    ``y = z x x``.

    Args:
        vertices: (n, 3) float.
        radius: support radius R > 0 (units of ``vertices``).
        min_neighbors: fewer neighbours than this makes the point invalid.

    Returns:
        ``LocalFrames(frames (n, 3, 3), eigenvalues (n, 3), valid (n,))``.
    """
    v = _check_vertices(vertices)
    r = _check_radius(radius)
    k = _check_min_neighbors(min_neighbors)
    n = len(v)
    frames = np.full((n, 3, 3), np.nan)
    evals = np.full((n, 3), np.nan)
    valid = np.zeros(n, dtype=bool)
    for start, stop, i, j, d in _pair_chunks(v, r):
        f, e, ok, _, _ = _lrf(_rows_of(v, j) - _rows_of(v, start + i), d, i, stop - start, r, k)
        f[~ok] = np.nan
        e[~ok] = np.nan
        frames[start:stop], evals[start:stop], valid[start:stop] = f, e, ok
    return LocalFrames(frames, evals, valid)


def shot(vertices: np.ndarray, faces: np.ndarray | None, radius: float,
         normals: np.ndarray | None = None, min_neighbors: int = 5, *,
         return_valid: bool = False, out: np.ndarray | None = None,
         point_weights: np.ndarray | None = None) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """SHOT descriptor of every vertex, with all mesh vertices as support.

    Args:
        vertices: (n, 3) float positions.
        faces: (m, 3) int 0-based triangles; used only for the area-weighted
            vertex normals, may be None when ``normals`` is given.
        radius: support radius R > 0 (units of ``vertices``); see
            ``shot_radius``.
        normals: optional (n, 3) float normals (normalised here); zero rows
            mark vertices without a normal, which then cast no votes.
        min_neighbors: a vertex with fewer neighbours in ``(0, R]`` is
            degenerate (no reliable frame).
        return_valid: also return the validity mask.
        out: optional (n, 352) float64 C-contiguous array to write the
            descriptors into (e.g. memory shared with another process).
        point_weights: optional (n,) float >= 0, each vertex's share of the
            surface (e.g. its lumped area): its votes in the LRF and the
            histograms are scaled by it, so the descriptor estimates the
            surface integral whatever the sampling. None: every vertex
            counts 1 (PCL).

    Returns:
        (n, 352) float64 descriptors (``out`` when given), each valid row with unit L2 norm;
        degenerate rows are all zeros (never a silent fake descriptor: use
        ``return_valid=True`` or ``np.any(desc, axis=1)`` to find them).
        With ``return_valid``: ``(descriptors, valid)``, valid (n,) bool.

    Raises:
        InputError: malformed vertices, faces or normals.
        ValueError: non-positive/non-finite radius, min_neighbors < 2.
    """
    desc, valid = multiscale_shot(vertices, faces, [radius], normals, min_neighbors,
                                  return_valid=True, out=out, point_weights=point_weights)
    return (desc, valid) if return_valid else desc


def multiscale_shot(vertices: np.ndarray, faces: np.ndarray | None, radii: Sequence[float],
                    normals: np.ndarray | None = None, min_neighbors: int = 5, *,
                    return_valid: bool = False, out: np.ndarray | None = None,
                    point_weights: np.ndarray | None = None,
                    ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """SHOT at several radii, concatenated: (n, 352 * len(radii)).

    One neighbour query at the largest radius per chunk of points, filtered
    for the smaller ones. Block ``k`` (columns ``352k .. 352k+351``) is the
    plain ``shot`` at ``radii[k]`` (its own LRF), unit norm when valid, zero
    when degenerate at that radius.

    Args:
        vertices, faces, normals, min_neighbors, point_weights: as in ``shot``.
        radii: one or more radii > 0.
        return_valid: also return the (n,) bool mask of rows valid at every
            radius.
        out: optional (n, 352 * len(radii)) float64 C-contiguous array to
            write the descriptors into.

    Returns:
        (n, 352 * len(radii)) float64 (``out`` when given), or ``(descriptors, valid)``.
    """
    v = _check_vertices(vertices)
    rs = [_check_radius(r) for r in np.atleast_1d(np.asarray(radii, dtype=object))]
    if not rs:
        raise ValueError("radii is empty")
    k = _check_min_neighbors(min_neighbors)
    nrm = _unit_normals(v, faces, normals)
    normal_ok = np.any(nrm != 0, axis=1)
    n = len(v)
    pw = _check_point_weights(point_weights, n)
    shape = (n, SHOT_DIM * len(rs))
    if out is None:
        out = np.empty(shape)  # every row is written below (degenerate ones as zeros)
    elif out.shape != shape or out.dtype != np.float64 or not out.flags.c_contiguous or not out.flags.writeable:
        raise ValueError(f"out must be a writeable C-contiguous float64 array of shape {shape}, "
                         f"got {out.dtype} {out.shape}")
    valid = np.ones(n, dtype=bool)
    rmax = max(rs)
    for start, stop, i, j, d in _pair_chunks(v, rmax):
        for s, r in enumerate(rs):
            if r < rmax:
                keep = d <= r
                bi, bj, bd = i[keep], j[keep], d[keep]
            else:
                bi, bj, bd = i, j, d
            hist, ok = _shot_block(v, nrm, normal_ok, start, stop, bi, bj, bd, r, k, pw)
            out[start:stop, s * SHOT_DIM:(s + 1) * SHOT_DIM] = hist
            valid[start:stop] &= ok
    return (out, valid) if return_valid else out


#: Mean vertex spacing, as a fraction of the SHOT radius, below which a mesh gets SHOT on a decimated
#: copy (see :func:`sampled_shot`): the radius over 4 sqrt(2), a support of about 100 vertices
#: (a 20,000-vertex full shape at the default radius of 0.04 sqrt(area)).
SHOT_SAMPLE_SPACINGS = 4.0 * np.sqrt(2.0)


def shot_sample_count(vertices: np.ndarray, faces: np.ndarray, radius: float,
                      spacings: float = SHOT_SAMPLE_SPACINGS) -> int:
    """The vertex count at which a mesh's mean spacing ``sqrt(area / n)`` is ``radius / spacings``.

    It depends on the surface's area, not on its triangulation, so a part
    and the full shape it was cut from (or any two meshes of one surface)
    get copies of the same density.
    """
    area = surface_area(vertices, faces)
    return max(1, int(round(area * (spacings / radius) ** 2)))


def sampled_shot(vertices: np.ndarray, faces: np.ndarray, radius: float, spacings: float = SHOT_SAMPLE_SPACINGS,
                 *, out: np.ndarray | None = None) -> np.ndarray:
    """SHOT whose cost stops growing with the mesh's density: computed on a copy of a fixed spacing.

    The radius is a fixed fraction of the shape, so on a dense mesh every
    support holds more neighbours and plain :func:`shot` grows with the
    square of the density. A mesh with more vertices than
    :func:`shot_sample_count` (spacing ``radius / spacings``) is decimated
    (quadric edge collapse, Open3D) to that count, SHOT is computed there,
    and every vertex takes the inverse-distance blend of its 4 nearest
    decimated vertices' descriptors (renormalised).
    The count comes from the area, so both shapes of a match are sampled
    alike whatever their own vertex counts. On the copy every neighbour votes with its vertex
    area (``point_weights``): decimation keeps more vertices where the
    surface bends, and unweighted votes would measure that sampling instead
    of the surface. A decimated mesh, not a random sample of the vertices:
    a random sample's clumps and gaps make the histograms much noisier.
    Smaller meshes get plain :func:`shot` (every vertex counts 1).

    Args:
        vertices: (n, 3) float; faces: (m, 3) int; radius: support radius (units of ``vertices``).
        spacings: the copy's mean vertex spacing is ``radius / spacings``.
        out: optional (n, 352) float64 C-contiguous array to write into.

    Returns:
        (n, 352) float64, as :func:`shot`.
    """
    v = _check_vertices(vertices)
    n = len(v)
    f = _check_faces(faces, n)
    r = _check_radius(radius)
    if not np.isfinite(spacings) or spacings <= 0:
        raise ValueError(f"spacings must be finite and > 0, got {spacings!r}")
    count = shot_sample_count(v, f, r, spacings)
    if n <= count:
        return shot(v, f, r, out=out)
    coarse_v, coarse_f = decimate(v, f, count)
    desc = shot(coarse_v, coarse_f, r, point_weights=vertex_areas(coarse_v, coarse_f))
    carried = _interpolated(desc, coarse_v, v)
    if out is None:
        return carried
    if out.shape != (n, SHOT_DIM) or out.dtype != np.float64 or not out.flags.c_contiguous:
        raise ValueError(f"out must be a C-contiguous float64 array of shape {(n, SHOT_DIM)}, "
                         f"got {out.dtype} {out.shape}")
    out[:] = carried
    return out


def _interpolated(desc: np.ndarray, points: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """(t, q) descriptors ``desc`` (s, q) at ``points`` (s, 3) carried to ``targets`` (t, 3) by
    :func:`~scanmatch.mesh.carry`, rows renormalised (zero stays zero)."""
    blend = carry(desc, points, targets)
    norm = np.linalg.norm(blend, axis=1, keepdims=True)
    return np.divide(blend, norm, out=np.zeros_like(blend), where=norm > 0)
