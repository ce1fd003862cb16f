"""Orientation: the operators that let a spectral map tell left from right.

Intrinsic quantities (eigenvalues, heat kernels, geodesics) cannot tell a
shape from its mirror image, so the spectral energy of a map and of its
left/right flip are nearly equal. Orientation breaks the tie (Ren, Poulenard,
Wonka & Ovsjanikov 2018, "Continuous and orientation-preserving
correspondences via functional maps"): for a function ``f`` the operator

    O_f(g) = < n, grad f x grad g >

(``n`` the outward unit normal) commutes with the pullback of an
orientation-preserving map and anti-commutes with that of a mirror. In the
eigenbasis it is a small (k, k) matrix, so a solver term built on it costs
nothing that grows with the mesh.

Arrays in, arrays out; no I/O.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .errors import InputError
from .mesh import outward_sign

__all__ = ["outward_sign", "face_gradient_operator", "orientation_operators"]


def face_gradient_operator(vertices: np.ndarray, faces: np.ndarray) -> tuple[sp.csr_matrix, np.ndarray, np.ndarray]:
    """The per-face gradient of piecewise-linear functions.

    Args:
        vertices: (n, 3) float positions.
        faces: (m, 3) int vertex indices.

    Returns:
        G: (3 m, n) sparse, ``(G @ f).reshape(m, 3)`` is the gradient of the
            vertex function f on each face (units of f per length unit);
        normals: (m, 3) float unit face normals (from the winding);
        areas: (m,) float face areas.

    Raises:
        InputError: a face has zero area (its gradient is undefined).
    """
    p = vertices[faces]
    cross = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    double_area = np.linalg.norm(cross, axis=1)
    if (double_area <= 0).any():
        raise InputError(f"{int((double_area <= 0).sum())} degenerate (zero-area) faces")
    normals = cross / double_area[:, None]
    m = len(faces)
    # grad f = sum_i f_i (n x e_i) / (2 A), e_i the edge opposite corner i, counter-clockwise.
    edges = (p[:, 2] - p[:, 1], p[:, 0] - p[:, 2], p[:, 1] - p[:, 0])
    rows, cols, vals = [], [], []
    base = 3 * np.arange(m)
    for corner, e in enumerate(edges):
        w = np.cross(normals, e) / double_area[:, None]
        for axis in range(3):
            rows.append(base + axis)
            cols.append(faces[:, corner])
            vals.append(w[:, axis])
    G = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(3 * m, len(vertices)))
    return G, normals, 0.5 * double_area


def orientation_operators(vertices: np.ndarray, faces: np.ndarray, evecs: np.ndarray,
                          functions: np.ndarray, block: int = 4096) -> np.ndarray:
    """The operators O_f of each function, in the eigenbasis.

    ``O[j][a, b] = int phi_a < n, grad f_j x grad phi_b > dA`` with n the
    outward normal (see :func:`scanmatch.mesh.outward_sign`); faces are processed in blocks
    so memory stays bounded on large meshes.

    Args:
        vertices: (n, 3) float; faces: (m, 3) int.
        evecs: (n, k) float eigenbasis.
        functions: (n, q) float vertex functions f_j.
        block: faces per block.

    Returns:
        (q, k, k) float: ``O[j]`` the operator of ``functions[:, j]``.

    Raises:
        InputError: ``evecs`` or ``functions`` do not have one row per
            vertex, or a face has zero area.
    """
    if evecs.shape[0] != len(vertices) or functions.shape[0] != len(vertices):
        raise InputError(
            f"orientation operators need (n, k) and (n, q) arrays for n = {len(vertices)} vertices; "
            f"got {evecs.shape} and {functions.shape}")
    G, normals, areas = face_gradient_operator(vertices, faces)
    normals = normals * outward_sign(vertices, faces)
    # Sparse products take C-ordered dense operands; eigsh returns Fortran order, and
    # scipy would copy the whole array for every block (a third of this function's time).
    evecs, functions = np.ascontiguousarray(evecs), np.ascontiguousarray(functions)
    k, q = evecs.shape[1], functions.shape[1]
    out = np.zeros((q, k, k))
    for start in range(0, len(faces), block):
        sl = slice(start, min(start + block, len(faces)))
        rows = slice(3 * sl.start, 3 * sl.stop)
        grad_basis = (G[rows] @ evecs).reshape(-1, 3, k)          # (b, 3, k)
        grad_f = (G[rows] @ functions).reshape(-1, 3, q)          # (b, 3, q)
        # (n x grad f) . grad phi_b, weighted by the face area.
        turned = np.cross(normals[sl, :, None], grad_f, axisa=1, axisb=1, axisc=2) * areas[sl, None, None]
        face_values = turned @ grad_basis  # (b, q, 3) @ (b, 3, k): ~4x faster than einsum's loop
        face_basis = evecs[faces[sl]].mean(axis=1)                      # (b, k): phi_a on the face
        out += (face_basis.T @ face_values.reshape(len(face_basis), q * k)).reshape(k, q, k).transpose(1, 0, 2)
    return out
