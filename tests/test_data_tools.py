"""The generated humanoid (data_tools.humanoid) and the virtual scanner (data_tools.virtual_scan)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from data_tools import humanoid
from data_tools.humanoid import named_pose, pose_body, posed_joints, rest_body, symmetry_map
from data_tools.shapes import icosphere, torus
from data_tools.virtual_scan import ScanResult, main, read_scan_gt, virtual_scan, write_scan
from scanmatch.errors import InputError
from scanmatch.io import read_mesh, write_mesh
from scanmatch.mesh import Mesh, boundary_edges, connected_component_labels, face_areas, validate_mesh

TOUCH = 0.01  # m: "touching" = within 1 cm (or inside)


@pytest.fixture(scope="module")
def body() -> tuple[Mesh, humanoid.Skeleton]:
    return rest_body()


@pytest.fixture(scope="module")
def posed(body) -> dict[str, Mesh]:
    mesh, skel = body
    return {name: pose_body(mesh, skel, named_pose(name)) for name in humanoid.POSE_NAMES}


@pytest.fixture(scope="module")
def rest_scan(body) -> ScanResult:
    mesh, _ = body
    return virtual_scan(mesh.vertices, mesh.faces)


def _edge_face_counts(faces: np.ndarray) -> np.ndarray:
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    return np.unique(e, axis=0, return_counts=True)[1]


def _min_angles_deg(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    p = v[f]
    out = []
    for i in range(3):
        a, b = p[:, (i + 1) % 3] - p[:, i], p[:, (i + 2) % 3] - p[:, i]
        c = (a * b).sum(1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
        out.append(np.degrees(np.arccos(np.clip(c, -1, 1))))
    return np.min(out, axis=0)


def _unit_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def _near(points_a: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """Distance from each point of a to the nearest point of b."""
    return cKDTree(points_b).query(points_a)[0]


# --------------------------------------------------------------------------- #
# Humanoid
# --------------------------------------------------------------------------- #

def test_rest_body_is_a_clean_closed_genus0_surface(body):
    mesh, _ = body
    v, f = mesh.vertices, mesh.faces
    validate_mesh(mesh)  # finite, referenced, positive area, one component
    n_comp, _ = connected_component_labels(len(v), f)
    assert n_comp == 1
    assert len(boundary_edges(f)) == 0                 # closed
    counts = _edge_face_counts(f)
    assert np.all(counts == 2)                         # manifold: every edge in exactly 2 faces
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    assert len(np.unique(directed, axis=0)) == len(directed)  # consistently oriented
    assert len(v) - len(counts) + len(f) == 2          # Euler characteristic: genus 0
    assert len(np.unique(f, axis=0)) == len(f) and np.all(f[:, 0] != f[:, 1])
    # No degenerate triangles.
    areas = face_areas(v, f)
    assert areas.min() > 0.05 * areas.mean()
    assert _min_angles_deg(v, f).min() > 10.0
    # Outward orientation: positive enclosed volume.
    volume = np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6
    assert 0.03 < volume < 0.12                       # m^3: a human body is ~0.06-0.08
    height = v[:, 1].max() - v[:, 1].min()
    assert 1.5 <= height <= 2.0
    assert abs(v[:, 1].min()) < 0.005                  # standing on y = 0
    assert abs(len(v) - 8000) <= 0.03 * 8000


def test_rest_body_is_deterministic_and_copies(body):
    mesh, skel = body
    v, f = humanoid._build_body.__wrapped__(8000, 0)   # bypass the cache: a real rebuild
    assert np.array_equal(v, mesh.vertices) and np.array_equal(f, mesh.faces)
    again, _ = rest_body()
    again.vertices[0] += 1.0                           # callers get their own copies
    assert not np.array_equal(again.vertices, rest_body()[0].vertices)


def test_body_sdf_matches_mesh(body):
    mesh, _ = body
    assert np.abs(humanoid.body_sdf(mesh.vertices)).max() < 1e-6
    assert humanoid.body_sdf(np.array([[0.0, 1.2, 0.0]]))[0] < -0.05   # inside the torso
    assert humanoid.body_sdf(np.array([[0.0, 1.2, 0.5]]))[0] > 0.2     # in front of it


def test_skinning_weights(body):
    mesh, skel = body
    w = skel.weights
    assert w.shape == (mesh.n_vertices, len(skel.names))
    assert np.allclose(w.sum(axis=1), 1.0) and w.min() >= 0
    assert (w > 0).sum(axis=1).max() <= 4
    leaves = [skel.index(n) for n in ("head_top", "left_toe", "right_hand_tip")]
    assert np.all(w[:, leaves] == 0)
    # Every posable part owns vertices; left and right weights mirror each other.
    assert set(np.unique(skel.labels)) == {skel.index(n) for n in humanoid.PART_NAMES}
    sym = symmetry_map(mesh)
    li, ri = skel.index("left_elbow"), skel.index("right_elbow")
    assert np.mean(np.abs(w[:, li] - w[sym, ri]) < 0.05) > 0.98


def test_posing_keeps_vertex_order_and_moves_vertices(body, posed):
    mesh, skel = body
    assert np.allclose(posed["rest"].vertices, mesh.vertices)
    e = np.unique(np.sort(np.concatenate([mesh.faces[:, [0, 1]], mesh.faces[:, [1, 2]]]), axis=1),
                  axis=0)
    rest_len = np.linalg.norm(mesh.vertices[e[:, 0]] - mesh.vertices[e[:, 1]], axis=1)
    for name, pm in posed.items():
        assert pm.vertices.shape == mesh.vertices.shape and np.array_equal(pm.faces, mesh.faces)
        assert np.all(np.isfinite(pm.vertices))
        if name == "rest":
            continue
        moved = np.linalg.norm(pm.vertices - mesh.vertices, axis=1)
        assert moved.max() > 0.1, name
        # Rigid parts stay rigid: the torso does not move in arm-only poses.
        stretch = np.linalg.norm(pm.vertices[e[:, 0]] - pm.vertices[e[:, 1]], axis=1) / rest_len
        assert 0.1 < stretch.min() and stretch.max() < 3.0, name
    # The waving hand is above the head; the posed joints follow the mesh.
    pj = dict(zip(skel.names, posed_joints(skel, named_pose("wave"))))
    assert pj["right_hand_tip"][1] > pj["head_top"][1] - 0.05
    hand = skel.part_mask("right_wrist")
    assert np.linalg.norm(posed["wave"].vertices[hand].mean(0) - pj["right_wrist"]) < 0.15


@pytest.mark.parametrize("name", ["t_pose", "walk", "wave"])
def test_free_poses_have_no_skinning_artifacts(body, posed, name):
    """Moderate, twist-free rotations: no folded triangles, no self-intersection."""
    import pymeshlab

    mesh, skel = body
    pose = named_pose(name)
    M, _ = humanoid._joint_transforms(skel, pose, False, None)
    dominant = skel.labels[mesh.faces[:, 0]]
    expected = np.einsum("fab,fb->fa", M[dominant], _unit_normals(mesh.vertices, mesh.faces))
    got = _unit_normals(posed[name].vertices, mesh.faces)
    assert np.all((got * expected).sum(axis=1) > 0)   # no triangle flipped (candy wrapper)
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(posed[name].vertices, mesh.faces))
    ms.compute_selection_by_self_intersections_per_face()
    assert ms.current_mesh().face_selection_array().sum() == 0


def test_touching_poses_really_touch(body, posed):
    mesh, skel = body
    for side in ("left", "right"):
        forearm_hand = skel.part_mask(f"{side}_elbow", f"{side}_wrist")
        hand = skel.part_mask(f"{side}_wrist")
        thigh_hip = skel.part_mask(f"{side}_hip", "pelvis")
        torso = skel.part_mask("pelvis", "spine")
        v = posed["arms_down_touching"].vertices
        assert (_near(v[forearm_hand], v[thigh_hip]) < TOUCH).sum() >= 10, side
        v = posed["hands_on_hips"].vertices
        assert (_near(v[hand], v[torso]) < TOUCH).sum() >= 10, side
        v = posed["sit"].vertices
        assert (_near(v[hand], v[skel.part_mask(f"{side}_hip")]) < TOUCH).sum() >= 5, side
        # In the rest A-pose the same parts are far apart.
        assert _near(mesh.vertices[forearm_hand], mesh.vertices[thigh_hip]).min() > 0.1


def test_symmetry_map(body):
    mesh, _ = body
    sym = symmetry_map(mesh)
    assert sym.shape == (mesh.n_vertices,) and sym.dtype == np.int64
    assert np.mean(sym[sym] == np.arange(mesh.n_vertices)) > 0.9
    mirrored = mesh.vertices * np.array([-1.0, 1.0, 1.0])
    err = np.linalg.norm(mirrored - mesh.vertices[sym], axis=1)
    assert np.mean(err < 0.005) > 0.9                  # approximately symmetric body
    assert err.max() > 0.001                           # ...but not exactly (dominant arm)
    side = np.abs(mesh.vertices[:, 0]) > 0.02
    assert np.all(np.sign(mesh.vertices[sym[side], 0]) == -np.sign(mesh.vertices[side, 0]))


def test_pose_input_forms_and_errors(body):
    mesh, skel = body
    by_vec = pose_body(mesh, skel, {"left_elbow": [0.0, 0.0, np.radians(30)]})
    by_euler = pose_body(mesh, skel, {"left_elbow": [0, 0, 30]}, euler_degrees=True)
    by_matrix = pose_body(mesh, skel, {"left_elbow": Rotation.from_euler("z", 30, degrees=True)
                                       .as_matrix()})
    assert np.allclose(by_vec.vertices, by_euler.vertices)
    assert np.allclose(by_vec.vertices, by_matrix.vertices)
    shifted = pose_body(mesh, skel, {}, translation=[1.0, 0.0, 0.0])
    assert np.allclose(shifted.vertices, mesh.vertices + [1.0, 0.0, 0.0])
    with pytest.raises(InputError, match="unknown joint 'elbow'"):
        pose_body(mesh, skel, {"elbow": [0, 0, 1]})
    with pytest.raises(InputError, match="unknown joint"):
        pose_body(mesh, skel, {"head_top": [0, 0, 1]})    # a leaf owns nothing
    with pytest.raises(InputError, match="rotation vector"):
        pose_body(mesh, skel, {"neck": [0, 1]})
    with pytest.raises(InputError, match="unknown pose"):
        named_pose("moonwalk")
    with pytest.raises(InputError):
        rest_body(target_vertices=10)


def test_pose_other_mesh_recomputes_weights(body):
    """A mesh in the rest frame with another vertex count: weights come from its vertices."""
    _, skel = body
    v, f = icosphere(2, radius=0.03)
    wrist = skel.joints[skel.index("left_wrist")]
    ball = Mesh(v + wrist + 0.05 * humanoid._ARM_DIR, f)   # a ball in the left hand
    moved = pose_body(ball, skel, named_pose("arms_down_touching"))
    pj = dict(zip(skel.names, posed_joints(skel, named_pose("arms_down_touching"))))
    centre = moved.vertices.mean(axis=0)
    assert np.linalg.norm(centre - pj["left_wrist"]) < 0.1
    assert centre[1] < wrist[1] - 0.1                  # the hand went down with the arm


# --------------------------------------------------------------------------- #
# Virtual scanner
# --------------------------------------------------------------------------- #

def _gt_points(vertices: np.ndarray, faces: np.ndarray, scan: ScanResult) -> np.ndarray:
    ok = scan.face >= 0
    return np.einsum("kj,kja->ka", scan.bary[ok], vertices[faces[scan.face[ok]]])


def test_scan_points_lie_on_their_ground_truth(body, rest_scan):
    mesh, _ = body
    s = rest_scan
    p = s.n_points
    assert 100_000 <= p <= 200_000                     # FAUST-like density
    for arr, shape in ((s.points, (p, 3)), (s.normals, (p, 3)), (s.bary, (p, 3))):
        assert arr.shape == shape
    assert s.face.dtype == np.int64 and s.camera.shape == (p,)
    assert set(np.unique(s.camera)) == set(range(6))
    ok = s.face >= 0
    gt = _gt_points(mesh.vertices, mesh.faces, s)
    res = s.points[ok] - gt
    dist = np.linalg.norm(res, axis=1)
    assert s.noise_sigma == pytest.approx(0.002 * np.ptp(mesh.vertices[:, 1]) / 1.75)
    assert dist.max() < 6 * s.noise_sigma
    assert np.std(dist * np.sign(np.einsum("ka,ka->k", res, s.normals[ok]))) == \
        pytest.approx(s.noise_sigma, rel=0.05)
    # Noise is along the ray from the camera.
    ray = gt - s.camera_positions[s.camera[ok]]
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    assert np.abs(np.cross(res, ray)).max() < 1e-9
    # Normals: unit, the hit triangle's, facing the camera.
    assert np.allclose(np.linalg.norm(s.normals, axis=1), 1.0)
    tri_n = _unit_normals(mesh.vertices, mesh.faces)[s.face[ok]]
    assert np.allclose(np.abs(np.einsum("ka,ka->k", tri_n, s.normals[ok])), 1.0)
    assert np.all(np.einsum("ka,ka->k", s.normals[ok], ray) < 0)
    assert np.all(s.bary[ok] >= 0) and np.allclose(s.bary[ok].sum(axis=1), 1.0)


def test_open3d_uv_convention():
    """primitive_uvs (u, v) are the weights of vertices 1 and 2; vertex 0 gets 1 - u - v."""
    import open3d as o3d

    v, f = icosphere(2)
    v = v * np.array([1.3, 1.0, 0.7])                   # not symmetric: a wrong order shows
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))
    rng = np.random.default_rng(1)
    origin = np.array([0.1, -0.2, 0.05])
    d = rng.standard_normal((500, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    ans = scene.cast_rays(o3d.core.Tensor(np.hstack([np.broadcast_to(origin, d.shape), d])
                                          .astype(np.float32)))
    hit = ans["t_hit"].numpy().astype(np.float64)[:, None] * d + origin
    tri = v[f[ans["primitive_ids"].numpy().astype(np.int64)]]
    u, w = ans["primitive_uvs"].numpy().astype(np.float64).T
    ours = np.einsum("kj,kja->ka", np.column_stack([1 - u - w, u, w]), tri)
    wrong = np.einsum("kj,kja->ka", np.column_stack([u, w, 1 - u - w]), tri)
    assert np.abs(ours - hit).max() < 1e-5
    assert np.abs(wrong - hit).max() > 1e-2


def test_scan_ground_truth_reproduces_the_rays(body):
    """Noise-free scan: re-casting from each point's camera hits that point on that face."""
    import open3d as o3d

    mesh, _ = body
    s = virtual_scan(mesh.vertices, mesh.faces, noise=0.0, outlier_fraction=0.0,
                     resolution=(60, 90))
    assert np.all(s.face >= 0)
    eye = s.camera_positions[s.camera]
    d = s.points - eye
    dist = np.linalg.norm(d, axis=1)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                        o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    ans = scene.cast_rays(o3d.core.Tensor(np.hstack([eye, d / dist[:, None]]).astype(np.float32)))
    assert np.abs(ans["t_hit"].numpy() - dist).max() < 1e-4
    assert np.mean(ans["primitive_ids"].numpy().astype(np.int64) == s.face) > 0.99


