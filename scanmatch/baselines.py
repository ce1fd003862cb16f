"""The competitors of FSPM, run on the same descriptors, refinement and evaluator.

Each method turns the normalised spectral inputs of a match (the
:class:`~scanmatch.matching.SpectralProblem`: eigenvalues, descriptor
coefficients, rank, refinement samples) into a basis transform and a
point-wise map:

- ``fspm-p2p``: part-to-part FSPM (paper eq. 16): ``P, Q`` on the product
  of two Stiefel manifolds ``St(k, r) x St(k, r)``, solved by MADMM like
  eq. 14; map by nearest neighbours of ``Phi_M P`` among ``Psi_N Q``.
- ``jad``: joint approximate diagonalisation (eq. 8): ``Q`` in ``O(k)``,
  full rank, Frobenius data term; Riemannian gradient descent.
- ``fmap``: the plain functional map (eq. 5, least squares) at a small
  basis, refined by ZoomOut (Melzi et al. 2019) up to k.
- ``pfm``: Partial Functional Maps (Rodolà et al. 2017): a k x k map C and a
  soft part indicator v on the full shape's vertices, optimised in turn
  (nonlinear conjugate gradient for C, L-BFGS for v) under the slanted-diagonal
  mask, the orthogonality and area priors and a Mumford-Shah length of the part.

``fspm-p2p``, ``jad`` and ``pfm`` share FSPM's refinement (anchors ->
heat kernels -> re-solve, warm-started); ``fmap`` has ZoomOut instead, as
the issue asks. Arrays in, arrays out; no I/O.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.optimize import minimize

from . import correspondence as corr
from .solver import off_diagonal_energy, polar_retraction, prox_l21, random_stiefel

#: PFM's released settings where they are stated (k and the alternations are options).
PFM_MASK_SIGMA = 0.03      # decay of the slanted-diagonal mask with frequency
PFM_C_ITERATIONS = 300     # conjugate-gradient iterations of a C-step
PFM_V_ITERATIONS = 150     # L-BFGS iterations of a v-step
#: PFM weights on the normalised problem (full area 1, descriptor coefficients of mean
#: column norm 1), relative to the data term's mean column residual: mask, off-diagonal
#: and diagonal orthogonality of C^T C, area of the part, Mumford-Shah length.
PFM_WEIGHTS = {"mask": 1e-3, "off": 1.0, "diag": 1.0, "area": 20.0, "length": 0.05}
#: ZoomOut's starting basis size and its step (one basis function per iteration, as published).
ZOOMOUT_START = 20
ZOOMOUT_STEP = 1
#: JAD: Riemannian gradient steps of the descriptor solve and of each refinement round.
JAD_ITERATIONS = 300
JAD_REFINE_ITERATIONS = 60


# ----------------------------------------------------------------------------- manifold descent

def _sym(X: np.ndarray) -> np.ndarray:
    return 0.5 * (X + X.T)


def stiefel_descent(cost_grad: Callable[[list[np.ndarray]], tuple[float, list[np.ndarray]]],
                    points: list[np.ndarray], steps: int, step: float = 1.0, barzilai_borwein: bool = False
                    ) -> tuple[list[np.ndarray], float, float]:
    """Riemannian gradient descent on a product of Stiefel manifolds.

    Armijo backtracking from a step that doubles after every accepted one
    (so a warm-started caller keeps its scale), polar retraction. With
    ``barzilai_borwein`` the next trial step is instead the short
    Barzilai-Borwein step ``|s.y| / y.y`` of the last move (s the change of
    the points, y that of the Riemannian gradients), as in the eq. 14 solver:
    on an ill-conditioned cost it takes far fewer steps than doubling.

    Args:
        cost_grad: ``points -> (value, Euclidean gradients)`` of the smooth cost.
        points: the (k_i, r_i) factors, each with orthonormal columns.
        steps: gradient steps.
        step: the first trial step.

    Returns:
        (points, value, the next trial step).
    """
    value, grads = cost_grad(points)
    for _ in range(steps):
        rgrads = [G - X @ _sym(X.T @ G) for X, G in zip(points, grads)]
        norm2 = float(sum(np.vdot(g, g) for g in rgrads))
        if norm2 < 1e-24:
            break
        while True:
            trial = [polar_retraction(X - step * g) for X, g in zip(points, rgrads)]
            trial_value, trial_grads = cost_grad(trial)
            if trial_value <= value - 1e-4 * step * norm2 or step < 1e-12:
                break
            step *= 0.5
        if trial_value > value:  # no descent at the smallest step: stationary to round-off
            break
        if barzilai_borwein:
            step = _short_bb_step(points, trial, rgrads, trial_grads, step)
        else:
            step *= 2.0
        points, value, grads = trial, trial_value, trial_grads
    return points, value, step


def _short_bb_step(points: list[np.ndarray], trial: list[np.ndarray], rgrads: list[np.ndarray],
                   trial_grads: list[np.ndarray], step: float) -> float:
    """The short Barzilai-Borwein step ``|s.y| / y.y`` between two points of the product manifold
    (twice the last step when it is undefined), kept within [1e-8, 1e8]."""
    sy = yy = 0.0
    for X_old, X_new, g_old, G_new in zip(points, trial, rgrads, trial_grads):
        y = (G_new - X_new @ _sym(X_new.T @ G_new)) - g_old
        sy += float(np.vdot(X_new - X_old, y))
        yy += float(np.vdot(y, y))
    trial_step = abs(sy) / yy if abs(sy) > 1e-30 and yy > 1e-30 else 2.0 * step
    return min(max(trial_step, 1e-8), 1e8)


def _off_diagonal_gradient(X: np.ndarray, evals: np.ndarray) -> tuple[float, np.ndarray]:
    """``off(X^T diag(evals) X)`` and its Euclidean gradient ``4 diag(evals) X offdiag(M)``."""
    M = X.T @ (evals[:, None] * X)
    off = M - np.diag(np.diag(M))
    return float((off * off).sum()), 4.0 * (evals[:, None] * X) @ off


# ----------------------------------------------------------------------------- JAD (eq. 8)

def solve_jad(evals: np.ndarray, A: np.ndarray, B: np.ndarray, mu: float, Q0: np.ndarray,
              steps: int = JAD_ITERATIONS) -> np.ndarray:
    """Eq. 8: ``min_{Q in O(k)} off(Q^T Lambda Q) + mu ||A - Q^T B||_F^2``.

    Args:
        evals: (k,) float normalised full-shape eigenvalues.
        A, B: (k, q) float part / full coefficients.
        mu: weight of the data term.
        Q0: (k, k) orthogonal start.

    Returns:
        (k, k) orthogonal Q.
    """
    BBt, BAt = B @ B.T, B @ A.T

    def cost_grad(points):
        Q, = points
        off, g_off = _off_diagonal_gradient(Q, evals)
        R = A - Q.T @ B
        return off + mu * float((R * R).sum()), [g_off + 2.0 * mu * (BBt @ Q - BAt)]

    (Q,), _, _ = stiefel_descent(cost_grad, [Q0], steps)
    return Q


# ----------------------------------------------------------------------------- part-to-part (eq. 16)

@dataclass
class PartToPartResult:
    """Output of :func:`solve_part_to_part`: P (k, r) on the first shape, Q (k, r) on the second,
    the eq. 16 objective and the MADMM iterations run."""

    P: np.ndarray
    Q: np.ndarray
    objective: float
    iterations: int


def part_to_part_objective(P: np.ndarray, Q: np.ndarray, evals_m: np.ndarray, evals_n: np.ndarray,
                           A: np.ndarray, B: np.ndarray, mu: float) -> float:
    """Eq. 16: ``off(P^T L_M P) + off(Q^T L_N Q) + mu ||P^T A - Q^T B||_{2,1}``."""
    R = P.T @ A - Q.T @ B
    return (off_diagonal_energy(P, evals_m) + off_diagonal_energy(Q, evals_n)
            + mu * float(np.linalg.norm(R, axis=0).sum()))


def part_to_part_orientation(P: np.ndarray, Q: np.ndarray, O_m: np.ndarray, O_n: np.ndarray
                             ) -> tuple[float, np.ndarray, np.ndarray]:
    """The orientation term of two bases: ``sum_j ||P^T O_m[j] P - Q^T O_n[j] Q||_F^2``, and its
    Euclidean gradients in P and Q.

    ``O[j]`` is the operator ``<n, grad f_j x grad .>`` of a matched function f_j
    (:func:`scanmatch.orientation.orientation_operators`) in each shape's eigenbasis; in the new
    bases a map that keeps left and right commutes with them, so the two (r, r) operators agree,
    while a mirrored map flips their sign. The part-to-part form of the term FSPM adds to eq. 14.

    Args:
        P, Q: (k, r) float; O_m, O_n: (m, k, k) float operators on the first / second shape.
    """
    OP, OQ = O_m @ P, O_n @ Q                                    # (m, k, r)
    D = P.T @ OP - Q.T @ OQ                                      # (m, r, r)
    Dt = np.swapaxes(D, 1, 2)
    grad_p = 2.0 * (OP @ Dt + np.swapaxes(O_m, 1, 2) @ P @ D).sum(axis=0)
    grad_q = -2.0 * (OQ @ Dt + np.swapaxes(O_n, 1, 2) @ Q @ D).sum(axis=0)
    return float((D * D).sum()), grad_p, grad_q


def solve_part_to_part(evals_m: np.ndarray, evals_n: np.ndarray, A: np.ndarray, B: np.ndarray, r: int,
                       mu: float = 1.0, P0: np.ndarray | None = None, Q0: np.ndarray | None = None,
                       max_iter: int = 150, inner_iter: int = 4, seed: int = 0,
                       barzilai_borwein: bool = False,
                       orientation: tuple[np.ndarray, np.ndarray] | None = None,
                       orientation_weight: float = 0.0) -> PartToPartResult:
    """Eq. 16 by MADMM on ``St(k, r) x St(k, r)``.

    Split ``Z = P^T A - Q^T B``; the (P, Q)-step is a few Riemannian gradient
    steps on ``off(P^T L_M P) + off(Q^T L_N Q) + rho/2 ||P^T A - Q^T B - Z + U||^2``
    (+ the weighted :func:`part_to_part_orientation` term);
    the Z-step is the l2,1 column shrinkage; rho adapts by residual
    balancing, as in :func:`scanmatch.solver.solve_partial_batch`.

    Args:
        evals_m, evals_n: (k,) float normalised eigenvalues of both shapes (one common scale).
        A, B: (k, q) float coefficients of the same descriptor channels on both shapes.
        r: rank, 1 <= r <= k.
        P0, Q0: (k, r) warm starts (seeded random Stiefel points when None).
        barzilai_borwein: see :func:`stiefel_descent`.
        orientation: (O_m, O_n), each (m, k, k), the orientation operators of both shapes, used
            when ``orientation_weight > 0``.

    Returns:
        PartToPartResult (its objective is eq. 16's, without the orientation term).
    """
    k = len(evals_m)
    P = polar_retraction(P0) if P0 is not None else random_stiefel(k, r, seed)
    Q = polar_retraction(Q0) if Q0 is not None else random_stiefel(k, r, seed + 7919)
    rho = 1.0
    Z = prox_l21(P.T @ A - Q.T @ B, mu / rho)
    U = np.zeros_like(Z)
    step = 1.0
    scale = np.sqrt(Z.size)
    it = 0
    for it in range(1, max_iter + 1):
        target = Z - U

        def cost_grad(points, rho=rho, target=target):
            P_, Q_ = points
            off_p, g_p = _off_diagonal_gradient(P_, evals_m)
            off_q, g_q = _off_diagonal_gradient(Q_, evals_n)
            D = P_.T @ A - Q_.T @ B - target
            value, grad_p, grad_q = off_p + off_q + 0.5 * rho * float((D * D).sum()), g_p + rho * (A @ D.T), \
                g_q - rho * (B @ D.T)
            if orientation is not None and orientation_weight > 0:
                o, o_p, o_q = part_to_part_orientation(P_, Q_, *orientation)
                value, grad_p, grad_q = (value + orientation_weight * o, grad_p + orientation_weight * o_p,
                                         grad_q + orientation_weight * o_q)
            return value, [grad_p, grad_q]

        (P, Q), _, step = stiefel_descent(cost_grad, [P, Q], inner_iter, step, barzilai_borwein)
        R = P.T @ A - Q.T @ B
        Z_old = Z
        Z = prox_l21(R + U, mu / rho)
        U = U + R - Z
        r_norm, s_norm = np.linalg.norm(R - Z), rho * np.linalg.norm(Z - Z_old)
        eps_pri = 1e-5 * scale + 1e-4 * max(np.linalg.norm(R), np.linalg.norm(Z))
        if it > 5 and r_norm < eps_pri and s_norm < 1e-5 * scale + 1e-4 * rho * np.linalg.norm(U):
            break
        if r_norm > 10.0 * s_norm:
            rho, U = 2.0 * rho, 0.5 * U
        elif s_norm > 10.0 * r_norm:
            rho, U = 0.5 * rho, 2.0 * U
    return PartToPartResult(P, Q, part_to_part_objective(P, Q, evals_m, evals_n, A, B, mu), it)


#: Part-to-part refinement: a sample's match is trusted when the match's own nearest point back
#: on the first shape lies within this distance of the sample (units of sqrt(second shape's area)),
#: and at least this fraction of the samples (the most consistent) is always kept.
P2P_ROUND_TRIP = 0.1
P2P_MIN_TRUSTED = 0.2


def round_trip_consistent(positions: np.ndarray, samples: np.ndarray, back: np.ndarray,
                          tolerance: float = P2P_ROUND_TRIP, min_fraction: float = P2P_MIN_TRUSTED) -> np.ndarray:
    """(s,) bool the samples whose round trip (to their match on the other shape, and from there
    to its nearest point back) ends within ``tolerance`` of where it began.

    Part to part, a point off the overlap has no true match, but the point map gives it one; its
    match's own match usually lies elsewhere, so this test drops most such points (and mismatched
    ones) from the anchors without knowing the overlap. When fewer than ``min_fraction`` pass
    (a poor early map), the ``min_fraction`` most consistent are kept so that refinement can go on.

    Args:
        positions: (p, 3) float the first shape's vertices (canonical units).
        samples: (s,) int its sampled vertices; back: (s,) int each one's round-trip vertex.
    """
    trip = np.linalg.norm(positions[back] - positions[samples], axis=1)
    ok = trip <= tolerance
    if ok.sum() < min_fraction * len(samples):
        ok = trip <= np.quantile(trip, min_fraction)
    return ok


def part_to_part_rank(area_m: float, area_n: float, k: int) -> int:
    """The part-to-part rank of the reference code: ``round(min(a_N / a_M, a_M / a_N) * k)``.

    Unlike the part-to-full rank it is not capped below k: the ratio never
    exceeds 1, and on cut FAUST pairs the error fell as r rose to k.
    """
    ratio = min(area_n / area_m, area_m / area_n)
    return int(np.clip(round(ratio * k), 2, k))


# ----------------------------------------------------------------------------- functional maps (eq. 5)

def fit_functional_map(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Eq. 5: ``argmin_C ||C B - A||_F^2`` for the (k, k) map of full-shape coefficients to part ones.

    Args:
        A: (k, q) float part coefficients; B: (k, q) float full coefficients.
    """
    return np.linalg.lstsq(B.T, A.T, rcond=None)[0].T


