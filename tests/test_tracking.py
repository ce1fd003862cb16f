"""The template on the scan, the PC2 point cache and the frame-to-frame figures, on generated
shapes with known answers."""

import numpy as np
import pytest

from data_tools.shapes import bumpy_sphere, flat_grid, subdivide
from scanmatch.errors import InputError
from scanmatch.mesh import Mesh, mean_edge_length, submesh
from scanmatch.pointcache import PointCacheWriter, read_pc2
from scanmatch.tracking import (
    TemplateOnScan,
    TemporalConsistency,
    carry_map,
    closest_points,
    nearest_inverse,
    read_back_map,
    template_on_scan,
)


def _rotation(degrees: float) -> np.ndarray:
    a = np.radians(degrees)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


#: The rigid motion that carries the template's frame to :func:`half_scan`'s scan (degrees about z; shift).
_SCAN_TURN, _SCAN_SHIFT = 30.0, np.array([0.5, -0.2, 0.1])


def _in_template_frame(scan_vertices: np.ndarray) -> np.ndarray:
    """(n, 3) :func:`half_scan`'s scan points moved back into the template's frame."""
    return (scan_vertices - _SCAN_SHIFT) @ _rotation(_SCAN_TURN)


@pytest.fixture(scope="module")
def half_scan():
    """A template (bumpy sphere), and as 'scan' its finer upper part moved by a known rigid motion,
    with the scan -> template map of nearest vertices (many-to-one) and 5 % of it corrupted."""
    tv, tf = bumpy_sphere(subdivisions=3)
    fv, ff = subdivide(tv, tf, 1)
    upper = submesh(Mesh(fv, ff), fv[:, 2] > -0.2)
    from scipy.spatial import cKDTree

    _, true_map = cKDTree(tv).query(upper.vertices)
    rng = np.random.default_rng(0)
    corrupted = true_map.copy()
    wrong = rng.choice(len(corrupted), len(corrupted) // 20, replace=False)
    corrupted[wrong] = rng.integers(0, len(tv), len(wrong))
    R, t = _rotation(_SCAN_TURN), _SCAN_SHIFT
    scan = Mesh(upper.vertices @ R.T + t, upper.faces)
    truth = tv @ R.T + t
    # Covered: within one template edge length of the scan's surface (as the tracking benchmark counts).
    on_scan, _, _ = closest_points(scan.vertices, scan.faces, truth)
    edge = mean_edge_length(tv, tf)
    return {"template": Mesh(tv, tf), "scan": scan, "map": corrupted, "truth": truth, "edge": edge,
            "covered": np.linalg.norm(on_scan - truth, axis=1) <= edge}


def test_template_lands_on_the_scan_where_the_scan_covers_it(half_scan):
    T, scan, truth = half_scan["template"], half_scan["scan"], half_scan["truth"]
    result = template_on_scan(scan.vertices, scan.faces, half_scan["map"], T.vertices, T.faces)
    assert result.positions.shape == (T.n_vertices, 3) and result.positions.dtype == np.float32
    covered, visible = half_scan["covered"], result.visible
    assert (visible & covered).sum() / visible.sum() > 0.97  # precision
    assert (visible & covered).sum() / covered.sum() > 0.95  # recall
    error = np.linalg.norm(result.positions - truth, axis=1)
    assert np.median(error[visible]) < 0.2 * half_scan["edge"]
    # The robust fit rejects the corrupted matches: it beats plain least squares and the plain inverse.
    plain = template_on_scan(scan.vertices, scan.faces, half_scan["map"], T.vertices, T.faces, rounds=0,
                             closest_rounds=0)
    naive = nearest_inverse(scan.vertices, half_scan["map"], T.vertices)
    robust_error = error[visible].mean()
    assert robust_error < np.linalg.norm(plain.positions - truth, axis=1)[visible].mean()
    assert robust_error < 0.5 * np.linalg.norm(naive - truth, axis=1)[visible].mean()
    assert 0.9 < result.inlier_fraction < 0.97  # the 5 % corrupted ones are out
    # Face + barycentric name the reported point; invisible vertices have none and confidence 0.
    corners = scan.vertices[scan.faces[result.face[visible]]]
    rebuilt = np.einsum("vj,vja->va", result.barycentric[visible], corners)
    np.testing.assert_allclose(rebuilt, result.positions[visible], atol=1e-5)
    assert (result.face[~visible] == -1).all() and np.isnan(result.barycentric[~visible]).all()
    assert (result.confidence[~visible] == 0).all() and (result.confidence[visible] > 0).all()


def test_the_placement_does_not_depend_on_how_the_scan_is_turned(half_scan):
    """The same scan captured turned by 150 degrees: the template lands on it turned alike, and the
    map read back is the same (the smoothness alone would hold the turn back: a rotation's
    displacement is not harmonic on a curved surface)."""
    T, scan, edge = half_scan["template"], half_scan["scan"], half_scan["edge"]
    from scipy.spatial.transform import Rotation

    R = Rotation.from_rotvec(np.radians(150.0) * np.array([1.0, 2.0, 2.0]) / 3.0).as_matrix()
    shift = np.array([1.0, 2.0, -0.5])
    turned_scan = scan.vertices @ R.T + shift
    placed = template_on_scan(scan.vertices, scan.faces, half_scan["map"], T.vertices, T.faces)
    turned = template_on_scan(turned_scan, scan.faces, half_scan["map"], T.vertices, T.faces)
    assert turned.turn_degrees > 100 and placed.turn_degrees == pytest.approx(30.0, abs=2.0)
    both = placed.visible & turned.visible
    assert both.sum() > 0.95 * max(placed.visible.sum(), turned.visible.sum())
    gap = np.linalg.norm(turned.positions[both] - (placed.positions[both] @ R.T + shift), axis=1)
    assert np.median(gap) < 0.01 * edge and gap.max() < 0.5 * edge
    same = read_back_map(scan.vertices, scan.faces, placed, T.faces, half_scan["map"]) == \
        read_back_map(turned_scan, scan.faces, turned, T.faces, half_scan["map"])
    assert same.mean() > 0.99


def test_a_region_the_map_misses_is_placed_by_the_closest_point_rounds(half_scan):
    """A many-to-one map that lands on no vertex of a covered patch (its scan vertices sent to the
    patch's rim, as a map slid along a limb does): the fit to the map alone leaves the patch
    invisible, the closest-point rounds find it covered and place it on the scan."""
    from scipy.spatial import cKDTree

    T, scan, truth, edge = half_scan["template"], half_scan["scan"], half_scan["truth"], half_scan["edge"]
    _, true_map = cKDTree(T.vertices).query(_in_template_frame(scan.vertices))
    top = np.argmax(T.vertices[:, 2])
    patch = np.linalg.norm(T.vertices - T.vertices[top], axis=1) < 6 * edge
    outside = np.flatnonzero(~patch)
    slid = true_map.copy()
    inside = patch[true_map]
    slid[inside] = outside[cKDTree(T.vertices[outside]).query(T.vertices[true_map[inside]])[1]]
    alone = template_on_scan(scan.vertices, scan.faces, slid, T.vertices, T.faces, closest_rounds=0)
    rounds = template_on_scan(scan.vertices, scan.faces, slid, T.vertices, T.faces)
    assert alone.visible[patch].mean() < 0.5
    assert rounds.visible[patch].mean() > 0.95
    # Placed no worse than the fit to the map alone had put them (the rounds move vertices onto the
    # surface; along it they stay where that fit put them), within an edge length of the truth.
    patch_error = np.median(np.linalg.norm(rounds.positions - truth, axis=1)[patch])
    assert patch_error <= np.median(np.linalg.norm(alone.positions - truth, axis=1)[patch]) + 0.05 * edge
    assert patch_error < edge
    # Where the scan does not reach (the lower part of the sphere), nothing became visible.
    assert (rounds.visible & ~half_scan["covered"]).sum() <= (alone.visible & ~half_scan["covered"]).sum() + \
        0.01 * T.n_vertices


def test_the_map_read_back_from_the_placement_mends_the_corrupted_matches(half_scan):
    from scipy.spatial import cKDTree

    T, scan, edge = half_scan["template"], half_scan["scan"], half_scan["edge"]
    _, true_map = cKDTree(T.vertices).query(_in_template_frame(scan.vertices))
    placed = template_on_scan(scan.vertices, scan.faces, half_scan["map"], T.vertices, T.faces)
    read = read_back_map(scan.vertices, scan.faces, placed, T.faces, half_scan["map"])
    assert read.shape == (scan.n_vertices,) and read.dtype == np.int64

    def off(m):  # template-space distance of each match from the nearest-vertex truth, in edge lengths
        return np.linalg.norm(T.vertices[m] - T.vertices[true_map], axis=1) / edge

    corrupted = off(half_scan["map"]) > 3  # the fixture's 5 % random matches, nearly all far off
    assert 0.04 < corrupted.mean() < 0.05
    assert (off(read)[corrupted] < 1.5).mean() > 0.95  # read back: next to the truth
    assert off(read).mean() < 0.7 * off(half_scan["map"]).mean()
    # The right matches stay within a ring: a scan vertex between two template vertices may take either.
    assert np.quantile(off(read)[~corrupted], 0.95) < 1.5
    # Without any visible placed vertex the map is kept as it is.
    hidden = TemplateOnScan(placed.positions, np.zeros(T.n_vertices, bool), placed.face, placed.barycentric,
                            placed.confidence, placed.inlier_fraction)
    np.testing.assert_array_equal(read_back_map(scan.vertices, scan.faces, hidden, T.faces, half_scan["map"]),
                                  half_scan["map"])


def _plate(z: float, flip: bool = False, nx: int = 6) -> Mesh:
    """A flat square grid at height z, facing +z (or -z when flipped), spacing 1."""
    vertices, faces = flat_grid(nx, nx)
    vertices[:, 2] = z
    return Mesh(vertices, faces[:, ::-1] if flip else faces)


def test_read_back_skips_a_placed_sheet_that_faces_the_other_way():
    """Two sheets of the placed template pressed together (a hand on the hip): the scan surface facing
    up lies nearer to the sheet above it, which faces down; its matches come from the sheet below."""
    from scipy.spatial import cKDTree

    below, above, scan = _plate(0.0), _plate(1.0, flip=True), _plate(0.6)
    n = below.n_vertices
    template = Mesh(np.vstack([below.vertices, above.vertices]), np.vstack([below.faces, above.faces + n]))
    placed = TemplateOnScan(template.vertices.astype(np.float32), np.ones(2 * n, bool), np.zeros(2 * n, np.int64),
                            np.zeros((2 * n, 3), np.float32), np.ones(2 * n, np.float32), 1.0)
    assert (cKDTree(template.vertices).query(scan.vertices)[1] >= n).all()  # nearest: the sheet above
    read = read_back_map(scan.vertices, scan.faces, placed, template.faces, np.full(n, -1))
    np.testing.assert_array_equal(read, np.arange(n))  # the sheet below, vertex under vertex


def test_closest_points_on_a_triangle():
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    points, face, bary = closest_points(v, np.array([[0, 1, 2]]), np.array([[0.2, 0.3, 1.0], [2.0, 2.0, 0.0]]))
    np.testing.assert_allclose(points, [[0.2, 0.3, 0], [0.5, 0.5, 0]], atol=1e-6)
    np.testing.assert_allclose(bary, [[0.5, 0.2, 0.3], [0, 0.5, 0.5]], atol=1e-6)
    assert (face == 0).all()


def test_carry_map_follows_a_small_motion():
    v, f = bumpy_sphere(subdivisions=2)
    previous_map = np.arange(len(v))
    assert (carry_map(v, previous_map, v + 0.001) == previous_map).all()


def test_temporal_consistency_of_steady_motion_is_speed_without_jitter():
    v = np.zeros((5, 3))
    figures = TemporalConsistency(unit=2.0)
    rows = [figures.add(v + [0.1 * t, 0, 0], np.ones(5, bool)) for t in range(4)]
    assert rows[0] == {"speed": None, "jitter": None}
    assert rows[1]["speed"] == pytest.approx(0.05) and rows[1]["jitter"] is None
    assert rows[3]["jitter"] == pytest.approx(0.0, abs=1e-12)
    report = figures.report()
    assert report["mean_speed_x100"] == pytest.approx(5.0) and report["mean_jitter_x100"] == pytest.approx(0.0)
    # A point tracked with noise shows jitter; a point visible in no frame pair counts nowhere.
    noisy = TemporalConsistency(unit=1.0)
    for t in range(3):
        noisy.add(v + [0.0, 0.01 * (-1) ** t, 0], np.ones(5, bool))
    assert noisy.report()["mean_jitter_x100"] == pytest.approx(4.0)


def test_pc2_round_trip_with_a_rewritten_frame(tmp_path):
    frames = np.random.default_rng(0).normal(size=(3, 7, 3)).astype(np.float32)
    path = tmp_path / "tracks.pc2"
    with PointCacheWriter(path, 7, start_frame=1.0) as cache:
        for frame in frames:
            cache.write(frame)
        cache.rewrite(1, frames[1] * 2)
    positions, start, rate = read_pc2(path)
    expected = frames.copy()
    expected[1] *= 2
    np.testing.assert_array_equal(positions, expected)
    assert (start, rate) == (1.0, 1.0)
    header = path.read_bytes()[:32]
    assert header[:12] == b"POINTCACHE2\0"
    assert np.frombuffer(header[12:20], "<i4").tolist() == [1, 7]
    assert np.frombuffer(header[28:32], "<i4").tolist() == [3]
    assert path.stat().st_size == 32 + 3 * 7 * 12


def test_pc2_errors(tmp_path):
    path = tmp_path / "bad.pc2"
    with PointCacheWriter(path, 4) as cache:
        cache.write(np.zeros((4, 3)))
        with pytest.raises(InputError, match="expected"):
            cache.write(np.zeros((5, 3)))
    path.write_bytes(path.read_bytes()[:-4])
    with pytest.raises(InputError, match="header"):
        read_pc2(path)
    (tmp_path / "other.pc2").write_bytes(b"not a cache at all, really not")
    with pytest.raises(InputError, match="not a PC2"):
        read_pc2(tmp_path / "other.pc2")
    # An interrupted writer leaves no file behind.
    with pytest.raises(RuntimeError), PointCacheWriter(tmp_path / "gone.pc2", 2) as cache:
        raise RuntimeError
    assert not list(tmp_path.glob("*gone*"))


def test_closest_point_rounds_keep_a_misplaced_region_unsure(half_scan):
    """A patch of the scan matched 60 degrees away: the fit to the map marks it unsure, and the
    closest-point rounds (whose targets agree with any smooth placement) must not make it sure."""
    from scipy.spatial import cKDTree

    T, scan = half_scan["template"], half_scan["scan"]
    in_template_frame = _in_template_frame(scan.vertices)
    tree = cKDTree(T.vertices)
    _, slid = tree.query(in_template_frame)
    patch = in_template_frame[:, 0] > 0.7
    slid[patch] = tree.query(in_template_frame[patch] @ _rotation(60.0).T)[1]
    alone = template_on_scan(scan.vertices, scan.faces, slid, T.vertices, T.faces, closest_rounds=0)
    rounds = template_on_scan(scan.vertices, scan.faces, slid, T.vertices, T.faces, closest_rounds=2)
    patch_template = T.vertices[:, 0] > 0.75
    right = (T.vertices[:, 0] < 0.3) & rounds.visible
    assert alone.confidence[patch_template].mean() < 0.4 and rounds.confidence[right].mean() > 0.7
    assert rounds.confidence[patch_template].mean() <= alone.confidence[patch_template].mean() + 0.05
