"""The end-to-end partial-to-full matcher: meshes in, a vertex map out.

Glues the numerical cores together (eigenbasis -> descriptors -> solver ->
map -> refinement) and owns the choices that make one default work across
shapes: a common scale for both shapes, normalised eigenvalues and
descriptor coefficients, and the rank rule. No file I/O except the
optional eigenbasis cache.
"""

from __future__ import annotations

import contextlib
import numbers
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from . import correspondence as corr
from .descriptors import SHOT_DIM, shot, shot_radius
from .errors import InputError
from .laplacian import Eigenbasis, cached_eigenbasis
from .mesh import Mesh, canonical_coordinates, surface_area, validate_mesh
from .orientation import orientation_operators
from .parallel import SideJob, run_pair, shared_array, side_jobs_allowed
from .solver import OrientationTerm, SolverOptions, objective, random_stiefel, solve_partial, solve_partial_batch


@dataclass
class MatchOptions:
    """Every knob of :func:`match_partial`, with defaults measured on SHREC'16."""

    k: int = 50
    laplacian: str = "cotangent"
    rank_rule: str = "area"          # "area" | "eigenvalues" | "full"
    rank_cap: float = 0.9            # r <= rank_cap * k: the area ratio may exceed 1
    shot_radius: float | None = None  # relative to sqrt(full area); None = area+resolution rule
    mu: float = 1.0
    max_iter: int = 150
    inner_iter: int = 4
    starts: int = 3                  # solver starts: the descriptor fit, then seeded random points
    coarse_ks: tuple = ()            # also start every seed from these coarse sizes (>= k adds nothing; pipelines: 30)
    coarse_rounds: int = 2           # refinement rounds of coarse candidates before lifting them to k
    refine_rounds: int = 5
    refine_fraction: float = 0.1
    refine_max_anchors: int = 1000   # caps the data term, so refinement cost does not grow with the mesh
    refine_keep: float = 0.9
    refine_iter: int = 15            # MADMM iterations per refinement round
    agreement: float = 0.05          # starts beyond two only if the first two maps differ by more (mean
                                     # distance of the samples' images, units of sqrt(full area); 0 = all)
    refine_orientation: bool = False  # the orientation term in the refinement rounds too (the descriptor
                                      # solve sets the orientation; heat-kernel anchors keep it)
    pick: str = "objective"          # winner: "objective" (lowest eq. 14) | "consensus" (the medoid map;
                                     # needs 3+ candidates, the objective decides between 2)
    icp_rounds: int = 0
    heat_time: float = 3.0           # in units of 1 / (largest full eigenvalue)
    orientation_weight: float = 2.0  # orientation-preserving term (Ren et al. 2018); 0 = off
    orientation_functions: int = 8   # descriptor directions whose operators it uses
    seed: int = 0
    cache: bool = True
    cache_dir: str | None = None
    allow_disconnected: bool = False
    workers: int = 0                 # processes per match: 1, or 2 (a forked child prepares half of the
                                     # shapes and solves the third start while the first two are solved);
                                     # 0 = 2 on a multi-core machine unless this is a multiprocessing worker

    def validate(self) -> None:
        if self.k < 2:
            raise InputError(f"k must be >= 2, got {self.k}")
        if self.rank_rule not in ("area", "eigenvalues", "full"):
            raise InputError(f"rank_rule must be 'area', 'eigenvalues' or 'full', got {self.rank_rule!r}")
        if not 0 < self.rank_cap <= 1:
            raise InputError(f"rank_cap must be in (0, 1], got {self.rank_cap}")
        if self.refine_rounds < 0 or self.starts < 1 or self.max_iter < 1 or self.refine_iter < 1:
            raise InputError("refine_rounds must be >= 0, starts, max_iter and refine_iter >= 1")
        if not 0 < self.refine_fraction <= 1 or not 0 < self.refine_keep <= 1:
            raise InputError("refine_fraction and refine_keep must be in (0, 1]")
        if any(isinstance(size, bool) or not isinstance(size, numbers.Integral) or size < 2
               for size in self.coarse_ks):
            raise InputError(f"coarse_ks must be basis sizes >= 2, got {list(self.coarse_ks)}")
        if not self.agreement >= 0:
            raise InputError(f"agreement must be >= 0, got {self.agreement}")
        if self.pick not in ("objective", "consensus"):
            raise InputError(f"pick must be 'objective' or 'consensus', got {self.pick!r}")
        if self.orientation_weight < 0 or self.orientation_functions < 1:
            raise InputError("orientation_weight must be >= 0 and orientation_functions >= 1")
        if isinstance(self.workers, bool) or not isinstance(self.workers, numbers.Integral) or \
                not 0 <= self.workers <= 2:
            raise InputError(f"workers must be 0 (auto), 1 or 2, got {self.workers!r}")


