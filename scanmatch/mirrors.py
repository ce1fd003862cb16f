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
re-refinement kept only when the map judge prefers it. :func:`finish_match`
puts it in its place: the mirror handling, then the assessment of the final
map. The scan pipeline's match stage and the benchmarks call
:func:`finish_match`, so that a benchmark measures what users run.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from .correspondence import (
    ORIENTATION_SLACK,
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
from .mesh import vertex_normals
from .options import MatchOptions
from .turns import normal_agreement, resolve_turn_in_frame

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
        judge: the :class:`~scanmatch.matching.MapJudge` used (reuse it to assess the final map).
    """

    map: np.ndarray
    figures: dict = field(default_factory=dict)
    judge: MapJudge | None = None


def settle_mirrors(result: MatchResult, match: np.ndarray, symmetry: np.ndarray,
                   options: MatchOptions, judge: MapJudge | None = None,
                   shared_frame: bool = False) -> MirrorOutcome:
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
        judge: a :class:`~scanmatch.matching.MapJudge` of ``result``'s shapes when the caller
            has one (its orientation scorer is used too); built here otherwise.
        shared_frame: the two shapes were captured in one frame (same up axis and facing):
            a whole-body turn is then undone by the normals (:mod:`scanmatch.turns`).

    Returns:
        :class:`MirrorOutcome`.
    """
    part_mesh, full_mesh = result.partial.mesh, result.full.mesh
    # The whole-body mirror test (orientation), then limb swaps (geodesic distortion);
    # the matcher's geodesic solvers are reused.
    part_d, sources = part_geodesics(result.partial, SWAP_REPAIR_SOURCES)
    full_solver = geodesic_solver(result.full)
    judge = judge or MapJudge(result.partial, result.full)
    score = judge.orientation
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
    refined_relabelling: dict[str, np.ndarray] = {}

    def second_look(kept: np.ndarray, relabelled: np.ndarray) -> bool:
        # Both maps refined, then judged as the confidence judges them: the relabelling must
        # preserve orientation about as well and be less distorted.
        before, after = refine_from_map(result, kept, options), refine_from_map(result, relabelled, options)
        refined_relabelling["map"] = after
        return bool(score(after) >= score(before) - ORIENTATION_SLACK
                    and judge(after).figures["distortion"] < judge(before).figures["distortion"])

    match, relabel = relabel_mirrored_parts(part_mesh.vertices, part_mesh.faces, full_mesh.vertices,
                                            full_mesh.faces, match, symmetry, orientation=score,
                                            second_look=second_look)
    if relabel.get("kept_on_second_look"):
        match, relabel["refined"] = refined_relabelling["map"], True
    elif relabel["mirrored_fraction"]:
        refined = refine_from_map(result, match, options)
        relabel["refined"] = bool(judge(refined).figures["distortion"] <= judge(match).figures["distortion"])
        match = refined if relabel["refined"] else match
    swaps["joint_relabelling"] = relabel
    if shared_frame:
        # A whole-body turn keeps the handedness and the distances: only the shared frame's
        # normals tell it (the refined mirror replaces the map if they agree clearly better).
        part_normals = vertex_normals(part_mesh.vertices, part_mesh.faces)
        full_normals = vertex_normals(full_mesh.vertices, full_mesh.faces)
        match, swaps["frame_turn"] = resolve_turn_in_frame(
            match, symmetry, lambda m: refine_from_map(result, m, options),
            lambda m: normal_agreement(part_normals, full_normals, m), orientation=score)
    # Distortions in the common unit (sqrt of the template's area), comparable across scans.
    unit = common_unit(full_mesh)
    for key in ("distortion_before", "distortion_after"):
        swaps[key] = round(swaps[key] / unit, 6)
    return MirrorOutcome(match, {**info, **swaps}, judge)


def finish_match(result: MatchResult, symmetry: np.ndarray | None, options: MatchOptions,
                 shared_frame: bool = False) -> tuple[np.ndarray, dict, MapAssessment | None]:
    """A solver's map made final: :func:`settle_mirrors` when ``symmetry`` is given, then the
    assessment of the final map when ``options.assess`` is on (one map judge for both).

    Args:
        result: the match (run it with ``assess`` off: the map is judged here, once it is final).
        symmetry: (n,) int the full shape's left/right self-map, or None (no mirror handling).
        options: the matcher options of ``result``.
        shared_frame: see :func:`settle_mirrors`.

    Returns:
        The final (p,) int64 map, the report's extra sections (``orientation`` when mirrors
        were handled) and the map's assessment (None with ``assess`` off).
    """
    # The distortion pick's judge when the solver built one: its distances are the same.
    judge = result.judge or MapJudge(result.partial, result.full)
    match, figures = result.map, {}
    if symmetry is not None:
        outcome = settle_mirrors(result, match, symmetry, options, judge, shared_frame)
        match, figures["orientation"] = outcome.map, outcome.figures
    assessment = judge(match) if options.assess else None
    return match, figures, assessment
