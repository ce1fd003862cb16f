"""The Fully Spectral Partial Matching solver (Litany et al. 2017, eq. 14).

Solves, over the Stiefel manifold ``St(k, r) = {Q in R^{k x r}: Q^T Q = I}``::

    min_Q  off(Q^T Lambda Q) + mu * || A_r - Q^T B ||_{2,1}

with MADMM (Kovnatsky, Glashoff & Bronstein 2016): split ``Z = A_r - Q^T B``;
the Q-step is a smooth problem on the manifold solved by a few Riemannian
gradient steps (short Barzilai-Borwein step, Armijo backtracking by quadratic
interpolation, polar retraction in r x r form); the Z-step is the exact
proximal map of the l2,1 norm (column shrinkage). The penalty rho adapts by residual balancing and the loop stops
on primal and dual residuals. An optional orientation-preserving term
(:class:`OrientationTerm`, Ren et al. 2018) joins the smooth Q-step, so the
solver itself prefers a map over its left/right mirror.

An outer iteration costs O(k r q) for the data residual and O((1 + m) k^2 r)
per inner gradient step, with k ~ 50, q descriptor channels and m
orientation functions: nothing depends on the number of vertices.
:func:`solve_partial_batch` runs several starts through the same matrix
products. Arrays in, arrays out; no I/O.
"""

from __future__ import annotations

