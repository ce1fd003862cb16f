"""The end-to-end partial-to-full matcher: meshes in, a vertex map out.

Glues the numerical cores together (eigenbasis -> descriptors -> solver ->
map -> refinement) and owns the choices that make one default work across
shapes: a common scale for both shapes, normalised eigenvalues and
descriptor coefficients, and the rank rule. No file I/O except the
optional eigenbasis cache.

The spectral part of a match reads top-down: :func:`spectral_problem` does
the vertex-sized work once (a :class:`SpectralProblem`);
:func:`_all_candidates` schedules the solver starts (which seeds, whether
further starts run speculatively on the second core); :func:`_candidates`
solves and refines one candidate per seed; :func:`_pick` chooses the winner.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import cKDTree
from threadpoolctl import threadpool_limits

from . import correspondence as corr
from .confidence import TORN_AREA_FLAG
from .descriptors import DEFAULT_SPACING_FACTOR, SHOT_DIM, sampled_shot, shot_radius
from .errors import InputError
from .laplacian import Eigenbasis, cached_eigenbasis
from .mesh import (
    Mesh,
    canonical_coordinates,
    carry,
    carry_weights,
    component_count,
    decimate,
    surface_area,
    validate_mesh,
    vertex_areas,
)
from .options import MatchOptions
from .orientation import orientation_operators
from .parallel import SideJob, one_blas_thread, run_pair, shared_array, side_jobs_allowed
from .solver import (
    OrientationTerm,
    SolverOptions,
    SolverResult,
    objective,
    random_stiefel,
    solve_partial,
    solve_partial_batch,
)

if TYPE_CHECKING:
    from .confidence import MapAssessment


@contextlib.contextmanager
def timed(timings: dict[str, float], key: str) -> Iterator[None]:
    """Add the seconds the ``with`` block takes to ``timings[key]``.

    A stage that runs several times (both shapes, every basis size, the
    speculative child's share) thus reports its sum.
    """
    t0 = time.perf_counter()
    yield
    add_timings(timings, {key: time.perf_counter() - t0})


def add_timings(into: dict[str, float], other: dict[str, float]) -> dict[str, float]:
    """Add every stage of ``other`` to ``into`` (missing stages start at 0); returns ``into``."""
    for key, seconds in other.items():
        into[key] = into.get(key, 0.0) + seconds
    return into


@dataclass
class MatchResult:
    """Output of :func:`match_partial`.

    Attributes:
        map: (p,) int64, for each partial vertex the matched full vertex
            (with ``zoom_k``: the winner's map after :func:`slanted_zoomout`).
        Q: (k, r) float final basis transform (the winner's, before any ZoomOut).
        k, rank: basis size and reduced rank.
        iterations: MADMM iterations of the descriptor solve (all starts).
        refine_iterations: MADMM iterations over all refinement rounds.
        objective: eq. 14 objective (descriptor data term) of the chosen
            candidate's final Q (the selection criterion of ``pick="objective"``).
        timings: plain dict of seconds per stage (laplacian, eigen,
            descriptors, prepare, orientation, solver, refine, map, zoom, total).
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
    partial: PreparedShape | None = None  # the prepared shapes, reusable by callers
    full: PreparedShape | None = None
    candidates: np.ndarray | None = None            # (c, k, r) every candidate's final Q
    candidate_objectives: np.ndarray | None = None  # (c,) their eq. 14 objectives (fspm-p2p: eq. 16)
    chosen: int | None = None                       # index of the winner in candidates (any pick)
    candidate_distortions: np.ndarray | None = None # (c,) their maps' geodesic distortions (pick="distortion")
    assessment: MapAssessment | None = None         # how sure the map is (``options.assess``)
    problem: SpectralProblem | None = None          # the spectral problem solved (reused by refine_from_map)
    method: str = "fspm"                            # the method that made the map (MatchOptions.method)
    P: np.ndarray | None = None                     # fspm-p2p: the part's (k, r) basis transform
    details: dict = field(default_factory=dict)     # method-specific figures (e.g. the ranks a sweep tried)
    judge: MapJudge | None = None                   # the distortion pick's judge (reused for the assessment)
    unzoomed_map: np.ndarray | None = None          # (p,) the winner's own map when ZoomOut refined ``map``

    def report(self) -> dict:
        """The scalar figures of the match, timings rounded to 0.1 ms (for JSON reports)."""
        report = {"method": self.method, "k": self.k, "rank": self.rank, "iterations": self.iterations,
                  "refine_iterations": self.refine_iterations, "objective": self.objective,
                  "timings": {key: round(v, 4) for key, v in self.timings.items()}}
        if self.details:
            report["details"] = self.details
        if self.assessment is not None:
            report["confidence"] = self.assessment.report()
        return report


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
    # As the full shape of a match: its orientation term's (q, m) directions and (m, k, k) operators by m,
    # built on first use (a template's serve every scan matched to it: see scanmatch.template_cache).
    orientation_operators: dict = field(default_factory=dict)
    # With zoom_k, as the full shape of a match (or as a part whose ZoomOut needs more than its k functions):
    # its larger eigenbasis for the final map's ZoomOut, built on first use (a separate solve: the first k
    # eigenvectors of a larger one differ by round-off and sign).
    zoom_basis: Eigenbasis | None = None

    @property
    def positions(self) -> np.ndarray:
        """(n, 3) positions in the eigenbasis' frame (the mesh's own when not recorded)."""
        return self.points if self.points is not None else self.mesh.vertices


def prepare_shape(mesh: Mesh, options: MatchOptions, unit: float, radius: float,
                  timings: dict[str, float] | None = None) -> PreparedShape:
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
                   timings: dict[str, float] | None = None) -> tuple[PreparedShape, PreparedShape]:
    """:func:`prepare_shape` for both shapes of a match, on two cores when
    ``options.workers`` allows.

    The four jobs (two eigenbases, two SHOT fields) are independent and most
    of the matcher's vertex-sized work. A forked child computes the part's
    eigenbasis and the full shape's SHOT while this process does the other
    two, which splits the work about evenly (the full shape's eigenbasis
    alone would leave the child idle much of the time).

    Returns:
        (prepared part, prepared full shape), the same bits either way;
        ``timings`` receives the stages summed over both shapes (CPU seconds,
        not wall time).
    """
    for mesh in (partial, full):
        validate_mesh(mesh, allow_disconnected=options.allow_disconnected)
    return _prepare_validated_pair(partial, full, options, unit, radius, {} if timings is None else timings)


def _prepare_validated_pair(partial: Mesh, full: Mesh, options: MatchOptions, unit: float, radius: float,
                            timings: dict[str, float]) -> tuple[PreparedShape, PreparedShape]:
    """:func:`prepare_shapes` of two meshes that passed ``validate_mesh``."""
    _check_size(partial, options)
    _check_size(full, options)
    part_points, full_points = canonical_coordinates(partial.vertices, unit), canonical_coordinates(full.vertices, unit)
    side_jobs = side_jobs_allowed(options.workers)
    # The full SHOT field is written in place: by a forked child, into shared memory (no pickling).
    full_descriptors = (shared_array if side_jobs else np.empty)((full.n_vertices, SHOT_DIM))

    def child_half() -> tuple[Eigenbasis, dict[str, float]]:
        child_timings: dict[str, float] = {}
        basis = _shape_basis(part_points, partial.faces, options, child_timings)
        _shape_descriptors(full_points, full.faces, radius, child_timings, out=full_descriptors)
        return basis, child_timings

    (full_basis, partial_descriptors), (partial_basis, child_timings) = run_pair(
        f"preparing {partial.name} and {full.name}",
        lambda: (_shape_basis(full_points, full.faces, options, timings),
                 _shape_descriptors(part_points, partial.faces, radius, timings)),
        child_half, side_jobs)
    add_timings(timings, child_timings)
    return (_prepared(partial, part_points, partial_basis, partial_descriptors),
            _prepared(full, full_points, full_basis, full_descriptors))


#: A pair is matched on working copies when one of its shapes has this many times the vertices of
#: its copy: a mesh only a little finer than its copy costs about what the copy would, and keeping
#: its own triangulation keeps its map.
WORKING_COPY_FACTOR = 2.0

#: The working copies' mean vertex spacing is the SHOT radius over this: the spacing at which
#: :func:`~scanmatch.descriptors.shot_radius`'s resolution floor meets its relative radius, the
#: coarsest mesh whose SHOT support keeps the relative radius (about 50 vertices in it).
COPY_SPACINGS = DEFAULT_SPACING_FACTOR


def working_copies(partial: Mesh, full: Mesh, radius: float) -> tuple[Mesh, Mesh] | None:
    """Copies of a dense pair at a vertex spacing of ``radius`` / :data:`COPY_SPACINGS`, or None
    when neither shape is :data:`WORKING_COPY_FACTOR` times finer.

    Both shapes get the vertex count of that spacing over their own area
    (:func:`~scanmatch.descriptors.shot_sample_count`), so the copies share one
    density whatever the inputs' (quadric edge collapse; a shape already at or
    below it is kept as it is). Every part of the match then costs what it
    does at that density: the eigenbases, SHOT, the candidates' maps, ZoomOut.
    It is also about the density of the meshes the matcher's settings were
    made on (SHREC'16's 10,000-vertex shapes: a SHOT support of about 50
    vertices, refinement anchors capped at 1,000 = 10 % of such a part).
    Copies at SHOT's sample spacing (radius / 4 sqrt 2, twice the vertices)
    measured less accurate (docs/benchmarks.md, session 17).

    Args:
        radius: the SHOT radius in the meshes' units (:func:`descriptor_radius` x :func:`common_unit`).
    """
    from .descriptors import shot_sample_count

    counts = [shot_sample_count(mesh.vertices, mesh.faces, radius, COPY_SPACINGS) for mesh in (partial, full)]
    if all(mesh.n_vertices < WORKING_COPY_FACTOR * count for mesh, count in zip((partial, full), counts)):
        return None
    copies = []
    for mesh, count in zip((partial, full), counts):
        if mesh.n_vertices <= count:
            copies.append(mesh)
            continue
        vertices, faces = decimate(mesh.vertices, mesh.faces, count)
        copy = Mesh(vertices, faces, name=f"{mesh.name} (working copy)")
        if component_count(copy.n_vertices, copy.faces) != component_count(mesh.n_vertices, mesh.faces):
            return None  # the decimation split or merged parts: match the mesh itself
        copies.append(copy)
    return copies[0], copies[1]


def carry_map(copy_map: np.ndarray, copy_partial: np.ndarray, copy_full: np.ndarray, partial: np.ndarray,
              full: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """A point map between working copies carried to the meshes they were made from.

    Each part vertex takes the blend (:func:`~scanmatch.mesh.carry`) of the images of its nearest
    copy vertices, or the nearest one's image where those images lie apart by more than
    :data:`CARRY_SPREAD` ``spacing`` (a seam of the map: a blend there would fall between two
    limbs), and then the nearest full vertex.

    Args:
        copy_map: (c,) int full-copy vertex per part-copy vertex.
        copy_partial: (c, 3) and copy_full: (d, 3) float the copies' vertices.
        partial: (p, 3) and full: (n, 3) float the meshes' vertices (same units).
        spacing: the copies' vertex spacing.

    Returns:
        (p,) int64 full vertex per part vertex, and (p,) int64 the nearest part-copy vertex of each
        (to carry per-vertex figures along).
    """
    images = copy_full[copy_map]
    idx, weights = carry_weights(copy_partial, partial)
    neighbours = images[idx]
    blend = np.einsum("tk,tkq->tq", weights, neighbours)
    spread = np.linalg.norm(neighbours - blend[:, None], axis=2).max(axis=1)
    target = np.where((spread < CARRY_SPREAD * spacing)[:, None], blend, neighbours[:, 0])
    return cKDTree(full).query(target)[1].astype(np.int64), idx[:, 0].astype(np.int64)


#: Images of neighbouring copy vertices more than this many copy spacings apart are not blended
#: (:func:`carry_map`): a correct map moves them by about one spacing.
CARRY_SPREAD = 3.0


def _match_on_copies(partial: Mesh, full: Mesh, copy_partial: Mesh, copy_full: Mesh, opts: MatchOptions,
                     timings: dict[str, float], t_start: float) -> MatchResult:
    """:func:`match_partial` of a dense pair solved on its :func:`working_copies`.

    The result's map and per-vertex confidence are the meshes' own (carried from the copies); its
    ``partial`` / ``full`` are the copies' prepared shapes the spectral problem was solved on, so
    ``candidates`` and ``Q`` refer to their bases; ``details["working_copies"]`` says so.
    """
    result = match_partial(copy_partial, copy_full, dataclasses.replace(opts, working_copies=False))
    with timed(timings, "map"):
        result.map, nearest = carry_map(result.map, copy_partial.vertices, copy_full.vertices, partial.vertices,
                                        full.vertices, _spacing(copy_full))
    if result.assessment is not None:
        result.assessment = dataclasses.replace(result.assessment,
                                                vertex_confidence=result.assessment.vertex_confidence[nearest])
    result.unzoomed_map = None
    result.details = {**result.details, "working_copies": {"partial_vertices": copy_partial.n_vertices,
                                                           "full_vertices": copy_full.n_vertices}}
    result.timings = {**add_timings(dict(result.timings), timings), "total": time.perf_counter() - t_start}
    return result


def _spacing(mesh: Mesh) -> float:
    """The mean vertex spacing sqrt(area / n) of a mesh, in its units."""
    return float(np.sqrt(surface_area(mesh.vertices, mesh.faces) / mesh.n_vertices))


def candidate_map(result: MatchResult, index: int, partial: Mesh, full: Mesh) -> np.ndarray:
    """(p,) int64 full vertex per vertex of ``partial``: candidate ``index``'s own point map (before
    any finish), on the meshes that were matched, also when the result was solved on their
    :func:`working_copies` (its candidates live in the copies' bases; the map is carried back as
    the final one is).

    Args:
        result: a :func:`match_partial` result; partial, full: the meshes given to it.
    """
    match, _ = corr.spectral_map(result.partial.basis.evecs, result.full.basis.evecs, result.candidates[index])
    if "working_copies" not in result.details:
        return match
    copy_partial, copy_full = result.partial.mesh, result.full.mesh
    return carry_map(match, copy_partial.vertices, copy_full.vertices, partial.vertices, full.vertices,
                     _spacing(copy_full))[0]


def _check_size(mesh: Mesh, options: MatchOptions) -> None:
    if mesh.n_vertices <= options.k + 1:
        raise InputError(f"{mesh.name}: {mesh.n_vertices} vertices is too few for k = {options.k}")


def _shape_basis(points: np.ndarray, faces: np.ndarray, options: MatchOptions,
                 timings: dict[str, float]) -> Eigenbasis:
    """The eigenbasis of a shape in canonical coordinates (from the cache when allowed)."""
    cache_dir = (Path(options.cache_dir) if options.cache_dir else None) if options.cache else False
    own: dict[str, float] = {}  # cached_eigenbasis sets its stages; this shape's are added to the others'
    with threadpool_limits(limits=1, user_api="blas"):
        basis = cached_eigenbasis(points, faces, options.k, options.laplacian, cache_dir, own)
    add_timings(timings, own)
    return basis


def _shape_descriptors(points: np.ndarray, faces: np.ndarray, radius: float, timings: dict[str, float],
                       out: np.ndarray | None = None) -> np.ndarray:
    """(n, 352) SHOT field of a shape in canonical coordinates (written into ``out`` when given);
    on a sample of a dense mesh (:func:`~scanmatch.descriptors.sampled_shot`)."""
    with timed(timings, "descriptors"), threadpool_limits(limits=1, user_api="blas"):
        return sampled_shot(points, faces, radius, out=out)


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


@one_blas_thread
def match_partial(partial: Mesh, full: Mesh, options: MatchOptions | None = None,
                  prepared_full: PreparedShape | None = None) -> MatchResult:
    """Dense map from a partial shape to a full shape (FSPM, part-to-full).

    Args:
        partial: the part (scan), a connected triangle mesh.
        full: the full shape (template), a connected triangle mesh.
        options: see :class:`MatchOptions`.
        prepared_full: ``full`` prepared already with these options (a
            template matched to many scans: :func:`scanmatch.template_cache.prepare_template`);
            only the part is prepared then. The map is the same bits.

    A pair with a shape of twice its working copy's vertices or more is solved on decimated copies
    (:func:`working_copies`, option ``working_copies``) and its map carried
    back. With ``assess``, a whole part's map that tears a block off gives
    way to an untorn candidate (:func:`untorn_alternative`) before it is judged.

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
    timings: dict[str, float] = {}
    validate_mesh(full, allow_disconnected=opts.allow_disconnected)
    validate_mesh(partial, allow_disconnected=opts.allow_disconnected)
    area_ratio = surface_area(partial.vertices, partial.faces) / surface_area(full.vertices, full.faces)
    if not PART_AREA_BOUNDS[0] <= area_ratio <= PART_AREA_BOUNDS[1]:
        # A part ten times the full shape's area, or a thousandth of it, means other units (mm against m: 1e6).
        raise InputError(f"{partial.name}: its area is {area_ratio:.3g} x that of {full.name}; both shapes must "
                         f"share units (millimetres against metres gives 1e6)")
    unit = common_unit(full)
    radius = descriptor_radius(full, opts, unit)
    if opts.working_copies and opts.method == "fspm" and prepared_full is None:
        t_copies = time.perf_counter()
        copies = working_copies(partial, full, radius * unit)
        if copies is not None:  # the stage is timed only when it made copies
            timings["working_copies"] = time.perf_counter() - t_copies
            return _match_on_copies(partial, full, *copies, opts, timings, t_start)
    if opts.method == "pfm":
        opts = dataclasses.replace(opts, k=opts.pfm_k)  # PFM's own basis size (its released code's)
    with timed(timings, "prepare"):  # wall time; the stages inside are summed over both shapes
        if prepared_full is None:
            prepared_partial, prepared_full = _prepare_validated_pair(partial, full, opts, unit, radius, timings)
        else:
            if prepared_full.mesh.n_vertices != full.n_vertices or prepared_full.basis.k != opts.k:
                raise InputError(f"prepared_full: prepared for another mesh or k (k = {prepared_full.basis.k})")
            prepared_partial = prepare_shape(partial, opts, unit, radius, timings)
    if opts.method == "fspm":
        result = match_prepared(prepared_partial, prepared_full, opts)
    else:
        from .methods import match_baseline

        result = match_baseline(prepared_partial, prepared_full, opts)
    result.partial, result.full = prepared_partial, prepared_full
    if opts.assess:
        with timed(timings, "confidence"):
            judge = result.judge or MapJudge(prepared_partial.mesh, prepared_full.mesh)
            if opts.method == "fspm":  # a final answer: a torn map gives way as in the pipeline
                _, figures, replacement = untorn_alternative(result, result.map, {}, opts, judge)
                result = replacement or result
                if "torn_fallback" in figures:
                    result.details = {**result.details, "torn_fallback": figures["torn_fallback"]}
            result.assessment = judge(result.map)
    result.timings = {**timings, **result.timings, "total": time.perf_counter() - t_start}
    return result


#: Sources of the confidence's distortion test: enough to see a swapped limb from several sides.
CONFIDENCE_SOURCES = 16
#: A part with at least this share of the full shape's area is a whole shape (a scan of the whole
#: body, a kid with glued parts): it has no spare surface to be spread over, so a map of it that
#: stretches distances does so because the part is glued somewhere, and candidate maps are judged
#: without counting stretch (:func:`~scanmatch.confidence.contraction_distortion`). A smaller
#: part can be laid over more surface than it covers, which only stretch shows.
WHOLE_PART_AREA = 0.9


class MapJudge:
    """Assesses maps between two meshes (see :mod:`scanmatch.confidence`).

    What does not depend on the map is built once: the part's sources and
    their distances, the full shape's edge graph, the orientation test's
    triangles. Distances are edge-path lengths
    (:func:`~scanmatch.mesh.graph_distances`): cheap, and unlike the heat
    method not thrown off by badly shaped triangles or a scan's boundaries,
    which would make correct maps look distorted.
    """

    def __init__(self, mesh_p: Mesh, mesh_f: Mesh, orientation: Callable[[np.ndarray], float] | None = None) -> None:
        """``mesh_p``, ``mesh_f``: the part and the full shape (a map sends the part's vertices to the
        full shape's); ``orientation``: their :func:`~scanmatch.correspondence.orientation_scorer`
        when the caller has one already."""
        from .mesh import edge_length_graph, edge_lengths, graph_distances

        self.sources = corr.farthest_point_sampling(mesh_p.vertices, min(CONFIDENCE_SOURCES, mesh_p.n_vertices))
        # Kept: a distortion restricted to part of the part (``within``) takes sources of its own.
        # The edges serve the distances and the tear test (:func:`~scanmatch.confidence.torn_pieces`).
        self.part_edges, self.part_edge_lengths = edge_lengths(mesh_p.vertices, mesh_p.faces)
        full_edges = edge_lengths(mesh_f.vertices, mesh_f.faces)
        self.part_graph = edge_length_graph(mesh_p.vertices, mesh_p.faces, (self.part_edges, self.part_edge_lengths))
        self.part_distances = graph_distances(self.part_graph, self.sources)
        self.full_graph = edge_length_graph(mesh_f.vertices, mesh_f.faces, full_edges)
        self.full_edge_length = float(np.median(full_edges[1]))
        self._orientation = orientation
        self._orientation_signs = None
        self._meshes = (mesh_p, mesh_f)
        self.unit = common_unit(mesh_f)
        self.whole_part = bool(surface_area(mesh_p.vertices, mesh_p.faces)
                               >= WHOLE_PART_AREA * surface_area(mesh_f.vertices, mesh_f.faces))
        self.part_vertex_area = vertex_areas(mesh_p.vertices, mesh_p.faces)

    @property
    def orientation(self) -> Callable[[np.ndarray], float]:
        """The orientation scorer, built on first use (the distortion pick does not need it)."""
        if self._orientation is None:
            self._orientation = corr.mean_orientation(self.orientation_signs[1])
        return self._orientation

    @property
    def orientation_signs(self) -> tuple[np.ndarray, Callable[[np.ndarray], np.ndarray]]:
        """The orientation test's triangles one by one (:func:`~scanmatch.correspondence.orientation_signs`:
        their anchor part vertices and ``match -> (t,)`` signs), built on first use."""
        if self._orientation_signs is None:
            mesh_p, mesh_f = self._meshes
            self._orientation_signs = corr.orientation_signs(mesh_p.vertices, mesh_p.faces,
                                                             mesh_f.vertices, mesh_f.faces)
        return self._orientation_signs

    def __call__(self, match: np.ndarray) -> MapAssessment:
        """The assessment of one (p,) map."""
        from .confidence import assess_map

        # The tear test judges whole parts only: a smaller part's map tears around its own narrow
        # necks on maps that are only partly wrong (docs/design.md, "Tears").
        return assess_map(self.part_distances, self._full_distances(match), match, self.unit,
                          self.orientation(match), self.torn_area(match) if self.whole_part else None)

    def torn_pieces(self, match: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The pieces the tears of a (p,) map cut the part into: :func:`~scanmatch.confidence.torn_pieces`."""
        from .confidence import torn_pieces

        return torn_pieces(self.part_edges, self.part_edge_lengths, self.part_vertex_area,
                           self._meshes[1].vertices, self.full_edge_length, match)

    def torn_area(self, match: np.ndarray) -> float:
        """The share of the part a (p,) map's tears cut off: :func:`~scanmatch.confidence.torn_area`."""
        from .confidence import torn_area

        return torn_area(self.torn_pieces(match)[1])

    def distortion(self, match: np.ndarray, within: np.ndarray | None = None) -> float:
        """The geodesic distortion that decides between maps of one part, in units of sqrt(full area).

        Of a whole part (:data:`WHOLE_PART_AREA`), the mean
        :func:`~scanmatch.confidence.contraction_distortion`: it does not count the
        stretched image distances that glued parts (a topological merge, an armpit filled by
        the reconstruction) give a correct map. Of a smaller part, both ways
        (:func:`~scanmatch.confidence.vertex_distortion`). The assessment's ``distortion``
        figure always counts both ways.

        ``within``: (p,) bool, the part vertices where the map means something (part to part: the
        estimated overlap). Then both the sources (well spread over those vertices) and the mean are
        taken there only: off the overlap a match is arbitrary, and a source there would make every
        distance from it wrong. Part to part, a cut of either shape makes a correct map's
        distances come out wrong either way, so both ways are counted
        (:func:`~scanmatch.confidence.vertex_distortion`)."""
        from .confidence import contraction_distortion, mean_distortion, vertex_distortion
        from .mesh import graph_distances

        if within is None:
            per_vertex = contraction_distortion if self.whole_part else vertex_distortion
            return mean_distortion(per_vertex(self.part_distances, self._full_distances(match), match, self.unit))
        inside = np.flatnonzero(within)
        if len(inside) == 0:
            return float("inf")
        mesh_p = self._meshes[0]
        sources = inside[corr.farthest_point_sampling(mesh_p.vertices[inside],
                                                      min(CONFIDENCE_SOURCES, len(inside)))]
        part_distances = graph_distances(self.part_graph, sources)
        per_vertex = vertex_distortion(part_distances, self._full_distances(match, sources), match, self.unit)
        return mean_distortion(per_vertex[inside])

    def _full_distances(self, match: np.ndarray, sources: np.ndarray | None = None) -> np.ndarray:
        """(s, n) edge-path distances on the full shape from the images under ``match`` of ``sources``
        (default: the judge's own)."""
        from .mesh import graph_distances

        return graph_distances(self.full_graph, match[self.sources if sources is None else sources])


@one_blas_thread
def refine_from_map(result: MatchResult, match: np.ndarray, opts: MatchOptions) -> np.ndarray:
    """The matcher's refinement rounds started from a point map (p,) instead of a solver candidate.

    The point map (e.g. after the pipeline mirrored swapped limbs, region by
    region) is turned into the basis transform that fits it best on the
    refinement samples (Procrustes), refined like any candidate, with the
    orientation term when the options have it, and mapped again: the edits
    become one smooth map again, and what they left half repaired is pulled
    to the nearest consistent solution.

    Args:
        result: the :func:`match_partial` result the map came from (its
            prepared shapes and spectral problem are reused).

    Returns:
        (p,) int64 the refined map.
    """
    return _refined_from_map(result.partial, result.full, result.problem, match, opts)[0]


def _refined_from_map(partial: PreparedShape, full: PreparedShape, problem: SpectralProblem, match: np.ndarray,
                      opts: MatchOptions) -> tuple[np.ndarray, np.ndarray, int]:
    """The refinement rounds from the basis transform that fits the (p,) point map ``match`` best on
    the refinement samples (Procrustes): the refined map (p,), its Q (k, r) and the MADMM iterations."""
    phi, psi, samples = partial.basis, full.basis, problem.samples
    start = corr.procrustes_stiefel(psi.evecs[match[samples]], phi.evecs[samples, :problem.rank],
                                    np.ones(len(samples)))
    refined, iterations = _refine(phi, psi, problem.evals, start[None], problem.rank, samples, opts,
                                  opts.refine_rounds, problem.orientation)
    return corr.spectral_map(phi.evecs, psi.evecs, refined[0])[0], refined[0], int(iterations[0])


@one_blas_thread
def match_from_map(partial: Mesh, full: PreparedShape, start_map: np.ndarray,
                   options: MatchOptions) -> MatchResult:
    """A match warm-started from a point map instead of solver starts (tracking: the previous
    frame's map carried onto this frame's scan).

    The part is prepared, the spectral problem built, and the refinement rounds run from the
    basis transform that fits ``start_map`` best (as :func:`refine_from_map`): no descriptor
    solves, one candidate. A start that is right up to the small motion between frames is pulled
    onto this scan's own spectral solution.

    Args:
        partial: the part (scan mesh); full: the template from :func:`prepare_template` (same options).
        start_map: (p,) int a template vertex per part vertex.

    Returns:
        MatchResult with the prepared shapes and the spectral problem (not assessed).
    """
    opts = options
    opts.validate()
    t_start = time.perf_counter()
    timings: dict[str, float] = {}
    start_map = np.asarray(start_map, dtype=np.int64)
    if start_map.shape != (partial.n_vertices,) or start_map.min() < 0 or start_map.max() >= full.mesh.n_vertices:
        raise InputError(f"start_map must hold one full-shape vertex per part vertex ({partial.n_vertices})")
    validate_mesh(partial, allow_disconnected=opts.allow_disconnected)
    unit = common_unit(full.mesh)
    with timed(timings, "prepare"):
        prepared_partial = prepare_shape(partial, opts, unit, descriptor_radius(full.mesh, opts, unit), timings)
    problem = spectral_problem(prepared_partial, full, opts, timings=timings)
    with timed(timings, "refine"):
        match, Q, iterations = _refined_from_map(prepared_partial, full, problem, start_map, opts)
    # The same ZoomOut as a cold match's winner, so that a frame's warm and cold maps compare at one resolution.
    match, unzoomed, zoomed = _zoomed_winner(prepared_partial, full, opts, problem, match, timings)
    timings["total"] = time.perf_counter() - t_start
    return MatchResult(map=match, Q=Q, k=opts.k, rank=problem.rank, iterations=0, refine_iterations=iterations,
                       objective=float(objective(Q[None], problem.evals, problem.A[:problem.rank], problem.B,
                                                 opts.mu)[0]),
                       timings=timings, partial=prepared_partial, full=full, problem=problem,
                       details={"zoom_k": zoomed}, unzoomed_map=unzoomed)


def assess_match(partial: Mesh, full: Mesh, match: np.ndarray,
                 orientation: Callable[[np.ndarray], float] | None = None) -> MapAssessment:
    """How sure the map ``match`` (p,) of ``partial``'s vertices onto ``full``'s is (see :class:`MapJudge`)."""
    return MapJudge(partial, full, orientation)(match)


@dataclass(frozen=True, eq=False)
class SpectralProblem:
    """The normalised eq. 14 inputs of one match: the vertex-sized work, done once.

    Every start and every refinement round of the match reads it; the forked
    child that solves further starts inherits it as it is.

    Attributes:
        evals: (k,) float full-shape eigenvalues scaled to max 1.
        A: (k, q) float part descriptor coefficients, divided by B's mean
            column norm (so mu ~ 1 works at any size).
        B: (k, q) float full-shape descriptor coefficients, same scale.
        rank: the reduced rank r (the part's map uses its first r basis functions).
        samples: (s,) int64 part vertices whose matches drive refinement
            (:func:`refinement_samples`).
        orientation: operators of the orientation term, or None when
            ``orientation_weight`` is 0.
    """

    evals: np.ndarray
    A: np.ndarray
    B: np.ndarray
    rank: int
    samples: np.ndarray
    orientation: OrientationTerm | None


def spectral_problem(partial: PreparedShape, full: PreparedShape, opts: MatchOptions,
                     samples: np.ndarray | None = None,
                     timings: dict[str, float] | None = None) -> SpectralProblem:
    """The :class:`SpectralProblem` of two prepared shapes.

    Args:
        partial, full: the prepared shapes (both in the common unit).
        opts: matcher options (k, rank rule, orientation term, refinement samples).
        samples: (s,) int part vertices for refinement; by default
            :func:`refinement_samples` of ``partial``.
        timings: receives the ``orientation`` seconds.
    """
    phi, psi = partial.basis, full.basis
    B, norm = normalised_coefficients(full)
    A = phi.project(partial.descriptors) / norm
    r = estimate_rank(phi, psi, partial.area / full.area, opts.k, opts.rank_rule, opts.rank_cap)
    with timed({} if timings is None else timings, "orientation"):
        orientation = orientation_term(partial, full, A, B, r, opts)
    if samples is None:
        samples = refinement_samples(partial, opts)
    return SpectralProblem(evals=psi.evals / psi.evals[-1], A=A, B=B, rank=r, samples=samples,
                           orientation=orientation)


def orientation_term(partial: PreparedShape, full: PreparedShape, A: np.ndarray, B: np.ndarray, r: int,
                     opts: MatchOptions) -> OrientationTerm | None:
    """Operators of the orientation term, from the descriptor field's leading directions.

    The functions are the descriptor combinations that vary most on the
    full shape (right singular vectors of B), smoothed by the bases, so the
    part's and the full shape's functions correspond wherever the
    descriptors do. Both sets share one scale: the full operators' mean norm.
    (Computing the part's operators in a forked child saved nothing: the two
    processes slowed each other down by about as much as the split gained.)

    Args:
        A: (k, q) float normalised part coefficients; B: (k, q) float full ones.
        r: the reduced rank (the part's operators act on its first r basis functions).

    Returns:
        OrientationTerm with full (m, k, k) and part (m, r, r) operators,
        m = min(orientation_functions, q, k); None when the term is off.
    """
    if opts.orientation_weight <= 0:
        return None
    count = min(opts.orientation_functions, B.shape[1], B.shape[0])
    directions, O_full = full_orientation_operators(full, B, count)
    phi = partial.basis
    # The part's operators are only ever used on its first r basis functions.
    O_part = orientation_operators(partial.positions, partial.mesh.faces, phi.evecs[:, :r],
                                   phi.evecs @ (A @ directions))
    scale = float(np.linalg.norm(O_full, axis=(1, 2)).mean())
    return OrientationTerm(full=O_full / scale, part=O_part / scale)


def full_orientation_operators(full: PreparedShape, B: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
    """The full shape's side of :func:`orientation_term`, which depends on nothing else: the (q, count)
    descriptor directions (leading right singular vectors of its normalised coefficients ``B``, (k, q))
    and its (count, k, k) operators, computed once per shape and kept in ``full.orientation_operators``."""
    if count not in full.orientation_operators:
        directions = np.linalg.svd(B, full_matrices=False)[2][:count].T     # (q, count)
        psi = full.basis
        operators = orientation_operators(full.positions, full.mesh.faces, psi.evecs, psi.evecs @ (B @ directions))
        full.orientation_operators[count] = (directions, operators)
    return full.orientation_operators[count]


def normalised_coefficients(full: PreparedShape) -> tuple[np.ndarray, float]:
    """The full shape's (k, q) descriptor coefficients over their mean column norm, and that norm
    (the scale both shapes' coefficients are divided by)."""
    B = full.basis.project(full.descriptors)
    norm = np.linalg.norm(B, axis=0).mean()
    return B / norm, norm


def refinement_samples(partial: PreparedShape, opts: MatchOptions) -> np.ndarray:
    """The fixed, well-spread part vertices whose matches drive refinement: (s,) int64.

    s is ``refine_fraction`` of the part's vertices, at most
    ``refine_max_anchors`` (so that refinement costs the same on any mesh).
    """
    count = min(opts.refine_max_anchors, max(1, round(opts.refine_fraction * partial.mesh.n_vertices)))
    return corr.farthest_point_sampling(partial.mesh.vertices, count)


@one_blas_thread
def match_prepared(partial: PreparedShape, full: PreparedShape, options: MatchOptions) -> MatchResult:
    """The spectral part of the matcher: solve, refine, pick, map (no vertex-sized solve).

    Returns:
        MatchResult without the prepared shapes; its timings hold the
        orientation, solver, refine, map and total seconds.
    """
    opts = options
    timings: dict[str, float] = {}
    t_start = time.perf_counter()
    problem = spectral_problem(partial, full, opts, timings=timings)
    seeds = list(range(opts.seed, opts.seed + opts.starts))
    judge = CandidateJudge(partial, full, timings) if opts.pick == "distortion" else None
    found = _all_candidates(partial, full, opts, problem, seeds, timings, judge)
    if judge is not None:
        judge.distortions(found.Qs)  # every candidate mapped and judged, each under its own stage
    with timed(timings, "refine"):  # the pick compares refined candidates: part of refinement
        objectives, best = _pick(partial, full, opts, problem, found.Qs, judge)
    Q = found.Qs[best]
    with timed(timings, "map"):  # the distortion pick has mapped every candidate already
        match = final_map(partial, full, Q) if judge is None else judge.maps[best]
    match, unzoomed, zoomed = _zoomed_winner(partial, full, opts, problem, match, timings)
    timings["total"] = time.perf_counter() - t_start
    return MatchResult(map=match, Q=Q, k=opts.k, rank=problem.rank, iterations=found.solver_iterations,
                       refine_iterations=found.refine_iterations, objective=float(objectives[best]),
                       timings=timings, candidates=found.Qs, candidate_objectives=objectives, chosen=best,
                       problem=problem,
                       candidate_distortions=None if judge is None else judge.distortions(found.Qs),
                       judge=None if judge is None else judge.judge,
                       details={"zoom_k": zoomed}, unzoomed_map=unzoomed)


def candidate_result(result: MatchResult, index: int, opts: MatchOptions,
                     match: np.ndarray | None = None) -> MatchResult:
    """``result`` as if its candidate ``index`` had won the pick: that candidate's point map
    (``match`` when the caller has it already), zoomed as the winner's was (the ZoomOut's seconds
    are added to ``result.timings``)."""
    Q = result.candidates[index]
    if match is None:
        with timed(result.timings, "map"):
            match = final_map(result.partial, result.full, Q)
    match, unzoomed, _ = _zoomed_winner(result.partial, result.full, opts, result.problem, match, result.timings)
    return dataclasses.replace(result, map=match, Q=Q, chosen=index, unzoomed_map=unzoomed,
                               objective=float(result.candidate_objectives[index]))


#: Candidates tried in place of a winner whose final map tears a block off (:func:`untorn_alternative`).
TORN_ALTERNATIVES = 2


def _as_solved(result: MatchResult) -> tuple[np.ndarray, dict]:
    """The finish of :func:`match_partial`: a candidate's map as it is (no mirror handling)."""
    return result.map, {}


def untorn_alternative(result: MatchResult, match: np.ndarray, figures: dict, options: MatchOptions,
                       judge: MapJudge,
                       settled: Callable[[MatchResult], tuple[np.ndarray, dict]] = _as_solved,
                       ) -> tuple[np.ndarray, dict, MatchResult | None]:
    """The final (p,) map, or that of another candidate when the winner's tears a block off (a whole
    part only: :attr:`MapJudge.whole_part`).

    A map that tears off a block (:data:`~scanmatch.confidence.TORN_AREA_FLAG`: the hips turned
    half a turn against the torso) fits the descriptors and keeps most distances, so the pick can
    prefer it, and no mirror repairs a turn. Then the other candidates whose own maps tear nothing
    off, best objective first (at most :data:`TORN_ALTERNATIVES`), go through the same finish
    (``settled``: the pipeline's mirror handling and ZoomOut; :func:`match_partial`: none), and
    the first whose final map tears nothing off replaces the winner. Tested on the final map, not
    at the pick: a candidate with a limb on its twin tears too, and the mirror handling mends that.

    Returns:
        The map, ``figures`` (the replacement's own when one was taken) with ``torn_fallback``
        when the winner tore, and the replacement's :func:`candidate_result` (None: kept).
    """
    if not judge.whole_part or result.candidates is None or len(result.candidates) < 2:
        return match, figures, None  # the tear test judges whole parts only, as the flag does
    torn = judge.torn_area(match)
    if torn < TORN_AREA_FLAG:
        return match, figures, None
    others = [int(i) for i in np.argsort(result.candidate_objectives, kind="stable") if i != result.chosen]
    report = {"torn_area": round(torn, 4), "tried": [], "replaced_by": None}
    for index in others:  # mapped one by one, until TORN_ALTERNATIVES untorn ones have been tried
        if len(report["tried"]) == TORN_ALTERNATIVES:
            break
        own_map = final_map(result.partial, result.full, result.candidates[index])
        if judge.torn_area(own_map) >= TORN_AREA_FLAG:
            continue
        replacement = candidate_result(result, index, options, own_map)
        alternative, alternative_figures = settled(replacement)
        alternative_torn = judge.torn_area(alternative)
        report["tried"].append({"candidate": index, "torn_area": round(alternative_torn, 4)})
        if alternative_torn < TORN_AREA_FLAG:
            report["replaced_by"] = index
            return alternative, {**alternative_figures, "torn_fallback": report}, replacement
    return match, {**figures, "torn_fallback": report}, None


#: Part x full vertex pairs beyond which the final map searches coarse, then locally.
DENSE_MAP_PAIRS = 4e8


def final_map(partial: PreparedShape, full: PreparedShape, Q: np.ndarray) -> np.ndarray:
    """(p,) int64 the point map of the transform Q (k, r): every pair compared, or on meshes
    beyond :data:`DENSE_MAP_PAIRS` :func:`~scanmatch.correspondence.spectral_map_dense`."""
    return _point_map(partial.basis.evecs, full.basis.evecs, Q, full.positions)


def _point_map(phi: np.ndarray, psi: np.ndarray, Q: np.ndarray, full_positions: np.ndarray) -> np.ndarray:
    """:func:`final_map` of eigenvector arrays phi (p, >= r), psi (n, k) and Q (k, r)."""
    if len(phi) * len(psi) <= DENSE_MAP_PAIRS:
        return corr.spectral_map(phi, psi, Q)[0]
    return corr.spectral_map_dense(phi, psi, Q, full_positions, _reference_rows(len(psi)))[0]


#: Full-shape eigenfunctions added per step of the final map's ZoomOut.
ZOOM_STEP = 10
#: Full shapes with more vertices get the ZoomOut's larger eigenbasis on a copy decimated to this many
#: vertices, carried to every vertex: on the mesh itself (zoom_k functions, n x 2 zoom_k Lanczos vectors)
#: it would cost more time and memory than the rest of the match, and functions of a few hundred
#: wavelengths per body are smooth at that spacing.
ZOOM_BASIS_VERTICES = 20_000
#: The ZoomOut's fits use at least this many part vertices per full-shape function.
ZOOM_ROWS_PER_FUNCTION = 5


def zoom_size(partial: PreparedShape, full: PreparedShape, opts: MatchOptions, ratio: float,
              overlap: np.ndarray | None = None) -> int:
    """The full-shape basis size the final map's ZoomOut ends at (<= opts.k: no ZoomOut).

    Along the slanted diagonal, kf full functions go with ``ratio * kf``
    part ones (part to full: ratio = rank / k). Where that needs more than
    the part's own k functions (a nearly whole part, or part to part with a
    ratio above 1) the part gets a larger basis of its own
    (:func:`zoomed_map`), so the limit is what :func:`zoom_functions` gives
    the part's mesh, over the ratio. Capped by ``opts.zoom_k`` and by the
    size of the full mesh the basis is computed on.

    ``overlap`` (p,) bool, part to part: the overlap's vertices, the only
    rows the fits may use, must give ``ZOOM_ROWS_PER_FUNCTION`` per full
    function. (Part to full, every part vertex has a true match and a small
    part's fits take all of them, however few.)
    """
    if opts.zoom_k <= opts.k:
        return 0
    size = min(opts.zoom_k, round(zoom_functions(partial.mesh.n_vertices, opts) / max(ratio, 1e-9)),
               min(full.mesh.n_vertices, ZOOM_BASIS_VERTICES) - 2)
    if overlap is not None:
        size = min(size, int(np.count_nonzero(overlap)) // ZOOM_ROWS_PER_FUNCTION)
    return int(size)


def zoom_functions(n_vertices: int, opts: MatchOptions) -> int:
    """How many eigenfunctions :func:`zoom_basis` gives a mesh of ``n_vertices`` at most."""
    return min(opts.zoom_k, min(n_vertices, ZOOM_BASIS_VERTICES) - 2)


def _zoomed_winner(partial: PreparedShape, full: PreparedShape, opts: MatchOptions, problem: SpectralProblem,
                   match: np.ndarray, timings: dict[str, float]) -> tuple[np.ndarray, np.ndarray | None, int]:
    """A part-to-full winner's (p,) map after :func:`zoomed_map` when :func:`zoom_size` asks for one:
    (the map, the winner's own map or None when not zoomed, the ZoomOut's size or 0)."""
    zoomed = zoom_size(partial, full, opts, problem.rank / opts.k)
    if zoomed <= opts.k:
        return match, None, 0
    return zoomed_map(partial, full, opts, problem, match, timings), match, zoomed


def zoomed_map(partial: PreparedShape, full: PreparedShape, opts: MatchOptions, problem: SpectralProblem,
               match: np.ndarray, timings: dict[str, float], ratio: float | None = None,
               overlap: np.ndarray | None = None) -> np.ndarray:
    """The winner's (p,) map refined by :func:`slanted_zoomout` up to :func:`zoom_size` full-shape
    eigenfunctions (the larger basis computed, or read from the cache, once per shape).

    Args:
        ratio: part functions per full function (default: the solve's rank / k, part to full).
        overlap: (p,) bool, part to part: the part vertices estimated to have a true match. The
            fits then use well-spread vertices of the overlap only (elsewhere the map's matches
            are arbitrary).

    The part keeps its own k functions when the last step needs no more; otherwise it gets a
    larger basis of just the size needed (``partial.zoom_basis``): without it the slanted diagonal
    would stop at k / ratio full functions, hardly more than k for a nearly whole part (a scan
    against a whole template), and below k part to part with a ratio above 1.
    ``timings`` receives the larger bases' laplacian / eigen seconds and the ZoomOut's as ``zoom``.
    """
    ratio = problem.rank / opts.k if ratio is None else ratio
    size = zoom_size(partial, full, opts, ratio, overlap)
    # One size per full shape (the cache is keyed by it), whatever each match needs of it.
    psi = _zoom_basis_of(full, size, opts, timings)
    part_size = max(1, round(ratio * size))
    phi = partial.basis if part_size <= partial.basis.k else _zoom_basis_of(partial, part_size, opts, timings,
                                                                             functions=part_size)
    with timed(timings, "zoom"):
        if overlap is not None:
            candidates = np.flatnonzero(overlap)
            samples = candidates[corr.farthest_point_sampling(
                partial.mesh.vertices[candidates], min(len(candidates), ZOOM_ROWS_PER_FUNCTION * size))]
        else:
            samples = problem.samples
            if len(samples) < ZOOM_ROWS_PER_FUNCTION * size:
                # The fit of the last step has ``size`` unknowns per part function: with fewer sample
                # rows than a few times that it is underdetermined and the map goes to noise.
                samples = corr.farthest_point_sampling(
                    partial.mesh.vertices, min(partial.mesh.n_vertices, ZOOM_ROWS_PER_FUNCTION * size))
        return slanted_zoomout(phi.evecs, psi.evecs[:, :size], match, samples, ratio, opts.k, full.positions)


def _zoom_basis_of(shape: PreparedShape, size: int, opts: MatchOptions, timings: dict[str, float],
                   functions: int | None = None) -> Eigenbasis:
    """``shape.zoom_basis``, computed first (``functions``, default ``opts.zoom_k``, of them) when it is
    missing or has fewer than ``size`` functions."""
    if shape.zoom_basis is None or shape.zoom_basis.k < size:
        own = opts if functions is None else dataclasses.replace(opts, zoom_k=functions)
        shape.zoom_basis = zoom_basis(shape.positions, shape.mesh.faces, own, timings)
    return shape.zoom_basis


def zoom_basis(points: np.ndarray, faces: np.ndarray, opts: MatchOptions, timings: dict[str, float]) -> Eigenbasis:
    """The full shape's first ``opts.zoom_k`` eigenfunctions for the final map's ZoomOut: (n, K) evecs.

    A mesh beyond :data:`ZOOM_BASIS_VERTICES` gets them on a decimated copy, carried to its
    vertices (:func:`~scanmatch.mesh.carry`); they are then not M-orthonormal on the mesh itself,
    which the ZoomOut's least-squares fits do not need. ``mass`` is the copy's there.
    """
    if len(points) <= ZOOM_BASIS_VERTICES:
        return _shape_basis(points, faces, dataclasses.replace(opts, k=zoom_functions(len(points), opts)), timings)
    with timed(timings, "zoom"):
        copy_v, copy_f = decimate(points, faces, ZOOM_BASIS_VERTICES)
    basis = _shape_basis(copy_v, copy_f, dataclasses.replace(opts, k=zoom_functions(len(copy_v), opts)), timings)
    with timed(timings, "zoom"):
        return Eigenbasis(basis.evals, carry(basis.evecs, copy_v, points), basis.mass)


def slanted_zoomout(phi: np.ndarray, psi: np.ndarray, match: np.ndarray, samples: np.ndarray, ratio: float,
                    k_start: int, full_positions: np.ndarray, step: int = ZOOM_STEP) -> np.ndarray:
    """ZoomOut (Melzi et al. 2019) of a part-to-full point map along the slanted diagonal.

    The map's own resolution is that of the solver's r-dimensional
    embedding (r = 6-8 for a part an eighth of the body): its matches snap
    to where that coarse embedding is nearest. Each step fits the
    functional map C (kp, kf) that carries the first kf full eigenfunctions
    to the first ``kp = ratio * kf`` part ones (the slanted diagonal's
    slope) on the current matches, then maps again in that larger
    embedding, adding ``step`` full functions each time: the map becomes
    sharper while every step stays smooth enough to correct its own
    noise. The intermediate steps use the well-spread ``samples`` only
    (least squares), so they cost the same on any part; the last one maps
    every part vertex.

    Args:
        phi: (p, kp_max) float part eigenvectors; psi: (n, K) float full eigenvectors, K the last size.
        match: (p,) int the starting map; samples: (s,) int part vertices of the intermediate steps.
        ratio: part functions per full function (rank / k of the solve; part to part, the area ratio).
        k_start: the first full basis size (the solve's k).
        full_positions: (n, 3) float, for the dense search of very large meshes (:func:`final_map`).

    Returns:
        (p,) int64 the refined map.
    """
    sizes = list(range(k_start, psi.shape[1] + 1, step))
    if sizes[-1] != psi.shape[1]:
        sizes.append(psi.shape[1])
    reference = _reference_rows(len(psi))
    sample_match = np.asarray(match, dtype=np.int64)[samples]
    for i, kf in enumerate(sizes):
        kp = int(np.clip(round(ratio * kf), 1, phi.shape[1]))
        # Q carries full coefficients to part ones (psi[match] Q ~ phi), as the solver's Q does. Fitted
        # this way round, not as the part-to-full map transposed: the full functions restricted to a
        # part are far from orthonormal there, and the transpose shrinks the full embedding towards
        # the origin by about the part's share of the area, which collapses the map onto a few vertices.
        Q = np.linalg.lstsq(psi[sample_match, :kf], phi[samples, :kp], rcond=None)[0]   # (kf, kp)
        if i == len(sizes) - 1:
            return _point_map(phi[:, :kp], psi[:, :kf], Q, full_positions)
        sample_match = reference[corr.nearest_rows(phi[samples, :kp], psi[reference, :kf] @ Q)[0]]
    raise AssertionError("unreachable: sizes is never empty")


@dataclass
class _Candidates:
    """Refined candidate maps of one match, in seed order (seeds at k, then at each coarse size).

    Attributes:
        Qs: (c, k, r) float final basis transforms.
        results: the c descriptor solves (before refinement).
        refine_iterations: MADMM iterations of all c over all refinement rounds.
    """

    Qs: np.ndarray
    results: list[SolverResult]
    refine_iterations: int

    @property
    def solver_iterations(self) -> int:
        """MADMM iterations of the c descriptor solves."""
        return sum(res.iterations for res in self.results)

    def joined(self, later: _Candidates) -> _Candidates:
        """These candidates followed by ``later``'s."""
        return _Candidates(np.concatenate([self.Qs, later.Qs]), self.results + later.results,
                           self.refine_iterations + later.refine_iterations)


def _adaptive_starts(opts: MatchOptions) -> bool:
    """Whether the first two candidates decide if the further starts are solved at all.

    When the first two maps agree (and, for the distortion pick, one of them
    is hardly distorted) a further start rarely wins the pick, so it is
    skipped; otherwise it is solved too. On SHREC'16 that kept the errors
    close to those of solving every start for a good part less solver time.
    Not for the consensus pick (a medoid needs every candidate), nor with
    coarse bases (candidates are solved in batches per basis size, not seed
    by seed), nor for two starts or fewer.
    """
    return (opts.agreement > 0 and opts.pick in ("objective", "distortion") and opts.starts > 2
            and not opts.coarse_ks)


class CandidateJudge:
    """The distortion pick's view of the candidates: each one's point map and its geodesic
    distortion (:meth:`MapJudge.distortion`), computed once per candidate, in candidate order.
    ``timings`` receives the maps' seconds under ``map`` (the winner's map is one of them) and
    the distortions' under ``refine`` (the pick counts as refinement)."""

    def __init__(self, partial: PreparedShape, full: PreparedShape, timings: dict[str, float]) -> None:
        self.partial, self.full, self.timings = partial, full, timings
        self.judge = MapJudge(partial.mesh, full.mesh)
        self.maps: list[np.ndarray] = []      # (p,) int64 per candidate judged so far
        self._distortions: list[float] = []

    def distortions(self, Qs: np.ndarray) -> np.ndarray:
        """(c,) the distortions of the maps of candidates Qs (c, k, r); those of a longer list
        judged before are reused (the candidates only ever grow at the end)."""
        for Q in Qs[len(self.maps):]:
            with timed(self.timings, "map"):
                match = final_map(self.partial, self.full, Q)
            self.maps.append(match)
            with timed(self.timings, "refine"):
                self._distortions.append(self.judge.distortion(match))
        return np.array(self._distortions[:len(Qs)])


def _all_candidates(partial: PreparedShape, full: PreparedShape, opts: MatchOptions, problem: SpectralProblem,
                    seeds: list[int], timings: dict[str, float], judge: CandidateJudge | None = None) -> _Candidates:
    """Every candidate the pick chooses from: the scheduling of :func:`_candidates`.

    Without :func:`_adaptive_starts`, one candidate per seed. With it, the
    first two seeds, then the rest only when those two maps disagree by more
    than ``opts.agreement`` or (with the distortion pick's ``judge``) both
    are distorted by more than ``opts.further_distortion``: a limb laid on
    the wrong one or a part shrunk onto a smaller region, which a second
    start often repeats. When side jobs are allowed the rest start at once
    in a forked child, in case they are needed (the same bits as solving them
    afterwards here; the child is killed when the first two settle it).
    When every one of those is still distorted (with the ``judge``),
    :func:`_distorted_starts` adds ``opts.distorted_starts`` more.
    """
    if not _adaptive_starts(opts):
        return _candidates(partial, full, opts, problem, seeds, timings)
    with contextlib.ExitStack() as stack:
        further = None
        if side_jobs_allowed(opts.workers):
            further = stack.enter_context(SideJob("solving the further starts", _further_candidates,
                                                  partial, full, opts, problem, seeds[2:]))
        first = _candidates(partial, full, opts, problem, seeds[:2], timings)
        gap = _map_disagreement(partial.basis, full.basis, full.positions, first.Qs, problem.samples)
        settled = not gap > opts.agreement
        if settled and judge is not None:
            settled = bool(judge.distortions(first.Qs).min() <= opts.further_distortion)
        if settled:
            return first
        more, more_timings = (further.result() if further
                              else _further_candidates(partial, full, opts, problem, seeds[2:]))
    add_timings(timings, more_timings)  # summed over both processes, like preparation
    found = first.joined(more)
    if judge is None or not opts.distorted_starts or judge.distortions(found.Qs).min() <= opts.further_distortion:
        return found
    return found.joined(_distorted_starts(partial, full, opts, problem, seeds[-1] + 1, timings))


def _distorted_starts(partial: PreparedShape, full: PreparedShape, opts: MatchOptions, problem: SpectralProblem,
                      first_seed: int, timings: dict[str, float]) -> _Candidates:
    """The ``opts.distorted_starts`` further random starts from ``first_seed`` on, solved when
    every candidate so far is distorted: no start has found the basin of the right map, and the
    solver's basins on a shape depend on its triangulation, so more random starts are what raise
    the odds. In two batches, the second in a forked child when side jobs are allowed (the same
    bits either way: a start's batch mates change only round-off, and the batches are the same)."""
    seeds = list(range(first_seed, first_seed + opts.distorted_starts))
    if len(seeds) == 1:
        found, own = _further_candidates(partial, full, opts, problem, seeds)
        add_timings(timings, own)
        return found
    half = (len(seeds) + 1) // 2
    (here, here_timings), (there, there_timings) = run_pair(
        "solving the starts for distorted maps",
        lambda: _further_candidates(partial, full, opts, problem, seeds[:half]),
        lambda: _further_candidates(partial, full, opts, problem, seeds[half:]),
        side_jobs_allowed(opts.workers))
    add_timings(timings, here_timings)
    add_timings(timings, there_timings)
    return here.joined(there)


def _pick(partial: PreparedShape, full: PreparedShape, opts: MatchOptions, problem: SpectralProblem,
          Qs: np.ndarray, judge: CandidateJudge | None = None) -> tuple[np.ndarray, int]:
    """The eq. 14 objectives (c,) of candidates Qs (c, k, r) and the index of the winner.

    ``pick="distortion"`` (with its ``judge``): the candidate whose map
    keeps geodesic distances best (ties: the lower objective). The
    objective measures how well the descriptors fit, and a map that lays a
    limb on the wrong one or shrinks a small part onto a smaller region can
    fit them as well as the right map; distances from well-spread sources
    on the part cannot come out right for such a map.
    ``pick="objective"``: the lowest objective. ``pick="consensus"``: the
    candidate whose map the others agree with (the medoid), because the
    objective alone can prefer a part laid on its mirror image; two
    candidates have no medoid, so there the objective decides.
    """
    objectives = objective(Qs, problem.evals, problem.A[:problem.rank], problem.B, opts.mu)
    images = (_sample_images(partial.basis, full.basis, full.positions, Qs, problem.samples)
              if opts.pick == "consensus" and len(Qs) > 2 else None)
    distortions = judge.distortions(Qs) if opts.pick == "distortion" and judge is not None else None
    return objectives, pick_candidate(opts.pick, objectives, distortions, images)


def pick_candidate(pick: str, objectives: np.ndarray, distortions: np.ndarray | None = None,
                   images: np.ndarray | None = None) -> int:
    """The index of the winning candidate under ``pick`` (``MatchOptions.pick``), for any method
    with several candidates (``fspm``, ``fspm-p2p``).

    Args:
        objectives: (c,) each candidate's own objective (lower is better).
        distortions: (c,) their maps' geodesic distortions (``pick="distortion"``; ties go to
            the lower objective); None: the objective decides.
        images: (c, s, 3) where each candidate sends the same s samples (``pick="consensus"``:
            the medoid; with two candidates or fewer there is none and the objective decides).
    """
    if pick == "consensus" and images is not None and len(images) > 2:
        return corr.medoid_candidate(images)
    if pick == "distortion" and distortions is not None:
        return int(np.lexsort((objectives, distortions))[0])
    return int(np.argmin(objectives))


def _candidates(partial: PreparedShape, full: PreparedShape, opts: MatchOptions, problem: SpectralProblem,
                seeds: list[int], timings: dict[str, float], descriptor_first: bool = True) -> _Candidates:
    """Solve and refine one candidate per seed (per basis size).

    Each seed is solved at the full k and, with coarse_ks, from coarse bases
    (the seeds of one basis size as one batch). The coarse ones take their
    first rounds of refinement at their own size and are then lifted to the
    full basis; all candidates finish the refinement side by side. With
    ``descriptor_first`` the first seed's start is :func:`descriptor_start`.
    Each start takes its own steps; its batch mates change only round-off.

    Returns:
        _Candidates with Qs (len(seeds) * basis sizes, k, r); ``timings``
        receives the solver and refine seconds.
    """
    A, B, samples, orientation = problem.A, problem.B, problem.samples, problem.orientation
    phi, psi = partial.basis, full.basis
    solver_opts = _solver_options(opts, opts.max_iter)
    sizes = list(dict.fromkeys(min(size or opts.k, opts.k) for size in [None, *opts.coarse_ks]))
    coarse_rounds = min(opts.coarse_rounds, opts.refine_rounds)
    first_results, lifted, refine_iterations = [], [], 0
    for k0 in sizes:
        phi0, psi0 = _truncate(phi, k0), _truncate(psi, k0)
        evals0 = psi0.evals / psi0.evals[-1]
        r0 = estimate_rank(phi0, psi0, partial.area / full.area, k0, opts.rank_rule, opts.rank_cap)
        with timed(timings, "solver"):
            starts = solver_starts(A[:r0], B[:k0], seeds, descriptor_first)
            results = solve_partial_batch(evals0, A[:k0], B[:k0], r0, starts, options=solver_opts,
                                          orientation=orientation)
        first_results += results
        with timed(timings, "refine"):
            # The first rounds at the candidate's own size, so that all have had as
            # many when they join one batch at k for the rest.
            Qs, n_iter = _refine(phi0, psi0, evals0, np.stack([res.Q for res in results]), r0, samples, opts,
                                 coarse_rounds, orientation)
            refine_iterations += int(n_iter.sum())
            if k0 < opts.k:
                Qs = _lifted(phi0, psi0, phi, psi, Qs, samples, problem.rank)
            lifted.append(Qs)
    with timed(timings, "refine"):
        # Every candidate finishes: pruning to the few lowest objectives after the
        # coarse rounds measured clearly worse on SHREC'16 cuts (a coarse candidate's
        # objective there does not yet tell which one ends best).
        Qs, n_iter = _refine(phi, psi, problem.evals, np.concatenate(lifted), problem.rank, samples, opts,
                             opts.refine_rounds - coarse_rounds, orientation)
    return _Candidates(Qs, first_results, refine_iterations + int(n_iter.sum()))


def _lifted(phi0: Eigenbasis, psi0: Eigenbasis, phi: Eigenbasis, psi: Eigenbasis, Qs: np.ndarray,
            samples: np.ndarray, r: int) -> np.ndarray:
    """Coarse to fine: the (b, k, r) transforms whose maps of the samples match those of
    the coarse (b, k0, r0) ones (Procrustes on the samples' matches)."""
    fine = []
    for Q in Qs:
        sample_match, _ = corr.spectral_map(phi0.evecs, psi0.evecs, Q, rows=samples)
        fine.append(corr.procrustes_stiefel(psi.evecs[sample_match], phi.evecs[samples, :r],
                                            np.ones(len(samples))))
    return np.stack(fine)


def _further_candidates(partial: PreparedShape, full: PreparedShape, opts: MatchOptions, problem: SpectralProblem,
                        seeds: list[int]) -> tuple[_Candidates, dict[str, float]]:
    """:func:`_candidates` of the starts beyond the first two (random ones), with their own
    timings (so that a forked child can send both back)."""
    timings: dict[str, float] = {}
    with threadpool_limits(limits=1, user_api="blas"):
        return _candidates(partial, full, opts, problem, seeds, timings, descriptor_first=False), timings


def solver_starts(A_r: np.ndarray, B: np.ndarray, seeds: list[int], descriptor_first: bool = True) -> np.ndarray:
    """(len(seeds), k, r) the starts of the descriptor solves, one per seed: with
    ``descriptor_first`` the first is :func:`descriptor_start`, the others seeded random Stiefel
    points (k = B's rows, r = A_r's)."""
    k, r = B.shape[0], A_r.shape[0]
    return np.stack(([descriptor_start(A_r, B)] if descriptor_first else [])
                    + [random_stiefel(k, r, seed) for seed in seeds[int(descriptor_first):]])


def descriptor_start(A_r: np.ndarray, B: np.ndarray) -> np.ndarray:
    """The Stiefel point whose map best fits the descriptors in the least-squares sense.

    ``argmin_{Q^T Q = I} ||Q^T B - A_r||_F``: the polar factor of ``B A_r^T``
    (Procrustes). It ignores the off-diagonal term and the robust l2,1 norm,
    but starts the solver in the descriptors' basin instead of wherever a
    random point lies, which lowered the errors on SHREC'16's holes shapes
    for more than one seed set (see the README).

    Args:
        A_r: (r, q) float part coefficients (first r rows); B: (k, q) float full ones.

    Returns:
        (k, r) float with orthonormal columns.
    """
    return corr.procrustes_stiefel(B.T, A_r.T, np.ones(B.shape[1]))


def solve_and_refine(partial: PreparedShape, full: PreparedShape, opts: MatchOptions,
                     problem: SpectralProblem) -> tuple[np.ndarray, int]:
    """One start of the spectral part: the descriptor solve at k from seed ``opts.seed``,
    then every refinement round (driven by ``problem.samples``).

    Args:
        problem: ``spectral_problem(partial, full, opts)`` (vertex-sized work, done once).

    Returns:
        Q (k, r) and the MADMM iterations run in all.
    """
    res = solve_partial(problem.evals, problem.A, problem.B, problem.rank, seed=opts.seed,
                        orientation=problem.orientation, options=_solver_options(opts, opts.max_iter))
    Qs, iterations = _refine(partial.basis, full.basis, problem.evals, res.Q[None], problem.rank, problem.samples,
                             opts, opts.refine_rounds, problem.orientation)
    return Qs[0], res.iterations + int(iterations[0])


def _solver_options(opts: MatchOptions, max_iter: int) -> SolverOptions:
    """The solver knobs of a descriptor solve or a refinement round."""
    return SolverOptions(mu=opts.mu, max_iter=max_iter, inner_iter=opts.inner_iter,
                         orientation_weight=opts.orientation_weight)


def _truncate(basis: Eigenbasis, k: int) -> Eigenbasis:
    """The first k eigenpairs of a basis."""
    return Eigenbasis(basis.evals[:k], basis.evecs[:, :k], basis.mass)


REFINE_REFERENCE = 10000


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


def heat_kernel_data(phi: Eigenbasis, psi: Eigenbasis, samples: np.ndarray, reference: np.ndarray,
                     sample_match: np.ndarray, sample_residual: np.ndarray,
                     opts: MatchOptions) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One refinement round's data term: the best-fitting ``refine_keep`` of the samples' matches
    become heat kernels on both shapes.

    Args:
        samples: (s,) part vertices; reference: full vertices the matches index into;
        sample_match: (s,) int rows of ``reference``; sample_residual: (s,) float their residuals.

    Returns:
        A_h (k, a) and B_h (k, a) heat-kernel coefficients, and the (a,) full anchor vertices.
    """
    t_heat = opts.heat_time / psi.evals[-1]
    anchors = corr.select_anchors(samples, sample_residual, opts.refine_keep)
    targets = reference[sample_match[anchors]]
    return (corr.heat_kernel_coefficients(phi.evecs, phi.evals, samples[anchors], t_heat),
            corr.heat_kernel_coefficients(psi.evecs, psi.evals, targets, t_heat), targets)


def _refine(phi: Eigenbasis, psi: Eigenbasis, evals: np.ndarray, Qs: np.ndarray, r: int,
            samples: np.ndarray, opts: MatchOptions, rounds: int,
            orientation: OrientationTerm | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The paper's refinement: matched samples -> heat kernels -> re-solve, warm-started.

    ``Qs`` is a batch (b, k, r) of candidate maps refined side by side, each
    with its own anchors. Returns the refined (b, k, r) batch and the MADMM
    iterations (b,) each ran.
    """
    iterations = np.zeros(len(Qs), dtype=np.int64)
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
            a_h, b_h, _ = heat_kernel_data(phi, psi, samples, reference, sample_match, sample_residual, opts)
            A_h.append(a_h)
            B_h.append(b_h)
        results = solve_partial_batch(evals, np.stack(A_h), np.stack(B_h), r, Qs, options=refine_opts,
                                      orientation=orientation if opts.refine_orientation else None)
        iterations += [res.iterations for res in results]
        Qs = np.stack([res.Q for res in results])
    return Qs, iterations


def geodesic_solver(shape: PreparedShape) -> object:
    """The shape's prefactored heat-method distance solver (``compute_distance(source) -> (n,)``),
    built once and kept."""
    if shape.geodesic_solver is None:
        from .evaluation import heat_distance_solver

        shape.geodesic_solver = heat_distance_solver(shape.mesh.vertices, shape.mesh.faces)
    return shape.geodesic_solver


def part_geodesics(shape: PreparedShape, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Geodesics on the part from ``count`` well-spread sources: (count, p) float, sources (count,) int64."""
    sources = corr.farthest_point_sampling(shape.mesh.vertices, count)
    solver = geodesic_solver(shape)
    return np.array([solver.compute_distance(int(s)) for s in sources]), sources
