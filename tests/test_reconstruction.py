"""Scan front end: cleaning, normals, reconstruction, topology, remeshing.

Clouds are generated here: dense samples of closed surfaces (sphere, torus,
two touching spheres) with Gaussian noise and uniform outliers, so every
expected answer (outliers, outward direction, true surface, genus) is known.
"""

from __future__ import annotations

import dataclasses
import inspect

import numpy as np
import pytest

from data_tools.shapes import icosphere, sample_surface, torus
from scanmatch.errors import InputError
from scanmatch.mesh import Mesh, validate_mesh
from scanmatch.options import CleanOptions, NormalsOptions, ReconstructOptions, RemeshOptions
from scanmatch.reconstruction import (
    clean_points,
    estimate_normals,
    point_to_vertex,
    reconstruct_mesh,
    repair_and_remesh,
    scale_estimate,
    topology_report,
)

# --------------------------------------------------------------------------- #
# generated clouds
# --------------------------------------------------------------------------- #

def _sample(v: np.ndarray, f: np.ndarray, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """n area-uniform samples of a triangle mesh and their face normals."""
    return sample_surface(v, f, n, rng)


def _with_outliers(p: np.ndarray, n_out: int, rng: np.random.Generator, pad: float = 0.5):
    """Shuffle ``p`` with ``n_out`` uniform outliers in its padded box; mask of surface rows."""
    lo, hi = p.min(axis=0), p.max(axis=0)
    size = hi - lo
    out = rng.uniform(lo - pad * size, hi + pad * size, size=(n_out, 3))
    pts = np.vstack([p, out])
    perm = rng.permutation(len(pts))
    return pts[perm], perm < len(p)


def _sphere_cloud(n: int = 30_000, noise: float = 0.002, seed: int = 0, radius: float = 1.0):
    rng = np.random.default_rng(seed)
    v, f = icosphere(4, radius)
    p, _ = _sample(v, f, n, rng)
    p = p / np.linalg.norm(p, axis=1, keepdims=True) * radius  # on the true sphere
    return p + rng.normal(scale=noise * radius, size=p.shape), rng


def _torus_cloud(n: int = 40_000, noise: float = 0.002, seed: int = 1):
    rng = np.random.default_rng(seed)
    v, f = torus(1.0, 0.35, 96, 36)
    p, _ = _sample(v, f, n, rng)
    return p + rng.normal(scale=noise, size=p.shape), rng


@pytest.fixture(scope="module")
def noisy_sphere():
    """Noisy unit sphere with 2% outliers and 25 NaN rows."""
    p, rng = _sphere_cloud()
    pts, surface = _with_outliers(p, 600, rng)
    nan_rows = rng.choice(len(pts), size=25, replace=False)
    pts[nan_rows] = np.nan
    surface[nan_rows] = False
    return pts, surface, nan_rows


@pytest.fixture(scope="module")
def sphere_mesh():
    p, _ = _sphere_cloud()
    n, _ = estimate_normals(p)
    mesh, figures = reconstruct_mesh(p, n, depth=6)
    return mesh, figures


def _chain(points: np.ndarray, depth: int = 6):
    res, fc = clean_points(points)
    kept, merged = res["kept_index"], res["merged_into"]
    p = points[kept]
    n, fn = estimate_normals(p)
    mesh, fr = reconstruct_mesh(p, n, depth=depth)
    return kept, merged, fc, n, fn, mesh, fr


# --------------------------------------------------------------------------- #
# options: one definition of every default
# --------------------------------------------------------------------------- #

@pytest.mark.parametrize("function, options", [
    (clean_points, CleanOptions),
    (estimate_normals, NormalsOptions),
    (reconstruct_mesh, ReconstructOptions),
    (repair_and_remesh, RemeshOptions),
], ids=["clean", "normals", "reconstruct", "remesh"])
def test_keyword_options_are_the_options_dataclass(function, options):
    params = inspect.signature(function).parameters.values()
    keywords = {p.name: p.default for p in params if p.kind is inspect.Parameter.KEYWORD_ONLY and p.name != "name"}
    fields = {f.name: f.default for f in dataclasses.fields(options)}
    assert set(keywords) == set(fields)
    assert keywords == fields  # same defaults (types included: 4.0, not 4)
    assert all(type(keywords[k]) is type(fields[k]) for k in fields)


# --------------------------------------------------------------------------- #
# scale
# --------------------------------------------------------------------------- #

def test_scale_estimate_follows_units_and_ignores_duplicates_and_nan():
    p, _ = _sphere_cloud(n=5000)
    s = scale_estimate(p)
    # Uniform samples of the unit sphere: P(no neighbour within s) = exp(-n s^2 / 4) = 1/2.
    assert s == pytest.approx(np.sqrt(4.0 * np.log(2.0) / len(p)), rel=0.05)
    assert scale_estimate(p * 1000.0) == pytest.approx(1000.0 * s, rel=1e-9)
    doubled = np.vstack([p, p, [[np.nan, 0.0, 0.0]]])
    assert scale_estimate(doubled) == pytest.approx(s, rel=0.05)
    with pytest.raises(InputError, match="scale"):
        scale_estimate(np.zeros((3, 3)))


# --------------------------------------------------------------------------- #
# clean_points
# --------------------------------------------------------------------------- #

def test_clean_removes_outliers_keeps_surface(noisy_sphere):
    pts, surface, nan_rows = noisy_sphere
    res, fig = clean_points(pts, reattach_factor=0)
    kept, merged = res["kept_index"], res["merged_into"]
    assert kept.dtype == np.int64 and merged.dtype == np.int64
    assert np.all(np.diff(kept) > 0) and kept.min() >= 0 and kept.max() < len(pts)
    assert np.isfinite(pts[kept]).all()
    outliers = ~surface & np.isfinite(pts).all(axis=1)
    assert (~np.isin(np.flatnonzero(outliers), kept)).mean() > 0.9  # most outliers gone
    assert np.isin(np.flatnonzero(surface), kept).mean() > 0.97  # most surface kept
    # Without downsampling every kept point represents itself, the rest is -1.
    np.testing.assert_array_equal(merged[kept], np.arange(len(kept)))
    assert (merged >= 0).sum() == len(kept)
    assert np.all(merged[nan_rows] == -1)
    assert fig["points_in"] == len(pts) and fig["nan_removed"] == len(nan_rows)
    assert fig["points_kept"] == len(kept)
    assert (fig["nan_removed"] + fig["statistical_removed"] + fig["radius_removed"]
            + fig["cluster_removed"] + fig["points_kept"]) == len(pts)
    assert fig["clusters_found"] == 1  # the surviving outliers are DBSCAN noise, not clusters
    # Reattachment: far outliers stay -1; genuine samples that the statistical
    # test dropped (it always takes a tail: here none thanks to the outliers'
    # spread, ~3% on the bare sphere) inherit the nearest kept point.
    res2, fig2 = clean_points(pts)
    np.testing.assert_array_equal(res2["kept_index"], kept)
    m2 = res2["merged_into"]
    assert (m2[surface] >= 0).all() and (m2[outliers] < 0).mean() > 0.95
    assert np.all(m2[nan_rows] == -1) and np.all(m2[kept] == np.arange(len(kept)))
    bare, _ = _sphere_cloud()
    res3, fig3 = clean_points(bare)
    assert fig3["statistical_removed"] > 0.01 * len(bare) and fig3["reattached"] > 0
    assert (res3["merged_into"] >= 0).mean() > 0.995
    near = res3["merged_into"] >= 0
    gap = np.linalg.norm(bare[near] - bare[res3["kept_index"][res3["merged_into"][near]]], axis=1)
    assert gap.max() <= CleanOptions().reattach_factor * fig3["spacing"]


def test_clean_voxel_returns_input_representatives_and_merge_map(noisy_sphere):
    pts, _, _ = noisy_sphere
    res, fig = clean_points(pts, voxel_factor=4.0)
    kept, merged = res["kept_index"], res["merged_into"]
    full = clean_points(pts)[0]["kept_index"]
    np.testing.assert_array_equal(clean_points(pts, voxel=4.0)[0]["kept_index"], kept)  # alias
    assert len(kept) < 0.4 * len(full)
    assert np.all(np.diff(kept) > 0) and np.isfinite(pts[kept]).all()
    np.testing.assert_array_equal(merged[kept], np.arange(len(kept)))
    survivors = np.flatnonzero(merged >= 0)
    # Voxels dropped by DBSCAN take their members with them.
    assert len(kept) < len(survivors) <= len(kept) + fig["voxel_merged"] + fig["reattached"]
    # A merged point lies in its representative's voxel (within a voxel
    # diagonal); a reattached one within reattach_factor (4) spacings of its kept point.
    gap = np.linalg.norm(pts[survivors] - pts[kept[merged[survivors]]], axis=1)
    reach = max(4.0 * np.sqrt(3), CleanOptions().reattach_factor)
    assert gap.max() <= reach * fig["spacing"] * 1.0001
    # Every surface point kept at full resolution still gets a representative.
    assert np.isin(full, survivors).mean() > 0.99


def test_clean_downsamples_a_dense_scan_to_max_points_first(noisy_sphere):
    pts, surface, nan_rows = noisy_sphere
    res, fig = clean_points(pts, max_points=8000)
    kept, merged = res["kept_index"], res["merged_into"]
    assert abs(fig["presampled_points"] - 8000) <= 0.06 * 8000 and len(kept) <= fig["presampled_points"]
    assert np.all(np.diff(kept) > 0) and np.isfinite(pts[kept]).all()
    np.testing.assert_array_equal(merged[kept], np.arange(len(kept)))
    # Every surface point still gets a kept point near it (its voxel's, or reattached); far outliers none.
    outliers = ~surface & np.isfinite(pts).all(axis=1)
    assert (merged[surface] >= 0).mean() > 0.995 and (merged[outliers] < 0).mean() > 0.9
    assert np.all(merged[nan_rows] == -1)
    near = merged >= 0
    gap = np.linalg.norm(pts[near] - pts[kept[merged[near]]], axis=1)
    assert np.median(gap) < fig["spacing"]  # spacing: that of the representatives
    # Not denser than max_points: nothing changes.
    np.testing.assert_array_equal(clean_points(pts, max_points=len(pts))[0]["kept_index"],
                                  clean_points(pts, max_points=0)[0]["kept_index"])


def test_clean_reports_the_dropped_clusters():
    """A large part that falls apart from the body (a leg on a sparse view) must show in the figures."""
    rng = np.random.default_rng(9)
    body, _ = _sphere_cloud(n=20_000, seed=9)
    leg, _ = _sphere_cloud(n=4_000, seed=10, radius=0.45)
    speck, _ = _sphere_cloud(n=1_000, seed=11, radius=0.22)
    p = rng.permutation(np.vstack([body, leg + [3.0, 0, 0], speck + [0, 3.0, 0]]))
    res, fig = clean_points(p)
    assert fig["clusters_found"] == 3 and fig["points_kept"] > 0.95 * 20_000
    sizes = fig["dropped_clusters"]
    assert len(sizes) == 2 and sizes[0] > 0.9 * 4_000 and 0.9 * 1_000 < sizes[1] <= 1_000
    reached = fig["points_in"] - fig["statistical_removed"] - fig["radius_removed"]
    assert fig["dropped_cluster_fractions"] == [round(c / reached, 4) for c in sizes]
    assert fig["dropped_fraction"] == pytest.approx(sum(sizes) / reached, abs=1e-4)
    # Counted in input points also when downsampling merges them into representatives.
    _, vfig = clean_points(p, voxel_factor=3.0)
    assert vfig["dropped_clusters"][0] == pytest.approx(sizes[0], rel=0.02)
    # Nothing dropped: empty list, zero fraction.
    _, one = clean_points(body)
    assert one["dropped_clusters"] == [] and one["dropped_fraction"] == 0.0
    # keep_largest=False keeps clusters above min_cluster_fraction and reports the rest.
    _, most = clean_points(p, keep_largest=False, min_cluster_fraction=0.1)
    assert len(most["dropped_clusters"]) == 1 and most["dropped_clusters"][0] == sizes[1]


def test_clean_errors_name_the_stage():
    with pytest.raises(InputError, match="^clean: .*empty"):
        clean_points(np.zeros((0, 3)))
    with pytest.raises(InputError, match="^clean: all 3000 points have NaN"):
        clean_points(np.full((3000, 3), np.nan))
    with pytest.raises(InputError, match="^clean: .*shape"):
        clean_points(np.zeros((10, 2)))
    with pytest.raises(InputError, match="^clean: only 400 finite points"):
        clean_points(_sphere_cloud(n=400)[0])
    # Isolated pairs: each point's only neighbour is its twin, so the spacing
    # is the twin distance and nothing has a dense neighbourhood.
    rng = np.random.default_rng(3)
    centres = rng.uniform(0, 1, size=(1500, 3))
    pairs = np.vstack([centres, centres + rng.normal(scale=1e-4, size=centres.shape)])
    with pytest.raises(InputError, match="^clean: all .* removed as outliers"):
        clean_points(pairs)
    with pytest.raises(InputError, match="^clean: all .* removed as outliers"):
        clean_points(_sphere_cloud(n=3000)[0], radius_factor=1e-3)


# --------------------------------------------------------------------------- #
# scale invariance (mm vs m, placement)
# --------------------------------------------------------------------------- #

def test_millimetres_and_metres_give_the_same_result():
    p, rng = _torus_cloud(n=30_000)
    metres, _ = _with_outliers(p, 300, rng)
    mm = metres * 1000.0 + np.array([2500.0, -800.0, 120.0])
    a = _chain(metres)
    b = _chain(mm)
    for key in ("nan_removed", "statistical_removed", "radius_removed", "clusters_found",
                "cluster_removed", "points_kept"):
        assert a[2][key] == b[2][key], key
    np.testing.assert_array_equal(a[0], b[0])
    assert a[2]["spacing"] * 1000.0 == pytest.approx(b[2]["spacing"], rel=1e-9)
    assert (np.einsum("ij,ij->i", a[3], b[3]) > 0).mean() > 0.999  # same normals
    ta, tb = topology_report(a[5]), topology_report(b[5])
    for key in ("components", "genus", "boundary_loops"):
        assert ta[key] == tb[key], key
    assert ta["genus"] == 1
    assert abs(ta["vertices"] - tb["vertices"]) <= 0.01 * ta["vertices"]
    ra, fa = repair_and_remesh(a[5], target_vertices=1500)
    rb, fb = repair_and_remesh(b[5], target_vertices=1500)
    assert fa["topology_after"]["genus"] == fb["topology_after"]["genus"] == 1
    assert abs(ra.n_vertices - rb.n_vertices) <= 0.03 * ra.n_vertices


# --------------------------------------------------------------------------- #
# normals
# --------------------------------------------------------------------------- #

def test_normals_point_outward_on_sphere():
    p, _ = _sphere_cloud()
    n, fig = estimate_normals(p)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-9)
    radial = p / np.linalg.norm(p, axis=1, keepdims=True)
    dots = np.einsum("ij,ij->i", n, radial)
    assert (dots > 0).mean() > 0.95
    assert np.median(dots) > 0.95  # and they are normals, not just outward-ish
    assert fig["outward_fraction"] > 0.95 and fig["points"] == len(p)
    # The voxel-subset path for large clouds.
    n2, fig2 = estimate_normals(p, coarse_target=3000)
    assert fig2["orientation_subset"] < 0.2 * len(p)
    assert (np.einsum("ij,ij->i", n2, radial) > 0).mean() > 0.95


