"""A virtual body scanner: ray-cast a triangle mesh into a raw, FAUST-like point cloud.

Several pinhole depth cameras stand around the subject (about 2 m away,
alternately above and below its centre), each frame fitted to the subject.
Every camera pixel casts one ray with Open3D's ``RaycastingScene``; a hit
becomes a point with the normal of the triangle it hit (turned towards the
camera, as real scanners report) and its exact ground truth: the triangle
and the barycentric coordinates of the hit. Occlusion holes (armpits,
between the legs, under the chin) come out of the ray casting by themselves;
on top of that the scanner

* adds Gaussian depth noise along each ray,
* drops grazing hits (a real sensor gets no return there),
* drops the soles (a subject stands on the floor), and
* adds outliers: uniform points in an enlarged bounding box plus a few
  clusters of "floaters" near the surface.

Scale: every length parameter is given in metres for a 1.75 m tall subject
and scaled by ``height / 1.75``, where ``height`` is the mesh's extent along
``up``; a body modelled in millimetres therefore gets the same scan (in
millimetres).

Command line::

    python -m data_tools.virtual_scan MESH OUT_PREFIX [--cameras N] [--noise X] [--seed S]

writes ``OUT_PREFIX.ply`` (points and normals) and ``OUT_PREFIX.gt.txt``.
"""

from __future__ import annotations

import argparse
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from scanmatch.errors import InputError
from scanmatch.io import read_mesh, read_scan_gt, write_mesh, write_scan_gt  # noqa: F401 (read_scan_gt re-exported)
from scanmatch.mesh import Mesh

__all__ = ["ScanResult", "virtual_scan", "write_scan", "read_scan_gt", "REFERENCE_HEIGHT", "main"]

#: Subject height (m) the length parameters refer to.
REFERENCE_HEIGHT = 1.75



@dataclass
class ScanResult:
    """A raw scan and its ground truth; p points, c cameras.

    Attributes:
        points: (p, 3) float64 positions, mesh units (noise included).
        normals: (p, 3) float64 unit normals; for surface points the normal of
            the hit triangle, oriented towards the camera; random for outliers.
        face: (p,) int64 source triangle, -1 for outliers.
        bary: (p, 3) float64 barycentric weights of the noise-free hit on
            ``faces[face]`` (in that vertex order); NaN rows for outliers.
        camera: (p,) int64 camera that produced the point (outliers are
            attributed to a random camera, as in a real scan).
        camera_positions: (c, 3) float64 camera centres.
        noise_sigma: standard deviation of the depth noise, mesh units.
        scale: mesh height / 1.75 m, the factor applied to lengths.
    """

    points: np.ndarray
    normals: np.ndarray
    face: np.ndarray
    bary: np.ndarray
    camera: np.ndarray
    camera_positions: np.ndarray
    noise_sigma: float
    scale: float

    @property
    def n_points(self) -> int:
        return int(len(self.points))

    @property
    def is_outlier(self) -> np.ndarray:
        """(p,) bool: points not on the surface."""
        return self.face < 0


# --------------------------------------------------------------------------- #
# Scanning
# --------------------------------------------------------------------------- #