@pytest.mark.parametrize("fraction", [0.0, 0.01, 0.2])
def test_outlier_fraction(body, fraction):
    mesh, _ = body
    s = virtual_scan(mesh.vertices, mesh.faces, outlier_fraction=fraction, resolution=(80, 120))
    out = s.is_outlier
    assert abs(out.mean() - fraction) < 2.0 / s.n_points + 1e-12
    assert np.all(np.isnan(s.bary[out])) and not np.any(np.isnan(s.bary[~out]))
    assert np.all(s.face[out] == -1)
    lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
    pad = 0.2 * (hi - lo).max()
    assert np.all((s.points >= lo - pad) & (s.points <= hi + pad))
    if fraction > 0.1:  # some outliers are far from the surface, some are clustered floaters
        d = _near(s.points[out], mesh.vertices)
        assert np.mean(d > 0.05) > 0.3
        k = cKDTree(s.points[out]).query(s.points[out], k=6)[0][:, -1]
        assert np.mean(k < 0.02) > 0.15


def test_scan_is_deterministic(body):
    mesh, _ = body
    a = virtual_scan(mesh.vertices, mesh.faces, resolution=(60, 90), seed=3)
    b = virtual_scan(mesh.vertices, mesh.faces, resolution=(60, 90), seed=3)
    c = virtual_scan(mesh.vertices, mesh.faces, resolution=(60, 90), seed=4)
    for field in ("points", "normals", "face", "bary", "camera"):
        assert np.array_equal(getattr(a, field), getattr(b, field), equal_nan=True)
    assert not np.array_equal(a.points, c.points)


