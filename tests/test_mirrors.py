"""The match's last steps (scanmatch.mirrors) and the distortion pick, on a small generated shape."""

import numpy as np
import pytest
from scipy.spatial.distance import cdist

from data_tools.shapes import ridged_sphere
from scanmatch.matching import MapJudge, MatchOptions, final_map, match_partial
from scanmatch.mesh import Mesh, submesh
from scanmatch.mirrors import finish_match


def test_distortion_pick_takes_the_least_distorted_candidate():
    v, f = ridged_sphere(3)
    full = Mesh(v, f, name="full")
    part = submesh(full, v[:, 0] < 0.0, name="half")  # half the shape: candidates that differ
    options = MatchOptions(k=30, starts=4, refine_rounds=2, agreement=0, seed=5, assess=False, cache=False,
                           zoom_k=0)  # the pick itself: its map before any ZoomOut
    by_objective = match_partial(part, full, MatchOptions(**{**options.__dict__, "pick": "objective"}))
    result = match_partial(part, full, MatchOptions(**{**options.__dict__, "pick": "distortion"}))
    judge = MapJudge(result.partial.mesh, result.full.mesh)
    distortions = [judge(final_map(result.partial, result.full, Q)).figures["distortion"] for Q in result.candidates]
    assert result.chosen == int(np.argmin(distortions)) != by_objective.chosen
    assert np.array_equal(result.map, final_map(result.partial, result.full, result.candidates[result.chosen]))


def test_finish_match_handles_mirrors_only_with_a_symmetry():
    v, f = ridged_sphere(3)
    full = Mesh(v, f, name="full")
    part = submesh(full, v[:, 0] < 0.55, name="part")
    options = MatchOptions(k=30, starts=2, refine_rounds=3, cache=False)
    result = match_partial(part, full, MatchOptions(**{**options.__dict__, "assess": False}))
    plain, figures, assessment = finish_match(result, None, options)
    assert np.array_equal(plain, result.map) and figures == {}
    assert assessment.vertex_confidence.shape == (part.n_vertices,)
    symmetry = np.argmin(cdist(full.vertices * [1, -1, 1], full.vertices), axis=1)  # the shape's y -> -y mirror
    settled, figures, assessment = finish_match(result, symmetry, options)
    assert settled.shape == (part.n_vertices,) and {"flipped", "regions_mirrored", "joint_relabelling"} <= \
        set(figures["orientation"])
    assert assessment.report()["distortion"] == pytest.approx(
        MapJudge(result.partial.mesh, result.full.mesh)(settled).figures["distortion"])


def test_a_shared_frame_judges_the_whole_body_turn_by_the_normals():
    v, f = ridged_sphere(3)
    full = Mesh(v, f, name="full")
    part = submesh(full, v[:, 0] < 0.55, name="part")  # in the full shape's frame
    options = MatchOptions(k=30, starts=2, refine_rounds=3, cache=False)
    result = match_partial(part, full, MatchOptions(**{**options.__dict__, "assess": False}))
    symmetry = np.argmin(cdist(full.vertices * [1, -1, 1], full.vertices), axis=1)
    plain, figures, _ = finish_match(result, symmetry, options)
    assert "frame_turn" not in figures["orientation"]  # off unless the frame is declared shared
    settled, figures, _ = finish_match(result, symmetry, options, shared_frame=True)
    turn = figures["orientation"]["frame_turn"]
    assert turn["normal_agreement"] > turn["mirror_normal_agreement"]  # a right map's mirror agrees worse
    assert not turn["turned_back"] and np.array_equal(settled, plain)


def test_limb_swap_hypotheses_run_only_when_asked_and_leave_a_right_map_alone():
    from data_tools.humanoid import rest_body, symmetry_map

    body, _ = rest_body(target_vertices=1500)
    symmetry = symmetry_map(body)
    options = MatchOptions(k=30, starts=2, refine_rounds=2, cache=False)
    result = match_partial(body, body, MatchOptions(**{**options.__dict__, "assess": False}))
    plain, figures, _ = finish_match(result, symmetry, options)
    assert "limb_swaps" not in figures["orientation"]  # off unless asked (the pipeline asks)
    settled, figures, _ = finish_match(result, symmetry, options, limb_swaps=True)
    swaps = figures["orientation"]["limb_swaps"]
    assert swaps["limb_pairs"] == 2 and swaps["hypotheses"] >= 1
    assert not swaps["swapped"] and np.array_equal(settled, plain)
    assert swaps["distortion_best_swap"] > swaps["distortion_kept"]  # the swapped limbs stay visible


def test_a_final_map_that_tears_a_block_off_gives_way_to_an_untorn_candidate():
    """The winner's map of a whole part replaced by one with the lower half turned half a turn about
    the axis (torn along the equator): the finish takes the best other candidate whose map tears
    nothing off. The tear test judges whole parts only."""
    import dataclasses

    from scipy.spatial import cKDTree

    from scanmatch.confidence import TORN_AREA_FLAG
    from scanmatch.matching import candidate_result

    v, f = ridged_sphere(3)
    full = Mesh(v, f, name="full")
    part = Mesh(v[:, [1, 0, 2]] * [1.0, -1.0, 1.0], f, name="whole")  # the whole shape, turned a quarter
    options = MatchOptions(k=30, starts=3, refine_rounds=2, agreement=0, zoom_k=0, cache=False)
    result = match_partial(part, full, MatchOptions(**{**options.__dict__, "assess": False}))
    kept, figures, assessment = finish_match(result, None, options)
    assert "torn_fallback" not in figures and assessment.figures["torn_area"] < TORN_AREA_FLAG
    lower = result.partial.mesh.vertices[:, 2] < 0.0
    turned = result.map.copy()
    turned[lower] = cKDTree(v).query(v[result.map[lower]] * [-1.0, -1.0, 1.0])[1]
    assert MapJudge(result.partial.mesh, result.full.mesh).torn_area(turned) >= TORN_AREA_FLAG
    replaced, figures, assessment = finish_match(dataclasses.replace(result, map=turned), None, options)
    fallback = figures["torn_fallback"]
    assert fallback["replaced_by"] not in (None, result.chosen) and not assessment.flagged
    assert np.array_equal(replaced, candidate_result(result, fallback["replaced_by"], options).map)
    half = submesh(full, v[:, 0] < 0.55, name="part")
    result = match_partial(half, full, MatchOptions(**{**options.__dict__, "assess": False}))
    assert "torn_area" not in MapJudge(result.partial.mesh, result.full.mesh)(result.map).figures
