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
    # An orientation test that would refuse it (as a raw map's noisy one does on thin limbs)
    # defers to the caller's second look at the two maps, and only then.
    refusing = lambda m: -float(np.mean(m != swapped))  # noqa: E731 (a score every change lowers)
    asked = []
    refused, info = relabel_mirrored_parts(v, f, v, f, swapped, sym, orientation=refusing,
                                           second_look=lambda a, b: asked.append(b) or False)
    assert np.array_equal(refused, swapped) and info["relabelling_refused"] and len(asked) == 1
    kept, info = relabel_mirrored_parts(v, f, v, f, swapped, sym, orientation=refusing,
                                        second_look=lambda a, b: True)
    assert np.array_equal(kept, asked[0]) and np.mean(kept == truth) > 0.85
    assert info["kept_on_second_look"] and not info["relabelling_refused"]


def test_shortcut_free_distortions_leave_out_the_glued_pairs():
    from scanmatch.correspondence import shortcut_free_distortions

    part = np.array([[1.0, 2.0, 0.5]])  # the third pair is 0.5 on the part: a glue across 4
    full_a = np.array([[1.0, 2.0, 4.0, 0.0]])
    full_b = np.array([[1.0, 3.0, 4.0, 0.0]])
    a, b = shortcut_free_distortions(part, full_a, np.array([0, 1, 2]), full_b, np.array([0, 1, 2]), 0.5)
    assert (a, b) == (0.0, 0.5)  # mean over the first two pairs only
    # Every pair counts with ratio 0: the glue's 3.5 dominates both.
    assert shortcut_free_distortions(part, full_a, np.array([0, 1, 2]), full_b, np.array([0, 1, 2]), 0.0) == \
        pytest.approx((3.5 / 3, 4.5 / 3))


def test_a_leg_folded_onto_the_other_is_mirrored_back_when_the_knees_are_glued(body):
    """The part's distances as if the knees were glued together (a zero-length bridge, as in
    SHREC'16 topology), and the left leg laid on the right one: the glue makes the fold look
    isometric around the knees, the pairs it shortens must not decide."""
    mesh, skeleton, sym = body
    truth = np.arange(mesh.n_vertices)
    solver = heat_distance_solver(mesh.vertices, mesh.faces)
    left, right = np.flatnonzero(skeleton.part_mask("left_knee")), np.flatnonzero(skeleton.part_mask("right_knee"))
    d = np.linalg.norm(mesh.vertices[left][:, None] - mesh.vertices[right][None], axis=2)
    i, j = np.unravel_index(np.argmin(d), d.shape)
    a, b = int(left[i]), int(right[j])  # the closest points of the two knees
    from_a, from_b = solver.compute_distance(a), solver.compute_distance(b)
    sources = farthest_point_sampling(mesh.vertices, 32)
    surface = np.array([solver.compute_distance(int(s)) for s in sources])
    glued = np.minimum(surface, np.minimum(surface[:, [a]] + from_b[None], surface[:, [b]] + from_a[None]))
    assert (glued < 0.5 * surface).mean() > 0.01  # the glue is a real shortcut
    leg = skeleton.part_mask("left_hip", "left_knee", "left_ankle", "left_toe")
    folded = truth.copy()
    folded[leg] = sym[truth[leg]]
    score = orientation_scorer(mesh.vertices, mesh.faces, mesh.vertices, mesh.faces)

    def agreement(ratio: float) -> float:
        repaired, _ = repair_symmetric_swaps(mesh.vertices, glued, sources,
                                             lambda vs: [solver.compute_distance(int(x)) for x in vs], folded, sym,
                                             orientation=score, shortcut_ratio=ratio)
        return max(np.mean(repaired == truth), np.mean(repaired == sym))
    assert np.mean(folded == truth) < 0.9
    assert agreement(0.5) > 0.9


def test_the_side_coordinate_changes_sign_under_the_mirror_and_the_limbs_come_in_pairs(body):
    from scanmatch.symmetry import side_coordinate, symmetric_limbs

    mesh, skeleton, sym = body
    v, f = mesh.vertices, mesh.faces
    side = side_coordinate(v, f, sym)
    assert np.corrcoef(side, -side[sym])[0, 1] > 0.95  # odd under the left/right map
    hands = skeleton.part_mask("left_wrist", "right_wrist")
    assert np.abs(side[hands]).min() > 0.3 > 0.1 > np.abs(side[skeleton.part_mask("head")]).max()
    limbs = symmetric_limbs(v, f, sym)
    arms = skeleton.part_mask("left_elbow", "left_wrist", "right_elbow", "right_wrist")
    shins = skeleton.part_mask("left_knee", "left_ankle", "right_knee", "right_ankle")
    assert len(limbs) == 2
    assert all(np.array_equal(pair, pair[sym]) for pair in limbs)  # each pair holds a limb and its mirror
    # One pair is the arms, the other the legs; neither holds the head.
    assert sorted(int(np.argmax([pair[arms].mean(), pair[shins].mean()])) for pair in limbs) == [0, 1]
    assert max(pair[arms].mean() for pair in limbs) > 0.8 and max(pair[shins].mean() for pair in limbs) > 0.8
    assert not any(pair[skeleton.part_mask("head")].any() for pair in limbs)


