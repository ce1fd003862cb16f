"""Orientation operators: known values on the sphere, mirror anti-commutation, the solver term."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from data_tools.shapes import bumpy_sphere, icosphere
from scanmatch.correspondence import spectral_map
from scanmatch.errors import InputError
from scanmatch.laplacian import cotangent_laplacian, eigenbasis
from scanmatch.orientation import orientation_operators, outward_sign
from scanmatch.solver import OrientationTerm, SolverOptions, orientation_energy, solve_partial


def test_height_operator_on_the_sphere_rotates_x_into_y():
    # On the unit sphere n x grad z = (y, -x, 0), so O_z(x) = y and O_z(y) = -x:
    # int x O_z(y) = -int x^2 = -4 pi / 3 and int y O_z(x) = +4 pi / 3.
    v, f = icosphere(4)
    O = orientation_operators(v, f, v[:, :2], v[:, 2:])[0]
    np.testing.assert_allclose(O, [[0, -4 * np.pi / 3], [4 * np.pi / 3, 0]], atol=0.02)


def test_operators_are_skew_and_ignore_the_winding_convention():
    v, f = bumpy_sphere()
    basis = eigenbasis(*cotangent_laplacian(v, f), 12)
    functions = np.stack([v[:, 0] * v[:, 1], v[:, 2] ** 2 + v[:, 0]], axis=1)
    O = orientation_operators(v, f, basis.evecs, functions)
    assert np.abs(O + O.transpose(0, 2, 1)).max() < 1e-10 * np.abs(O).max()  # closed surface
    assert outward_sign(v, f) == 1.0 and outward_sign(v, f[:, ::-1]) == -1.0
    np.testing.assert_allclose(orientation_operators(v, f[:, ::-1], basis.evecs, functions), O, atol=1e-12)


def test_a_mirror_image_negates_the_operators():
    v, f = bumpy_sphere()
    basis = eigenbasis(*cotangent_laplacian(v, f), 10)
    functions = np.stack([v[:, 1] + v[:, 0] ** 2, v[:, 2]], axis=1)
    mirrored = v * np.array([-1.0, 1.0, 1.0])
    O = orientation_operators(v, f, basis.evecs, functions)
    O_mirror = orientation_operators(mirrored, f[:, ::-1], basis.evecs, functions)
    np.testing.assert_allclose(O_mirror, -O, atol=1e-12)


def _mirror_symmetric_shape(k: int):
    """A shape symmetric under x -> -x, its eigenbasis and the mirror vertex map."""
    v, f = icosphere(3)
    v = v * np.array([1.0, 1.3, 0.8]) + 0.15 * np.stack([np.zeros(len(v)), v[:, 2] ** 2, v[:, 1] * v[:, 0] ** 2], 1)
    basis = eigenbasis(*cotangent_laplacian(v, f), k)
    _, mirror_of = cKDTree(v).query(v * [-1, 1, 1])
    functions = np.stack([v[:, 1], v[:, 2] + v[:, 0] ** 2], axis=1)  # mirror-symmetric
    O = orientation_operators(v, f, basis.evecs, functions)
    return v, basis, mirror_of, O / np.linalg.norm(O, axis=(1, 2)).mean()


def test_the_term_vanishes_on_the_true_map_and_not_on_its_mirror():
    # Self-match with symmetric functions: the identity and the mirror fit them
    # equally; the term tells them apart (a mirror anti-commutes: ||R||^2 = 4 ||O||^2).
    _, basis, mirror_of, O = _mirror_symmetric_shape(12)
    mirror_C = basis.evecs.T @ (basis.mass[:, None] * basis.evecs[mirror_of])  # a signed permutation
    identity_energy, _ = orientation_energy(np.eye(12), O, O)
    mirror_energy, _ = orientation_energy(mirror_C.T, O, O)
    assert identity_energy < 1e-12 * (O ** 2).sum()  # zero up to the expansion's round-off
    assert mirror_energy > 2.0 * (O ** 2).sum()


def test_the_fast_energy_matches_the_residual_form_and_its_gradient():
    # The term is evaluated through S, T and W (skew operators); compare with
    # sum ||Q^T F - P Q^T||^2 formed directly, and the gradient with finite
    # differences, at a Q off the manifold (the expansion must not assume Q^T Q = I).
    rng = np.random.default_rng(3)
    m, k, r = 3, 7, 5
    F, P = (rng.standard_normal((m, k, k)) for _ in range(2))
    term = OrientationTerm(F, P)
    assert np.abs(term.full + term.full.transpose(0, 2, 1)).max() == 0.0  # the skew part is kept
    skew_F, skew_P = term.full, term.part[:, :r, :r]

    def direct(Q):
        return 2.5 * sum(((Q.T @ skew_F[j] - skew_P[j] @ Q.T) ** 2).sum() for j in range(m))

    Q = rng.standard_normal((k, r))
    values, grads = term.energy_function(k, r, 2.5)(np.stack([Q, 2 * Q]))  # a batch of two
    value, grad = values[0], grads[0]
    assert value == pytest.approx(direct(Q), rel=1e-12)
    assert values[1] == pytest.approx(direct(2 * Q), rel=1e-12)
    h, numeric = 1e-6, np.zeros_like(Q)
    for index in np.ndindex(Q.shape):
        step = np.zeros_like(Q)
        step[index] = h
        numeric[index] = (direct(Q + step) - direct(Q - step)) / (2 * h)
    np.testing.assert_allclose(grad, numeric, rtol=1e-6, atol=1e-5)


def test_the_solver_term_resolves_a_mirror_ambiguity():
    # Descriptors symmetric under the mirror cannot tell the identity from the
    # flip; with the orientation term the solver recovers the identity.
    v, basis, _, O = _mirror_symmetric_shape(12)
    centres = np.random.default_rng(0).standard_normal((40, 3))
    bumps = [np.exp(-((v - c * s) ** 2).sum(1) / 0.3) for c in centres for s in ([1, 1, 1], [-1, 1, 1])]
    descriptors = np.stack(bumps[0::2], 1) + np.stack(bumps[1::2], 1)
    A = basis.project(descriptors)
    A /= np.linalg.norm(A, axis=0).mean()
    evals = basis.evals / basis.evals[-1]

    def identity_rate(weight):
        exact = 0
        for seed in range(4):
            Q = solve_partial(evals, A, A, 12, options=SolverOptions(orientation_weight=weight),
                              orientation=OrientationTerm(O, O), seed=seed).Q
            match, _ = spectral_map(basis.evecs, basis.evecs, Q)
            exact += bool(np.all(match == np.arange(len(v))))
        return exact

    assert identity_rate(0.0) == 0
    assert identity_rate(3.0) >= 3


def test_mismatched_arrays_are_refused():
    v, f = icosphere(1)
    with pytest.raises(InputError, match="orientation operators"):
        orientation_operators(v, f, v[:-1, :2], v[:, :1])
