"""The FSPM solver on problems with known answers."""

import numpy as np
import pytest

from scanmatch.errors import InputError
from scanmatch.solver import (
    SolverOptions,
    l21_norm,
    off_diagonal_energy,
    polar_retraction,
    prox_l21,
    random_stiefel,
    solve_partial,
    solve_partial_batch,
    step_grams,
    tangent_retraction,
)


def _planted_problem(k=30, r=20, q=120, seed=1, outlier_columns=0):
    """A problem whose global minimum is a signed column selection Q*.

    off(Q*^T L Q*) = 0 for any signed selection of coordinate vectors and the
    data term vanishes by construction, so Q* is a global minimiser.
    """
    rng = np.random.default_rng(seed)
    evals = np.sort(rng.uniform(0.05, 1.0, k))
    evals[0] = 0.0
    cols = np.sort(rng.choice(k, r, replace=False))
    Q_true = np.zeros((k, r))
    Q_true[cols, np.arange(r)] = rng.choice([-1.0, 1.0], r)
    B = rng.standard_normal((k, q)) / np.sqrt(k)
    A = np.vstack([Q_true.T @ B, rng.standard_normal((k - r, q))])
    if outlier_columns:
        bad = rng.choice(q, outlier_columns, replace=False)
        A[:r, bad] += 3.0 * rng.standard_normal((r, outlier_columns))
    return evals, A, B, Q_true


def test_retraction_from_step_grams_is_the_polar_factor():
    rng = np.random.default_rng(3)
    Q = np.stack([random_stiefel(12, 5, seed) for seed in range(4)])
    G = rng.standard_normal(Q.shape)
    G = G - Q @ (0.5 * (np.swapaxes(Q, 1, 2) @ G + np.swapaxes(G, 1, 2) @ Q))  # tangent at Q
    QtQ, S2, GtG = step_grams(Q, G)
    for t in (1e-9, 1e-3, 0.05, 0.5, 3.0):  # no correction, Newton-Schulz, and the SVD fallback
        step = t / np.linalg.norm(G, axis=(1, 2))[:, None, None]
        X = tangent_retraction(Q - step * G, QtQ - step * S2 + step**2 * GtG)
        U, _, Vt = np.linalg.svd(Q - step * G, full_matrices=False)
        assert np.allclose(X, U @ Vt, atol=1e-12)
        assert np.allclose(X, polar_retraction(Q - step * G), atol=1e-12)
        assert np.allclose(np.swapaxes(X, 1, 2) @ X, np.eye(5), atol=1e-13)


def test_prox_l21_is_exact():
    rng = np.random.default_rng(0)
    W = rng.standard_normal((5, 40)) * rng.uniform(0, 2, 40)
    t = 1.0
    Z = prox_l21(W, t)
    norms = np.linalg.norm(W, axis=0)
    small = norms <= t
    assert np.all(Z[:, small] == 0)
    # Optimality of 0.5||Z - W||^2 + t||Z||_{2,1} for non-zero columns: W - Z = t Z/||Z||.
    Zb = Z[:, ~small]
    np.testing.assert_allclose(W[:, ~small] - Zb, t * Zb / np.linalg.norm(Zb, axis=0), atol=1e-12)
    # And no random perturbation does better.
    def f(X):
        return 0.5 * ((X - W) ** 2).sum() + t * l21_norm(X)

    for _ in range(50):
        assert f(Z) <= f(Z + 1e-3 * rng.standard_normal(Z.shape)) + 1e-12


def test_solver_recovers_planted_basis_from_random_start():
    evals, A, B, Q_true = _planted_problem()
    res = solve_partial(evals, A, B, Q_true.shape[1], options=SolverOptions(mu=1.0, max_iter=500), seed=3)
    assert np.linalg.norm(res.Q - Q_true) / np.linalg.norm(Q_true) < 1e-2
    assert res.objective < 1e-2  # l2,1 of a ~1e-5 residual over 120 columns


def test_l21_ignores_corrupted_descriptor_channels():
    evals, A, B, Q_true = _planted_problem(outlier_columns=12, seed=2)
    res = solve_partial(evals, A, B, Q_true.shape[1], options=SolverOptions(mu=1.0, max_iter=500), seed=0)
    assert np.linalg.norm(res.Q - Q_true) / np.linalg.norm(Q_true) < 5e-2


def test_stiefel_constraint_is_kept_and_objective_decreases():
    evals, A, B, _ = _planted_problem(seed=4)
    res = solve_partial(evals, A, B, 20, options=SolverOptions(max_iter=100, keep_history=True), seed=1)
    np.testing.assert_allclose(res.Q.T @ res.Q, np.eye(20), atol=1e-10)
    assert len(res.history) == res.iterations and res.history[-1] < res.history[0]
    assert res.history[-1] == pytest.approx(res.objective)
    assert solve_partial(evals, A, B, 20, options=SolverOptions(max_iter=100), seed=1).history == []


def test_solver_is_deterministic_given_seed():
    evals, A, B, _ = _planted_problem(seed=5)
    a = solve_partial(evals, A, B, 20, options=SolverOptions(max_iter=50), seed=7)
    b = solve_partial(evals, A, B, 20, options=SolverOptions(max_iter=50), seed=7)
    np.testing.assert_array_equal(a.Q, b.Q)


def test_a_batch_of_starts_runs_each_start_as_it_would_alone():
    # One shared problem (the descriptor solve) and one problem per start
    # (refinement of several candidates). The iteration amplifies round-off
    # on non-convex problems, so compare on planted problems, where every
    # start reaches the known minimum: same answer, same stopping point.
    planted = [_planted_problem(seed=seed) for seed in (1, 2, 3)]
    evals = planted[0][0]
    planted = [(evals, *p[1:]) for p in planted]  # one spectrum, three problems
    starts = np.stack([random_stiefel(30, 20, seed) for seed in range(3)])
    opts = SolverOptions(max_iter=400, tol_abs=1e-6, tol_rel=1e-5)
    shared = (planted[0][1], planted[0][2])
    per_start = (np.stack([p[1] for p in planted]), np.stack([p[2] for p in planted]))
    for A, B in (shared, per_start):
        batch = solve_partial_batch(evals, A, B, 20, starts, opts)
        for i, result in enumerate(batch):
            A_i, B_i = (A, B) if A.ndim == 2 else (A[i], B[i])
            alone = solve_partial(evals, A_i, B_i, 20, Q0=starts[i], options=opts)
            assert result.converged and alone.converged
            assert abs(result.iterations - alone.iterations) <= 1
            np.testing.assert_allclose(result.Q, alone.Q, atol=1e-5)
    assert len({r.iterations for r in batch}) > 1  # the starts stopped at different times


def test_off_diagonal_energy_zero_for_coordinate_columns():
    evals = np.linspace(0, 1, 10)
    Q = np.eye(10)[:, [1, 4, 7]]
    assert off_diagonal_energy(Q, evals) == 0.0
    assert off_diagonal_energy(random_stiefel(10, 3, 0), evals) > 0.0


@pytest.mark.parametrize("bad", ["shape", "rank", "nan"])
def test_bad_inputs_raise(bad):
    evals, A, B, _ = _planted_problem(k=10, r=5, q=20)
    if bad == "shape":
        A = A[:, :5]
    if bad == "nan":
        B = B.copy()
        B[0, 0] = np.nan
    r = 11 if bad == "rank" else 5
    with pytest.raises(InputError):
        solve_partial(evals, A, B, r)
