"""The mirror handling of a finished match: the one home of what follows the solver when the
template's left/right self-map is known.

Intrinsic quantities cannot tell a body from its mirror image, so the
spectral solver's map may be mirrored as a whole or limb by limb. With the
template's symmetry map, :func:`settle_mirrors` runs, in order: the
whole-body orientation test (:func:`~scanmatch.correspondence.resolve_orientation`),
the one-region-at-a-time limb-swap repair
(:func:`~scanmatch.correspondence.repair_symmetric_swaps`) and a
refinement of the edited map, then the joint relabelling of mirrored parts
(:func:`~scanmatch.correspondence.relabel_mirrored_parts`) and a
re-refinement kept only when the map judge prefers it. The scan pipeline's
match stage and the benchmarks call this one function, so that a benchmark
measures what users run.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from .correspondence import (
    orientation_scorer,
    relabel_mirrored_parts,
    repair_symmetric_swaps,
    resolve_orientation,
)
from .matching import (
    MapJudge,
    MatchResult,
    common_unit,
    geodesic_solver,
    part_geodesics,
    refine_from_map,
)
from .options import MatchOptions

if TYPE_CHECKING:
    from .confidence import MapAssessment

#: Sources of the swap repair's geodesic-distortion test.
SWAP_REPAIR_SOURCES = 32


@dataclass
class MirrorOutcome:
    """What :func:`settle_mirrors` made of a map.

    Attributes:
        map: (p,) int64 full-shape vertex per part vertex.
        figures: the report's ``orientation`` section (whole-body test, swap
            repair, joint relabelling; distortions in units of sqrt(full area)).
        orientation: the shapes' :func:`~scanmatch.correspondence.orientation_scorer`.
        judge: the :class:`~scanmatch.matching.MapJudge` when one was built (reuse it to
            assess the final map), else None.
    """

    map: np.ndarray
    figures: dict = field(default_factory=dict)
    orientation: Callable[[np.ndarray], float] | None = None
    judge: MapJudge | None = None

    def assessor(self, result: MatchResult) -> MapJudge:
        """The judge of maps between ``result``'s shapes (the one built here, or a new one)."""
        return self.judge or MapJudge(result.partial, result.full, self.orientation)


def settle_mirrors(result: MatchResult, match: np.ndarray, symmetry: np.ndarray,
                   options: MatchOptions) -> MirrorOutcome:
    """Undo whole-body and limb mirrors of ``match`` using the full shape's left/right map.

    Pure: arrays and prepared shapes in, map and figures out; no I/O.

    Args:
        result: the :func:`~scanmatch.matching.match_partial` (or ``match_from_map``) result
            ``match`` came from: its prepared shapes (``result.partial``: p vertices,
            ``result.full``: n vertices) and spectral problem are reused, and the full
            shape's geodesic solver is built on it once.
        match: (p,) int full vertex per part vertex (the solver's map).
        symmetry: (n,) int the full shape's left/right self-map.
        options: the matcher options of ``result`` (its refinement settings).

    Returns:
        :class:`MirrorOutcome`.
    """
    part_mesh, full_mesh = result.partial.mesh, result.full.mesh
    # The whole-body mirror test (orientation), then limb swaps (geodesic distortion);
    # the matcher's geodesic solvers are reused.
    part_d, sources = part_geodesics(result.partial, SWAP_REPAIR_SOURCES)
    full_solver = geodesic_solver(result.full)
    score = orientation_scorer(part_mesh.vertices, part_mesh.faces, full_mesh.vertices, full_mesh.faces)
    match, info = resolve_orientation(match, symmetry, score)
    match, swaps = repair_symmetric_swaps(
        part_mesh.vertices, part_d, sources, lambda vs: [full_solver.compute_distance(int(v)) for v in vs],
        match, symmetry, orientation=score)
    if swaps["regions_mirrored"] or info["flipped"]:
        # Mirrored regions leave seams and half-turned limbs: refining from the edited map makes it
        # one smooth map again (the refinement's orientation term settles the turned limbs).
        match = refine_from_map(result, match, options)
        swaps["refined_after_repair"] = True
    # Then the finished map's parts labelled jointly: undoes swaps the one-region-at-a-time repair
    # cannot (both arms on each other). Refined again only if that keeps the repair: a refinement
    # can slide back into the swap, judged by the distortion the confidence uses.
    match, relabel = relabel_mirrored_parts(part_mesh.vertices, part_mesh.faces, full_mesh.vertices,
                                            full_mesh.faces, match, symmetry, orientation=score)
    judge = None
    if relabel["mirrored_fraction"]:
        refined = refine_from_map(result, match, options)
        judge = MapJudge(result.partial, result.full, score)  # reused for the final assessment
        relabel["refined"] = bool(judge(refined).figures["distortion"] <= judge(match).figures["distortion"])
        match = refined if relabel["refined"] else match
    swaps["joint_relabelling"] = relabel
    # Distortions in the common unit (sqrt of the template's area), comparable across scans.
    unit = common_unit(full_mesh)
    for key in ("distortion_before", "distortion_after"):
        swaps[key] = round(swaps[key] / unit, 6)
    return MirrorOutcome(match, {**info, **swaps}, score, judge)


def finish_match(result: MatchResult, symmetry: np.ndarray | None,
                 options: MatchOptions) -> tuple[np.ndarray, dict, MapAssessment | None]:
    """A solver's map made final: :func:`settle_mirrors` when ``symmetry`` is given, then the
    assessment of the final map when ``options.assess`` is on.

    Args:
        result: the match (its ``map``, (p,) int, is the start; run it with ``assess`` off:
            the map is judged here, once it is final).
        symmetry: (n,) int the full shape's left/right self-map, or None (no mirror handling).
        options: the matcher options of ``result``.

    Returns:
        The final (p,) int64 map, the report's extra sections (``orientation`` when mirrors
        were handled) and the map's assessment (None with ``assess`` off).
    """
    outcome, figures = None, {}
    match = result.map
    if symmetry is not None:
        outcome = settle_mirrors(result, match, symmetry, options)
        match, figures["orientation"] = outcome.map, outcome.figures
    assessment = None
    if options.assess:
        judge = outcome.assessor(result) if outcome else MapJudge(result.partial, result.full)
        assessment = judge(match)
    return match, figures, assessment