def test_scanner_normals_are_used_and_reoriented():
    p, rng = _sphere_cloud(n=10_000)
    radial = p / np.linalg.norm(p, axis=1, keepdims=True)
    signs = rng.choice([-1.0, 1.0], size=len(p))
    given = radial * signs[:, None] * 3.0  # random signs, not unit length
    given[:50] = 0.0  # missing scanner normals are estimated
    n, fig = estimate_normals(p, given)
    assert fig["scanner_normals_used"] == len(p) - 50
    np.testing.assert_allclose(n[50:], radial[50:], atol=1e-9)
    assert (np.einsum("ij,ij->i", n[:50], radial[:50]) > 0.5).all()
    assert fig["flipped_fraction"] == pytest.approx((signs[50:] < 0).mean(), abs=0.01)


def test_normals_outward_on_two_close_spheres_and_torus():
    rng = np.random.default_rng(5)
    v, f = icosphere(4, 1.0)
    a, _ = _sample(v, f, 15_000, rng)
    b, _ = _sample(v, f, 15_000, rng)
    centres = np.array([[-1.03, 0, 0], [1.03, 0, 0]])  # a 0.06 gap
    p = np.vstack([a + centres[0], b + centres[1]])
    n, _ = estimate_normals(p)
    which = np.repeat([0, 1], 15_000)
    radial = p - centres[which]
    assert (np.einsum("ij,ij->i", n, radial) > 0).mean() > 0.97

    q, _ = _torus_cloud(n=20_000)
    nt, _ = estimate_normals(q)
    ring = q.copy()
    ring[:, 2] = 0
    ring = ring / np.linalg.norm(ring, axis=1, keepdims=True)  # direction to the tube axis
    tube_out = q - ring * 1.0
    assert (np.einsum("ij,ij->i", nt, tube_out) > 0).mean() > 0.97


