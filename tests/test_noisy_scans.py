"""Dense, noisy scans (a consumer depth sensor at 2-3 m): noise wider than the point spacing.

The scans here scatter their points 0.25-0.3 % of the body height off the
surface while the samples are 0.1-0.19 % apart. The clean stage must accept
them (estimating the noise and downsampling for it) and the front end must
still make one mesh close to the true surface; a box of uniform noise must
still be refused, and an ordinary scan must not be touched by the adaptation.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from data_tools.humanoid import rest_body
from data_tools.shapes import sample_surface
from data_tools.virtual_scan import REFERENCE_HEIGHT, virtual_scan
from scanmatch.errors import InputError
from scanmatch.mesh import face_areas
from scanmatch.pipeline import _stage_clean
from scanmatch.reconstruction import (
    clean_points,
    estimate_normals,
    noise_estimate,
    reconstruct_mesh,
    repair_and_remesh,
    surface_variation,
)


@pytest.fixture(scope="module")
def body():
    mesh, _ = rest_body(target_vertices=3000)
    return mesh, float(np.ptp(mesh.vertices[:, 1]))


def _distance(mesh, points: np.ndarray) -> np.ndarray:
    """(p,) unsigned distance of ``points`` to the triangles of ``mesh``."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                        o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy().astype(np.float64)


def _surface_samples(mesh, spacing: float, noise: float, rng: np.random.Generator) -> np.ndarray:
    """Area-uniform samples of ``mesh`` with median neighbour distance ``spacing`` (before the
    noise), displaced along their face normal by Gaussian noise of deviation ``noise``."""
    # Uniform density rho has median nearest-neighbour distance sqrt(ln 2 / (pi rho)).
    n = int(np.log(2.0) / (np.pi * spacing ** 2) * face_areas(mesh.vertices, mesh.faces).sum())
    p, normals = sample_surface(mesh.vertices, mesh.faces, n, rng)
    return p + rng.normal(scale=noise, size=(n, 1)) * normals


@pytest.fixture(scope="module")
def dense_noisy_scan(body):
    """A virtual scan, six cameras: noise 0.3 % of the height along the rays, ~0.1 % spacing."""
    mesh, _ = body
    scan = virtual_scan(mesh.vertices, mesh.faces, resolution=(400, 600), noise=0.003 * REFERENCE_HEIGHT, seed=4)
    return scan


def test_dense_noisy_scan_passes_clean_and_reconstructs(body, dense_noisy_scan):
    mesh, height = body
    points = dense_noisy_scan.points
    # The surface test of old (20-point neighbourhoods) sees a volume in it.
    assert surface_variation(points[~dense_noisy_scan.is_outlier]) > 0.15
    # The noise adaptation itself (max_points 0; downsampling first would widen the spacing past the
    # noise by itself: checked at the end).
    arrays, figures = _stage_clean({"points": points}, {"max_points": 0})
    assert figures["noise_adapted"] and figures["noise_resolved"]
    assert figures["noise_to_spacing"] > 1.0
    assert figures["voxel_used"] == pytest.approx(3.0 * figures["noise"])
    assert figures["voxel_factor_used"] == pytest.approx(figures["voxel_used"] / figures["spacing"], abs=1e-3)
    assert figures["spacing_kept"] > figures["noise"]  # downsampled to a spacing above the noise
    assert figures["surface_variation"] < 0.15
    kept = arrays["kept_index"]
    assert 10_000 < len(kept) < 0.3 * len(points)
    # Every surface point is still represented (the outlier filters take a few genuine ones).
    on_surface = ~dense_noisy_scan.is_outlier
    assert (arrays["merged_into"][on_surface] >= 0).mean() > 0.99

    p = points[kept]
    normals, nfig = estimate_normals(p)
    rec, rfig = reconstruct_mesh(p, normals)
    out, mfig = repair_and_remesh(rec, target_vertices=3000)
    topo = mfig["topology_after"]
    assert topo["components"] == 1 and topo["manifold"]
    d = _distance(mesh, out.vertices) / height
    assert d.mean() < 0.002 and np.quantile(d, 0.95) < 0.005  # well within the noise of the samples
    # ... and the mesh covers the body, not a part of it (soles and deep occlusions aside).
    coverage = _distance(out, mesh.vertices) / height
    assert (coverage < 0.01).mean() > 0.9
    # Downsampled first (max_points), the kept points lie on a surface and every surface point is
    # still represented.
    arrays, figures = _stage_clean({"points": points}, {"max_points": 60_000})
    assert figures["presampled_points"] < len(points) and figures["surface_variation"] < 0.15
    assert (arrays["merged_into"][on_surface] >= 0).mean() > 0.99


