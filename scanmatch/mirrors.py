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
puts it in its place: the mirror handling, the final ZoomOut, the regions
mirrored in place on the symmetry plane (:func:`mirror_in_place`), then the
assessment of the final map. The scan pipeline's match stage and the benchmarks call
:func:`finish_match`, so that a benchmark measures what users run.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from .correspondence import (
    MAX_LABELLED_PARTS,
    ORIENTATION_SLACK,
    geodesic_cells,
    limb_swap_candidates,
    mirror_reversed_cells,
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
    untorn_alternative,
    zoomed_map,
)
from .mesh import Mesh, vertex_normals
from .options import MatchOptions
from .parallel import one_blas_thread
from .symmetry import symmetric_limbs
from .turns import normal_agreement, resolve_turn_in_frame

if TYPE_CHECKING:
    from .confidence import MapAssessment

#: Sources of the swap repair's geodesic-distortion test.
SWAP_REPAIR_SOURCES = 32
#: A cell mirrored in place (:func:`~scanmatch.correspondence.mirror_reversed_cells`) may raise the
#: map's distortion by this fraction at most: on the symmetry plane its image stays where it was (a
#: seam at its border costs a little), while a cell off the plane moves across the body, which raises
#: the distances of its vertices by a limb's width.
IN_PLACE_SLACK = 0.05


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


