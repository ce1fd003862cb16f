"""Laplace-Beltrami discretisations and the truncated eigenbasis.

Convention: ``L`` is the positive semi-definite stiffness matrix and ``M``
the (diagonal, lumped) mass matrix, so ``L phi = lambda M phi``. Boundaries
get natural (Neumann) conditions because the cotangent weights are simply
summed over the faces that exist.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla

from .errors import InputError
from .mesh import vertex_areas


@dataclass
class Eigenbasis:
    """The first k eigenpairs of ``L phi = lambda M phi``.

    Attributes:
        evals: (k,) float, ascending, first one ~0; units 1/length^2.
        evecs: (n, k) float, M-orthonormal: ``evecs.T @ M @ evecs = I``.
        mass: (n,) float lumped vertex areas (the diagonal of M).
    """

    evals: np.ndarray
    evecs: np.ndarray
    mass: np.ndarray

    @property
    def k(self) -> int:
        return int(self.evals.shape[0])

    def project(self, functions: np.ndarray) -> np.ndarray:
        """Spectral coefficients ``Phi^T M F`` of (n, q) functions: (k, q)."""
        return self.evecs.T @ (self.mass[:, None] * functions)


def cotangent_laplacian(vertices: np.ndarray, faces: np.ndarray) -> tuple[sp.csr_matrix, np.ndarray]:
    """Cotangent stiffness matrix and lumped mass.

    Args:
        vertices: (n, 3) float.
        faces: (m, 3) int.

    Returns:
        L: (n, n) sparse, symmetric PSD, rows sum to zero.
        mass: (n,) float lumped vertex areas.
    """
    v0, v1, v2 = (vertices[faces[:, i]] for i in range(3))
    n = len(vertices)
    rows, cols, vals = [], [], []
    # The cotangent of the angle at corner c (position pc) weights the opposite edge (a, b).
    for a, b, pa, pb, pc in ((1, 2, v1, v2, v0), (2, 0, v2, v0, v1), (0, 1, v0, v1, v2)):
        u, w = pa - pc, pb - pc
        cross = np.linalg.norm(np.cross(u, w), axis=1)
        cot = np.einsum("ij,ij->i", u, w) / np.maximum(cross, 1e-300)
        rows.append(faces[:, a])
        cols.append(faces[:, b])
        vals.append(0.5 * cot)
    i = np.concatenate(rows)
    j = np.concatenate(cols)
    w = np.concatenate(vals)
    off = sp.coo_matrix((w, (i, j)), shape=(n, n))
    off = (off + off.T).tocsr()
    L = sp.diags(np.asarray(off.sum(axis=1)).ravel()) - off
    return L.tocsr(), vertex_areas(vertices, faces)


def robust_laplacian(vertices: np.ndarray, faces: np.ndarray | None = None) -> tuple[sp.csr_matrix, np.ndarray]:
    """Tufted intrinsic-Delaunay Laplacian (Sharp & Crane 2020) via ``robust_laplacian``.

    Works on non-manifold meshes and, with ``faces`` None or empty, on point
    clouds. Returns the same (L, mass) pair as :func:`cotangent_laplacian`.
    """
    import robust_laplacian as rl  # optional compiled dependency, imported lazily

    if faces is None or len(faces) == 0:
        L, M = rl.point_cloud_laplacian(np.asarray(vertices, dtype=np.float64))
    else:
        L, M = rl.mesh_laplacian(np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64))
    return sp.csr_matrix(L), np.asarray(M.diagonal(), dtype=np.float64)


def spectral_shift(L: sp.spmatrix, mass: np.ndarray) -> float:
    """The shift-invert shift: slightly below zero, so ``L - sigma M`` is definite
    although L is singular; scale-free (a small fraction of the typical first
    non-zero eigenvalue)."""
    return -1e-3 * float(L.diagonal().mean() / mass.mean()) / L.shape[0]


#: ARPACK's relative accuracy of the Ritz values (0 = machine precision).
EIGEN_TOLERANCE = 1e-10


def eigenbasis(L: sp.spmatrix, mass: np.ndarray, k: int) -> Eigenbasis:
    """First ``k`` eigenpairs of ``L phi = lambda M phi`` by shift-invert Lanczos.

    The shift sits slightly below zero so the factorised matrix is definite
    even though L is singular. Eigenvectors are re-normalised to be exactly
    M-orthonormal and given a deterministic sign (largest-magnitude entry
    positive), so the cache and repeated runs agree bit for bit.
    """
    n = L.shape[0]
    if k < 1:
        raise InputError(f"k must be >= 1, got {k}")
    if k >= n - 1:
        raise InputError(f"k = {k} eigenpairs need a mesh with more than {k + 1} vertices (got {n})")
    if not np.all(mass > 0):
        raise InputError(f"{int((mass <= 0).sum())} vertices have zero area (degenerate or unreferenced)")
    M = sp.diags(mass)
    sigma = spectral_shift(L, mass)
    rng = np.random.default_rng(0)
    v0 = rng.standard_normal(n)
    try:
        # L - sigma M is symmetric positive definite, so it needs no pivoting: a
        # symmetric fill-reducing ordering gives much sparser factors than eigsh's
        # own LU (COLAMD, built for unsymmetric matrices), hence cheaper solves per
        # Lanczos step; and a 1e-10 tolerance stops ARPACK sooner than machine
        # precision would, while the eigenvectors still agree with those of
        # tol = 0 to near round-off.
        lu = sla.splu((L - sigma * M).tocsc(), permc_spec="MMD_AT_PLUS_A",
                      options={"SymmetricMode": True, "DiagPivotThresh": 0.0})
        inverse = sla.LinearOperator((n, n), matvec=lu.solve, dtype=np.float64)
        evals, evecs = sla.eigsh(L.tocsc(), k=k, M=M.tocsc(), sigma=sigma, which="LM", v0=v0, OPinv=inverse,
                                 tol=EIGEN_TOLERANCE)
    except (sla.ArpackNoConvergence, RuntimeError) as exc:  # pragma: no cover - rare
        raise InputError(f"eigen-decomposition did not converge ({exc}); is the mesh degenerate?") from exc
    order = np.argsort(evals)
    evals, evecs = evals[order], evecs[:, order]
    evals = np.maximum(evals, 0.0)
    norms = np.sqrt(np.einsum("ij,i,ij->j", evecs, mass, evecs))
    evecs = evecs / norms
    signs = np.sign(evecs[np.abs(evecs).argmax(axis=0), np.arange(k)])
    evecs = evecs * np.where(signs == 0, 1.0, signs)
    return Eigenbasis(evals=evals, evecs=evecs, mass=np.asarray(mass, dtype=np.float64))


def laplacian(vertices: np.ndarray, faces: np.ndarray, kind: str = "cotangent") -> tuple[sp.csr_matrix, np.ndarray]:
    """Dispatch on ``kind``: ``"cotangent"`` or ``"robust"``."""
    if kind == "cotangent":
        return cotangent_laplacian(vertices, faces)
    if kind == "robust":
        return robust_laplacian(vertices, faces)
    raise InputError(f"unknown Laplacian kind {kind!r} (expected 'cotangent' or 'robust')")


def default_cache_dir() -> Path:
    """``$SCANMATCH_CACHE`` or ``~/.cache/scanmatch``."""
    return Path(os.environ.get("SCANMATCH_CACHE", Path.home() / ".cache" / "scanmatch"))


def mesh_hash(vertices: np.ndarray, faces: np.ndarray, *extra: object) -> str:
    """Content hash of a mesh (exact bytes) and any parameters."""
    h = hashlib.sha1()
    h.update(np.ascontiguousarray(vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(faces, dtype=np.int64).tobytes())
    for item in extra:
        h.update(repr(item).encode())
    return h.hexdigest()


_CACHE_VERSION = 2  # 2: symmetric-ordering factorisation, tol 1e-10


def cached_eigenbasis(
    vertices: np.ndarray,
    faces: np.ndarray,
    k: int,
    kind: str = "cotangent",
    cache_dir: Path | None | bool = None,
    timings: dict | None = None,
) -> Eigenbasis:
    """Laplacian + eigenbasis, cached on disk by mesh content, ``k`` and ``kind``.

    ``cache_dir=False`` disables the cache. ``timings`` (if given) receives
    ``laplacian`` and ``eigen`` seconds (0 for a cache hit on ``eigen``).
    """
    import time

    from .io import atomic_write

    path = None
    if cache_dir is not False:
        root = Path(cache_dir) if cache_dir else default_cache_dir()
        path = root / "eigen" / f"{mesh_hash(vertices, faces, k, kind, _CACHE_VERSION)}.npz"
        if path.exists():
            t0 = time.perf_counter()
            try:
                with np.load(path) as data:
                    basis = Eigenbasis(data["evals"], data["evecs"], data["mass"])
                if timings is not None:
                    timings["laplacian"] = 0.0
                    timings["eigen"] = time.perf_counter() - t0
                return basis
            except Exception:  # a corrupt cache entry is recomputed, never trusted
                pass
    t0 = time.perf_counter()
    L, mass = laplacian(vertices, faces, kind)
    t1 = time.perf_counter()
    basis = eigenbasis(L, mass, k)
    t2 = time.perf_counter()
    if timings is not None:
        timings["laplacian"] = t1 - t0
        timings["eigen"] = t2 - t1
    if path is not None:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with atomic_write(path, "wb") as fh:
                np.savez(fh, evals=basis.evals, evecs=basis.evecs, mass=basis.mass)
        except OSError:
            pass  # the cache is an optimisation; an unwritable cache dir is not an error
    return basis