import functools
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
    keep_history: bool = False       # record the objective at every iteration (diagnostics; costs one
                                     # objective evaluation per iteration)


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
        part: (m, k_p, k_p) float operators on the part, k_p >= r (sliced to r inside).
    """

    full: np.ndarray
    part: np.ndarray

    def __post_init__(self):
        self.full = 0.5 * (self.full - self.full.transpose(0, 2, 1))
        self.part = 0.5 * (self.part - self.part.transpose(0, 2, 1))

    def energy_function(self, k: int, r: int, weight: float = 1.0):
        """``Q -> (weight * energy, its Euclidean gradient)`` for a batch Q of shape (b, k, r).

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
        P = np.ascontiguousarray(P)
        S = F_h @ F_h.T
        T = np.einsum("jab,jac->bc", P, P)

        def energy(Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            # Q: (b, k, r), a batch of starts.
            QP = (Q[:, None] @ P[None]).reshape(-1, m * k, r)  # Q P_j stacked (no transposed copy)
            W = F_h @ QP
            half_grad = S @ Q + Q @ T + 2.0 * W
            return weight * _inner(Q, half_grad), (2.0 * weight) * half_grad

        return energy


def orientation_energy(Q: np.ndarray, O_full: np.ndarray, O_part: np.ndarray) -> tuple[float, np.ndarray]:
    """The orientation term and its Euclidean gradient in Q, (k, r).

    Args:
        Q: (k, r) float; O_full: (m, k, k) float; O_part: (m, r, r) float.
    """
    k, r = Q.shape
    value, grad = OrientationTerm(O_full, O_part).energy_function(k, r)(Q[None])
    return float(value[0]), grad[0]


@dataclass
class SolverResult:
    """Output of :func:`solve_partial`.

    Attributes:
        Q: (k, r) float with ``Q^T Q = I``.
        iterations: outer MADMM iterations run.
        converged: True when the residual test stopped the loop.
        objective: final value of the (non-smooth) objective.
        history: objective per outer iteration (with ``keep_history``, else empty).
    """

    Q: np.ndarray
    iterations: int
    converged: bool
    objective: float
    history: list = field(default_factory=list)


def _column_norms(X: np.ndarray) -> np.ndarray:
    """Column norms, (..., r, q) -> (..., q); einsum skips np.linalg.norm's overhead (the MADMM loop
    calls this thousands of times on small arrays)."""
    return np.sqrt(np.einsum("...ij,...ij->...j", X, X))


def _inner(X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """Frobenius inner product of each pair of matrices of two (b, m, n) stacks: (b,)."""
    return np.einsum("bij,bij->b", X, Y)


def _frobenius(X: np.ndarray) -> np.ndarray:
    """Frobenius norm of each matrix of a (b, m, n) stack: (b,)."""
    return np.sqrt(_inner(X, X))


def off_diagonal_energy(Q: np.ndarray, evals: np.ndarray):
    """``off(Q^T diag(evals) Q)``: sum of squared off-diagonal entries.

    Q is (k, r) (returns a float) or a batch (b, k, r) (returns (b,)).
    """
    M = np.swapaxes(Q, -1, -2) @ (evals[:, None] * Q)
    value = (M * M).sum(axis=(-2, -1)) - (np.diagonal(M, axis1=-2, axis2=-1) ** 2).sum(axis=-1)
    return float(value) if Q.ndim == 2 else value


def l21_norm(X: np.ndarray):
    """Sum of the column norms of X: (r, q) -> float, (b, r, q) -> (b,)."""
    value = _column_norms(X).sum(axis=-1)
    return float(value) if X.ndim == 2 else value


def prox_l21(W: np.ndarray, threshold) -> np.ndarray:
    """Proximal map of ``threshold * ||.||_{2,1}``: shrink each column's norm.

    ``Z_j = max(0, 1 - threshold / ||W_j||) W_j``; exact, not an approximation.
    W is (r, q) or (b, r, q); threshold a float or (b, 1, 1).
    """
    norms = _column_norms(W)[..., None, :]
    scale = np.maximum(0.0, 1.0 - threshold / np.maximum(norms, 1e-300))
    return W * scale


def objective(Q: np.ndarray, evals: np.ndarray, A_r: np.ndarray, B: np.ndarray, mu: float):
    """The eq. 14 objective (batched like :func:`off_diagonal_energy`)."""
    return off_diagonal_energy(Q, evals) + mu * l21_norm(A_r - np.swapaxes(Q, -1, -2) @ B)


NS_STEPS = 6


def polar_retraction(X: np.ndarray) -> np.ndarray:
    """Nearest Stiefel point to X (orthogonal polar factor); X is (k, r) or (b, k, r).

    After a small tangent step X^T X = I + O(t^2), where Newton-Schulz
    iterations ``X <- X (3I - X^T X) / 2`` converge quadratically using two
    tiny matrix products each, far cheaper than an SVD call at the matcher's
    sizes (k ~ 50), where a call's overhead dominates. Far from the manifold
    it falls back to the SVD.
    """
    r = X.shape[-1]
    for _ in range(NS_STEPS):
        E = np.swapaxes(X, -1, -2) @ X
        E.reshape(-1, r * r)[:, :: r + 1] -= 1.0
        err = float(np.abs(E).max())
        if err < 1e-13:
            return X
        if err > 0.3:
            break
        X = X - 0.5 * (X @ E)
    U, _, Vt = np.linalg.svd(X, full_matrices=False)
    return U @ Vt


def tangent_retraction(Y: np.ndarray, A: np.ndarray) -> np.ndarray:
    """:func:`polar_retraction` of Y given its Gram matrix ``A = Y^T Y``, mostly in r x r.

    Along a step ``Y = Q - t G`` the Gram matrix is
    ``Q^T Q - 2 t sym(Q^T G) + t^2 G^T G`` (see :func:`step_grams`), so every
    trial step costs only r x r products: the Newton-Schulz iterates are
    ``Y M`` with M a polynomial in A, the same iterates as
    :func:`polar_retraction` without its (k, r) products.

    Args:
        Y: (b, k, r) points off the manifold; A: (b, r, r) ``Y^T Y``.

    When the r x r iteration stalls or diverges it hands ``Y M`` to
    :func:`polar_retraction`, whose (k, r) iteration recovers some of those
    cases before its SVD fallback; writing that function through this one
    would skip them and change maps.
    """
    r = Y.shape[-1]
    E = A.copy()
    E.reshape(-1, r * r)[:, :: r + 1] -= 1.0
    M = None  # the identity until the first update (I @ X is X exactly: skip those products)
    for _ in range(NS_STEPS):
        err = float(np.abs(E).max())
        if err < 1e-13:
            return Y if M is None else Y @ M
        if err > 0.3:
            break
        M = _identity(r) - 0.5 * E if M is None else M - 0.5 * (M @ E)
        E = M @ A @ M                                  # (Y M)^T (Y M) - I; M is symmetric
        E.reshape(-1, r * r)[:, :: r + 1] -= 1.0
    return polar_retraction(Y if M is None else Y @ M)


@functools.lru_cache(maxsize=8)
def _identity(r: int) -> np.ndarray:
    """The (r, r) identity, built once per size (np.eye costs as much as an r x r product here)."""
    eye = np.eye(r)
    eye.flags.writeable = False
    return eye


def step_grams(Q: np.ndarray, G: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(Q^T Q, 2 sym(Q^T G), G^T G)``, each (b, r, r): the Gram matrix of
    ``Q - t G`` is ``QtQ - t S + t^2 GtG`` for any step t."""
    Qt = np.swapaxes(Q, 1, 2)
    QtG = Qt @ G
    return Qt @ Q, QtG + np.swapaxes(QtG, 1, 2), np.swapaxes(G, 1, 2) @ G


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


def _rows(a: np.ndarray, sel: np.ndarray | None) -> np.ndarray:
    """``a[sel]``, or ``a`` itself for ``sel=None`` (every start: no gathering copy)."""
    return a if sel is None else a[sel]


def _q_step(Q, evals, BBt, BCt, rho, n_steps, step, orient=None, fixed=None):
    """A few Riemannian gradient steps on off(Q^T L Q) + rho/2 ||Q^T B - C||^2
    (+ the weighted orientation term when ``orient`` is its energy function),
    for a batch of b independent starts.

    Args:
        Q: (b, k, r) current points; BBt: (1 or b, k, k) ``B B^T``; BCt:
            (b, k, r) ``B C^T`` (precomputed, so the cost is independent of
            the descriptor count q); rho: (b,) penalties; step: (b,) BB step
            sizes carried between calls (warm start).
        fixed: ``(value, gradient)`` of the C-free terms (off-diagonal and
            orientation) at Q, as returned by the previous call, or None.

    Each start takes its own Barzilai-Borwein steps with its own Armijo
    backtracking, exactly as it would alone; only the matrix products are
    shared, which amortises numpy's per-call overhead over the batch.

    Returns:
        (Q, step, fixed) with ``fixed`` evaluated at the returned Q.
    """
    lam = evals[:, None]
    r = Q.shape[-1]
    shared_B = BBt.shape[0] == 1

    def fixed_terms(X):
        LX = lam * X
        M = np.swapaxes(X, 1, 2) @ LX
        M.reshape(len(X), r * r)[:, :: r + 1] = 0.0  # off-diagonal part
        f, g = _inner(M, M), 4.0 * (LX @ M)
        if orient is not None:
            fo, go = orient(X)
            f, g = f + fo, g + go
        return f, g

    def cost_grad(X, sel, fixed_at_X=None):
        # sel: the starts X belongs to (None: all of them, no gathering copies)
        f0, g0 = fixed_terms(X) if fixed_at_X is None else fixed_at_X
        BX = (BBt if shared_B else _rows(BBt, sel)) @ X
        C, rho_sel = _rows(BCt, sel), _rows(rho, sel)
        f = f0 + 0.5 * rho_sel * _inner(X, BX - 2.0 * C)
        return f, g0 + rho_sel[:, None, None] * (BX - C), (f0, g0)

    def riemannian(X, G):
        XtG = np.swapaxes(X, 1, 2) @ G
        return G - X @ (0.5 * (XtG + np.swapaxes(XtG, 1, 2)))

    b = len(Q)
    f, g, (f0, g0) = cost_grad(Q, None, fixed)
    Q, f0, g0, step = Q.copy(), f0.copy(), g0.copy(), step.copy()
    rg = riemannian(Q, g)
    stepping = np.ones(len(Q), dtype=bool)
    for _ in range(n_steps):
        gnorm2 = _inner(rg, rg)
        stepping &= gnorm2 >= 1e-24
        pending = np.flatnonzero(stepping)
        t = step.copy()
        QtQ, S2, GtG = step_grams(Q, rg)
        accepted, new = [], []
        for _ in range(20):  # Armijo backtracking, per start
            if not len(pending):
                break
            sel = None if len(pending) == b else pending  # the common case: every start on its first trial
            tp = _rows(t, sel)[:, None, None]
            Xp = tangent_retraction(_rows(Q, sel) - tp * _rows(rg, sel),
                                    _rows(QtQ, sel) - tp * _rows(S2, sel) + (tp * tp) * _rows(GtG, sel))
            fp, gp, (fp0, gp0) = cost_grad(Xp, sel)
            ok = fp <= f[pending] - 1e-4 * t[pending] * gnorm2[pending]
            if ok.all():
                accepted.append(pending)
                new.append((Xp, fp, gp, fp0, gp0))
                pending = pending[:0]
                break
            if ok.any():
                accepted.append(pending[ok])
                new.append((Xp[ok], fp[ok], gp[ok], fp0[ok], gp0[ok]))
            # Shorter trial from the quadratic through f(0), f'(0) and f(t), kept in
            # [0.1 t, 0.5 t]: plain halving left a long tail of trials, and a batch
            # waits for its slowest start.
            rejected, t_bad = pending[~ok], t[pending[~ok]]
            curvature = 2.0 * (fp[~ok] - f[rejected] + t_bad * gnorm2[rejected])
            t_quad = gnorm2[rejected] * t_bad ** 2 / np.where(curvature > 0, curvature, 1.0)
            t[rejected] = np.clip(np.where(curvature > 0, t_quad, 0.5 * t_bad), 0.1 * t_bad, 0.5 * t_bad)
            pending = rejected
        stepping[pending] = False  # backtracking failed: this start stops for this Q-step
        for idx, (Xn, fn, gn, fn0, gn0) in zip(accepted, new):
            sel = None if len(idx) == b else idx  # all accepted at once: no gathering copies
            rgn = riemannian(Xn, gn)
            s_, y_ = Xn - _rows(Q, sel), rgn - _rows(rg, sel)
            # The short Barzilai-Borwein step s.y / y.y: the long one, s.s / s.y, often
            # failed the Armijo test (the Q-step's function changes with Z and U between
            # calls, so the last step overestimates the next); the short one nearly
            # always passes, at no loss of objective, and saves the backtracking.
            sy, yy = np.abs(_inner(s_, y_)), _inner(y_, y_)
            bb = sy / np.where(yy > 1e-30, yy, 1.0)
            trial = np.where((sy > 1e-30) & (yy > 1e-30), bb, _rows(t, sel) * 2.0)
            step[idx] = np.minimum(np.maximum(trial, 1e-8), 1e8)  # np.clip's overhead is larger on tiny arrays
            if sel is None:
                Q, f, rg, f0, g0 = Xn, fn, rgn, fn0, gn0
            else:
                Q[idx], f[idx], rg[idx], f0[idx], g0[idx] = Xn, fn, rgn, fn0, gn0
    return Q, step, (f0, g0)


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
    k = np.shape(evals)[0]
    if Q0 is None:
        Q0 = random_stiefel(k, r, seed)
    elif np.shape(Q0) != (k, r):
        raise InputError(f"warm start has shape {np.shape(Q0)}, expected {(k, r)}")
    return solve_partial_batch(evals, A, B, r, np.asarray(Q0)[None], options, orientation)[0]


def solve_partial_batch(
    evals: np.ndarray,
    A: np.ndarray,
    B: np.ndarray,
    r: int,
    Q0: np.ndarray,
    options: SolverOptions | None = None,
    orientation: OrientationTerm | None = None,
) -> list[SolverResult]:
    """Solve eq. 14 from several starts at once (one result per start).

    Every start runs as it would alone: its own penalty, step sizes and
    stopping test; a start that has converged is kept as it was while the
    others go on. At k ~ 50 the matrices are too small to keep numpy busy,
    so sharing each product across the starts saves most of the per-call
    overhead.

    Args:
        evals: (k,) float full-shape eigenvalues (normalised, e.g. max 1).
        A, B: (k, q) float coefficients shared by all starts, or (b, k, q)
            one problem per start (refinement of several candidates).
        r: reduced rank, 1 <= r <= k.
        Q0: (b, k, r) starting points (projected onto the manifold).
        options: solver knobs.
        orientation: operators of the orientation term, used when
            ``options.orientation_weight > 0``.
    """
    opts = options or SolverOptions()
    evals = np.asarray(evals, dtype=np.float64)
    A = np.asarray(A, dtype=np.float64)
    B = np.asarray(B, dtype=np.float64)
    Q = np.asarray(Q0, dtype=np.float64)
    k = evals.shape[0]
    if Q.ndim != 3 or Q.shape[1:] != (k, r):
        raise InputError(f"starting points have shape {Q.shape}, expected (b, {k}, {r})")
    A3, B3 = (A[None] if A.ndim == 2 else A), (B[None] if B.ndim == 2 else B)
    if A3.ndim != 3 or B3.ndim != 3 or A3.shape[0] not in (1, len(Q)) or A3.shape[0] != B3.shape[0]:
        raise InputError(f"solver needs A and B of shape (k, q) or (b, k, q) with b = {len(Q)}; "
                         f"got {A.shape} and {B.shape}")
    for A_i, B_i in zip(A3, B3):
        _validate(evals, A_i, B_i, r)
    b, q = len(Q), B3.shape[2]
    Q = polar_retraction(Q)
    orient = None
    if orientation is not None and opts.orientation_weight > 0:
        orient = orientation.energy_function(k, r, float(opts.orientation_weight))
    A_r = A3[:, :r]
    BBt = B3 @ np.swapaxes(B3, 1, 2)
    BAt = B3 @ np.swapaxes(A_r, 1, 2)
    if B3.shape[0] != b:  # one shared problem: BAt is needed per start below
        BAt = np.broadcast_to(BAt, (b, k, r))
    rho = np.full(b, float(opts.rho))
    mu = float(opts.mu)
    Z = prox_l21(A_r - np.swapaxes(Q, 1, 2) @ B3, (mu / rho)[:, None, None])
    U = np.zeros_like(Z)
    step, fixed = np.ones(b), None
    history = np.zeros((opts.max_iter, b))
    done_at = np.zeros(b, dtype=np.int64)  # iteration at which a start converged (0: not yet)
    Q_done = np.empty_like(Q)
    scale = np.sqrt(r * q)
    it = 0
    for it in range(1, opts.max_iter + 1):
        # Q-step: C = A_r - Z + U, so B C^T = B A_r^T - B (Z - U)^T.
        BCt = BAt - B3 @ np.swapaxes(Z - U, 1, 2)
        Q, step, fixed = _q_step(Q, evals, BBt, BCt, rho, opts.inner_iter, step, orient, fixed)
        R = A_r - np.swapaxes(Q, 1, 2) @ B3
        Z_old = Z
        Z = prox_l21(R + U, (mu / rho)[:, None, None])
        primal = R - Z
        U = U + primal
        r_norm = _frobenius(primal)
        s_norm = rho * _frobenius(Z - Z_old)
        if opts.keep_history:
            history[it - 1] = off_diagonal_energy(Q, evals) + mu * l21_norm(R)
        eps_pri = opts.tol_abs * scale + opts.tol_rel * np.maximum(_frobenius(R), _frobenius(Z))
        eps_dual = opts.tol_abs * scale + opts.tol_rel * rho * _frobenius(U)
        newly = (done_at == 0) & (r_norm < eps_pri) & (s_norm < eps_dual) & (it > 5)
        if newly.any():
            done_at[newly] = it
            Q_done[newly] = Q[newly]
            if (done_at > 0).all():
                break
        if opts.adapt_rho:
            up, down = r_norm > 10.0 * s_norm, s_norm > 10.0 * r_norm
            rho = np.where(up, rho * 2.0, np.where(down, rho * 0.5, rho))
            U = U * np.where(up, 0.5, np.where(down, 2.0, 1.0))[:, None, None]
    results = []
    for i in range(b):
        converged = bool(done_at[i])
        Q_i = Q_done[i] if converged else Q[i]
        n_iter = int(done_at[i]) if converged else it
        A_i, B_i = A_r[min(i, len(A_r) - 1)], B3[min(i, len(B3) - 1)]
        results.append(SolverResult(Q=Q_i.copy(), iterations=n_iter, converged=converged,
                                    objective=objective(Q_i, evals, A_i, B_i, mu),
                                    history=list(history[:n_iter, i]) if opts.keep_history else []))
    return results
