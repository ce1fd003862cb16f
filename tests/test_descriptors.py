"""Tests of scanmatch.descriptors (SHOT): layout, invariances, degeneracy, errors.

Meshes are built here: subdivided icospheres displaced by a smooth,
non-symmetric function (a perfect sphere has degenerate LRFs everywhere).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from data_tools.shapes import ridged_sphere
from scanmatch.descriptors import (
    SHOT_DIM,
    SHOT_SAMPLE_SPACINGS,
    multiscale_shot,
    sampled_shot,
    shot,
    shot_lrf,
    shot_radius,
    shot_sample_count,
)
from scanmatch.errors import InputError
from scanmatch.mesh import subdivide, surface_area, vertex_normals

# ------------------------------------------------------------------ meshes

@pytest.fixture(scope="module")
def bumpy() -> tuple[np.ndarray, np.ndarray]:
    return ridged_sphere(4)  # 2562 vertices


def well_conditioned(vertices: np.ndarray, radius: float, gap: float = 0.05) -> np.ndarray:
    """(n,) bool: valid LRF with relative eigenvalue gaps above ``gap``."""
    lrf = shot_lrf(vertices, radius)
    e = lrf.eigenvalues
    with np.errstate(invalid="ignore"):
        ok = ((e[:, 0] - e[:, 1]) > gap * e[:, 0]) & ((e[:, 1] - e[:, 2]) > gap * e[:, 0])
    return ok & lrf.valid


def random_rigid(seed: int) -> tuple[np.ndarray, np.ndarray]:
    rot = Rotation.random(random_state=seed).as_matrix()
    shift = np.random.default_rng(seed).normal(size=3) * 5.0
    return rot, shift


# ---------------------------------------------- literal per-point reference

def reference_shot(v: np.ndarray, normals: np.ndarray, radius: float,
                   points: np.ndarray, min_neighbors: int = 5) -> np.ndarray:
    """Per-point transcription of PCL's SHOTEstimation::interpolateSingleChannel.

    Uses PCL's bit trick for the sector index (independent of the module's
    atan2 floor) and the module's documented deviations: cosine neighbour
    not wrapped modulo 10, LRF ties broken by the weighted projection sum.
    """
    nb_cos = 10
    r12, r14, r34 = radius / 2, radius / 4, 3 * radius / 4
    out = np.zeros((len(points), SHOT_DIM))
    for row, p in enumerate(points):
        dvec = v - v[p]
        dist = np.linalg.norm(dvec, axis=1)
        nb = np.flatnonzero((dist <= radius) & (dist > 0))
        if len(nb) < min_neighbors:
            continue
        q, dd = dvec[nb], dist[nb]
        w = radius - dd
        cov = np.einsum("k,ka,kb->ab", w, q, q) / w.sum()
        _, evecs = np.linalg.eigh(cov)
        x, z = evecs[:, 2].copy(), evecs[:, 0].copy()
        for ax in (x, z):
            pr = q @ ax
            score = 2 * np.sum(pr >= 0) - len(nb)
            if score < 0 or (score == 0 and np.sum(w * pr) < 0):
                ax *= -1.0
        y = np.cross(z, x)
        h = np.zeros(SHOT_DIM)
        for k in range(len(nb)):
            n = normals[nb[k]]
            if not np.any(n):
                continue
            cosd = float(np.clip(n @ z, -1.0, 1.0))
            bd = (1.0 + cosd) * nb_cos / 2
            xf, yf, zf = q[k] @ x, q[k] @ y, q[k] @ z
            distance = dd[k]
            bit4 = 1 if (yf > 0 or (yf == 0.0 and xf < 0)) else 0
            bit3 = (1 - bit4) if (xf > 0 or (xf == 0.0 and yf > 0)) else bit4
            di = ((bit4 << 3) + (bit3 << 2)) << 1
            if xf * yf > 0 or xf == 0.0:
                di += 0 if abs(xf) >= abs(yf) else 4
            else:
                di += 4 if abs(xf) > abs(yf) else 0
            di += 1 if zf > 0 else 0
            di += 2 if distance > r12 else 0
            step = int(np.floor(bd + 0.5))
            vol = di * (nb_cos + 1)
            bd -= step
            iw = 1 - abs(bd)
            if bd > 0:
                h[vol + step + 1] += bd  # PCL: (step + 1) % 10
            else:
                h[vol + step - 1 if step > 0 else vol] += -bd
            if distance > r12:
                rdist = (distance - r34) / r12
                if distance > r34:
                    iw += 1 - rdist
                else:
                    iw += 1 + rdist
                    h[(di - 2) * (nb_cos + 1) + step] -= rdist
            else:
                rdist = (distance - r14) / r12
                if distance < r14:
                    iw += 1 + rdist
                else:
                    iw += 1 - rdist
                    h[(di + 2) * (nb_cos + 1) + step] += rdist
            inc = np.arccos(np.clip(zf / distance, -1.0, 1.0))
            if inc > np.pi / 2 or (abs(inc - np.pi / 2) < 1e-30 and zf <= 0):
                idist = (inc - 3 * np.pi / 4) / (np.pi / 2)
                if inc > 3 * np.pi / 4:
                    iw += 1 - idist
                else:
                    iw += 1 + idist
                    h[(di + 1) * (nb_cos + 1) + step] -= idist
            else:
                idist = (inc - np.pi / 4) / (np.pi / 2)
                if inc < np.pi / 4:
                    iw += 1 + idist
                else:
                    iw += 1 - idist
                    h[(di - 1) * (nb_cos + 1) + step] += idist
            if yf != 0.0 or xf != 0.0:
                az = np.arctan2(yf, xf)
                sel = di >> 2
                adist = (az - (-7 * np.pi / 8 + np.pi / 4 * sel)) / (np.pi / 4)
                assert -0.5 - 1e-9 <= adist <= 0.5 + 1e-9  # sector trick == atan2 sectors
                adist = max(-0.5, min(adist, 0.5))
                if adist > 0:
                    iw += 1 - adist
                    h[((di + 4) % 32) * (nb_cos + 1) + step] += adist
                else:
                    iw += 1 + adist
                    h[((di - 4 + 32) % 32) * (nb_cos + 1) + step] -= adist
            h[vol + step] += iw
        out[row] = h / np.linalg.norm(h)
    return out


# ------------------------------------------------------------------- tests

def test_shape_dtype_and_unit_norm(bumpy):
    v, f = bumpy
    radius = shot_radius(v, f)
    desc, valid = shot(v, f, radius, return_valid=True)
    assert desc.shape == (len(v), SHOT_DIM) == (2562, 352)
    assert desc.dtype == np.float64
    assert valid.all()
    assert np.all(desc >= 0)
    np.testing.assert_allclose(np.linalg.norm(desc, axis=1), 1.0, atol=1e-12)
    # Without return_valid: just the array, identical values.
    np.testing.assert_array_equal(shot(v, f, radius), desc)
    # Into a given array (stale values are overwritten): the same values, in place.
    out = np.full_like(desc, 5.0)
    assert shot(v, f, radius, out=out) is out
    np.testing.assert_array_equal(out, desc)


@pytest.mark.parametrize("subdiv, scale", [(3, 1.0), (4, 0.3)])
def test_matches_per_point_pcl_transcription(subdiv, scale):
    v, f = ridged_sphere(subdiv)
    v = v * scale
    radius = 0.15 * np.sqrt(surface_area(v, f))
    pts = np.arange(0, len(v), max(1, len(v) // 40))
    ref = reference_shot(v, vertex_normals(v, f), radius, pts)
    got = shot(v, f, radius)[pts]
    np.testing.assert_allclose(got, ref, atol=1e-10)


def test_lrf_properties(bumpy):
    v, f = bumpy
    radius = shot_radius(v, f)
    lrf = shot_lrf(v, radius)
    assert lrf.frames.shape == (len(v), 3, 3) and lrf.eigenvalues.shape == (len(v), 3)
    assert lrf.valid.all()
    eye = np.einsum("nij,nkj->nik", lrf.frames, lrf.frames)
    np.testing.assert_allclose(eye, np.broadcast_to(np.eye(3), eye.shape), atol=1e-10)
    np.testing.assert_allclose(np.linalg.det(lrf.frames), 1.0, atol=1e-10)  # right-handed
    assert np.all(np.diff(lrf.eigenvalues, axis=1) <= 0)
    # z is the (unsigned) surface normal of the patch.
    align = np.abs(np.einsum("ni,ni->n", lrf.frames[:, 2], vertex_normals(v, f)))
    assert np.median(align) > 0.95
    # Brute force: the axes are the eigenvectors of the distance-weighted
    # covariance about the point, C = sum (R - d)(p_i - p)(p_i - p)^T / sum (R - d),
    # with its eigenvalues; x and z point to the side holding the majority
    # of the neighbours (ties need the weighted-sum fallback).
    for p in range(0, len(v), 97):
        q = v - v[p]
        dist = np.linalg.norm(q, axis=1)
        inside = (dist > 0) & (dist <= radius)
        q, w = q[inside], radius - dist[inside]
        cov = np.einsum("k,ka,kb->ab", w, q, q) / w.sum()
        np.testing.assert_allclose(lrf.eigenvalues[p], np.linalg.eigvalsh(cov)[::-1],
                                   rtol=1e-9, atol=1e-12 * np.trace(cov))
        np.testing.assert_allclose(cov @ lrf.frames[p].T, lrf.frames[p].T * lrf.eigenvalues[p],
                                   atol=1e-9 * np.trace(cov))
        for axis in (lrf.frames[p, 0], lrf.frames[p, 2]):
            proj = q @ axis
            assert np.sum(proj >= 0) >= np.sum(proj < 0)


def test_rigid_motion_invariance(bumpy):
    v, f = bumpy
    radius = shot_radius(v, f)
    good = well_conditioned(v, radius)
    assert good.mean() > 0.5  # the test is about most of the shape, not a few points
    d0 = shot(v, f, radius)
    for seed in (0, 1):
        rot, shift = random_rigid(seed)
        d1 = shot(v @ rot.T + shift, f, radius)
        err = np.abs(d1 - d0).max(axis=1)
        assert err[good].max() < 1e-6
        # Honest about the rest: ill-conditioned frames may flip, but rarely.
        assert (err < 1e-6).mean() > 0.9


def test_uniform_scale_invariance(bumpy):
    v, f = bumpy
    s = 3.7
    radius = shot_radius(v, f)
    assert shot_radius(v * s, f) == pytest.approx(s * radius, rel=1e-12)
    good = well_conditioned(v, radius)
    d0 = shot(v, f, radius)
    d1 = shot(v * s, f, radius * s)
    assert np.abs(d1 - d0)[good].max() < 1e-6


def test_descriptors_discriminate_under_motion_and_noise(bumpy):
    v, f = bumpy
    radius = shot_radius(v, f)
    d0 = shot(v, f, radius)
    rot, shift = random_rigid(7)
    rng = np.random.default_rng(3)
    # sigma = 0.0005 sqrt(A), about 2.5% of the mean edge length.
    noisy = v + rng.normal(scale=0.0005 * np.sqrt(surface_area(v, f)), size=v.shape)
    d1 = shot(noisy @ rot.T + shift, f, radius)
    # Nearest neighbour in descriptor space (Euclidean == max dot product).
    nn = np.argmax(d1 @ d0.T, axis=1)
    assert (nn == np.arange(len(v))).mean() > 0.8


def test_isolated_point_is_degenerate_and_does_not_affect_others(bumpy):
    v, f = bumpy
    radius = shot_radius(v, f)
    v2 = np.vstack([v, [[100.0, 0.0, 0.0]]])  # referenced by no face: zero normal
    desc, valid = shot(v2, f, radius, return_valid=True)
    assert not valid[-1] and valid[:-1].all()
    assert not desc[-1].any()
    np.testing.assert_array_equal(np.any(desc, axis=1), valid)
    np.testing.assert_allclose(desc[:-1], shot(v, f, radius), atol=1e-12)
    lrf = shot_lrf(v2, radius)
    assert not lrf.valid[-1] and np.isnan(lrf.frames[-1]).all()


def test_tiny_radius_all_degenerate(bumpy):
    v, f = bumpy
    desc, valid = shot(v, f, 1e-6, return_valid=True)
    assert desc.shape == (len(v), SHOT_DIM)
    assert not valid.any() and not desc.any()


def test_min_neighbors_threshold(bumpy):
    v, f = bumpy
    radius = shot_radius(v, f)
    counts = np.array([np.sum(np.linalg.norm(v - p, axis=1) <= radius) - 1 for p in v[:200]])
    k = int(np.median(counts))
    _, valid = shot(v, f, radius, min_neighbors=k, return_valid=True)
    np.testing.assert_array_equal(valid[:200], counts >= k)
    assert 0 < valid[:200].sum() < 200


def test_explicit_normals(bumpy):
    v, f = bumpy
    radius = shot_radius(v, f)
    n = vertex_normals(v, f)
    ref = shot(v, f, radius)
    np.testing.assert_allclose(shot(v, None, radius, normals=3.0 * n), ref, atol=1e-12)


def test_multiscale_is_concatenation(bumpy):
    v, f = bumpy
    r = shot_radius(v, f)
    radii = [0.5 * r, r, 1.5 * r]
    multi, valid = multiscale_shot(v, f, radii, return_valid=True)
    assert multi.shape == (len(v), 3 * SHOT_DIM)
    singles = [shot(v, f, x, return_valid=True) for x in radii]
    np.testing.assert_allclose(multi, np.hstack([d for d, _ in singles]), atol=1e-12)
    np.testing.assert_array_equal(valid, np.logical_and.reduce([ok for _, ok in singles]))


def test_shot_radius_rule(bumpy):
    v, f = bumpy
    area = surface_area(v, f)
    n = len(v)
    assert shot_radius(v, f) == pytest.approx(max(0.04 * np.sqrt(area), 4.0 * np.sqrt(area / n)))
    assert shot_radius(v, f, spacing_factor=0) == pytest.approx(0.04 * np.sqrt(area))
    assert shot_radius(v, f, 0.2) == pytest.approx(0.2 * np.sqrt(area))
    # Coarser meshes of the same shape get a larger relative radius.
    vc, fc = ridged_sphere(2)
    assert shot_radius(vc, fc) / np.sqrt(surface_area(vc, fc)) > shot_radius(v, f) / np.sqrt(area)
    # A partial shape uses the full shape's scale.
    keep = np.all(v[f][:, :, 0] > 0, axis=1)
    fp = f[keep]
    used = np.unique(fp)
    remap = np.full(n, -1)
    remap[used] = np.arange(len(used))
    vp, fp = v[used], remap[fp]
    r_part = shot_radius(vp, fp, 0.2, reference_area=area)
    assert r_part == pytest.approx(0.2 * np.sqrt(area))
    assert shot_radius(vp, fp, 0.2) < r_part


@pytest.mark.parametrize("call", [
    lambda v, f: shot(v[:, :2], f, 0.1),
    lambda v, f: shot(v[None], f, 0.1),
    lambda v, f: shot(np.zeros((0, 3)), f, 0.1),
    lambda v, f: shot(np.where(np.arange(len(v))[:, None] == 3, np.nan, v), f, 0.1),
    lambda v, f: shot(v, f + 1, 0.1),
    lambda v, f: shot(v, f[:, :2], 0.1),
    lambda v, f: shot(v, None, 0.1),
    lambda v, f: shot(v, f, 0.1, normals=np.ones((3, 3))),
    lambda v, f: shot(v, f, 0.1, normals=np.full(v.shape, np.inf)),
    lambda v, f: shot_radius(v, -f),
], ids=["2d", "3d-array", "empty", "nan", "face-range", "face-shape", "no-faces",
        "normals-shape", "normals-inf", "radius-faces"])
def test_bad_arrays_raise_input_error(bumpy, call):
    v, f = bumpy
    with pytest.raises(InputError):
        call(v, f)


@pytest.mark.parametrize("call", [
    lambda v, f: shot(v, f, 0.0),
    lambda v, f: shot(v, f, -1.0),
    lambda v, f: shot(v, f, np.nan),
    lambda v, f: shot(v, f, np.inf),
    lambda v, f: shot(v, f, 0.1, min_neighbors=1),
    lambda v, f: multiscale_shot(v, f, []),
    lambda v, f: multiscale_shot(v, f, [0.1, -0.1]),
    lambda v, f: shot_lrf(v, 0.0),
    lambda v, f: shot_radius(v, f, 0.0),
    lambda v, f: shot_radius(v, f, reference_area=-1.0),
    lambda v, f: shot(v, f, 0.1, out=np.zeros((len(v), SHOT_DIM), dtype=np.float32)),
    lambda v, f: shot(v, f, 0.1, out=np.zeros((len(v) - 1, SHOT_DIM))),
    lambda v, f: shot(v, f, 0.1, out=np.zeros((SHOT_DIM, len(v))).T),
], ids=["r0", "r-neg", "r-nan", "r-inf", "min-nb", "radii-empty", "radii-neg", "lrf-r0",
        "rel0", "ref-area", "out-dtype", "out-shape", "out-order"])
def test_bad_parameters_raise_value_error(bumpy, call):
    v, f = bumpy
    with pytest.raises(ValueError):
        call(v, f)


# ------------------------------------------------- weights, centres, dense meshes

def test_point_weights_split_a_point_into_two_halves(bumpy):
    """A neighbour listed twice at half weight each votes exactly as it did once: weighted
    votes measure the surface, not how often it is sampled. Unweighted votes do not."""
    v, f = bumpy
    radius = shot_radius(v, f)
    normals = vertex_normals(v, f)
    twice = np.arange(0, len(v), 3)  # every third vertex duplicated in place
    v2 = np.vstack([v, v[twice]])
    n2 = np.vstack([normals, normals[twice]])
    weights = np.ones(len(v2))
    weights[twice] = 0.5
    weights[len(v):] = 0.5
    ref = shot(v, None, radius, normals=normals)
    got = shot(v2, None, radius, normals=n2, point_weights=weights)[:len(v)]
    # The duplicates' own rows see their twin at distance 0 (dropped), so compare the originals.
    np.testing.assert_allclose(got, ref, atol=1e-10)
    unweighted = shot(v2, None, radius, normals=n2)[:len(v)]
    assert np.abs(unweighted - ref).max() > 1e-3
    # Constant weights are no weights at all (the descriptor is normalised).
    np.testing.assert_allclose(shot(v, f, radius, point_weights=np.full(len(v), 7.0)), shot(v, f, radius),
                               atol=1e-12)


def test_sample_count_follows_the_area_not_the_vertices(bumpy):
    """The decimated copy's density is set by the radius: a mesh subdivided (same surface, 4x the
    vertices) gets the same count, and a part of a shape gets its share of the shape's count."""
    v, f = bumpy
    radius = shot_radius(v, f)
    whole = shot_sample_count(v, f, radius)
    assert shot_sample_count(*subdivide(v, f, 1), radius) == whole
    keep = v[f].mean(axis=1)[:, 2] > 0  # the upper half of the faces
    half = f[keep]
    share = surface_area(v, half) / surface_area(v, f)
    assert abs(shot_sample_count(v, half, radius) / whole - share) < 0.01
    assert whole == round(surface_area(v, f) * (SHOT_SAMPLE_SPACINGS / radius) ** 2)