def functional_map_matches(phi: np.ndarray, psi: np.ndarray, C: np.ndarray,
                           rows: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Point map of a (k, k) map C of full-shape coefficients to part ones: nearest rows of
    ``Phi_M`` among those of ``Psi_N C^T`` (the pull-back of deltas), (p,) matches and residuals."""
    return corr.spectral_map(phi, psi[:, :C.shape[1]], C.T, rows=rows)


def zoomout(phi: np.ndarray, psi: np.ndarray, part_mass: np.ndarray, match: np.ndarray, k_start: int,
            k_end: int, step: int = ZOOMOUT_STEP) -> tuple[np.ndarray, np.ndarray]:
    """ZoomOut (Melzi et al. 2019): alternate the map's spectral projection and its point map,
    one more basis function per iteration.

    Args:
        phi: (p, k) part eigenvectors (mass-orthonormal with ``part_mass``); psi: (n, k) full ones.
        match: (p,) int the starting point map.
        k_start, k_end: basis sizes of the first and last iteration.

    Returns:
        (k_end, k_end) final map C and the (p,) final point map.
    """
    C = None
    for size in range(k_start, k_end + 1, step):
        C = phi[:, :size].T @ (part_mass[:, None] * psi[match, :size])
        match, _ = functional_map_matches(phi[:, :size], psi[:, :size], C)
    return C, match


# ----------------------------------------------------------------------------- PFM

def slanted_mask(k: int, rank: int, sigma: float = PFM_MASK_SIGMA) -> np.ndarray:
    """PFM's (k, k) penalty mask: distance of (i, j) (1-based; i the full, j the part index)
    from the line ``j = (rank / k) i``, damped by ``exp(-sigma sqrt(i^2 + j^2))``."""
    i, j = np.meshgrid(np.arange(1, k + 1), np.arange(1, k + 1), indexing="ij")
    slope = rank / k
    distance = np.abs(slope * i - j) / np.hypot(1.0, slope)
    return np.exp(-sigma * np.hypot(i, j)) * distance


def eta(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """PFM's saturation ``eta(v) = (tanh(6 v - 3) + 1) / 2`` into [0, 1] and its derivative."""
    t = np.tanh(6.0 * v - 3.0)
    return 0.5 * (t + 1.0), 3.0 * (1.0 - t * t)


def _l21_smooth(R: np.ndarray, eps: float = 1e-8) -> tuple[float, np.ndarray]:
    """Smoothed ``sum_j ||R_j||`` and its gradient (R / column norms)."""
    norms = np.sqrt((R * R).sum(axis=0) + eps)
    return float(norms.sum()), R / norms


def gradient_operator(vertices: np.ndarray, faces: np.ndarray) -> tuple[sp.csr_matrix, np.ndarray]:
    """(3m, n) sparse map from vertex values to per-face gradients (x, y, z rows of each face
    stacked), and the (m,) face areas."""
    v0, v1, v2 = (vertices[faces[:, c]] for c in range(3))
    normal = np.cross(v1 - v0, v2 - v0)
    double_area = np.maximum(np.linalg.norm(normal, axis=1), 1e-300)
    unit = normal / double_area[:, None]
    rows, cols, vals = [], [], []
    m = len(faces)
    for c, (a, b) in enumerate(((v1, v2), (v2, v0), (v0, v1))):
        # The gradient of the hat function of corner c: n x (opposite edge) / (2 area).
        g = np.cross(unit, b - a) / double_area[:, None]
        for axis in range(3):
            rows.append(3 * np.arange(m) + axis)
            cols.append(faces[:, c])
            vals.append(g[:, axis])
    grad = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(3 * m, len(vertices)))
    return grad, 0.5 * double_area


