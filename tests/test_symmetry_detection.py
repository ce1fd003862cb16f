"""Left/right symmetry detection (scanmatch.symmetry) on shapes whose mirror is known."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from data_tools.shapes import bumpy_sphere, icosphere
from scanmatch.errors import InputError
from scanmatch.mesh import surface_area
from scanmatch.symmetry import detect_symmetry, nearest_involution, sign_hypotheses

# Small shapes: a smaller basis and sample keep each detection well under a second.
SMALL = {"k": 40, "k_screen": 24, "samples": 400}


def mirrored_blob() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An icosphere stretched and bumped by a field even in x only: its sole mirror is x -> -x.

    The icosphere's vertex set is itself symmetric under x -> -x, so the
    mirror is exact: vertex i maps to the vertex at (-x, y, z).
    """
    v, f = icosphere(3)
    x, y, z = v.T
    bump = (0.25 * np.exp(-((np.abs(x) - 0.6) ** 2 + (y - 0.5) ** 2 + (z - 0.5) ** 2) / 0.08)
            + 0.15 * np.exp(-((y + 0.7) ** 2 + (z - 0.3) ** 2) / 0.1))
    v = v * (1.0 + bump)[:, None] * np.array([1.0, 1.6, 0.8])
    mirror = cKDTree(v).query(v * np.array([-1.0, 1.0, 1.0]))[1]
    return v, f, mirror


def test_blob_mirror_is_found_exactly():
    v, f, mirror = mirrored_blob()
    result = detect_symmetry(v, f, **SMALL)
    assert result.map.dtype == np.int64 and result.map.shape == (len(v),)
    assert np.mean(result.map == mirror) > 0.97
    assert np.mean(result.map[result.map] == np.arange(len(v))) > 0.97  # an involution
    assert result.quality > 0.8
    assert result.orientation < -0.8


def test_rigid_motion_does_not_matter():
    v, f, mirror = mirrored_blob()
    rng = np.random.default_rng(3)
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    result = detect_symmetry(v @ q.T + np.array([5.0, -2.0, 1.0]), f, **SMALL)
    assert np.mean(result.map == mirror) > 0.97


def test_asymmetric_shape_gets_a_low_quality():
    v, f = bumpy_sphere(3, amplitude=0.5)
    assert detect_symmetry(v, f, **SMALL).quality < 0.25


@pytest.fixture(scope="module")
def body():
    from data_tools.humanoid import pose_body, rest_body, symmetry_map

    mesh, skeleton = rest_body(target_vertices=1500)
    return mesh, skeleton, symmetry_map(mesh), pose_body


def test_humanoid_rest_pose(body):
    mesh, _, truth, _ = body
    result = detect_symmetry(mesh.vertices, mesh.faces)
    assert np.mean(result.map == truth) > 0.95
    assert result.quality > 0.8


def test_humanoid_posed_is_intrinsic(body):
    """Hands on hips: no longer mirror-symmetric in space, still intrinsically."""
    mesh, skeleton, truth, pose_body = body
    from data_tools.humanoid import named_pose

    posed = pose_body(mesh, skeleton, named_pose("hands_on_hips"))
    result = detect_symmetry(posed.vertices, posed.faces)
    unit = np.sqrt(surface_area(posed.vertices, posed.faces))
    off = np.linalg.norm(posed.vertices[result.map] - posed.vertices[truth], axis=1) / unit
    assert np.mean(off < 0.05) > 0.95
    assert result.quality > 0.5


def test_identity_and_orientation_preserving_maps_score_zero():
    from scanmatch.symmetry import symmetry_quality

    assert symmetry_quality(0.0, 0.0, 0.96, 1.0) == 0.0  # the identity
    assert symmetry_quality(0.0, 0.0, -0.9, 0.5) == 0.0  # most of the surface left in place
    assert symmetry_quality(0.0, 0.0, -0.9, 0.05) == pytest.approx(1.0)


def test_spectral_helpers():
    rng = np.random.default_rng(0)
    q, _ = np.linalg.qr(rng.standard_normal((6, 6)))
    C = nearest_involution(q @ np.diag([1, 1, -1, 1, -1, 1.0]) @ q.T + 0.01 * rng.standard_normal((6, 6)))
    np.testing.assert_allclose(C @ C, np.eye(6), atol=1e-10)
    np.testing.assert_allclose(C, C.T, atol=1e-12)
    patterns = sign_hypotheses(np.array([1.0, 0.9, 0.05, 0.45, 0.95]), flips=2)
    np.testing.assert_array_equal(patterns[0], [1, 1, -1, -1, 1])
    assert all(p[0] == 1 and (p < 0).any() for p in patterns)


@pytest.mark.parametrize("vertices, faces, message", [
    (np.zeros((4, 2)), np.array([[0, 1, 2]]), "vertices must be an"),
    (np.zeros((4, 3)), np.array([[0, 1]]), "faces must be an"),
    (np.zeros((4, 3)), np.array([[0.5, 1, 2]]), "integer"),
    (np.full((3, 3), np.nan), np.array([[0, 1, 2]]), "NaN"),
    (np.eye(3), np.array([[0, 1, 7]]), "face indices"),
])
def test_bad_input_is_refused(vertices, faces, message):
    with pytest.raises(InputError, match=message):
        detect_symmetry(vertices, faces)


def test_too_small_mesh_is_refused():
    v, f = icosphere(1)  # 42 vertices: too few for 60 eigenpairs
    with pytest.raises(InputError):
        detect_symmetry(v, f)


@pytest.mark.parametrize("shape_id", [0, 13])
def test_faust_given_symmetry(shared_data, shape_id):
    """Against FAUST_r's own left/right map (people 0 and 1, different poses)."""
    from data_tools.faust_scans import symmetry_from_vts
    from scanmatch import io
    from scanmatch.evaluation import geodesic_from_sources

    root = shared_data / "faust_r"
    name = f"tr_reg_{shape_id:03d}"
    if not (root / "off" / f"{name}.off").exists():
        pytest.skip(f"FAUST_r shape {name} not found under {root}")
    mesh = io.read_mesh(root / "off" / f"{name}.off")
    v, f = mesh.vertices, mesh.faces
    truth = symmetry_from_vts(v, io.read_vts(root / "corres" / f"{name}.vts"),
                              io.read_vts(root / "corres" / f"{name}.sym.vts"))
    result = detect_symmetry(v, f)
    every = np.arange(0, len(v), 4)  # a quarter of the vertices keeps the geodesic cost down
    sources, row = np.unique(truth[every], return_inverse=True)
    error = geodesic_from_sources(v, f, sources)[row, result.map[every]] / np.sqrt(surface_area(v, f))
    assert error.mean() < 0.04
    assert np.mean(error <= 0.05) > 0.8
    assert result.quality > 0.2