def test_sampled_shot_small_mesh_is_plain_and_dense_part_agrees_with_dense_whole(bumpy):
    """Below its sample count a mesh gets plain SHOT. A 16x subdivided shape and a part cut from it
    (different vertex counts, decimated separately) get, away from the cut, descriptors that agree
    at the shared vertices; a wrong carry or a copy of the wrong density would scatter them."""
    v, f = bumpy
    radius = shot_radius(v, f)
    assert len(v) <= shot_sample_count(v, f, radius)
    np.testing.assert_array_equal(sampled_shot(v, f, radius), shot(v, f, radius))
    fine_v, fine_f = subdivide(v, f, 2)
    keep = fine_v[fine_f].mean(axis=1)[:, 2] > -0.2
    used = np.unique(fine_f[keep])
    renumber = np.full(len(fine_v), -1)
    renumber[used] = np.arange(len(used))
    part_v, part_f = fine_v[used], renumber[fine_f[keep]]
    assert len(fine_v) > shot_sample_count(fine_v, fine_f, radius)
    assert len(part_v) > shot_sample_count(part_v, part_f, radius)
    whole, part = sampled_shot(fine_v, fine_f, radius), sampled_shot(part_v, part_f, radius)
    inner = used[fine_v[used][:, 2] > -0.2 + 1.5 * radius]
    cosine = np.einsum("ij,ij->i", whole[inner], part[renumber[inner]])
    assert np.median(cosine) > 0.85
    assert np.median(np.einsum("ij,ij->i", whole[inner], np.roll(part[renumber[inner]], 500, axis=0))) < 0.6
    out = np.empty_like(whole)
    assert sampled_shot(fine_v, fine_f, radius, out=out) is out
    np.testing.assert_array_equal(out, whole)


def test_carry_interpolates_between_copy_vertices():
    """On a copy vertex the carried row is that vertex's; halfway between two (the other
    neighbours far off) it is their normalised mean."""
    from scanmatch.descriptors import _interpolated

    points = np.array([[0.0, 0, 0], [1.0, 0, 0], [0, 50.0, 0], [0, 0, 50.0], [50.0, 50, 50]])
    desc = np.zeros((5, 3))
    desc[0, 0] = desc[1, 1] = desc[2, 2] = desc[3, 2] = 1.0
    got = _interpolated(desc, points, np.array([[0.0, 0, 0], [0.5, 0, 0]]))
    np.testing.assert_allclose(got[0], desc[0], atol=1e-9)
    np.testing.assert_allclose(got[1][:2], [np.sqrt(0.5), np.sqrt(0.5)], atol=0.02)
    assert np.linalg.norm(got[1]) == pytest.approx(1.0)
