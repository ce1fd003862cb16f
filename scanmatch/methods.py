"""The baseline methods as matchers: prepared shapes in, a :class:`~scanmatch.matching.MatchResult` out.

Thin adapters between :func:`scanmatch.matching.match_partial` (which
prepares both shapes exactly as for FSPM: the same units, eigenbases and
SHOT fields) and the numerical cores of :mod:`scanmatch.baselines`. Every
method reads the same normalised spectral problem
(:func:`~scanmatch.matching.spectral_problem`) and, except ``fmap`` (which
has ZoomOut), is refined by the same rounds as FSPM: the trusted matches of
the refinement samples become heat-kernel data, the method re-solves
warm-started, ``refine_rounds`` times (``fspm-p2p``: ``p2p_refine_rounds``
times, trusting only round-trip-consistent matches, see :func:`_p2p`).
``fspm-p2p`` solves and refines one candidate per start (``starts``, as
``fspm``) and picks one as ``fspm`` does (``pick``; its distortion measured on
the first shape's round-trip-consistent vertices only); the winner's final
map then gets the ZoomOut ``fspm``'s has (``zoom_k``), fitted on the first
shape's estimated overlap (:func:`~scanmatch.matching.zoomed_map`).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import numpy as np

from . import baselines as bl
from . import correspondence as corr
from .matching import (
    MapJudge,
    MatchResult,
    PreparedShape,
    SpectralProblem,
    _reference_rows,
    descriptor_start,
    full_orientation_operators,
    heat_kernel_data,
    normalised_coefficients,
    pick_candidate,
    solver_starts,
    spectral_problem,
    timed,
    zoom_size,
    zoomed_map,
)
from .options import MatchOptions
from .orientation import orientation_operators
from .parallel import one_blas_thread

#: A method's solver: (partial, full, problem, opts) -> (candidate transforms, point map, re-solve, extra);
#: ``extra`` may hold ``refinement`` (refine_rounds' keywords), ``zoom`` and ``pick``
#: ((refined transforms, their maps) -> (winner, objectives (c,), distortions (c,) or None)).
#: A method's point map: (transform, part eigenvector rows, full eigenvector rows) -> (matches, residuals).
PointMap = Callable[[object, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]
#: A method's re-solve on heat-kernel data: (A_h (k, a), B_h (k, a), full anchor vertices (a,), transform) -> transform.
Resolve = Callable[[np.ndarray, np.ndarray, np.ndarray, object], object]
#: Which sample matches may become anchors: (transform, samples (s,), their full-shape vertices (s,)) -> (s,) bool.
Trusted = Callable[[object, np.ndarray, np.ndarray], np.ndarray]


def refine_rounds(partial: PreparedShape, full: PreparedShape, problem: SpectralProblem, opts: MatchOptions,
                  transform: object, point_map: PointMap, resolve: Resolve, rounds: int | None = None,
                  trusted: Trusted | None = None) -> object:
    """FSPM's refinement for any method: ``rounds`` (default ``opts.refine_rounds``) rounds of
    anchors -> heat kernels -> re-solve.

    The samples are ``problem.samples`` (only those ``trusted`` accepts, when
    given); anchors keep the ``refine_keep`` best-fitting matches; full-shape
    matches are searched among the same fixed vertex subset as FSPM's
    refinement, so the rounds cost the same on any mesh.
    """
    phi, psi = partial.basis, full.basis
    reference = _reference_rows(psi.evecs.shape[0])
    phi_samples, psi_reference = phi.evecs[problem.samples], psi.evecs[reference]
    for _ in range(opts.refine_rounds if rounds is None else rounds):
        match, residual = point_map(transform, phi_samples, psi_reference)
        samples = problem.samples
        if trusted is not None:
            keep = trusted(transform, samples, reference[match])
            samples, match, residual = samples[keep], match[keep], residual[keep]
        A_h, B_h, targets = heat_kernel_data(phi, psi, samples, reference, match, residual, opts)
        transform = resolve(A_h, B_h, targets, transform)
    return transform


def _jad(partial: PreparedShape, full: PreparedShape, problem: SpectralProblem, opts: MatchOptions):
    def point_map(Q, phi_rows, psi_rows):
        return corr.spectral_map(phi_rows, psi_rows, Q)

    def resolve(A_h, B_h, targets, Q):
        return bl.solve_jad(problem.evals, A_h, B_h, opts.mu, Q, steps=bl.JAD_REFINE_ITERATIONS)

    k = len(problem.evals)
    Q = bl.solve_jad(problem.evals, problem.A, problem.B, opts.mu, np.eye(k))
    return [Q], point_map, resolve, {}


def _p2p(partial: PreparedShape, full: PreparedShape, problem: SpectralProblem, opts: MatchOptions):
    evals_m = partial.basis.evals / full.basis.evals[-1]  # one scale for both spectra

    def point_map(PQ, phi_rows, psi_rows):
        P, Q = PQ
        return corr.nearest_rows(phi_rows @ P, psi_rows @ Q)

    def resolve(A_h, B_h, targets, PQ):
        res = bl.solve_part_to_part(evals_m, problem.evals, A_h, B_h, PQ[0].shape[1], opts.mu, *PQ,
                                    max_iter=opts.refine_iter, inner_iter=opts.inner_iter,
                                    barzilai_borwein=True)
        return res.P, res.Q

    def trusted(PQ, samples, targets):
        # Part to part, a sample off the overlap has no true match, yet every sample gets one:
        # only matches whose way back lands near where they started become anchors.
        P, Q = PQ
        back, _ = corr.nearest_rows(full.basis.evecs[targets] @ Q, partial.basis.evecs @ P)
        return bl.round_trip_consistent(partial.positions, samples, back)

    k = len(problem.evals)
    orientation = _p2p_orientation(partial, full, problem, opts) if opts.orientation_weight > 0 else None
    rank = bl.part_to_part_rank(partial.area, full.area, k)
    ranks = sorted({int(np.clip(round(rank * f), 2, k)) for f in opts.p2p_rank_sweep}) or [rank]
    seeds = list(range(opts.seed, opts.seed + opts.starts))

    def solve(r, Q0):
        # P starts where FSPM's part does: the part's own first r eigenfunctions.
        return bl.solve_part_to_part(evals_m, problem.evals, problem.A, problem.B, r, opts.mu, np.eye(k)[:, :r], Q0,
                                     max_iter=opts.max_iter, inner_iter=opts.inner_iter, barzilai_borwein=True,
                                     orientation=orientation, orientation_weight=opts.orientation_weight)

    best, tried = None, {}
    for r in ranks:
        # The rank is chosen on the descriptor start alone (the full shape's transform that best
        # fits the descriptors to the part's first r functions, Procrustes), as before the starts.
        res = solve(r, descriptor_start(problem.A[:r], problem.B))
        # Objectives of different ranks are compared per basis function (the data term grows with r).
        score = res.objective / r
        tried[r] = round(score, 6)
        if best is None or score < best[0]:
            best = (score, res)
    res = best[1]
    r = res.P.shape[1]
    # FSPM's further starts at that rank: seeded random transforms of the second shape. Eq. 16 and
    # its orientation term leave basins of about equal cost (a body and its mirror, a limb on the
    # other limb), and the descriptor start alone falls into the wrong one on some pairs; the
    # pick below tells them apart by the maps, not by the cost.
    found = [res] + [solve(r, Q0) for Q0 in solver_starts(problem.A[:r], problem.B, seeds)[1:]]
    refinement = {"rounds": opts.p2p_refine_rounds, "trusted": trusted}

    def pick(PQs, maps):
        # Distortion where a map means something: the first shape's round-trip-consistent
        # vertices (each candidate's own); off the overlap every candidate's matches are arbitrary.
        objectives = np.array([bl.part_to_part_objective(P, Q, evals_m, problem.evals, problem.A, problem.B,
                                                         opts.mu) for P, Q in PQs])
        distortions, images = None, None
        if opts.pick == "distortion":
            judge = MapJudge(partial.mesh, full.mesh)
            every = np.arange(partial.mesh.n_vertices)
            distortions = np.array([judge.distortion(match, trusted(PQ, every, match))
                                    for PQ, match in zip(PQs, maps)])
        elif opts.pick == "consensus":
            images = np.stack([full.positions[match[problem.samples]] for match in maps])
        return pick_candidate(opts.pick, objectives, distortions, images), objectives, distortions

    def zoom(PQ, match):
        # The final map's ZoomOut fits on the first shape's vertices whose round trip is
        # consistent, as the anchors do: those off the overlap have no true match to fit.
        # Its slope is the area ratio, not the solver's rank: at equal frequency the first
        # shape has area_m / area_n eigenfunctions per function of the second (Weyl's law),
        # which may exceed 1. The rank, min of that ratio and its inverse times k, is the
        # size of the subspace eq. 16 makes both bases share; as a slope it would pair the
        # larger shape's functions with higher-frequency ones of the smaller.
        return {"ratio": partial.area / full.area,
                "overlap": trusted(PQ, np.arange(partial.mesh.n_vertices), match)}

    return [(f.P, f.Q) for f in found], point_map, resolve, {"rank": r, "ranks_tried": tried,
                                                            "refinement": refinement, "zoom": zoom,
                                                            "pick": pick}


def _p2p_orientation(partial: PreparedShape, full: PreparedShape, problem: SpectralProblem,
                     opts: MatchOptions) -> tuple[np.ndarray, np.ndarray]:
    """Both shapes' (m, k, k) orientation operators for eq. 16, built as FSPM's
    (:func:`~scanmatch.matching.orientation_term`): the same descriptor directions and scale, but
    the first shape's on its whole basis (P rotates it), both made skew like FSPM's."""
    count = min(opts.orientation_functions, problem.B.shape[1], problem.B.shape[0])
    directions, O_full = full_orientation_operators(full, problem.B, count)
    phi = partial.basis
    O_part = orientation_operators(partial.positions, partial.mesh.faces, phi.evecs,
                                   phi.evecs @ (problem.A @ directions))
    scale = float(np.linalg.norm(O_full, axis=(1, 2)).mean())
    return tuple(0.5 * (O - O.transpose(0, 2, 1)) / scale for O in (O_part, O_full))


def _pfm(partial: PreparedShape, full: PreparedShape, problem: SpectralProblem, opts: MatchOptions):
    psi = full.basis
    shape = bl.PfmShape.of(psi.evecs, psi.mass, full.positions, full.mesh.faces)
    part_area = partial.area / full.area
    # The same normalisation as the spectral problem's coefficients.
    norm = float(normalised_coefficients(full)[1])

    def point_map(Cv, phi_rows, psi_rows):
        return bl.pfm_matches(phi_rows, psi_rows, Cv[0])

    def resolve(A_h, B_h, targets, Cv):
        # A C-step on the heat-kernel data restricted to the part found by the descriptor
        # solve: re-solving the vertex-sized part as well would cost every round about as
        # much as the whole descriptor solve, for a part the anchors barely move.
        C, v = Cv
        part, _ = bl.eta(v)
        weighted = psi.evecs.T @ ((psi.mass * part)[:, None] * (psi.evecs @ B_h))
        return bl.pfm_c_step(weighted, A_h, C, bl.slanted_mask(len(C), problem.rank), problem.rank,
                             bl.pfm_weights(A_h.shape[1])), v

    C, v = bl.solve_pfm(problem.A, full.descriptors / norm, shape, part_area, problem.rank, opts.pfm_alternations)
    return [(C, v)], point_map, resolve, {}


SOLVERS = {"jad": _jad, "fspm-p2p": _p2p, "pfm": _pfm}


@one_blas_thread
def match_baseline(partial: PreparedShape, full: PreparedShape, opts: MatchOptions) -> MatchResult:
    """Match two prepared shapes with ``opts.method`` (any of :data:`~scanmatch.options.MATCH_METHODS`
    but ``fspm``).

    Returns:
        MatchResult whose ``Q`` is the method's main transform (jad: the
        (k, k) orthogonal Q; fspm-p2p: the full shape's (k, r) Q, the part's
        P in ``P``; pfm: the (k, k) map C; fmap: the final ZoomOut map C);
        fspm-p2p with several starts: every candidate's Q, eq. 16 objective and (``pick``
        distortion) distortion, the winner in ``chosen`` and its objective in ``objective``;
        timings with solver, refine (the pick included), map and total seconds (fspm-p2p with
        ``zoom_k``: also zoom, and the larger bases' laplacian / eigen; ``map`` is then the
        ZoomOut's and ``unzoomed_map`` the method's own).
    """
    timings: dict[str, float] = {}
    t_start = time.perf_counter()
    candidate_objectives = candidate_distortions = transforms = None
    best = None
    plain = dataclasses.replace(opts, orientation_weight=0.0)  # no method here has the orientation term
    phi, psi = partial.basis, full.basis
    extra: dict = {}
    unzoomed = None
    problem = spectral_problem(partial, full, plain)
    if opts.method == "fmap":
        k0 = min(bl.ZOOMOUT_START, opts.k)
        with timed(timings, "solver"):
            C0 = bl.fit_functional_map(problem.A[:k0], problem.B[:k0])
            match, _ = bl.functional_map_matches(phi.evecs[:, :k0], psi.evecs[:, :k0], C0)
        with timed(timings, "refine"):
            C, match = bl.zoomout(phi.evecs, psi.evecs, phi.mass, match, k0, opts.k)
        transform, rank = C, opts.k
    else:
        with timed(timings, "solver"):
            transforms, point_map, resolve, extra = SOLVERS[opts.method](partial, full, problem, opts)
        refinement = extra.pop("refinement", {})
        with timed(timings, "refine"):
            transforms = [refine_rounds(partial, full, problem, opts, transform, point_map, resolve,
                                        **refinement) for transform in transforms]
        with timed(timings, "map"):
            maps = [point_map(transform, phi.evecs, psi.evecs)[0] for transform in transforms]
        pick = extra.pop("pick", None)
        best = 0
        if pick is not None and len(transforms) > 1:
            with timed(timings, "refine"):  # the pick counts as refinement, as fspm's does
                best, candidate_objectives, candidate_distortions = pick(transforms, maps)
        transform, match = transforms[best], maps[best]
        zoom = extra.pop("zoom", None)
        if zoom is not None and opts.zoom_k > opts.k:
            with timed(timings, "zoom"):
                fit = zoom(transform, match)
            size = zoom_size(partial, full, opts, **fit)
            if size > opts.k:
                unzoomed, match = match, zoomed_map(partial, full, opts, problem, match, timings, **fit)
            extra["zoom_k"] = size if size > opts.k else 0
        rank = extra.get("rank", problem.rank)
    timings["total"] = time.perf_counter() - t_start
    Q = transform[1] if opts.method == "fspm-p2p" else transform[0] if opts.method == "pfm" else transform
    several = candidate_objectives is not None
    return MatchResult(map=match, Q=Q, k=phi.k, rank=int(rank), iterations=0, refine_iterations=0,
                       objective=float(candidate_objectives[best]) if several else float("nan"),
                       timings=timings, problem=problem, method=opts.method,
                       P=transform[0] if opts.method == "fspm-p2p" else None,
                       candidates=np.stack([t[1] for t in transforms]) if several else None,
                       candidate_objectives=candidate_objectives, chosen=best if several else None,
                       candidate_distortions=candidate_distortions,
                       details={key: value for key, value in extra.items() if key != "rank"},
                       unzoomed_map=unzoomed)
