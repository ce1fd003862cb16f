"""Map recovery pieces: nearest neighbours in the embedding, refinement anchors, the consensus pick."""

import numpy as np
import pytest

from scanmatch.correspondence import medoid_candidate, nearest_rows, select_anchors


def test_nearest_rows_matches_brute_force_across_chunk_boundaries():
    rng = np.random.default_rng(0)
    query, reference = rng.standard_normal((700, 12)), rng.standard_normal((900, 12))
    index, distance = nearest_rows(query, reference, chunk=256)  # 700 rows: two full chunks and a partial one
    brute = np.linalg.norm(query[:, None, :] - reference[None, :, :], axis=2)
    np.testing.assert_array_equal(index, brute.argmin(axis=1))
    np.testing.assert_allclose(distance, brute.min(axis=1), rtol=1e-12)


def test_anchors_are_a_fixed_count_of_the_best_fitting_samples():
    # Candidates refined side by side need data terms of one size, ties included.
    residual = np.array([0.5, 0.1, 0.1, 0.9, 0.1, 0.3, 0.7, 0.1, 0.2, 0.1])
    anchors = select_anchors(np.arange(10) * 7, residual, keep_best=0.5)
    assert len(anchors) == 5 and np.all(np.diff(anchors) > 0)
    np.testing.assert_array_equal(np.sort(residual[anchors]), [0.1] * 5)
    assert len(select_anchors(np.arange(10), residual, keep_best=0.9)) == 9
    assert len(select_anchors(np.arange(3), residual[:3], keep_best=0.01)) == 1


def test_medoid_candidate_ignores_a_lone_outlier():
    rng = np.random.default_rng(4)
    truth = rng.standard_normal((50, 3))
    mirror = truth * np.array([-1.0, 1.0, 1.0])
    images = np.stack([truth + 0.01 * rng.standard_normal(truth.shape) for _ in range(4)] + [mirror])
    assert medoid_candidate(images) in range(4)
    assert medoid_candidate(images[[4, 0, 1]]) in (1, 2)  # order does not matter
    for bad in (images[:0], images[:, :0], np.full((3, 5, 3), np.nan)):
        with pytest.raises(ValueError, match="medoid_candidate"):
            medoid_candidate(bad)