def test_normals_errors():
    with pytest.raises(InputError, match="^normals: "):
        estimate_normals(np.zeros((5, 3)))
    with pytest.raises(InputError, match="^normals: .*NaN"):
        estimate_normals(np.vstack([_sphere_cloud(n=100)[0], [[np.nan, 0, 0]]]))
    with pytest.raises(InputError, match="^normals: orient must be 'outward' or 'keep', got 'inward'"):
        estimate_normals(_sphere_cloud(n=100)[0], orient="inward")
    p = _sphere_cloud(n=2000)[0]
    kept_signs, fig = estimate_normals(p, orient="keep")
    assert fig["flipped_fraction"] == 0.0 and kept_signs.shape == p.shape
    # 'keep' keeps the PCA signs: orienting only flips some of them.
    outward, _ = estimate_normals(p)
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", kept_signs, outward)), 1.0, atol=1e-12)
    # The old spelling 'none' is still accepted (not advertised).
    np.testing.assert_array_equal(estimate_normals(p, orient="none")[0], kept_signs)


# --------------------------------------------------------------------------- #
# reconstruction
# --------------------------------------------------------------------------- #

def test_poisson_sphere_is_close_and_genus_zero(sphere_mesh):
    mesh, fig = sphere_mesh
    r = np.linalg.norm(mesh.vertices, axis=1)
    assert np.abs(r - 1.0).mean() < 0.01
    assert np.abs(r - 1.0).max() < 0.05
    topo = topology_report(mesh)
    assert topo["components"] == 1 and topo["genus"] == 0
    assert topo["manifold"] and topo["consistently_oriented"]
    assert topo["boundary_loops"] <= 3  # trimming may open a pinhole at most
    # Faces follow the outward normals: positive enclosed volume.
    c = mesh.vertices[mesh.faces]
    volume = np.einsum("ij,ij->i", c[:, 0], np.cross(c[:, 1], c[:, 2])).sum() / 6.0
    assert volume == pytest.approx(4.0 / 3.0 * np.pi, rel=0.05)
    assert fig["vertices"] == mesh.n_vertices and fig["faces"] == mesh.n_faces