@dataclass
class MatchResult:
    """Output of :func:`match_partial`.

    Attributes:
        map: (p,) int64, for each partial vertex the matched full vertex.
        Q: (k, r) float final basis transform.
        k, rank: basis size and reduced rank.
        iterations: MADMM iterations of the descriptor solve (all starts).
        refine_iterations: MADMM iterations over all refinement rounds.
        objective: eq. 14 objective (descriptor data term) of the chosen
            candidate's final Q (the selection criterion of ``pick="objective"``).
        timings: seconds per stage (laplacian, eigen, descriptors, solver,
            refine, map, total).
        candidates, candidate_objectives: every candidate's final Q, in the
            order seeds at k, then seeds at each coarse size, and its
            objective (for diagnosing the pick); ``chosen`` indexes the winner.
    """

    map: np.ndarray
    Q: np.ndarray
    k: int
    rank: int
    iterations: int
    refine_iterations: int
    objective: float
    timings: dict = field(default_factory=dict)
    partial: "PreparedShape | None" = None  # the prepared shapes, reusable by callers
    full: "PreparedShape | None" = None
    candidates: np.ndarray | None = None            # (c, k, r) every candidate's final Q
    candidate_objectives: np.ndarray | None = None  # (c,) their eq. 14 objectives (the lowest wins by default)
    chosen: int | None = None                       # index of the winner in candidates (either pick)

    def report(self) -> dict:
        return {"k": self.k, "rank": self.rank, "iterations": self.iterations,
                "refine_iterations": self.refine_iterations, "objective": self.objective,
                "timings": {key: round(v, 4) for key, v in self.timings.items()}}


def estimate_rank(partial_basis: Eigenbasis, full_basis: Eigenbasis, area_ratio: float,
                  k: int, rule: str, cap: float) -> int:
    """Reduced rank r of the partial functional map.

    ``area``: r = ratio * k (the slope of the slanted diagonal);
    ``eigenvalues``: partial eigenvalues below the largest full one (the
    reference code's part-to-full rule); ``full``: r = k. Capped at
    ``cap * k`` because the ratio can exceed 1 and r = k loses the
    partiality prior.
    """
    if rule == "area":
        r = int(round(area_ratio * k))
    elif rule == "eigenvalues":
        r = int((partial_basis.evals < full_basis.evals[-1]).sum())
    else:
        r = k
    return int(np.clip(r, 2, max(2, int(round(cap * k)))))


@dataclass
class PreparedShape:
    """A validated mesh with its eigenbasis and descriptors (reusable across matches).

    Attributes:
        mesh: the input mesh.
        basis: eigenbasis in the mesh's own units.
        area: surface area (squared units).
        descriptors: (n, q) float descriptor field.
    """

    mesh: Mesh
    basis: Eigenbasis
    area: float
    descriptors: np.ndarray
    geodesic_solver: object = None  # built on first use (the pipeline's swap repair)
    points: np.ndarray | None = None  # (n, 3) canonical positions (the eigenbasis' frame)

    @property
    def positions(self) -> np.ndarray:
        """(n, 3) positions in the eigenbasis' frame (the mesh's own when not recorded)."""
        return self.points if self.points is not None else self.mesh.vertices


