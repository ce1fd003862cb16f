"""Mirror handling on the generated body, whose left/right symmetry is known."""

import numpy as np
import pytest

from scanmatch.correspondence import (
    farthest_point_sampling,
    orientation_score,
    orientation_scorer,
    repair_symmetric_swaps,
)
from scanmatch.evaluation import heat_distance_solver


@pytest.fixture(scope="module")
def body():
    from data_tools.humanoid import rest_body, symmetry_map

    mesh, skeleton = rest_body(target_vertices=3000)
    return mesh, skeleton, symmetry_map(mesh)


def test_orientation_tells_a_map_from_its_mirror(body):
    mesh, _, sym = body
    identity = np.arange(mesh.n_vertices)
    v, f = mesh.vertices, mesh.faces
    assert orientation_score(v, f, v, f, identity) > 0.8
    assert orientation_score(v, f, v, f, sym) < -0.8


@pytest.fixture(scope="module")
def swapped_limbs(body):
    """The body's map with its left leg and right arm on their mirror limbs, and geodesics to repair it."""
    mesh, skeleton, sym = body
    truth = np.arange(mesh.n_vertices)
    leg = skeleton.part_mask("left_hip", "left_knee", "left_ankle", "left_toe")
    arm = skeleton.part_mask("right_shoulder", "right_elbow", "right_wrist", "right_hand_tip")
    swapped = truth.copy()
    swapped[leg | arm] = sym[truth[leg | arm]]
    solver = heat_distance_solver(mesh.vertices, mesh.faces)
    sources = farthest_point_sampling(mesh.vertices, 32)
    part_d = np.array([solver.compute_distance(int(s)) for s in sources])

    def repair(**kwargs):
        return repair_symmetric_swaps(mesh.vertices, part_d, sources,
                                      lambda vs: [solver.compute_distance(int(x)) for x in vs], swapped, sym,
                                      **kwargs)
    return truth, swapped, repair


def test_swapped_limbs_are_mirrored_back(body, swapped_limbs):
    _, _, sym = body
    truth, swapped, repair = swapped_limbs
    repaired, info = repair()
    assert info["distortion_after"] < info["distortion_before"]
    # Up to a global mirror (isometric too; the orientation test settles that one).
    agree = lambda m: max(np.mean(m == truth), np.mean(m == sym))  # noqa: E731
    assert agree(swapped) < 0.75
    assert agree(repaired) > 0.82


def test_swap_repair_keeps_the_orientation(body, swapped_limbs):
    mesh, _, sym = body
    truth, swapped, repair = swapped_limbs
    v, f = mesh.vertices, mesh.faces
    score = orientation_scorer(v, f, v, f)
    # Undoing mirrored limbs raises the orientation score: the guard lets it through,
    # and the repair can no longer drift towards the global mirror.
    repaired, info = repair(orientation=score)
    assert np.mean(repaired == truth) > 0.82
    assert score(repaired) > score(swapped)
    # A guard that sees every mirror as a loss of orientation refuses them all.
    untouched, info = repair(orientation=lambda m: -float(np.mean(m != swapped)), orientation_slack=0.0)
    assert info["regions_mirrored"] == 0 and info["mirrors_refused"] > 0
    assert np.array_equal(untouched, swapped)


def test_joint_relabelling_undoes_swaps_that_only_make_sense_together(body):
    from scanmatch.correspondence import relabel_mirrored_parts

    mesh, skeleton, sym = body
    truth = np.arange(mesh.n_vertices)
    # Both arms on each other's side at once, and one thigh: mirroring any one of them alone
    # leaves the others wrong, which the region-by-region repair judges against.
    arms = skeleton.part_mask("left_shoulder", "left_elbow", "left_wrist", "left_hand_tip",
                              "right_shoulder", "right_elbow", "right_wrist", "right_hand_tip")
    thigh = skeleton.part_mask("right_hip", "right_knee")
    swapped = truth.copy()
    swapped[arms | thigh] = sym[truth[arms | thigh]]
    v, f = mesh.vertices, mesh.faces
    score = orientation_scorer(v, f, v, f)
    relabelled, info = relabel_mirrored_parts(v, f, v, f, swapped, sym, orientation=score)
    assert np.mean(swapped == truth) < 0.75
    assert np.mean(relabelled == truth) > 0.85
    assert info["inconsistency_after"] < info["inconsistency_before"]
    # A right map is left alone.
    kept, info = relabel_mirrored_parts(v, f, v, f, truth, sym, orientation=score)
    assert np.array_equal(kept, truth) and info["mirrored_fraction"] == 0.0