def test_scan_is_scale_invariant(body):
    """A body in millimetres gets the same scan, in millimetres."""
    mesh, _ = body
    m = virtual_scan(mesh.vertices, mesh.faces, resolution=(60, 90), seed=5)
    mm = virtual_scan(mesh.vertices * 1000.0, mesh.faces, resolution=(60, 90), seed=5)
    assert mm.noise_sigma == pytest.approx(1000 * m.noise_sigma)
    assert mm.n_points == m.n_points                  # float32 ray casting is scale-free here
    same = (m.face == mm.face) & (m.face >= 0)
    assert same.mean() > 0.95
    assert np.abs(mm.points[same] - 1000 * m.points[same]).max() < 0.1  # mm


def test_cameras_inside_the_bounding_box_or_the_mesh():
    v, f = icosphere(3)                                # unit sphere
    s = virtual_scan(v, f, camera_positions=np.array([[0.0, 0.0, 0.0], [0.2, 0.1, 0.0]]),
                     resolution=(40, 40), noise=0.0, outlier_fraction=0.0, drop_soles=False)
    assert s.n_points > 0.8 * 2 * 40 * 40             # inside a closed mesh nearly every ray hits
    r = np.linalg.norm(s.points, axis=1)
    assert np.all(np.abs(r - 1.0) < 0.02)              # on the (polygonal) sphere
    to_cam = s.camera_positions[s.camera] - s.points
    assert np.all(np.einsum("ka,ka->k", s.normals, to_cam) > 0)   # normals face the camera
    # A camera in the hole of a torus: inside the bounding box, outside the mesh.
    tv, tf = torus(1.0, 0.3)
    s = virtual_scan(tv, tf, camera_positions=np.zeros((1, 3)), resolution=(50, 50),
                     noise=0.0, outlier_fraction=0.0, up=(0, 0, 1))
    assert s.n_points > 100
    rho = np.hypot(np.linalg.norm(s.points[:, :2], axis=1) - 1.0, s.points[:, 2])
    assert np.all(np.abs(rho - 0.3) < 0.02)