def test_poisson_trims_the_balloon_over_a_missing_cap():
    p, _ = _sphere_cloud(n=25_000)
    p = p[p[:, 2] < 0.7]  # an unseen cap, like the soles of a standing body
    n, _ = estimate_normals(p)
    mesh, fig = reconstruct_mesh(p, n, depth=6)
    assert fig["faces_trimmed_distance"] + fig["faces_trimmed_density"] > 0
    # No surface over the hole (the balloon peaks near the pole, z ~ 1); a
    # rim within the trimming distance (3 octree cells) may stay.
    assert np.linalg.norm(mesh.vertices - [0, 0, 1.0], axis=1).min() > 0.4
    assert mesh.vertices[:, 2].max() < 0.85
    assert topology_report(mesh)["boundary_loops"] >= 1


def test_torus_is_genus_one():
    q, _ = _torus_cloud()
    n, _ = estimate_normals(q)
    mesh, _ = reconstruct_mesh(q, n, depth=6)
    topo = topology_report(mesh)
    assert topo["genus"] == 1 and topo["components"] == 1


def test_touching_spheres_are_glued_into_one_component():
    rng = np.random.default_rng(7)
    v, f = icosphere(4, 1.0)
    a, _ = _sample(v, f, 15_000, rng)
    b, _ = _sample(v, f, 15_000, rng)
    # Tangent at the origin; the scanner sees nothing where they touch.
    p = np.vstack([a + [-1.0, 0, 0], b + [1.0, 0, 0]])
    p = p[np.abs(p[:, 0]) > 0.05]
    p += rng.normal(scale=0.002, size=p.shape)
    res, fig = clean_points(p, keep_largest=False)
    kept = res["kept_index"]
    assert fig["points_kept"] > 0.95 * len(p)  # statistical removal takes a genuine tail
    n, _ = estimate_normals(p[kept])
    mesh, rfig = reconstruct_mesh(p[kept], n, depth=7)
    topo = topology_report(mesh)
    assert topo["components"] == 1 and rfig["components_dropped"] == 0  # a topological merge
    assert topo["genus"] == 0  # two spheres joined by a neck
    # Both spheres are there: the merged mesh spans both.
    assert mesh.vertices[:, 0].min() < -1.9 and mesh.vertices[:, 0].max() > 1.9