def prepare_shape(mesh: Mesh, options: MatchOptions, unit: float, radius: float,
                  timings: dict | None = None) -> PreparedShape:
    """Validate ``mesh``, compute (or load) its eigenbasis and its SHOT field.

    Args:
        mesh: the shape.
        options: matcher options.
        unit: the common length unit of both shapes being matched, sqrt of the
            full shape's area (see :func:`common_unit`).
        radius: SHOT radius in that unit, the same for both shapes (see
            :func:`descriptor_radius`).
        timings: receives laplacian / eigen / descriptors seconds (summed).

    Returns:
        PreparedShape in canonical coordinates: the eigenbasis is that of the
        shape scaled by ``1 / unit`` (the part keeps its size relative to the
        full shape, which the rank and heat kernels rely on).
    """
    timings = {} if timings is None else timings
    validate_mesh(mesh, allow_disconnected=options.allow_disconnected)
    _check_size(mesh, options)
    points = canonical_coordinates(mesh.vertices, unit)
    basis = _shape_basis(points, mesh.faces, options, timings)
    return _prepared(mesh, points, basis, _shape_descriptors(points, mesh.faces, radius, timings))


def prepare_shapes(partial: Mesh, full: Mesh, options: MatchOptions, unit: float, radius: float,
                   timings: dict | None = None) -> tuple[PreparedShape, PreparedShape]:
    """:func:`prepare_shape` for both shapes of a match, on two cores when
    ``options.workers`` allows.

    The four jobs (two eigenbases, two SHOT fields) are independent and most
    of the matcher's vertex-sized work. A forked child computes the part's
    eigenbasis and the full shape's SHOT while this process does the other
    two, which splits the work about evenly (the full shape's eigenbasis
    alone would leave the child idle half the time).

    Returns:
        (prepared part, prepared full shape), the same bits either way;
        ``timings`` receives the stages summed over both shapes (CPU seconds,
        not wall time).
    """
    for mesh in (partial, full):
        validate_mesh(mesh, allow_disconnected=options.allow_disconnected)
    return _prepare_validated_pair(partial, full, options, unit, radius, {} if timings is None else timings)


def _prepare_validated_pair(partial: Mesh, full: Mesh, options: MatchOptions, unit: float, radius: float,
                            timings: dict) -> tuple[PreparedShape, PreparedShape]:
    """:func:`prepare_shapes` of two meshes that passed ``validate_mesh``."""
    _check_size(partial, options)
    _check_size(full, options)
    part_points, full_points = canonical_coordinates(partial.vertices, unit), canonical_coordinates(full.vertices, unit)
    side_jobs = side_jobs_allowed(options.workers)
    # The full SHOT field is written in place: by a forked child, into shared memory (no pickling).
    full_descriptors = (shared_array if side_jobs else np.empty)((full.n_vertices, SHOT_DIM))

    def child_half() -> tuple[Eigenbasis, dict]:
        child_timings: dict = {}
        basis = _shape_basis(part_points, partial.faces, options, child_timings)
        _shape_descriptors(full_points, full.faces, radius, child_timings, out=full_descriptors)
        return basis, child_timings

    (full_basis, partial_descriptors), (partial_basis, child_timings) = run_pair(
        f"preparing {partial.name} and {full.name}",
        lambda: (_shape_basis(full_points, full.faces, options, timings),
                 _shape_descriptors(part_points, partial.faces, radius, timings)),
        child_half, side_jobs)
    for key, value in child_timings.items():
        timings[key] = timings.get(key, 0.0) + value
    return (_prepared(partial, part_points, partial_basis, partial_descriptors),
            _prepared(full, full_points, full_basis, full_descriptors))


def _check_size(mesh: Mesh, options: MatchOptions) -> None:
    if mesh.n_vertices <= options.k + 1:
        raise InputError(f"{mesh.name}: {mesh.n_vertices} vertices is too few for k = {options.k}")