def test_drop_soles(body):
    mesh, _ = body
    # Cameras under the floor see the soles unless they are dropped.
    below = np.array([[0.0, -1.0, 1.5], [1.5, -1.0, 0.0], [0.0, -1.0, -1.5], [-1.5, -1.0, 0.0]])
    kw = dict(camera_positions=below, resolution=(80, 120), noise=0.0, outlier_fraction=0.0)

    def soles(s: ScanResult) -> int:
        low = s.points[:, 1] - mesh.vertices[:, 1].min() < 0.03 * s.scale
        return int((low & (s.normals[:, 1] < -0.5)).sum())

    assert soles(virtual_scan(mesh.vertices, mesh.faces, drop_soles=False, **kw)) > 100
    assert soles(virtual_scan(mesh.vertices, mesh.faces, drop_soles=True, **kw)) == 0


def test_scan_density_follows_the_resolution(body, rest_scan):
    """Points per pixel are fixed: a 370 x 555 scan has FAUST's ~200k points.

    Checked on a quarter-size scan against the default one (the 200k scan
    itself takes a second; its speed is a benchmark's business, not a test's).
    """
    mesh, _ = body
    quarter = virtual_scan(mesh.vertices, mesh.faces, resolution=(160, 240))
    assert quarter.n_points == pytest.approx(rest_scan.n_points / 4, rel=0.01)
    np.testing.assert_allclose(np.bincount(quarter.camera, minlength=6),
                               np.bincount(rest_scan.camera, minlength=6) / 4, rtol=0.02)
    per_pixel = rest_scan.n_points / (320 * 480)
    assert per_pixel * 370 * 555 > 180_000