def test_noise_up_to_three_times_the_spacing(body):
    """Area-uniform samples 0.1 % of the height apart with 0.3 % normal noise: the target's corner."""
    mesh, height = body
    rng = np.random.default_rng(11)
    p = _surface_samples(mesh, 0.001 * height, 0.003 * height, rng)
    arrays, figures = _stage_clean({"points": p}, {"max_points": 0})  # the adaptation, not the first downsampling
    assert figures["noise_adapted"]
    # The estimate finds the noise that was added (RMS along the normal).
    assert figures["noise"] == pytest.approx(0.003 * height, rel=0.25)
    kept = p[arrays["kept_index"]]
    normals, _ = estimate_normals(kept)
    rec, _ = reconstruct_mesh(kept, normals, depth=7)
    out, mfig = repair_and_remesh(rec, target_vertices=2000)
    assert mfig["topology_after"]["components"] == 1
    d = _distance(mesh, out.vertices) / height
    assert d.mean() < 0.002


def test_box_of_uniform_noise_is_still_refused():
    rng = np.random.default_rng(5)
    box = rng.uniform(0.0, 1.0, size=(20_000, 3))
    est = noise_estimate(box)
    assert not est["resolved"] and est["variation"] > 0.18  # a volume at every neighbourhood size
    with pytest.raises(InputError, match="do not lie on a surface"):
        _stage_clean({"points": box}, {})


def test_ordinary_scan_is_not_adapted(body):
    mesh, _ = body
    scan = virtual_scan(mesh.vertices, mesh.faces, resolution=(160, 240), seed=6)  # the scanner's default noise
    res, fig = clean_points(scan.points)
    assert not fig["noise_adapted"] and fig["voxel_used"] == 0.0 and fig["noise_to_spacing"] < 1.0
    off, _ = clean_points(scan.points, max_noise_to_spacing=0.0)
    for key in ("kept_index", "merged_into"):
        np.testing.assert_array_equal(res[key], off[key])
    # The surface test and the normals keep their usual neighbourhoods too.
    _, sfig = _stage_clean({"points": scan.points}, {})
    assert sfig["surface_variation_k"] == 20
    assert sfig["surface_variation"] == pytest.approx(surface_variation(scan.points[res["kept_index"]]), abs=1e-4)
    _, nfig = estimate_normals(scan.points[res["kept_index"]])
    assert nfig["pca_k"] == 30 and nfig["pca_radius_factor"] == 8.0


def test_sparse_noisy_cloud_keeps_its_points_and_passes():
    """Too few points to downsample: the wider neighbourhoods alone must accept it."""
    rng = np.random.default_rng(8)
    d = rng.normal(size=(8000, 3))
    p = d / np.linalg.norm(d, axis=1, keepdims=True) * (1.0 + rng.normal(scale=0.06, size=(8000, 1)))
    arrays, fig = _stage_clean({"points": p}, {"min_points": 1000})
    assert fig["noise_to_spacing"] > 1.0 and not fig["noise_adapted"] and fig["voxel_used"] == 0.0
    assert fig["surface_variation_k"] > 20 and fig["surface_variation"] < 0.15
    normals, nfig = estimate_normals(p[arrays["kept_index"]])
    assert nfig["pca_k"] > 30  # widened to the scale that resolves the noise
    radial = p[arrays["kept_index"]]
    assert (np.einsum("ij,ij->i", normals, radial) > 0).mean() > 0.95