def test_ball_pivoting_alternative():
    p, _ = _sphere_cloud(n=8000, noise=0.0005)
    n, _ = estimate_normals(p)
    mesh, fig = reconstruct_mesh(p, n, method="ball_pivoting")
    assert fig["method"] == "ball_pivoting" and mesh.n_faces > 0.8 * 2 * len(p)
    assert np.abs(np.linalg.norm(mesh.vertices, axis=1) - 1.0).mean() < 0.01


def test_reconstruct_errors():
    p, _ = _sphere_cloud(n=3000)
    n, _ = estimate_normals(p)
    with pytest.raises(InputError, match="^reconstruct: normals"):
        reconstruct_mesh(p, n[:-1])
    with pytest.raises(InputError, match="^reconstruct: "):
        reconstruct_mesh(np.zeros((0, 3)), np.zeros((0, 3)))
    with pytest.raises(InputError, match="^reconstruct: method"):
        reconstruct_mesh(p, n, method="marching")
    with pytest.raises(InputError, match="^reconstruct: .*no faces"):
        reconstruct_mesh(p, n, depth=6, max_distance=1e-9)


# --------------------------------------------------------------------------- #
# topology report
# --------------------------------------------------------------------------- #

def test_topology_report_on_known_meshes():
    v, f = icosphere(2)
    t = topology_report(Mesh(v, f))
    assert (t["genus"], t["components"], t["boundary_loops"], t["euler_characteristic"]) == (0, 1, 0, 2)
    assert t["closed"] and t["manifold"] and t["consistently_oriented"]
    tv, tf = torus()
    assert topology_report(Mesh(tv, tf))["genus"] == 1
    # Two holes (fans of two far vertices) on a sphere: genus 0, 2 loops.
    holes = f[~np.isin(f, [0, 3]).any(axis=1)]
    t = topology_report(Mesh(v, holes))
    assert (t["genus"], t["boundary_loops"], t["unreferenced_vertices"]) == (0, 2, 2)
    # Two holes touching at one vertex are still two loops.
    fan = np.flatnonzero((f == 0).any(axis=1))
    apart = [i for i in fan[1:] if len(set(f[i]) & set(f[fan[0]])) == 1][0]
    t = topology_report(Mesh(v, np.delete(f, [fan[0], apart], axis=0)))
    assert t["boundary_loops"] == 2 and t["genus"] == 0 and t["non_manifold_vertices"] == 1
    # A fin on an edge: non-manifold edge.
    fin = Mesh(np.vstack([v, [[3.0, 3.0, 3.0]]]), np.vstack([f, [[f[0, 0], f[0, 1], len(v)]]]))
    t = topology_report(fin)
    assert t["non_manifold_edges"] == 1 and not t["manifold"]
    # Two spheres sharing one vertex: non-manifold vertex, one component.
    v2 = v + [2.0 * v[:, 0].max(), 0, 0]
    i, j = int(np.argmax(v[:, 0])), int(np.argmin(v2[:, 0]))
    f2 = f + len(v)
    f2[f2 == j + len(v)] = i
    t = topology_report(Mesh(np.vstack([v, v2]), np.vstack([f, f2])))
    assert t["components"] == 1 and t["non_manifold_vertices"] == 1
    # Separate spheres, a flipped face.
    t = topology_report(Mesh(np.vstack([v, v2]), np.vstack([f, f + len(v)])))
    assert t["components"] == 2 and t["genus"] == 0 and t["genus_per_component"] == [0, 0]
    flipped = f.copy()
    flipped[0] = flipped[0, [0, 2, 1]]
    assert not topology_report(Mesh(v, flipped))["consistently_oriented"]
    assert topology_report(Mesh(v, np.zeros((0, 3))))["faces"] == 0