def _shape_basis(points: np.ndarray, faces: np.ndarray, options: MatchOptions, timings: dict) -> Eigenbasis:
    """The eigenbasis of a shape in canonical coordinates (from the cache when allowed)."""
    cache_dir = (Path(options.cache_dir) if options.cache_dir else None) if options.cache else False
    t: dict = {}
    with threadpool_limits(limits=1, user_api="blas"):
        basis = cached_eigenbasis(points, faces, options.k, options.laplacian, cache_dir, t)
    for key in ("laplacian", "eigen"):
        timings[key] = timings.get(key, 0.0) + t[key]
    return basis


def _shape_descriptors(points: np.ndarray, faces: np.ndarray, radius: float, timings: dict,
                       out: np.ndarray | None = None) -> np.ndarray:
    """(n, 352) SHOT field of a shape in canonical coordinates (written into ``out`` when given)."""
    t0 = time.perf_counter()
    with threadpool_limits(limits=1, user_api="blas"):
        descriptors = shot(points, faces, radius, out=out)
    timings["descriptors"] = timings.get("descriptors", 0.0) + time.perf_counter() - t0
    return descriptors


def _prepared(mesh: Mesh, points: np.ndarray, basis: Eigenbasis, descriptors: np.ndarray) -> PreparedShape:
    return PreparedShape(mesh, basis, surface_area(points, mesh.faces), descriptors, points=points)


def common_unit(full: Mesh) -> float:
    """The length unit shared by both shapes of a match: sqrt(full area)."""
    return float(np.sqrt(surface_area(full.vertices, full.faces)))


def descriptor_radius(full: Mesh, options: MatchOptions, unit: float | None = None) -> float:
    """SHOT radius in the common unit, from the full shape's area and resolution
    (``unit``: :func:`common_unit` of ``full`` when already known)."""
    unit = common_unit(full) if unit is None else unit
    radius = shot_radius(full.vertices / unit, full.faces, relative=options.shot_radius)
    return round(radius, 10)  # the same bits whatever the input units


#: Part area / full area outside these bounds: the shapes are in different units.
PART_AREA_BOUNDS = (1e-3, 10.0)


def match_partial(partial: Mesh, full: Mesh, options: MatchOptions | None = None) -> MatchResult:
    """Dense map from a partial shape to a full shape (FSPM, part-to-full).

    Args:
        partial: the part (scan), a connected triangle mesh.
        full: the full shape (template), a connected triangle mesh.
        options: see :class:`MatchOptions`.

    Returns:
        MatchResult with ``map`` of shape (partial.n_vertices,).

    Raises:
        InputError: on empty, NaN, zero-area, disconnected or otherwise
            unusable meshes, shapes in different units (a part area outside
            :data:`PART_AREA_BOUNDS` times the full one), or bad options.
    """
    opts = options or MatchOptions()
    opts.validate()
    t_start = time.perf_counter()
    timings: dict = {}
    validate_mesh(full, allow_disconnected=opts.allow_disconnected)
    validate_mesh(partial, allow_disconnected=opts.allow_disconnected)
    area_ratio = surface_area(partial.vertices, partial.faces) / surface_area(full.vertices, full.faces)
    if not PART_AREA_BOUNDS[0] <= area_ratio <= PART_AREA_BOUNDS[1]:
        # A part ten times the full shape's area, or a thousandth of it, means other units (mm against m: 1e6).
        raise InputError(f"{partial.name}: its area is {area_ratio:.3g} x that of {full.name}; both shapes must "
                         f"share units (millimetres against metres gives 1e6)")
    unit = common_unit(full)
    radius = descriptor_radius(full, opts, unit)
    t0 = time.perf_counter()
    prepared_partial, prepared_full = _prepare_validated_pair(partial, full, opts, unit, radius, timings)
    timings["prepare"] = time.perf_counter() - t0  # wall time; the stages above are summed over both shapes
    result = match_prepared(prepared_partial, prepared_full, opts)
    result.partial, result.full = prepared_partial, prepared_full
    result.timings = {**timings, **result.timings, "total": time.perf_counter() - t_start}
    return result


