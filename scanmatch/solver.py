"""The Fully Spectral Partial Matching solver (Litany et al. 2017, eq. 14).

Solves, over the Stiefel manifold ``St(k, r) = {Q in R^{k x r}: Q^T Q = I}``::

    min_Q  off(Q^T Lambda Q) + mu * || A_r - Q^T B ||_{2,1}

with MADMM (Kovnatsky, Glashoff & Bronstein 2016): split ``Z = A_r - Q^T B``;
the Q-step is a smooth problem on the manifold solved by a few Riemannian
gradient steps (Barzilai-Borwein step, Armijo backtracking, polar
retraction); the Z-step is the exact proximal map of the l2,1 norm (column
shrinkage). The penalty rho adapts by residual balancing and the loop stops
on primal and dual residuals. An optional orientation-preserving term
(:class:`OrientationTerm`, Ren et al. 2018) joins the smooth Q-step, so the
solver itself prefers a map over its left/right mirror.

Every iteration costs O(k^2 r + k r q) with k ~ 50: nothing depends on the
number of vertices. Arrays in, arrays out; no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import InputError


@dataclass
class SolverOptions:
    """Knobs of :func:`solve_partial`. Defaults assume normalised inputs
    (see :func:`normalize_problem`)."""

    mu: float = 1.0
    rho: float = 1.0
    max_iter: int = 300
    inner_iter: int = 8
    tol_abs: float = 1e-5
    tol_rel: float = 1e-4
    adapt_rho: bool = True
    orientation_weight: float = 0.0  # weight of the orientation term (needs operators)


@dataclass
class OrientationTerm:
    """Operators of the orientation-preserving term (Ren et al. 2018).

    ``sum_j || Q^T O_full[j] - O_part[j][:r, :r] Q^T ||_F^2``: the map must
    commute with the operators ``<n, grad f_j x grad .>`` of matched
    functions f_j; a mirrored map anti-commutes instead.

    Only the skew-symmetric part of each operator is kept. On a closed
    surface the operators are skew already; on a part, the symmetric rest is
    the integral along the cut boundary, which the full shape has no
    counterpart for. Skew operators also make the term cheap (see
    :meth:`energy_function`).

    Attributes:
        full: (m, k, k) float operators on the full shape.
        part: (m, k, k) float operators on the part (sliced to r inside).
    """

    full: np.ndarray
    part: np.ndarray

    def __post_init__(self):
        self.full = 0.5 * (self.full - self.full.transpose(0, 2, 1))
        self.part = 0.5 * (self.part - self.part.transpose(0, 2, 1))

    def energy_function(self, k: int, r: int, weight: float = 1.0):
        """``Q -> (weight * energy, its Euclidean gradient)`` for a (k, r) Q.

        With F_j, P_j skew the energy expands to
        ``tr(Q^T S Q) + tr(T Q^T Q) + 2 <W, Q>`` with ``S = sum F_j F_j^T``,
        ``T = sum P_j^T P_j`` (precomputed) and ``W = sum_j F_j Q P_j``; the
        gradient is ``2 S Q + 2 Q T + 4 W``. W is two stacked matrix
        products, half the work of forming every residual.
        """
        m = self.full.shape[0]
        F = self.full[:, :k, :k]
        P = self.part[:, :r, :r]
        F_h = np.ascontiguousarray(F.transpose(1, 0, 2).reshape(k, m * k))   # [F_1 ... F_m]
        P_h = np.ascontiguousarray(P.transpose(1, 0, 2).reshape(r, m * r))   # [P_1 ... P_m]
        S = F_h @ F_h.T
        T = np.einsum("jab,jac->bc", P, P)

        def energy(Q: np.ndarray) -> tuple[float, np.ndarray]:
            QP = (Q @ P_h).reshape(k, m, r).transpose(1, 0, 2).reshape(m * k, r)  # stacked Q P_j
            W = F_h @ QP
            SQ, QT = S @ Q, Q @ T
            value = float((Q * SQ).sum() + (Q * QT).sum() + 2.0 * (W * Q).sum())
            return weight * value, (2.0 * weight) * (SQ + QT + 2.0 * W)

        return energy


def orientation_energy(Q: np.ndarray, O_full: np.ndarray, O_part: np.ndarray) -> tuple[float, np.ndarray]:
    """The orientation term and its Euclidean gradient in Q, (k, r).

    Args:
        Q: (k, r) float; O_full: (m, k, k) float; O_part: (m, r, r) float.
    """
    k, r = Q.shape
    return OrientationTerm(O_full, O_part).energy_function(k, r)(Q)


@dataclass
class SolverResult:
    """Output of :func:`solve_partial`.

    Attributes:
        Q: (k, r) float with ``Q^T Q = I``.
        iterations: outer MADMM iterations run.
        converged: True when the residual test stopped the loop.
        objective: final value of the (non-smooth) objective.
        history: objective per outer iteration.
    """

    Q: np.ndarray
    iterations: int
    converged: bool
    objective: float
    history: list = field(default_factory=list)


def off_diagonal_energy(Q: np.ndarray, evals: np.ndarray) -> float:
    """``off(Q^T diag(evals) Q)``: sum of squared off-diagonal entries."""
    M = Q.T @ (evals[:, None] * Q)
    return float((M * M).sum() - (np.diag(M) ** 2).sum())


def l21_norm(X: np.ndarray) -> float:
    """Sum of the column norms of X."""
    return float(np.linalg.norm(X, axis=0).sum())


def prox_l21(W: np.ndarray, threshold: float) -> np.ndarray:
    """Proximal map of ``threshold * ||.||_{2,1}``: shrink each column's norm.

    ``Z_j = max(0, 1 - threshold / ||W_j||) W_j``; exact, not an approximation.
    """
    norms = np.linalg.norm(W, axis=0)
    scale = np.maximum(0.0, 1.0 - threshold / np.maximum(norms, 1e-300))
    return W * scale


def objective(Q: np.ndarray, evals: np.ndarray, A_r: np.ndarray, B: np.ndarray, mu: float) -> float:
    """The eq. 14 objective."""
    return off_diagonal_energy(Q, evals) + mu * l21_norm(A_r - Q.T @ B)


NS_STEPS = 6


def polar_retraction(X: np.ndarray) -> np.ndarray:
    """Nearest Stiefel point to X (orthogonal polar factor).

    After a small tangent step X^T X = I + O(t^2), where Newton-Schulz
    iterations ``X <- X (3I - X^T X) / 2`` converge quadratically using two
    tiny matrix products each: ~30x cheaper than an SVD call at k ~ 50. Far
    from the manifold it falls back to the SVD.
    """
    r = X.shape[1]
    for _ in range(NS_STEPS):
        E = X.T @ X
        E.flat[:: r + 1] -= 1.0
        err = float(np.abs(E).max())
        if err < 1e-13:
            return X
        if err > 0.3:
            break
        X = X - 0.5 * (X @ E)
    U, _, Vt = np.linalg.svd(X, full_matrices=False)
    return U @ Vt


def random_stiefel(k: int, r: int, seed: int | np.random.Generator | None = 0) -> np.ndarray:
    """A (k, r) matrix with orthonormal columns, deterministic for a seed."""
    rng = np.random.default_rng(seed)
    q, rr = np.linalg.qr(rng.standard_normal((k, r)))
    return q * np.sign(np.diag(rr))


def _validate(evals: np.ndarray, A: np.ndarray, B: np.ndarray, r: int) -> None:
    k = evals.shape[0]
    if A.ndim != 2 or B.ndim != 2 or A.shape[0] != k or B.shape[0] != k or A.shape[1] != B.shape[1]:
        raise InputError(
            f"solver needs A and B of shape (k, q) with k = {k}; got {A.shape} and {B.shape}")
    if not 1 <= r <= k:
        raise InputError(f"rank r must be in [1, k = {k}], got {r}")
    for name, arr in (("eigenvalues", evals), ("A", A), ("B", B)):
        if not np.isfinite(arr).all():
            raise InputError(f"solver input {name} contains NaN or infinite values")


def _q_step(Q, evals, BBt, BCt, rho, n_steps, step, orient=None, fixed=None):
    """A few Riemannian gradient steps on off(Q^T L Q) + rho/2 ||Q^T B - C||^2
    (+ the weighted orientation term when ``orient`` is its energy function).

    ``BBt = B B^T`` and ``BCt = B C^T`` are precomputed, so the cost is
    independent of the descriptor count q. ``step`` carries the BB step size
    between calls (warm start). The terms that do not involve C (the
    off-diagonal and orientation terms) are returned for the final Q as
    ``fixed`` so the next call starts without re-evaluating them.

    Returns:
        (Q, step, fixed) with ``fixed = (value, gradient)`` at Q.
    """
    lam = evals[:, None]

    def fixed_terms(X):
        LX = lam * X
        M = X.T @ LX
        M.flat[:: M.shape[0] + 1] = 0.0  # off-diagonal part
        f, g = float((M * M).sum()), 4.0 * LX @ M
        if orient is not None:
            fo, go = orient(X)
            f, g = f + fo, g + go
        return f, g

    def cost_grad(X, fixed_at_X=None):
        f0, g0 = fixed_terms(X) if fixed_at_X is None else fixed_at_X
        BX = BBt @ X
        f = f0 + 0.5 * rho * float((X * (BX - 2.0 * BCt)).sum())
        return f, g0 + rho * (BX - BCt), (f0, g0)

    f, g, fixed = cost_grad(Q, fixed)
    rg = g - Q @ (0.5 * (Q.T @ g + g.T @ Q))
    for _ in range(n_steps):
        gnorm2 = float((rg * rg).sum())
        if gnorm2 < 1e-24:
            break
        t = step
        for _ in range(20):  # Armijo backtracking
            Qn = polar_retraction(Q - t * rg)
            fn, gn, fixed_n = cost_grad(Qn)
            if fn <= f - 1e-4 * t * gnorm2:
                break
            t *= 0.5
        else:
            break
        rgn = gn - Qn @ (0.5 * (Qn.T @ gn + gn.T @ Qn))
        s, y = Qn - Q, rgn - rg
        sy = abs(float((s * y).sum()))
        step = float((s * s).sum()) / sy if sy > 1e-30 else t * 2.0
        step = min(max(step, 1e-8), 1e8)
        Q, f, rg, fixed = Qn, fn, rgn, fixed_n
    return Q, step, fixed


def solve_partial(
    evals: np.ndarray,
    A: np.ndarray,
    B: np.ndarray,
    r: int,
    Q0: np.ndarray | None = None,
    options: SolverOptions | None = None,
    seed: int = 0,
    orientation: OrientationTerm | None = None,
) -> SolverResult:
    """Solve eq. 14 for the (k, r) basis transform Q.

    Args:
        evals: (k,) float full-shape eigenvalues (normalised, e.g. max 1).
        A: (k, q) float partial-shape coefficients ``Phi_M^T S_M F``.
        B: (k, q) float full-shape coefficients ``Psi_N^T S_N G``.
        r: reduced rank, 1 <= r <= k.
        Q0: (k, r) warm start; a seeded random Stiefel point when None.
        options: solver knobs.
        seed: seed for the random start.
        orientation: operators of the orientation term, used when
            ``options.orientation_weight > 0``.

    Returns:
        SolverResult with Q satisfying ``Q^T Q = I`` to machine precision.
    """
    opts = options or SolverOptions()
    evals = np.asarray(evals, dtype=np.float64)
    A = np.asarray(A, dtype=np.float64)
    B = np.asarray(B, dtype=np.float64)
    _validate(evals, A, B, r)
    k, q = B.shape
    if Q0 is None:
        Q = random_stiefel(k, r, seed)
    else:
        if Q0.shape != (k, r):
            raise InputError(f"warm start has shape {Q0.shape}, expected {(k, r)}")
        Q = polar_retraction(np.asarray(Q0, dtype=np.float64))
    A_r = A[:r]
    orient = None
    if orientation is not None and opts.orientation_weight > 0:
        orient = orientation.energy_function(k, r, float(opts.orientation_weight))
    BBt = B @ B.T
    BAt = B @ A_r.T
    rho, mu = float(opts.rho), float(opts.mu)
    QtB = Q.T @ B
    Z = prox_l21(A_r - QtB, mu / rho)
    U = np.zeros_like(Z)
    step, fixed = 1.0, None
    history: list[float] = []
    converged = False
    it = 0
    scale = np.sqrt(r * q)
    for it in range(1, opts.max_iter + 1):
        # Q-step: C = A_r - Z + U, so B C^T = B A_r^T - B (Z - U)^T.
        BCt = BAt - B @ (Z - U).T
        Q, step, fixed = _q_step(Q, evals, BBt, BCt, rho, opts.inner_iter, step, orient, fixed)
        QtB = Q.T @ B
        R = A_r - QtB
        Z_old = Z
        Z = prox_l21(R + U, mu / rho)
        primal = R - Z
        U = U + primal
        r_norm = float(np.linalg.norm(primal))
        s_norm = rho * float(np.linalg.norm(Z - Z_old))
        history.append(off_diagonal_energy(Q, evals) + mu * l21_norm(R))
        eps_pri = opts.tol_abs * scale + opts.tol_rel * max(np.linalg.norm(R), np.linalg.norm(Z))
        eps_dual = opts.tol_abs * scale + opts.tol_rel * rho * float(np.linalg.norm(U))
        if it > 5 and r_norm < eps_pri and s_norm < eps_dual:
            converged = True
            break
        if opts.adapt_rho:
            if r_norm > 10.0 * s_norm:
                rho *= 2.0
                U *= 0.5
            elif s_norm > 10.0 * r_norm:
                rho *= 0.5
                U *= 2.0
    return SolverResult(Q=Q, iterations=it, converged=converged,
                        objective=objective(Q, evals, A_r, B, mu), history=history)
