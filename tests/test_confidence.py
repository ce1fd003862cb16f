"""The map confidence: known maps of the generated body (exact mirror map known by construction)."""

import numpy as np
import pytest

from data_tools.humanoid import rest_body, symmetry_map
from scanmatch.confidence import (
    DISTORTION_FLAG,
    LOW_CONFIDENCE_FLAG,
    ORIENTATION_FLAG,
    TORN_AREA_FLAG,
    assess_map,
    judge_figures,
)
from scanmatch.correspondence import farthest_point_sampling, orientation_score
from scanmatch.mesh import edge_length_graph, graph_distances, surface_area


@pytest.fixture(scope="module")
def body():
    mesh, _ = rest_body(target_vertices=3000)
    graph = edge_length_graph(mesh.vertices, mesh.faces)
    sources = farthest_point_sampling(mesh.vertices, 16)
    return mesh, symmetry_map(mesh), graph, sources


def _assess(body, match):
    mesh, _, graph, sources = body
    v, f = mesh.vertices, mesh.faces
    return assess_map(graph_distances(graph, sources), graph_distances(graph, match[sources]), match,
                      np.sqrt(surface_area(v, f)), orientation_score(v, f, v, f, match))


def test_the_true_map_is_sure(body):
    result = _assess(body, np.arange(body[0].n_vertices))
    assert not result.flagged and result.score > 0.9 and result.vertex_confidence.min() > 0.99


def test_a_whole_body_mirror_is_flagged_by_orientation(body):
    result = _assess(body, body[1])
    assert result.flagged and result.score < 0.5
    assert any("mirrored" in reason for reason in result.reasons)
    assert result.figures["distortion"] < 0.01  # a mirror is an isometry: distortion alone cannot see it


def _swapped(body, region):
    mesh, symmetry = body[0], body[1]
    match = np.arange(mesh.n_vertices)
    match[region] = symmetry[region]
    return _assess(body, match)


def test_one_arm_on_the_other_side_shows_where_it_is(body):
    mesh = body[0]
    x = mesh.vertices[:, 0]
    arm = x > 0.35 * x.max()
    result = _swapped(body, arm)
    assert result.score < _assess(body, np.arange(mesh.n_vertices)).score
    # Low confidence sits on the arms (distances cannot tell which of the two is the wrong one),
    # not on the legs. One arm is a small share of the body: the map as a whole is not flagged.
    legs = mesh.vertices[:, 1] < np.percentile(mesh.vertices[:, 1], 30)
    assert result.vertex_confidence[arm].mean() < 0.5 < 0.8 < result.vertex_confidence[legs].mean()


def test_half_the_body_on_the_wrong_side_is_flagged(body):
    mesh = body[0]
    x = mesh.vertices[:, 0]
    result = _swapped(body, x > 0.02)  # the left half laid on the right one: the body folded
    assert result.flagged and result.score < 0.5


def test_mean_distortion_skips_unreached_vertices():
    from scanmatch.confidence import mean_distortion

    assert mean_distortion(np.array([0.1, np.nan, 0.3])) == pytest.approx(0.2)
    assert mean_distortion(np.array([np.nan, np.nan])) == float("inf")


def test_judge_figures_flags_each_failure_alone_and_scores_below_half_exactly_then():
    assert judge_figures(0.03, 0.1, 0.6) == (judge_figures(0.03, 0.1, 0.6)[0], ())
    assert judge_figures(0.03, 0.1, 0.6)[0] > 0.5
    for figures, word in (((DISTORTION_FLAG * 1.1, 0.1, 0.6), "distortion"),
                          ((0.03, LOW_CONFIDENCE_FLAG + 0.05, 0.6), "low confidence"),
                          ((0.03, 0.1, ORIENTATION_FLAG - 0.2), "mirrored"),
                          ((0.03, 0.1, 0.6, TORN_AREA_FLAG + 0.05), "torn off")):
        score, reasons = judge_figures(*figures)
        assert score < 0.5 and len(reasons) == 1 and word in reasons[0]
    # Topological merges: a correct map can have half its vertices at low confidence and stay unflagged.
    assert judge_figures(0.09, 0.5, 0.5)[1] == ()
    assert judge_figures(0.03, 0.1, None)[1] == ()
    assert judge_figures(0.03, 0.1, 0.6, TORN_AREA_FLAG - 0.05)[1] == ()