# --------------------------------------------------------------------------- #
# repair and remesh
# --------------------------------------------------------------------------- #

@pytest.mark.parametrize("method", ["isotropic", "decimate"])
def test_repair_and_remesh_hits_target(sphere_mesh, method):
    mesh, _ = sphere_mesh
    out, fig = repair_and_remesh(mesh, target_vertices=2000, method=method)
    validate_mesh(out)
    assert abs(out.n_vertices - 2000) <= 0.15 * 2000
    topo = fig["topology_after"]
    assert topo["components"] == 1 and topo["manifold"] and topo["genus"] == 0
    assert topo["consistently_oriented"] and topo["unreferenced_vertices"] == 0
    assert fig["vertices_after"] == out.n_vertices and fig["vertices_before"] == mesh.n_vertices
    assert np.abs(np.linalg.norm(out.vertices, axis=1) - 1.0).mean() < 0.01


def test_repair_fixes_a_defective_mesh():
    v, f = icosphere(4)
    n = len(v)
    f = f[~(f == 0).any(axis=1)]  # a pinhole
    island_v, island_f = icosphere(1, 0.05)
    v = np.vstack([v, island_v + 3.0, [[9.0, 9.0, 9.0]]])  # floating blob + unreferenced vertex
    f = np.vstack([f, island_f + n,
                   f[:1],  # exact duplicate face
                   f[1:2, [0, 2, 1]],  # opposite duplicate
                   [[f[5, 0], f[5, 1], n + 5]]])  # a fin: non-manifold edge
    mesh = Mesh(v, f, name="broken")
    assert not topology_report(mesh)["manifold"]
    out, fig = repair_and_remesh(mesh, target_vertices=1500)
    validate_mesh(out)
    topo = topology_report(out)
    assert topo["components"] == 1 and topo["manifold"] and topo["genus"] == 0
    assert fig["components_removed"] >= 1 and fig["holes_closed"] >= 1
    assert abs(out.n_vertices - 1500) <= 0.15 * 1500


def test_repair_errors():
    with pytest.raises(InputError, match="^repair: "):
        repair_and_remesh(Mesh(np.zeros((3, 3)), np.zeros((0, 3))))
    v, f = icosphere(2)
    with pytest.raises(InputError, match="^repair: method"):
        repair_and_remesh(Mesh(v, f), method="voxel")


# --------------------------------------------------------------------------- #
# point_to_vertex
# --------------------------------------------------------------------------- #

def test_point_to_vertex_matches_brute_force():
    rng = np.random.default_rng(2)
    verts = rng.normal(size=(300, 3))
    pts = rng.normal(size=(500, 3))
    pts[7] = np.nan
    idx, dist = point_to_vertex(pts, verts)
    d = np.linalg.norm(pts[:, None] - verts[None], axis=2)
    ok = np.isfinite(pts).all(axis=1)
    np.testing.assert_array_equal(idx[ok], np.argmin(d[ok], axis=1))
    np.testing.assert_allclose(dist[ok], d[ok].min(axis=1))
    assert idx[7] == -1 and np.isinf(dist[7]) and idx.dtype == np.int64
    with pytest.raises(InputError, match="^point_to_vertex: "):
        point_to_vertex(pts, np.zeros((0, 3)))
