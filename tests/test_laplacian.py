"""Laplacian and eigenbasis against analytic and independent spectra."""

import numpy as np
import pytest

from data_tools.shapes import icosphere, torus, torus_reference_spectrum
from scanmatch.errors import InputError
from scanmatch.laplacian import cached_eigenbasis, cotangent_laplacian, eigenbasis, robust_laplacian


def test_sphere_spectrum_is_l_times_l_plus_one():
    v, f = icosphere(4)
    L, mass = cotangent_laplacian(v, f)
    basis = eigenbasis(L, mass, 16)
    expected = np.array([0] + [2] * 3 + [6] * 5 + [12] * 7, dtype=float)
    np.testing.assert_allclose(basis.evals, expected, rtol=5e-3, atol=1e-8)


def test_torus_spectrum_matches_separation_of_variables():
    v, f = torus(1.0, 0.3, 120, 40)
    L, mass = cotangent_laplacian(v, f)
    basis = eigenbasis(L, mass, 20)
    reference = torus_reference_spectrum(1.0, 0.3, 20, n_theta=800)
    np.testing.assert_allclose(basis.evals[1:], reference[1:], rtol=1e-2)


def test_eigenvectors_are_mass_orthonormal_and_deterministic():
    v, f = torus(1.0, 0.4, 40, 16)
    L, mass = cotangent_laplacian(v, f)
    a = eigenbasis(L, mass, 12)
    b = eigenbasis(L, mass, 12)
    np.testing.assert_allclose(a.evecs.T @ (mass[:, None] * a.evecs), np.eye(12), atol=1e-10)
    np.testing.assert_array_equal(a.evecs, b.evecs)


def test_laplacian_rows_sum_to_zero_and_is_symmetric():
    v, f = icosphere(2)
    L, _ = cotangent_laplacian(v, f)
    np.testing.assert_allclose(np.asarray(L.sum(axis=1)).ravel(), 0, atol=1e-10)
    assert abs(L - L.T).max() < 1e-12


def test_robust_laplacian_agrees_on_a_good_mesh():
    v, f = icosphere(3)
    L, mass = robust_laplacian(v, f)
    basis = eigenbasis(L, mass, 4)
    np.testing.assert_allclose(basis.evals[1:], 2.0, rtol=2e-2)


def test_robust_laplacian_on_point_cloud():
    v, _ = icosphere(3)
    L, mass = robust_laplacian(v, None)
    basis = eigenbasis(L, mass, 4)
    np.testing.assert_allclose(basis.evals[1:], 2.0, rtol=0.1)


def test_cache_round_trip(tmp_path):
    v, f = icosphere(2)
    t1, t2 = {}, {}
    a = cached_eigenbasis(v, f, 8, cache_dir=tmp_path, timings=t1)
    b = cached_eigenbasis(v, f, 8, cache_dir=tmp_path, timings=t2)
    np.testing.assert_array_equal(a.evecs, b.evecs)
    assert t2["laplacian"] == 0.0
    assert len(list((tmp_path / "eigen").glob("*.npz"))) == 1
    assert not list((tmp_path / "eigen").glob("*.tmp*"))


def test_too_large_k_is_a_clear_error():
    v, f = icosphere(0)
    L, mass = cotangent_laplacian(v, f)
    with pytest.raises(InputError, match="eigenpairs"):
        eigenbasis(L, mass, 20)