def test_the_deciding_distortion_forgives_glued_parts_not_a_swapped_arm(body):
    """Both hands glued to the hips (the scan's edge graph gets short cuts there) only shorten the
    scan's distances: the two-way distortion of the correct map is large on much of the body, the
    contraction the candidates are judged by is 0. An arm laid on its twin brings its image next to
    the twin's sources: the contraction sees it at least as clearly as the two-way distortion."""
    import scipy.sparse as sp

    from scanmatch.confidence import contraction_distortion, vertex_distortion

    mesh, symmetry, graph, sources = body
    v = mesh.vertices
    unit = np.sqrt(surface_area(v, mesh.faces))
    hands = [int(np.argmax(v[:, 0])), int(np.argmin(v[:, 0]))]
    hips = [int(np.argmin(np.linalg.norm(v - [side * 0.15, 0.85, 0.0], axis=1))) for side in (1, -1)]
    glue = sp.csr_matrix((np.full(4, 0.01), (hands + hips, hips + hands)), shape=graph.shape)
    identity = np.arange(mesh.n_vertices)
    glued = graph_distances((graph + glue).tocsr(), sources), graph_distances(graph, sources)
    assert (vertex_distortion(*glued, identity, unit) > 0.075).mean() > 0.5
    assert np.abs(contraction_distortion(*glued, identity, unit)).max() < 1e-12
    arm = v[:, 0] > 0.35 * v[:, 0].max()
    swapped = np.where(arm, symmetry, identity)
    distances = graph_distances(graph, sources), graph_distances(graph, swapped[sources])
    contraction = contraction_distortion(*distances, swapped, unit)[arm].mean()
    assert contraction >= vertex_distortion(*distances, swapped, unit)[arm].mean() > 0.075


def test_a_block_turned_against_the_rest_is_torn_off_and_flagged(body):
    """The hips and legs turned half a turn about the body's axis (each leg laid on the other, front
    on back): every piece keeps its handedness and its distances, but the map is torn around the
    waist. An arm laid on its twin is torn off too, but it is less than a limb's share of the area."""
    from scipy.spatial import cKDTree

    from scanmatch.confidence import torn_area, torn_pieces
    from scanmatch.mesh import unique_edges, vertex_areas

    mesh, symmetry = body[0], body[1]
    v, f = mesh.vertices, mesh.faces
    edges = unique_edges(f)[0]
    lengths = np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1)
    area = vertex_areas(v, f)

    def torn(match):
        labels, shares = torn_pieces(edges, lengths, area, v, float(np.median(lengths)), match)
        assert labels.shape == (mesh.n_vertices,) and shares[0] == shares.max()
        return torn_area(shares)

    identity = np.arange(mesh.n_vertices)
    assert torn(identity) == 0.0
    hips = v[:, 1] < np.percentile(v[:, 1], 45)
    centre = v[hips].mean(axis=0)
    turned = (v[hips] - centre) * [-1.0, 1.0, -1.0] + centre
    match = identity.copy()
    match[hips] = cKDTree(v).query(turned)[1]
    assert torn(match) > 0.3
    result = assess_map(graph_distances(body[2], body[3]), graph_distances(body[2], match[body[3]]), match,
                        np.sqrt(surface_area(v, f)), orientation_score(v, f, v, f, match), torn(match))
    assert result.flagged and any("torn off" in reason for reason in result.reasons)
    arm = v[:, 0] > 0.35 * v[:, 0].max()
    assert 0.01 < torn(np.where(arm, symmetry, identity)) < TORN_AREA_FLAG
    # Unmatched vertices (-1) tear nothing.
    assert torn(np.where(arm, -1, identity)) == 0.0