def _validate(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise InputError(f"vertices must be a non-empty (n, 3) array, got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise InputError("vertices contain NaN or infinite coordinates")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise InputError(f"faces must be a non-empty (m, 3) array of triangles, got shape {f.shape}")
    if not np.issubdtype(f.dtype, np.integer):
        if not np.all(f == np.round(f)):
            raise InputError("faces must hold integer vertex indices")
    f = f.astype(np.int64)
    if f.min() < 0 or f.max() >= len(v):
        raise InputError(f"face indices span [{f.min()}, {f.max()}] but there are {len(v)} vertices")
    return v, f


def _frame(up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two horizontal unit axes (e1 = 'front' reference, e2) orthogonal to ``up``."""
    ref = np.array([0.0, 0.0, 1.0]) if abs(up[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = ref - (ref @ up) * up
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(up, e1)


def _camera_rays(eye: np.ndarray, target: np.ndarray, up: np.ndarray, vertices: np.ndarray,
                 resolution: tuple[int, int]) -> np.ndarray:
    """(h * w, 3) unit ray directions of a square-pixel pinhole camera.

    The frame is fitted to the mesh as seen from ``eye`` (5 % margin); a camera
    with part of the mesh beside or behind it (inside the bounding box) uses a
    fixed 90-degree field of view instead.
    """
    w, h = resolution
    fwd = target - eye
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, up)
    if np.linalg.norm(right) < 1e-9:  # looking straight along up
        right = np.cross(fwd, _frame(up)[0])
    right /= np.linalg.norm(right)
    cam_up = np.cross(right, fwd)
    rel = vertices - eye
    depth = rel @ fwd
    if np.all(depth > 1e-6 * np.abs(rel).max()):
        tx = np.abs(rel @ right / depth).max() * 1.05
        ty = np.abs(rel @ cam_up / depth).max() * 1.05
    else:
        tx = ty = 1.0
    focal = min(w / (2 * tx), h / (2 * ty))  # pixels; the tighter axis decides
    px = (np.arange(w) + 0.5 - w / 2) / focal
    py = (np.arange(h) + 0.5 - h / 2) / focal
    gx, gy = np.meshgrid(px, py)
    d = fwd + gx.reshape(-1, 1) * right - gy.reshape(-1, 1) * cam_up
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _random_unit(rng: np.random.Generator, n: int) -> np.ndarray:
    u = rng.standard_normal((n, 3))
    return u / np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-12)


def virtual_scan(vertices: np.ndarray, faces: np.ndarray, *, n_cameras: int = 6,
                 resolution: tuple[int, int] = (320, 480), noise: float = 0.002,
                 outlier_fraction: float = 0.01, drop_soles: bool = True, seed: int = 0,
                 up: tuple[float, float, float] = (0.0, 1.0, 0.0),
                 camera_distance: float = 2.0, max_incidence_deg: float = 80.0,
                 camera_positions: np.ndarray | None = None) -> ScanResult:
    """Scan a triangle mesh with virtual depth cameras.

    Args:
        vertices: (n, 3) float positions, any unit. faces: (m, 3) int.
        n_cameras: cameras evenly spaced around ``up``, alternately 20 degrees
            above and 10 degrees below the subject's centre, all aimed at it.
        resolution: (width, height) pixels per camera, one ray per pixel.
            The default gives ~150k points for a standing body and 6 cameras.
        noise: depth noise standard deviation along the ray, metres for a
            1.75 m subject (scaled by height / 1.75).
        outlier_fraction: fraction of the returned points that are outliers:
            70 % uniform in the bounding box enlarged by 10 % per side, 30 %
            in up to 5 clusters of floaters 2-10 cm off the surface.
        drop_soles: remove points within 3 cm (scaled) of the lowest point
            whose normal points down (within 60 degrees of straight down):
            the subject stands on the floor.
        seed: seed of the noise, outliers and final shuffle; equal seeds give
            identical scans.
        up: vertical direction of the mesh (the scanner's axis).
        camera_distance: horizontal distance of the cameras from the mesh's
            bounding-box centre, metres for a 1.75 m subject.
        max_incidence_deg: hits whose ray meets the surface more obliquely
            (angle to the normal above this) are dropped, like a sensor does.
        camera_positions: optional (c, 3) explicit camera centres (mesh
            units), all aimed at the bounding-box centre; overrides
            ``n_cameras`` and ``camera_distance``. Cameras may stand inside
            the bounding box or even inside the mesh.

    Returns:
        A :class:`ScanResult`, points in random order.

    Raises:
        InputError: malformed mesh or parameters.
    """
    import open3d as o3d  # heavy import, only needed to scan

    v, f = _validate(vertices, faces)
    try:
        w, h = (int(r) for r in resolution)
    except (TypeError, ValueError):
        raise InputError(f"resolution must be (width, height), got {resolution!r}") from None
    if w < 1 or h < 1:
        raise InputError(f"resolution must be positive, got {resolution!r}")
    if not (np.isfinite(noise) and noise >= 0):
        raise InputError(f"noise must be >= 0, got {noise!r}")
    if not (0.0 <= outlier_fraction < 1.0):
        raise InputError(f"outlier_fraction must be in [0, 1), got {outlier_fraction!r}")
    if not (0.0 < max_incidence_deg <= 90.0):
        raise InputError(f"max_incidence_deg must be in (0, 90], got {max_incidence_deg!r}")
    up_v = np.asarray(up, dtype=np.float64)
    if up_v.shape != (3,) or not np.linalg.norm(up_v) > 0:
        raise InputError(f"up must be a non-zero 3-vector, got {up!r}")
    up_v /= np.linalg.norm(up_v)
    rng = np.random.default_rng(seed)

    heights = v @ up_v
    lo, hi = v.min(axis=0), v.max(axis=0)
    size = float(heights.max() - heights.min())
    if not size > 0:  # a flat mesh lying across up: use its diagonal
        size = float(np.linalg.norm(hi - lo))
    if not size > 0:
        raise InputError("mesh has zero extent")
    scale = size / REFERENCE_HEIGHT
    centre = 0.5 * (lo + hi)

    if camera_positions is None:
        if int(n_cameras) != n_cameras or n_cameras < 1:
            raise InputError(f"n_cameras must be a positive integer, got {n_cameras!r}")
        e1, e2 = _frame(up_v)
        dist = camera_distance * scale
        az = 2 * np.pi * np.arange(n_cameras) / n_cameras
        elev = np.where(np.arange(n_cameras) % 2 == 0, np.radians(20.0), np.radians(-10.0))
        eyes = (centre + dist * (np.cos(az)[:, None] * e1 + np.sin(az)[:, None] * e2)
                + (dist * np.tan(elev))[:, None] * up_v)
    else:
        eyes = np.asarray(camera_positions, dtype=np.float64).reshape(-1, 3)
        if len(eyes) == 0 or not np.all(np.isfinite(eyes)):
            raise InputError("camera_positions must be a non-empty finite (c, 3) array")

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)),
                        o3d.core.Tensor(f.astype(np.uint32)))
    dirs, origins, cam_ids = [], [], []
    for c, eye in enumerate(eyes):
        target = centre if np.linalg.norm(centre - eye) > 1e-9 * size else eye + _frame(up_v)[0]
        d = _camera_rays(eye, target, up_v, v, (w, h))
        dirs.append(d)
        origins.append(np.broadcast_to(eye, d.shape))
        cam_ids.append(np.full(len(d), c, dtype=np.int64))
    d_all = np.concatenate(dirs)
    o_all = np.concatenate(origins)
    cam_all = np.concatenate(cam_ids)
    rays = np.hstack([o_all, d_all]).astype(np.float32)
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    t_hit = ans["t_hit"].numpy()
    prim = ans["primitive_ids"].numpy()
    uv = ans["primitive_uvs"].numpy().astype(np.float64)
    hit = np.isfinite(t_hit) & (prim != o3d.t.geometry.RaycastingScene.INVALID_ID)

    face = prim[hit].astype(np.int64)
    # Open3D's (u, v) weight vertices 1 and 2 of the triangle; vertex 0 gets the rest.
    bary = np.column_stack([1.0 - uv[hit].sum(axis=1), uv[hit]])
    bary = np.clip(bary, 0.0, 1.0)
    bary /= bary.sum(axis=1, keepdims=True)
    ray_d, cam = d_all[hit], cam_all[hit]
    tri = v[f[face]]                                     # (k, 3, 3)
    surf = np.einsum("kj,kja->ka", bary, tri)            # float64 hit, exact on the triangle
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.where(norm > 0, n / np.where(norm > 0, norm, 1.0), -ray_d)
    cos = np.einsum("ka,ka->k", n, ray_d)
    n[cos > 0] *= -1.0                                   # face the camera
    keep = np.abs(cos) >= np.cos(np.radians(max_incidence_deg)) - 1e-12
    if drop_soles:
        low = surf @ up_v - heights.min() < 0.03 * scale
        down = n @ up_v < -0.5  # within 60 degrees of straight down
        keep &= ~(low & down)
    face, bary, ray_d, cam, surf, n = face[keep], bary[keep], ray_d[keep], cam[keep], surf[keep], n[keep]
    sigma = noise * scale
    pts = surf + (rng.standard_normal(len(surf)) * sigma)[:, None] * ray_d

    # Outliers.
    n_out = int(round(len(pts) * outlier_fraction / (1.0 - outlier_fraction)))
    n_float = int(round(0.3 * n_out)) if len(pts) else 0
    n_uniform = n_out - n_float
    pad = 0.1 * (hi - lo) + 1e-9 * size
    out_pts = [rng.uniform(lo - pad, hi + pad, size=(n_uniform, 3))]
    if n_float:
        k = int(np.clip(n_float // 20, 1, 5))
        pick = rng.integers(0, len(pts), size=k)
        centres = surf[pick] + n[pick] * rng.uniform(0.02, 0.10, size=(k, 1)) * scale
        which = rng.integers(0, k, size=n_float)
        out_pts.append(centres[which] + rng.standard_normal((n_float, 3)) * 0.01 * scale)
    out_pts = np.concatenate(out_pts)

    points = np.vstack([pts, out_pts])
    normals = np.vstack([n, _random_unit(rng, n_out)])
    face_all = np.concatenate([face, np.full(n_out, -1, dtype=np.int64)])
    bary_all = np.vstack([bary, np.full((n_out, 3), np.nan)])
    cam_all = np.concatenate([cam, rng.integers(0, len(eyes), size=n_out)])
    # Shuffled, so that nothing can tell outliers (or cameras) from their position.
    order = rng.permutation(len(points))
    return ScanResult(points[order], normals[order], face_all[order], bary_all[order],
                      cam_all[order].astype(np.int64), eyes, float(sigma), float(scale))


# --------------------------------------------------------------------------- #
# Files
# --------------------------------------------------------------------------- #

def write_scan(path_prefix: str | os.PathLike, scan: ScanResult) -> tuple[Path, Path]:
    """Write ``<prefix>.ply`` (points + normals) and ``<prefix>.gt.txt``, atomically.

    The ground-truth file has a ``#`` header line, then one row per point, in
    point order: the source face (0-based) and its 3 barycentric weights;
    outliers are written ``-1 -1 -1 -1``.

    Returns:
        The two paths written.
    """
    prefix = os.fspath(path_prefix)
    ply, gt = Path(prefix + ".ply"), Path(prefix + ".gt.txt")
    cloud = Mesh(scan.points, np.zeros((0, 3), dtype=np.int64), name=ply.name,
                 extras={"normals": np.asarray(scan.normals, dtype=np.float64)})
    write_mesh(ply, cloud)
    write_scan_gt(gt, scan.face, scan.bary)
    return ply, gt


# --------------------------------------------------------------------------- #
# Command line
# --------------------------------------------------------------------------- #

def main(argv: list[str] | None = None) -> int:
    """``python -m data_tools.virtual_scan MESH OUT_PREFIX [...]``; returns the exit code."""
    ap = argparse.ArgumentParser(
        prog="python -m data_tools.virtual_scan",
        description="Ray-cast a mesh into a raw scan: OUT_PREFIX.ply + OUT_PREFIX.gt.txt")
    ap.add_argument("mesh", help="input triangle mesh (.off, .ply, .obj)")
    ap.add_argument("out_prefix", help="output path without extension")
    ap.add_argument("--cameras", type=int, default=6, help="number of cameras (default 6)")
    ap.add_argument("--noise", type=float, default=0.002,
                    help="depth noise sigma, metres for a 1.75 m subject (default 0.002)")
    ap.add_argument("--outliers", type=float, default=0.01, help="outlier fraction (default 0.01)")
    ap.add_argument("--resolution", type=int, nargs=2, metavar=("W", "H"), default=(320, 480),
                    help="pixels per camera (default 320 480)")
    ap.add_argument("--up", choices=("x", "y", "z"), default="y", help="vertical axis (default y)")
    ap.add_argument("--keep-soles", action="store_true", help="do not drop the soles")
    ap.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    args = ap.parse_args(argv)
    try:
        mesh = read_mesh(args.mesh)
        if mesh.n_faces == 0:
            raise InputError(f"{args.mesh}: has no faces; the scanner needs a triangle mesh")
        up = np.eye(3)["xyz".index(args.up)]
        scan = virtual_scan(mesh.vertices, mesh.faces, n_cameras=args.cameras,
                            resolution=tuple(args.resolution), noise=args.noise,
                            outlier_fraction=args.outliers, drop_soles=not args.keep_soles,
                            seed=args.seed, up=tuple(up))
        ply, gt = write_scan(args.out_prefix, scan)
    except InputError as exc:
        print(f"virtual_scan: error: {exc}", file=sys.stderr)
        return 2
    print(f"{scan.n_points} points ({int(scan.is_outlier.sum())} outliers) -> {ply}, {gt}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