def match_prepared(partial: PreparedShape, full: PreparedShape, options: MatchOptions) -> MatchResult:
    """The spectral part of the matcher: solve, map, refine (no vertex-sized solve)."""
    opts = options
    timings: dict = {}
    t_start = time.perf_counter()
    with threadpool_limits(limits=1, user_api="blas"):
        phi, psi = partial.basis, full.basis  # both already in the common unit
        evals, A, B, r = spectral_problem(partial, full, opts)
        t0 = time.perf_counter()
        orientation = orientation_term(partial, full, A, B, r, opts)
        timings["orientation"] = time.perf_counter() - t0
        samples = refinement_samples(partial, opts)
        problem = (evals, A, B, r, samples, orientation)
        seeds = list(range(opts.seed, opts.seed + opts.starts))
        # With the objective pick, the first two candidates decide whether more starts
        # are needed: when their maps agree a third rarely wins, when they disagree it
        # is solved too (SHREC'16, two seed sets: 3.43 / 6.89 and 3.74 / 6.36, against
        # 3.45 / 6.43 and 3.78 / 6.13 with every start, at ~75 % of the solver time).
        adaptive = opts.agreement > 0 and opts.pick == "objective" and opts.starts > 2 and not opts.coarse_ks
        with contextlib.ExitStack() as stack:
            further = None
            if adaptive and side_jobs_allowed(opts.workers):
                # The further starts begin at once on the second core, in case the first two disagree
                # (the same bits as solving them afterwards here; the child is killed when they agree).
                further = stack.enter_context(SideJob("solving the further starts", _further_candidates,
                                                      partial, full, opts, problem, seeds[2:]))
            Qs, first_results, refine_iterations = _candidates(partial, full, opts, problem,
                                                               seeds[:2] if adaptive else seeds, timings)
            if adaptive and _map_disagreement(phi, psi, full.positions, Qs[:2], samples) > opts.agreement:
                more, more_results, more_iterations, more_timings = \
                    further.result() if further else _further_candidates(partial, full, opts, problem, seeds[2:])
                Qs, first_results = np.concatenate([Qs, more]), first_results + more_results
                refine_iterations += more_iterations
                for key, value in more_timings.items():  # summed over both processes, like preparation
                    timings[key] = timings.get(key, 0.0) + value
        t0 = time.perf_counter()
        objectives = objective(Qs, evals, A[:r], B, opts.mu)
        best = int(np.argmin(objectives))
        if opts.pick == "consensus" and len(Qs) > 2:  # two candidates have no medoid
            best = _consensus_pick(phi, psi, full.positions, Qs, samples)
        Q = Qs[best]
        if opts.icp_rounds:
            ranks = list(np.linspace(max(2, r // 2), r, opts.icp_rounds).round().astype(int))
            Q, _, _ = corr.spectral_icp(phi.evecs, phi.mass, psi.evecs, Q, ranks)
        timings["refine"] = timings.get("refine", 0.0) + time.perf_counter() - t0
        t0 = time.perf_counter()
        match, _ = corr.spectral_map(phi.evecs, psi.evecs, Q)
        timings["map"] = time.perf_counter() - t0
        iterations = sum(res.iterations for res in first_results)
    timings["total"] = time.perf_counter() - t_start
    return MatchResult(map=match, Q=Q, k=opts.k, rank=r, iterations=iterations,
                       refine_iterations=refine_iterations, objective=float(objectives[best]), timings=timings,
                       candidates=Qs, candidate_objectives=objectives, chosen=best)


def _candidates(partial: PreparedShape, full: PreparedShape, opts: MatchOptions, problem: tuple, seeds: list,
                timings: dict, descriptor_first: bool = True) -> tuple[np.ndarray, list, int]:
    """Solve and refine one candidate per seed: (Qs (c, k, r), solver results, refinement iterations).

    Each seed is solved at the full k and, with coarse_ks, from coarse bases
    (the seeds of one basis size as one batch). The coarse ones take their
    first rounds of refinement at their own size and are then lifted to the
    full basis; all candidates finish the refinement side by side. With
    ``descriptor_first`` the first seed's start is :func:`descriptor_start`.
    Each start takes its own steps; its batch mates change only round-off.
    """
    evals, A, B, r, samples, orientation = problem
    phi, psi = partial.basis, full.basis
    solver_opts = _solver_options(opts, opts.max_iter)
    sizes = list(dict.fromkeys(min(size or opts.k, opts.k) for size in [None, *opts.coarse_ks]))
    coarse_rounds = min(opts.coarse_rounds, opts.refine_rounds)
    first_results, lifted, refine_iterations = [], [], 0
    for k0 in sizes:
        phi0, psi0 = _truncate(phi, k0), _truncate(psi, k0)
        evals0 = psi0.evals / psi0.evals[-1]
        r0 = estimate_rank(phi0, psi0, partial.area / full.area, k0, opts.rank_rule, opts.rank_cap)
        t0 = time.perf_counter()
        starts = ([descriptor_start(A[:r0], B[:k0])] if descriptor_first else []) + \
            [random_stiefel(k0, r0, seed) for seed in seeds[int(descriptor_first):]]
        results = solve_partial_batch(evals0, A[:k0], B[:k0], r0, np.stack(starts), options=solver_opts,
                                      orientation=orientation)
        timings["solver"] = timings.get("solver", 0.0) + time.perf_counter() - t0
        first_results += results
        t0 = time.perf_counter()
        # The first rounds at the candidate's own size, so that all have had as
        # many when they join one batch at k for the rest.
        Qs, n_iter = _refine(phi0, psi0, evals0, np.stack([res.Q for res in results]), r0, samples, opts,
                             coarse_rounds, orientation)
        refine_iterations += int(n_iter.sum())
        if k0 < opts.k:
            # Coarse to fine: each coarse map initialises the full basis (Procrustes).
            fine = []
            for Q in Qs:
                sample_match, _ = corr.spectral_map(phi0.evecs, psi0.evecs, Q, rows=samples)
                fine.append(corr.procrustes_stiefel(psi.evecs[sample_match], phi.evecs[samples, :r],
                                                    np.ones(len(samples))))
            Qs = np.stack(fine)
        lifted.append(Qs)
        timings["refine"] = timings.get("refine", 0.0) + time.perf_counter() - t0
    t0 = time.perf_counter()
    # Every candidate finishes: pruning to the 2 or 3 lowest objectives after
    # the coarse rounds measured clearly worse on SHREC'16 cuts.
    Qs, n_iter = _refine(phi, psi, evals, np.concatenate(lifted), r, samples, opts,
                         opts.refine_rounds - coarse_rounds, orientation)
    timings["refine"] = timings.get("refine", 0.0) + time.perf_counter() - t0
    return Qs, first_results, refine_iterations + int(n_iter.sum())


def _further_candidates(partial: PreparedShape, full: PreparedShape, opts: MatchOptions, problem: tuple,
                        seeds: list) -> tuple[np.ndarray, list, int, dict]:
    """:func:`_candidates` of the starts beyond the first two (random ones), with their own timings."""
    timings: dict = {}
    with threadpool_limits(limits=1, user_api="blas"):
        return (*_candidates(partial, full, opts, problem, seeds, timings, descriptor_first=False), timings)


def descriptor_start(A_r: np.ndarray, B: np.ndarray) -> np.ndarray:
    """The Stiefel point whose map best fits the descriptors in the least-squares sense.

    ``argmin_{Q^T Q = I} ||Q^T B - A_r||_F``: the polar factor of ``B A_r^T``
    (Procrustes). It ignores the off-diagonal term and the robust l2,1 norm,
    but starts the solver in the descriptors' basin; on SHREC'16 it lowered
    holes errors over two seed sets (see the README).

    Args:
        A_r: (r, q) float part coefficients (first r rows); B: (k, q) float full ones.

    Returns:
        (k, r) float with orthonormal columns.
    """
    return corr.procrustes_stiefel(B.T, A_r.T, np.ones(B.shape[1]))


def refinement_samples(partial: PreparedShape, opts: MatchOptions) -> np.ndarray:
    """The fixed, well-spread part vertices whose matches drive refinement."""
    count = min(opts.refine_max_anchors, max(1, round(opts.refine_fraction * partial.mesh.n_vertices)))
    return corr.farthest_point_sampling(partial.mesh.vertices, count)


def spectral_problem(partial: PreparedShape, full: PreparedShape,
                     opts: MatchOptions) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """The normalised eq. 14 inputs: eigenvalues (k,) scaled to max 1, descriptor
    coefficients A, B (k, q) divided by B's mean column norm (so mu ~ 1 works
    at any size), and the rank r."""
    phi, psi = partial.basis, full.basis
    A, B = phi.project(partial.descriptors), psi.project(full.descriptors)
    norm = np.linalg.norm(B, axis=0).mean()
    r = estimate_rank(phi, psi, partial.area / full.area, opts.k, opts.rank_rule, opts.rank_cap)
    return psi.evals / psi.evals[-1], A / norm, B / norm, r


def orientation_term(partial: PreparedShape, full: PreparedShape, A: np.ndarray, B: np.ndarray, r: int,
                     opts: MatchOptions) -> OrientationTerm | None:
    """Operators of the orientation term, from the descriptor field's leading directions.

    The functions are the descriptor combinations that vary most on the
    full shape (right singular vectors of B), smoothed by the bases, so the
    part's and the full shape's functions correspond wherever the
    descriptors do. Both sets share one scale: the full operators' mean norm.
    (Computing the part's operators in a forked child saved nothing: the two
    processes slowed each other by ~25 %.)
    """
    if opts.orientation_weight <= 0:
        return None
    count = min(opts.orientation_functions, B.shape[1], B.shape[0])
    directions = np.linalg.svd(B, full_matrices=False)[2][:count].T     # (q, count)
    phi, psi = partial.basis, full.basis
    # The part's operators are only ever used on its first r basis functions.
    O_part = orientation_operators(partial.positions, partial.mesh.faces, phi.evecs[:, :r],
                                   phi.evecs @ (A @ directions))
    O_full = orientation_operators(full.positions, full.mesh.faces, psi.evecs, psi.evecs @ (B @ directions))
    scale = float(np.linalg.norm(O_full, axis=(1, 2)).mean())
    return OrientationTerm(full=O_full / scale, part=O_part / scale)


def solve_and_refine(partial: PreparedShape, full: PreparedShape, opts: MatchOptions, samples: np.ndarray,
                     problem: tuple, orientation: OrientationTerm | None = None) -> tuple[np.ndarray, int]:
    """One start of the spectral part: the descriptor solve at k, then every refinement round.

    Args:
        problem: ``spectral_problem(partial, full, opts)`` (vertex-sized work, done once).
        orientation: ``orientation_term(...)`` of the same problem, or None.

    Returns:
        Q (k, r) and the MADMM iterations run in all.
    """
    evals, A, B, r = problem
    res = solve_partial(evals, A, B, r, seed=opts.seed, orientation=orientation,
                        options=_solver_options(opts, opts.max_iter))
    Qs, iterations = _refine(partial.basis, full.basis, evals, res.Q[None], r, samples, opts, opts.refine_rounds,
                             orientation)
    return Qs[0], res.iterations + int(iterations[0])


def _solver_options(opts: MatchOptions, max_iter: int) -> SolverOptions:
    """The solver knobs of a descriptor solve or a refinement round."""
    return SolverOptions(mu=opts.mu, max_iter=max_iter, inner_iter=opts.inner_iter,
                         orientation_weight=opts.orientation_weight)


def _truncate(basis: Eigenbasis, k: int) -> Eigenbasis:
    """The first k eigenpairs of a basis."""
    return Eigenbasis(basis.evals[:k], basis.evecs[:, :k], basis.mass)


REFINE_REFERENCE = 10000


def _consensus_pick(phi: Eigenbasis, psi: Eigenbasis, full_positions: np.ndarray, Qs: np.ndarray,
                    samples: np.ndarray) -> int:
    """Index of the candidate (b, k, r) whose map of the samples the others agree with (the medoid)."""
    return corr.medoid_candidate(_sample_images(phi, psi, full_positions, Qs, samples))


def _map_disagreement(phi: Eigenbasis, psi: Eigenbasis, full_positions: np.ndarray, Qs: np.ndarray,
                      samples: np.ndarray) -> float:
    """Mean distance between where two candidates (2, k, r) send the samples (full-shape units)."""
    return float(corr.map_disagreement(_sample_images(phi, psi, full_positions, Qs, samples))[0, 1])


def _sample_images(phi: Eigenbasis, psi: Eigenbasis, full_positions: np.ndarray, Qs: np.ndarray,
                   samples: np.ndarray) -> np.ndarray:
    """(c, s, 3) positions on the full shape where each candidate sends the s samples."""
    reference = _reference_rows(psi.evecs.shape[0])
    psi_reference = psi.evecs[reference]
    return np.stack([full_positions[reference[corr.spectral_map(phi.evecs, psi_reference, Q, rows=samples)[0]]]
                     for Q in Qs])


def _reference_rows(n_full: int) -> np.ndarray:
    """The full-shape vertices anchors are matched against: all, or a fixed subset of
    REFINE_REFERENCE so that the cost does not grow with the mesh."""
    if n_full <= REFINE_REFERENCE:
        return np.arange(n_full)
    return np.sort(np.random.default_rng(0).choice(n_full, REFINE_REFERENCE, replace=False))


def _refine(phi: Eigenbasis, psi: Eigenbasis, evals: np.ndarray, Qs: np.ndarray, r: int,
            samples: np.ndarray, opts: MatchOptions, rounds: int,
            orientation: OrientationTerm | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The paper's refinement: matched samples -> heat kernels -> re-solve, warm-started.

    ``Qs`` is a batch (b, k, r) of candidate maps refined side by side, each
    with its own anchors. Returns the refined (b, k, r) batch and the MADMM
    iterations (b,) each ran.
    """
    iterations = np.zeros(len(Qs), dtype=np.int64)
    t_heat = opts.heat_time / psi.evals[-1]
    refine_opts = _solver_options(opts, opts.refine_iter)
    # Anchors only need approximate matches: search a fixed subset of at most
    # REFINE_REFERENCE full vertices so the rounds cost the same on any mesh.
    reference = _reference_rows(psi.evecs.shape[0])
    psi_reference = psi.evecs[reference]
    for _ in range(rounds):
        A_h, B_h = [], []
        for Q in Qs:
            # Only the samples' matches feed the next round: map just those.
            sample_match, sample_residual = corr.spectral_map(phi.evecs, psi_reference, Q, rows=samples)
            anchors = corr.select_anchors(samples, sample_residual, opts.refine_keep)
            A_h.append(corr.heat_kernel_coefficients(phi.evecs, phi.evals, samples[anchors], t_heat))
            B_h.append(corr.heat_kernel_coefficients(psi.evecs, psi.evals, reference[sample_match[anchors]], t_heat))
        results = solve_partial_batch(evals, np.stack(A_h), np.stack(B_h), r, Qs, options=refine_opts,
                                      orientation=orientation if opts.refine_orientation else None)
        iterations += [res.iterations for res in results]
        Qs = np.stack([res.Q for res in results])
    return Qs, iterations


def geodesic_solver(shape: PreparedShape):
    """The shape's prefactored heat-method distance solver, built once and kept."""
    if shape.geodesic_solver is None:
        from .evaluation import heat_distance_solver

        shape.geodesic_solver = heat_distance_solver(shape.mesh.vertices, shape.mesh.faces)
    return shape.geodesic_solver


def part_geodesics(shape: PreparedShape, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Geodesics on the part from ``count`` well-spread sources: (count, p), sources."""
    sources = corr.farthest_point_sampling(shape.mesh.vertices, count)
    solver = geodesic_solver(shape)
    return np.array([solver.compute_distance(int(s)) for s in sources]), sources