@dataclass
class PfmShape:
    """What PFM's v-step needs of the full shape: (n, k) eigenvectors, (n,) vertex areas,
    the gradient operator and face areas of :func:`gradient_operator`, (m, n) face averaging."""

    psi: np.ndarray
    mass: np.ndarray
    grad: sp.csr_matrix
    face_area: np.ndarray
    face_mean: sp.csr_matrix

    @classmethod
    def of(cls, psi: np.ndarray, mass: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> PfmShape:
        grad, face_area = gradient_operator(vertices, faces)
        m = len(faces)
        face_mean = sp.csr_matrix((np.full(3 * m, 1.0 / 3.0), (np.repeat(np.arange(m), 3), faces.ravel())),
                                  shape=(m, len(vertices)))
        return cls(psi, mass, grad, face_area, face_mean)


def pfm_c_step(CA_target: np.ndarray, A: np.ndarray, C0: np.ndarray, mask: np.ndarray, rank: int,
               weights: dict, iterations: int = PFM_C_ITERATIONS) -> np.ndarray:
    """PFM's C-step: ``||C A - B(v)||_{2,1} + w_mask ||C o W||^2 + w_off sum_{i!=j} (C^T C)_ij^2
    + w_diag sum_i ((C^T C)_ii - d_i)^2`` with d = (1 x rank, 0 ...), by nonlinear conjugate gradient.

    Args:
        CA_target: (k, q) B(v), the full coefficients weighted by the part indicator.
        A: (k, q) part coefficients; C0: (k, k) start; mask: (k, k) :func:`slanted_mask`.
        weights: :data:`PFM_WEIGHTS` scaled to the data term.
    """
    k = A.shape[0]
    d = np.zeros(k)
    d[:rank] = 1.0
    W2 = mask * mask

    def fun(x):
        C = x.reshape(k, k)
        data, G = _l21_smooth(C @ A - CA_target)
        E = C.T @ C
        diag = np.diag(E) - d
        off = E - np.diag(np.diag(E))
        value = (data + weights["mask"] * float((W2 * C * C).sum()) + weights["off"] * float((off * off).sum())
                 + weights["diag"] * float(diag @ diag))
        grad = G @ A.T + 2.0 * weights["mask"] * W2 * C + 4.0 * C @ (weights["off"] * off
                                                                     + weights["diag"] * np.diag(diag))
        return value, grad.ravel()

    res = minimize(fun, C0.ravel(), jac=True, method="CG", options={"maxiter": iterations, "gtol": 1e-6})
    return res.x.reshape(k, k)


def pfm_v_step(CA: np.ndarray, G: np.ndarray, shape: PfmShape, part_area: float, v0: np.ndarray,
               weights: dict, iterations: int = PFM_V_ITERATIONS) -> np.ndarray:
    """PFM's v-step: ``||C A - Psi^T S (eta(v) G)||_{2,1} + w_area (a_M - sum S eta(v))^2
    + w_length sum_f a_f xi_f ||grad eta(v)||_f``, xi a bump at eta = 1/2 (the relaxed
    Mumford-Shah length of the part's boundary), by L-BFGS.

    Args:
        CA: (k, q) the mapped part coefficients; G: (n, q) full-shape functions.
        shape: the full shape's operators; part_area: a_M in the full shape's area units.
        v0: (n,) start.

    Returns:
        (n,) v (the part is eta(v)).
    """
    mass = shape.mass
    m = len(shape.face_area)
    # The two (n, k) x (k, q) products per evaluation are nearly all of PFM's cost: in float32
    # they take half the time, and the optimiser only needs the gradient's direction that precisely.
    psi32, G32 = shape.psi.astype(np.float32), G.astype(np.float32)

    def fun(v):
        part, deta = eta(v)
        R = CA - (psi32.T @ ((mass * part).astype(np.float32)[:, None] * G32)).astype(np.float64)
        data, Rn = _l21_smooth(R)
        g_eta = -mass * np.einsum("ij,ij->i", psi32 @ Rn.astype(np.float32), G32).astype(np.float64)
        gap = part_area - float(mass @ part)
        g_eta += -2.0 * weights["area"] * gap * mass
        grads = (shape.grad @ part).reshape(m, 3)
        norms = np.sqrt((grads * grads).sum(axis=1) + 1e-12)
        xi_v = np.exp(-((part - 0.5) ** 2) / (2 * 0.25 ** 2))
        xi = shape.face_mean @ xi_v
        length = float((shape.face_area * xi * norms).sum())
        g_eta += weights["length"] * (shape.grad.T @ ((shape.face_area * xi / norms)[:, None] * grads).ravel())
        g_eta += weights["length"] * (shape.face_mean.T @ (shape.face_area * norms)) * xi_v * (
            -(part - 0.5) / 0.25 ** 2)
        value = data + weights["area"] * gap * gap + weights["length"] * length
        return value, g_eta * deta

    res = minimize(fun, v0, jac=True, method="L-BFGS-B", options={"maxiter": iterations})
    return res.x


def pfm_weights(q: int) -> dict:
    """:data:`PFM_WEIGHTS` scaled to a data term of q channels (so that the descriptor
    solve and the heat-kernel refinement weigh the priors alike)."""
    return {key: value * q for key, value in PFM_WEIGHTS.items()}


def solve_pfm(A: np.ndarray, G: np.ndarray, shape: PfmShape, part_area: float, rank: int, alternations: int,
              C0: np.ndarray | None = None, v0: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """PFM's alternation: C-step, v-step, ``alternations`` times.

    Args:
        A: (k, q) part coefficients; G: (n, q) the same channels on the full shape.
        shape, part_area: see :func:`pfm_v_step`; rank: the slope of the mask and of d.
        C0, v0: warm starts (default: the mask's complement, normalised, and v = 1).

    Returns:
        C (k, k) mapping part coefficients to full ones, v (n,).
    """
    k, q = A.shape
    mask = slanted_mask(k, rank)
    weights = pfm_weights(q)
    C = (mask.max() - mask) / mask.max() if C0 is None else C0
    v = np.ones(len(shape.mass)) if v0 is None else v0
    for _ in range(alternations):
        part, _ = eta(v)
        C = pfm_c_step(shape.psi.T @ ((shape.mass * part)[:, None] * G), A, C, mask, rank, weights)
        v = pfm_v_step(C @ A, G, shape, part_area, v, weights)
    return C, v


def pfm_matches(phi: np.ndarray, psi: np.ndarray, C: np.ndarray,
                rows: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """PFM's point map: each part vertex's delta mapped by C (rows of ``Phi_M C^T``) against
    the rows of ``Psi_N``; (p,) matches and residuals."""
    query = phi if rows is None else phi[rows]
    return corr.nearest_rows(query @ C.T, psi)