def test_scan_input_errors():
    v, f = icosphere(1)
    with pytest.raises(InputError, match="face indices"):
        virtual_scan(v, f + 1)
    with pytest.raises(InputError, match="vertices"):
        virtual_scan(v[:, :2], f)
    with pytest.raises(InputError, match="outlier_fraction"):
        virtual_scan(v, f, outlier_fraction=1.0)
    with pytest.raises(InputError, match="resolution"):
        virtual_scan(v, f, resolution=(0, 10))


def test_write_read_roundtrip(tmp_path, body):
    mesh, _ = body
    s = virtual_scan(mesh.vertices, mesh.faces, resolution=(60, 90), outlier_fraction=0.05)
    ply, gt = write_scan(tmp_path / "scan", s)
    assert ply == tmp_path / "scan.ply" and gt == tmp_path / "scan.gt.txt"
    cloud = read_mesh(ply)
    assert cloud.n_faces == 0
    assert np.array_equal(cloud.vertices, s.points)
    assert np.array_equal(cloud.extras["normals"], s.normals)
    face, bary = read_scan_gt(gt)
    assert np.array_equal(face, s.face)
    assert np.array_equal(bary, s.bary, equal_nan=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scan.gt.txt", "scan.ply"]  # no temp files
    bad = tmp_path / "bad.gt.txt"
    bad.write_text("0 0.5 0.5\n")
    with pytest.raises(InputError, match="4 columns"):
        read_scan_gt(bad)
    bad.write_text("0.5 0.2 0.3 0.5\n")
    with pytest.raises(InputError, match="face indices"):
        read_scan_gt(bad)
    with pytest.raises(InputError, match="no such file"):
        read_scan_gt(tmp_path / "missing.gt.txt")


def test_cli(tmp_path, capsys):
    v, f = icosphere(3, radius=0.9)
    write_mesh(tmp_path / "ball.off", Mesh(v, f))
    assert main([str(tmp_path / "ball.off"), str(tmp_path / "out"), "--cameras", "4",
                 "--noise", "0.001", "--seed", "2", "--resolution", "50", "50"]) == 0
    face, _ = read_scan_gt(tmp_path / "out.gt.txt")
    assert len(face) == read_mesh(tmp_path / "out.ply").n_vertices > 1000
    capsys.readouterr()
    assert main([str(tmp_path / "nope.off"), str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("virtual_scan: error:") and err.count("\n") == 1


def test_faust_common_metric_restores_the_templates_area():
    from data_tools.faust_scans import common_metric
    from scanmatch.mesh import surface_area

    v, f = icosphere(3, radius=1.0)
    template = Mesh(v, f)
    shrunk = 0.8 * v + np.array([0.3, -0.2, 1.0])  # a unit-height rescaling, placed elsewhere
    restored = common_metric(shrunk, f, template)
    assert np.isclose(surface_area(restored, f), surface_area(v, f), rtol=1e-12)
    assert np.allclose(restored.mean(axis=0), shrunk.mean(axis=0))  # scaled in place
    assert np.allclose(restored - restored.mean(axis=0), (v - v.mean(axis=0)), atol=1e-12)


def test_variant_correspondence_keeps_the_anatomy():
    from data_tools.humanoid import variant_correspondence

    canonical, canonical_skeleton = rest_body(2000, seed=0)
    other, other_skeleton = rest_body(2000, seed=1)
    assert np.array_equal(variant_correspondence(canonical, 0, canonical, 0), np.arange(canonical.n_vertices))
    forward = variant_correspondence(other, 1, canonical, 0)
    # The same part of the body (dominant joint, so left stays left) on both shapes.
    assert np.mean(canonical_skeleton.labels[forward] == other_skeleton.labels) > 0.9
    back = variant_correspondence(canonical, 0, other, 1)
    round_trip = np.linalg.norm(other.vertices[back[forward]] - other.vertices, axis=1)
    assert np.median(round_trip) < 0.01  # m: within a vertex spacing of where it started


def test_pose_scans_pair_folder(tmp_path):
    from data_tools.pose_scans import make_pair
    from scanmatch.io import read_map

    paths = make_pair(tmp_path / "b1_a_to_t", 1, "rest", "t_pose", target_vertices=2000)
    template = read_mesh(paths["template"])
    face, bary = read_scan_gt(paths["gt"])
    assert len(read_map(paths["symmetry"], n_target=template.n_vertices)) == template.n_vertices
    # In the T-pose template the arms are horizontal; points on the scan's
    # left arm (the subject's left is +x) land on the template's left arm.
    points = read_mesh(paths["scan"]).vertices
    on_left_hand = (face >= 0) & (points[:, 0] > 0.45)
    hit = template.faces[face[on_left_hand], np.argmax(bary[on_left_hand], axis=1)]
    assert on_left_hand.sum() > 50 and np.all(template.vertices[hit, 0] > 0.45)