def test_a_limb_pair_swapped_as_a_whole_is_one_hypothesis_and_is_taken(body):
    from scanmatch.correspondence import geodesic_cells, limb_swap_candidates
    from scanmatch.mirrors import settle_limb_swaps
    from scanmatch.symmetry import symmetric_limbs

    mesh, skeleton, sym = body
    v, f = mesh.vertices, mesh.faces
    truth = np.arange(mesh.n_vertices)
    legs = skeleton.part_mask("left_hip", "left_knee", "left_ankle", "left_toe",
                              "right_hip", "right_knee", "right_ankle", "right_toe")
    swapped = truth.copy()
    swapped[legs] = sym[truth[legs]]
    candidates = limb_swap_candidates(geodesic_cells(v, f, 18), swapped, symmetric_limbs(v, f, sym))
    shins = skeleton.part_mask("left_knee", "left_ankle", "right_knee", "right_ankle")
    arms = skeleton.part_mask("left_elbow", "left_wrist", "right_elbow", "right_wrist")
    assert any(c[shins].mean() > 0.8 and not c[arms].any() for c in candidates)  # one of them is the legs
    # A stand-in judge that knows the answer: the hypothesis that undoes the swap wins, by the margin.
    wrong = lambda m: float(np.mean(m != truth))  # noqa: E731
    fixed, figures = settle_limb_swaps(swapped, sym, mesh, mesh, lambda m: (m, {}), wrong, lambda m: 1.0)
    assert figures["swapped"] and wrong(fixed) < 0.6 * wrong(swapped)  # the hips are left to the refinement
    # A right map keeps its map: no swap is less wrong.
    kept, figures = settle_limb_swaps(truth, sym, mesh, mesh, lambda m: (m, {}), wrong, lambda m: 1.0)
    assert figures["hypotheses"] >= 2 and not figures["swapped"] and np.array_equal(kept, truth)
    # A swap whose map would be flagged as mirrored is never taken.
    vetoed, figures = settle_limb_swaps(swapped, sym, mesh, mesh, lambda m: (m, {}), wrong, lambda m: 0.0)
    assert not figures["swapped"] and np.array_equal(vetoed, swapped)


def test_a_head_mirrored_in_place_is_mirrored_back_by_its_own_triangles(body):
    from scanmatch.correspondence import (
        MAX_LABELLED_PARTS,
        geodesic_cells,
        mirror_reversed_cells,
        orientation_signs,
    )

    mesh, skeleton, sym = body
    v, f = mesh.vertices, mesh.faces
    truth = np.arange(mesh.n_vertices)
    cells = geodesic_cells(v, f, MAX_LABELLED_PARTS)
    # The cells that lie on the head: mirrored there, the map stays on the head, left on right.
    head = np.isin(cells, np.unique(cells[skeleton.part_mask("head", "head_top")]))
    head &= np.isin(cells, [c for c in np.unique(cells) if (v[cells == c, 1] > 1.5).mean() > 0.5])
    assert 0.02 < head.mean() < 0.2
    mirrored = truth.copy()
    mirrored[head] = sym[head]
    anchors, signs = orientation_signs(v, f, v, f)
    assert signs(mirrored)[head[anchors]].mean() < -0.5 < 0.5 < signs(truth)[head[anchors]].mean()
    repaired, info = mirror_reversed_cells(cells, anchors, signs, mirrored, sym)
    assert np.array_equal(repaired, truth) and info["mirrored_fraction"] == pytest.approx(head.mean(), abs=1e-3)
    # A right map is left alone; so is a mirror the caller's test refuses.
    right, info = mirror_reversed_cells(cells, anchors, signs, truth, sym)
    assert np.array_equal(right, truth) and info["reversed_cells"] == 0
    refused, info = mirror_reversed_cells(cells, anchors, signs, mirrored, sym, accept=lambda kept, new: False)
    assert np.array_equal(refused, mirrored) and info["reversed_cells"] >= 1 and info["mirrored_fraction"] == 0

    # When mirroring back leaves the triangles only weakly right (+0.3 at most, as on a real head
    # whose template symmetry is inexact), only a cell that stays in place is mirrored back.
    def weakly(region):
        return lambda match: np.where(region[anchors], np.minimum(signs(match), 0.3), signs(match))

    assert 0 < weakly(head)(truth)[head[anchors]].mean() < 0.5
    unproven, info = mirror_reversed_cells(cells, anchors, weakly(head), mirrored, sym)
    assert np.array_equal(unproven, mirrored) and info["in_place_cells"] == 0
    in_place, info = mirror_reversed_cells(cells, anchors, weakly(head), mirrored, sym, full_positions=v)
    assert np.array_equal(in_place, truth) and info["in_place_cells"] == info["reversed_cells"] >= 1
    # An arm laid on the other arm moves across the body: it still needs its triangles clearly right.
    arm = skeleton.part_mask("left_elbow", "left_wrist", "left_hand_tip")
    arm_cells = [c for c in np.unique(cells[arm]) if arm[cells == c].mean() > 0.8]
    swapped_arm = np.isin(cells, arm_cells)
    assert swapped_arm.any()
    crossed = truth.copy()
    crossed[swapped_arm] = sym[swapped_arm]
    kept, info = mirror_reversed_cells(cells, anchors, weakly(swapped_arm), crossed, sym, full_positions=v)
    assert info["reversed_cells"] >= 1 and info["in_place_cells"] == 0 and np.array_equal(kept, crossed)
    _, info = mirror_reversed_cells(cells, anchors, signs, crossed, sym, full_positions=v)
    assert info["in_place_cells"] == 0 and info["mirrored_fraction"] > 0  # clearly right: mirrored back
