"""The whole-body turn test in a shared capture frame: known maps of the generated body."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from data_tools.humanoid import rest_body, symmetry_map
from scanmatch.correspondence import orientation_scorer
from scanmatch.mesh import vertex_normals
from scanmatch.turns import FRAME_TURN_MARGIN, normal_agreement, resolve_turn_in_frame


@pytest.fixture(scope="module")
def body():
    mesh, _ = rest_body(target_vertices=2000)
    v = mesh.vertices
    symmetry = symmetry_map(mesh)
    up = int(np.argmax(np.ptp(v, axis=0)))
    # The body turned round: every vertex on the one nearest its position rotated half a turn
    # about the height axis (left on right and front on back, handedness kept).
    centre = v.mean(axis=0)
    rotated = v - centre
    rotated[:, [i for i in range(3) if i != up]] *= -1
    _, turned = cKDTree(v - centre).query(rotated)
    return mesh, symmetry, turned


def _agreement(mesh):
    normals = vertex_normals(mesh.vertices, mesh.faces)
    return lambda m: normal_agreement(normals, normals, m)


def test_normal_agreement_of_the_true_map_is_one(body):
    mesh = body[0]
    assert _agreement(mesh)(np.arange(mesh.n_vertices)) == pytest.approx(1.0)


def test_a_turned_body_is_turned_back_and_a_right_map_kept(body):
    mesh, symmetry, turned = body
    agreement = _agreement(mesh)
    # Without a refinement the mirror of the turned map is the body seen from behind (front on
    # back only), which still agrees better than the turn: sideways normals point the right way again.
    chosen, figures = resolve_turn_in_frame(turned, symmetry, lambda m: m, agreement)
    assert figures["turned_back"] and figures["mirror_normal_agreement"] > figures["normal_agreement"]
    assert np.array_equal(chosen, symmetry[turned])
    identity = np.arange(mesh.n_vertices)
    kept, figures = resolve_turn_in_frame(identity, symmetry, lambda m: m, agreement)
    assert not figures["turned_back"] and np.array_equal(kept, identity)
    assert figures["mirror_normal_agreement"] < figures["normal_agreement"] - FRAME_TURN_MARGIN


def test_the_refined_mirror_is_what_is_judged(body):
    mesh, symmetry, turned = body
    identity = np.arange(mesh.n_vertices)
    calls = []

    def refine(m):
        calls.append(m)
        return identity  # a refinement that turns the mirrored map fully back round

    chosen, figures = resolve_turn_in_frame(turned, symmetry, refine, _agreement(mesh))
    assert len(calls) == 1 and np.array_equal(calls[0], symmetry[turned])
    assert np.array_equal(chosen, identity) and figures["mirror_normal_agreement"] == pytest.approx(1.0)


def test_a_refined_mirror_that_still_reverses_the_handedness_is_refused(body):
    mesh, symmetry, turned = body
    v, f = mesh.vertices, mesh.faces
    score = orientation_scorer(v, f, v, f)
    # Unrefined, the turned map's mirror is the body seen from behind: the normals agree better,
    # but its handedness is reversed, so it is a mirror, not a turned-back body.
    chosen, figures = resolve_turn_in_frame(turned, symmetry, lambda m: m, _agreement(mesh), orientation=score)
    assert figures["mirror_orientation_score"] < 0 and not figures["turned_back"]
    assert np.array_equal(chosen, turned)
    identity = np.arange(mesh.n_vertices)
    chosen, figures = resolve_turn_in_frame(turned, symmetry, lambda m: identity, _agreement(mesh),
                                            orientation=score)
    assert figures["turned_back"] and np.array_equal(chosen, identity)


def test_turn_study_ground_truth_takes_the_nearest_inlier_points_vertex():
    from data_tools.turn_study import mesh_ground_truth

    faces = np.array([[0, 1, 2], [1, 3, 2]])
    points = np.array([[0.0, 0, 0], [1.0, 0, 0], [5.0, 5, 5]])
    face = np.array([0, 1, -1])  # the far point is an outlier: never a ground truth
    bary = np.array([[1.0, 0, 0], [0, 0.2, 0.8], [np.nan] * 3])
    truth = mesh_ground_truth(np.array([[0.1, 0, 0], [0.9, 0, 0], [4.9, 5, 5]]), points, face, bary, faces)
    assert truth.tolist() == [0, 2, 2]
