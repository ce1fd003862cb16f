"""Generated meshes with known properties, for tests, benchmarks and demos.

Every function returns ``(vertices (n, 3) float, faces (m, 3) int)``.
"""

from __future__ import annotations

import numpy as np

from scanmatch.mesh import random_rigid_motion, split_faces, subdivide  # noqa: F401 (re-exported)


def flat_grid(nx: int, ny: int) -> tuple[np.ndarray, np.ndarray]:
    """A flat grid of nx by ny vertices at unit spacing in the plane z = 0, facing +z.

    Vertex (i, j) sits at (i, j, 0) with index ``i * ny + j``; each grid square is split into two
    triangles along its diagonal from (i, j) to (i + 1, j + 1).
    """
    x, y = np.meshgrid(np.arange(nx, dtype=float), np.arange(ny, dtype=float), indexing="ij")
    vertices = np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])
    idx = np.arange(nx * ny).reshape(nx, ny)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    return vertices, np.vstack([np.column_stack([a, b, c]), np.column_stack([a, c, d])])


def icosphere(subdivisions: int = 3, radius: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Geodesic sphere: an icosahedron split ``subdivisions`` times, projected."""
    t = (1.0 + 5 ** 0.5) / 2.0
    v = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
                  [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], dtype=float)
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
                  [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
                  [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]], dtype=np.int64)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    for _ in range(subdivisions):
        v, f = split_faces(v, f)
        v /= np.linalg.norm(v, axis=1, keepdims=True)
    return v * radius, f


def torus(major: float = 1.0, minor: float = 0.3, n_major: int = 64,
          n_minor: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """Torus of revolution around z: angle phi (major circle), theta (tube)."""
    phi, theta = np.meshgrid(np.arange(n_major) * 2 * np.pi / n_major,
                             np.arange(n_minor) * 2 * np.pi / n_minor, indexing="ij")
    rho = major + minor * np.cos(theta)
    v = np.stack([rho * np.cos(phi), rho * np.sin(phi), minor * np.sin(theta)], -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n_major), np.arange(n_minor), indexing="ij")
    a = i * n_minor + j
    b = ((i + 1) % n_major) * n_minor + j
    c = ((i + 1) % n_major) * n_minor + (j + 1) % n_minor
    d = i * n_minor + (j + 1) % n_minor
    f = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return v, f.astype(np.int64)


def torus_reference_spectrum(major: float, minor: float, count: int, n_theta: int = 2000) -> np.ndarray:
    """First ``count`` Laplace-Beltrami eigenvalues of a torus of revolution.

    Separation of variables: u = e^{i m phi} g(theta) turns the problem into
    1D periodic Sturm-Liouville problems
    ``-(1/(a^2 rho)) (rho g')' + m^2/rho^2 g = lambda g`` with
    ``rho = R + a cos(theta)``, solved here by a fine symmetric finite-volume
    discretisation: an independent reference for the mesh Laplacian.
    """
    import scipy.linalg

    h = 2 * np.pi / n_theta
    theta = np.arange(n_theta) * h
    rho = major + minor * np.cos(theta)
    rho_half = major + minor * np.cos(theta + h / 2)  # rho at i + 1/2
    w = rho * minor * minor  # mass weight of the generalized problem
    values: list[float] = []
    for m in range(0, count):
        # The angular term m^2/rho^2 >= m^2/(R+a)^2 bounds every eigenvalue of this m.
        if len(values) >= count and m * m / (major + minor) ** 2 > np.sort(values)[count - 1]:
            break
        main = (rho_half + np.roll(rho_half, 1)) / h ** 2 + m * m * minor * minor / rho
        off = -rho_half / h ** 2
        S = np.diag(main) + np.diag(off[:-1], 1) + np.diag(off[:-1], -1)
        S[0, -1] = S[-1, 0] = off[-1]
        ev = scipy.linalg.eigh(S, np.diag(w), eigvals_only=True, subset_by_index=[0, count - 1])
        values.extend(np.repeat(ev, 1 if m == 0 else 2))  # e^{+i m phi} and e^{-i m phi}
    return np.sort(np.asarray(values))[:count]


def bumpy_sphere(subdivisions: int = 4, amplitude: float = 0.15, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A sphere displaced by a random smooth field: no symmetries, well-defined LRFs."""
    v, f = icosphere(subdivisions)
    rng = np.random.default_rng(seed)
    field = np.zeros(len(v))
    for _ in range(12):
        direction = rng.standard_normal(3)
        direction /= np.linalg.norm(direction)
        freq = rng.uniform(1.5, 4.0)
        field += rng.uniform(0.3, 1.0) * np.cos(freq * v @ direction + rng.uniform(0, 2 * np.pi))
    field /= np.abs(field).max()
    # An anisotropic stretch breaks the remaining near-symmetries.
    return v * (1.0 + amplitude * field)[:, None] * np.array([1.3, 1.0, 0.8]), f


def ridged_sphere(subdivisions: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """A sphere with bumps at about SHOT's support scale.

    Anisotropic neighbourhoods give well-separated local-frame eigenvalues
    (a smooth, near-umbilic surface has an unstable SHOT x axis).
    """
    v, f = icosphere(subdivisions)
    x, y, z = v.T
    r = (1.0 + 0.15 * np.sin(7.0 * x + 1.0) * np.cos(5.0 * y - 0.5)
         + 0.1 * np.sin(9.0 * z + 2.0 * x) + 0.08 * np.cos(6.0 * y + 4.0 * z))
    return v * r[:, None], f


def sample_surface(vertices: np.ndarray, faces: np.ndarray, n: int,
                   rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """n area-uniform samples (n, 3) of a triangle mesh and their (n, 3) unit face normals."""
    from scanmatch.mesh import face_areas

    a = face_areas(vertices, faces)
    fi = rng.choice(len(faces), size=n, p=a / a.sum())
    r1, r2 = rng.random((2, n))
    s = np.sqrt(r1)
    bary = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
    points = np.einsum("ij,ijk->ik", bary, vertices[faces[fi]])
    v0, v1, v2 = (vertices[faces[:, i]] for i in range(3))
    normals = np.cross(v1 - v0, v2 - v0)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return points, normals[fi]