@one_blas_thread
def settle_mirrors(result: MatchResult, match: np.ndarray, symmetry: np.ndarray,
                   options: MatchOptions, judge: MapJudge | None = None,
                   shared_frame: bool = False, limb_swaps: bool = False) -> MirrorOutcome:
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
        limb_swaps: also test the hypotheses that a limb pair lies swapped as a whole
            (:func:`settle_limb_swaps`; the scan pipeline's ``match.limb_swaps``, on there).

    Returns:
        :class:`MirrorOutcome`.
    """
    part_mesh, full_mesh = result.partial.mesh, result.full.mesh
    # The whole-body mirror test (orientation), then limb swaps (geodesic distortion);
    # the matcher's geodesic solvers are reused.
    part_d, sources = part_geodesics(result.partial, SWAP_REPAIR_SOURCES)
    full_solver = geodesic_solver(result.full)
    judge = judge or MapJudge(part_mesh, full_mesh)
    score = judge.orientation
    unit = common_unit(full_mesh)

    def second_look(kept: np.ndarray, relabelled: np.ndarray, refined: dict) -> bool:
        # Both maps refined, then judged as the map judge judges candidates: the relabelling must
        # preserve orientation about as well and be less distorted.
        before, after = refine_from_map(result, kept, options), refine_from_map(result, relabelled, options)
        refined["map"] = after
        return bool(score(after) >= score(before) - ORIENTATION_SLACK
                    and judge.distortion(after) < judge.distortion(before))

    def settle(match: np.ndarray) -> tuple[np.ndarray, dict]:
        match, info = resolve_orientation(match, symmetry, score)
        match, swaps = repair_symmetric_swaps(
            part_mesh.vertices, part_d, sources, lambda vs: [full_solver.compute_distance(int(v)) for v in vs],
            match, symmetry, orientation=score)
        if swaps["regions_mirrored"] or info["flipped"]:
            # Mirrored regions leave seams and half-turned limbs: refining from the edited map makes
            # it one smooth map again (the refinement's orientation term settles the turned limbs).
            match = refine_from_map(result, match, options)
            swaps["refined_after_repair"] = True
        # Then the finished map's parts labelled jointly: undoes swaps the one-region-at-a-time
        # repair cannot (both arms on each other). Refined again only if that keeps the repair: a
        # refinement can slide back into the swap, judged by the map judge's distortion.
        refined_relabelling: dict[str, np.ndarray] = {}
        match, relabel = relabel_mirrored_parts(
            part_mesh.vertices, part_mesh.faces, full_mesh.vertices, full_mesh.faces, match, symmetry,
            orientation=score, second_look=lambda kept, new: second_look(kept, new, refined_relabelling))
        if relabel.get("kept_on_second_look"):
            match, relabel["refined"] = refined_relabelling["map"], True
        elif relabel["mirrored_fraction"]:
            refined = refine_from_map(result, match, options)
            relabel["refined"] = bool(judge.distortion(refined) <= judge.distortion(match))
            match = refined if relabel["refined"] else match
        swaps["joint_relabelling"] = relabel
        # Distortions in the common unit (sqrt of the template's area), comparable across scans.
        for key in ("distortion_before", "distortion_after"):
            swaps[key] = round(swaps[key] / unit, 6)
        return match, {**info, **swaps}

    match, figures = settle(match)
    if limb_swaps:
        match, swaps = settle_limb_swaps(match, symmetry, part_mesh, full_mesh,
                                         lambda m: settle(refine_from_map(result, m, options)),
                                         judge.distortion, score)
        # With a swap taken, the report describes the map kept: its own settle's figures.
        figures = {**swaps.pop("settled"), "limb_swaps": swaps} if swaps["swapped"] else \
            {**figures, "limb_swaps": swaps}
    if shared_frame:
        # A whole-body turn keeps the handedness and the distances: only the shared frame's
        # normals tell it (the refined mirror replaces the map if they agree clearly better).
        part_normals = vertex_normals(part_mesh.vertices, part_mesh.faces)
        full_normals = vertex_normals(full_mesh.vertices, full_mesh.faces)
        match, figures["frame_turn"] = resolve_turn_in_frame(
            match, symmetry, lambda m: refine_from_map(result, m, options),
            lambda m: normal_agreement(part_normals, full_normals, m), orientation=score)
    return MirrorOutcome(match, figures, judge)


#: A limb-swap hypothesis replaces the map only when its settled map is less distorted than the
#: settled map without the swap by this fraction. A second refinement and mirror pass alone moves
#: a map's distortion by several percent either way (a wrong hypothesis that slides back to the
#: right map comes out a little more or less distorted than "no swap"), while undoing a real swap
#: of a limb pair removes a hip or shoulder width from every distance between the limbs and the
#: rest of the body (docs/benchmarks.md, "Limb-pair swaps (session 11)").
LIMB_SWAP_MARGIN = 0.1


def settle_limb_swaps(match: np.ndarray, symmetry: np.ndarray, part_mesh: Mesh, full_mesh: Mesh,
                      settle: Callable[[np.ndarray], tuple[np.ndarray, dict]],
                      distortion: Callable[[np.ndarray], float],
                      orientation: Callable[[np.ndarray], float],
                      margin: float = LIMB_SWAP_MARGIN) -> tuple[np.ndarray, dict]:
    """Test the hypotheses "this limb pair lies swapped, both limbs at once", each judged once settled.

    Both legs laid on each other *and turned* (front on back) under a right
    upper body keep the surface's handedness, and before a refinement their
    distances are no better mirrored than as they are (a turned limb is off by
    its own thickness, a swapped one by the hip width), so neither the
    one-region repair nor the joint relabelling takes them. Mirrored, the
    limbs lie on their own side but still turned; the refinement's
    orientation term turns them round, and then the distances tell. So each
    limb pair of the template (:func:`~scanmatch.symmetry.symmetric_limbs`:
    the arms, the legs) gives a hypothesis (the part's cells the map lays
    mostly on that pair, mirrored: :func:`~scanmatch.correspondence.limb_swap_candidates`),
    and every hypothesis, including "no swap", goes through the same
    ``settle`` (refinement, then the mirror handling) before the geodesic
    distortion compares them: the same treatment on both sides, since a
    second pass alone changes a map's distortion. A swap wins only by
    ``margin`` over the less distorted of "no swap" settled again and the map
    as it is, and never when its map would be flagged as mirrored
    (orientation score below :data:`~scanmatch.confidence.ORIENTATION_FLAG`).

    Args:
        match: (p,) int the settled map.
        symmetry: (n,) int the full shape's left/right self-map.
        part_mesh, full_mesh: the two shapes (p and n vertices).
        settle: (p,) map -> ((p,) map, its figures), refinement then mirror handling.
        distortion: (p,) map -> mean geodesic distortion (the map judge's).
        orientation: (p,) map -> orientation score in [-1, 1].
        margin: the fraction of distortion a swap must save.

    Returns:
        The chosen (p,) map and figures: hypotheses tried, the distortions of "no swap" and of
        the best swap (units of sqrt(full area)), whether a swap was taken, and with a swap the
        settle figures of its map (``settled``).
    """
    from .confidence import ORIENTATION_FLAG

    limbs = symmetric_limbs(full_mesh.vertices, full_mesh.faces, symmetry)
    cells = geodesic_cells(part_mesh.vertices, part_mesh.faces, MAX_LABELLED_PARTS)
    candidates = limb_swap_candidates(cells, match, limbs)
    figures: dict = {"limb_pairs": len(limbs), "hypotheses": len(candidates), "swapped": False}
    if not candidates:
        return match, figures
    # "No swap" settled again as well, and the map as it is: a swap must beat both (the map kept is
    # ``match`` itself, and a second pass alone can make it more distorted or less).
    kept = min(distortion(match), distortion(settle(match)[0]))
    best, best_value, best_share, best_figures = None, np.inf, 0.0, {}
    for mask in candidates:
        trial = match.copy()
        trial[mask] = symmetry[match[mask]]
        trial, trial_figures = settle(trial)
        value = distortion(trial)
        if value < best_value and orientation(trial) >= ORIENTATION_FLAG:
            best, best_value, best_share, best_figures = trial, value, float(mask.mean()), trial_figures
    figures.update({"distortion_kept": round(kept, 6),
                    "distortion_best_swap": round(best_value, 6) if best is not None else None})
    if best is None or best_value >= kept * (1 - margin):
        return match, figures
    figures.update({"swapped": True, "swapped_fraction": round(best_share, 4), "settled": best_figures})
    return best, figures


@one_blas_thread
def finish_match(result: MatchResult, symmetry: np.ndarray | None, options: MatchOptions,
                 shared_frame: bool = False,
                 limb_swaps: bool = False) -> tuple[np.ndarray, dict, MapAssessment | None]:
    """A solver's map made final: :func:`settle_mirrors` when ``symmetry`` is given, then the
    assessment of the final map when ``options.assess`` is on (one map judge for both).

    Args:
        result: the match (run it with ``assess`` off: the map is judged here, once it is final).
        symmetry: (n,) int the full shape's left/right self-map, or None (no mirror handling).
        options: the matcher options of ``result``.
        shared_frame, limb_swaps: see :func:`settle_mirrors`.

    Returns:
        The final (p,) int64 map, the report's extra sections (``orientation`` when mirrors
        were handled) and the map's assessment (None with ``assess`` off).
    """
    if len(result.map) != result.partial.mesh.n_vertices:
        raise ValueError("finish_match: the result was solved on working copies (pass a prepared template, as "
                         "the pipeline does, or match with working_copies off)")
    # The distortion pick's judge when the solver built one: its distances are the same.
    judge = result.judge or MapJudge(result.partial.mesh, result.full.mesh)

    def settled(result: MatchResult) -> tuple[np.ndarray, dict]:
        match, figures = result.map, {}
        if symmetry is not None:
            # The mirror handling refines and compares maps at the solver's k, so it starts from the
            # winner's own map; a ZoomOut of ``result`` is done again on its outcome (a zoomed map
            # judged against refined, unzoomed hypotheses would be a different treatment, and every
            # repair would drop the zoom).
            start = result.map if result.unzoomed_map is None else result.unzoomed_map
            outcome = settle_mirrors(result, start, symmetry, options, judge, shared_frame, limb_swaps)
            match, figures["orientation"] = outcome.map, outcome.figures
            if result.unzoomed_map is not None:
                match = zoomed_map(result.partial, result.full, options, result.problem, match, result.timings)
            match, figures["orientation"]["reversed_cells"] = mirror_in_place(result, match, symmetry, judge)
        return match, figures

    match, figures = settled(result)
    match, figures, _ = untorn_alternative(result, match, figures, options, judge, settled)
    assessment = judge(match) if options.assess else None
    return match, figures, assessment


def mirror_in_place(result: MatchResult, match: np.ndarray, symmetry: np.ndarray,
                    judge: MapJudge) -> tuple[np.ndarray, dict]:
    """The last mirror test: regions on the symmetry plane (the head) laid on their mirror image in
    place (:func:`~scanmatch.correspondence.mirror_reversed_cells`, the cells of the joint
    relabelling), on the final (p,) map.

    On the final map because its test triangles need a map smooth at their scale: the solver's raw
    map of a small part is not, and there a mirrored head mirrored back does not come out clearly
    right. A cell is kept mirrored only if the map's distortion rises by :data:`IN_PLACE_SLACK` at
    most: a cell off the symmetry plane would move across the body.
    """
    part_mesh = result.partial.mesh
    cells = geodesic_cells(part_mesh.vertices, part_mesh.faces, MAX_LABELLED_PARTS)
    anchors, signs = judge.orientation_signs  # the triangles of the judge's orientation score
    return mirror_reversed_cells(
        cells, anchors, signs, match, symmetry,
        accept=lambda kept, mirrored: judge.distortion(mirrored) <= judge.distortion(kept) * (1 + IN_PLACE_SLACK),
        full_positions=result.full.mesh.vertices)
