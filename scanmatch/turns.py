"""Whole-body turns, when the capture frame is known: the map laid on the wrong side and turned round.

A mirror (left laid on right) reverses the surface's handedness, so the
orientation test sees it. A *turn* is different: the body laid on the other
side and also rotated about its height axis (the scan's front on the
template's back, its left on the template's right). It keeps the
handedness, so the orientation test calls it right, and its distances are
about as good as the right map's: neither the orientation score nor the
geodesic distortion tells it from a correct map reliably (on the
inter-subject FAUST scans the refined whole-body mirror of a *correct* map
was sometimes the less distorted one; docs/benchmarks.md, "Inter-subject and
flag (session 10)").

An extrinsic quantity does, when the scan and the template were captured in
the same frame (same up axis and the subject facing the same way; a fixed
scanner and a template exported in its frame): matched points should then
have normals pointing roughly the same way. A change of pose turns limbs,
but the torso and head keep their facing, so the mean agreement of a correct
map is clearly positive, and a turned one puts front normals on back ones.
:func:`resolve_turn_in_frame` compares the map with its refined whole-body
mirror by that agreement, and the orientation score keeps a veto (a refined
mirror that still reverses the handedness is a mirror, not a turned-back
body). It is a hint, not a default: scans taken in
another frame (hand-held, a turntable, a template from another tool) would
be judged against the wrong directions.

Pure functions: arrays in, arrays out; the refinement is passed in.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

#: How much higher the refined mirror's normal agreement must be to replace the map. A correct
#: map's mirror agrees clearly worse (mirroring reverses every sideways normal), a turned map's
#: mirror clearly better; the margin only keeps ties (a body seen from the side) out.
FRAME_TURN_MARGIN = 0.1


def normal_agreement(part_normals: np.ndarray, full_normals: np.ndarray, match: np.ndarray) -> float:
    """Mean cosine between each part vertex's normal and its image's normal (shared frame), in [-1, 1].

    Args:
        part_normals: (p, 3) float unit outward normals of the part.
        full_normals: (n, 3) float unit outward normals of the full shape, in the same frame.
        match: (p,) int full vertex per part vertex.
    """
    return float(np.einsum("ij,ij->i", part_normals, full_normals[match]).mean())


def resolve_turn_in_frame(match: np.ndarray, symmetry: np.ndarray, refine: Callable[[np.ndarray], np.ndarray],
                          agreement: Callable[[np.ndarray], float],
                          orientation: Callable[[np.ndarray], float] | None = None,
                          margin: float = FRAME_TURN_MARGIN) -> tuple[np.ndarray, dict]:
    """Keep ``match`` or its refined whole-body mirror, whichever agrees better with the shared frame.

    The mirror ``symmetry[match]`` of a turned map is on the right side but
    still turned (front on back); the refinement (with its orientation term)
    turns it back round, so the mirror is judged refined. A refined mirror
    that still reverses the handedness (orientation score below 0) is no
    turned-back body but a mirrored one, and is never taken: the orientation
    test keeps its say on mirrors, and a scan whose subject stands turned in
    the capture frame (the hint's premise false) is not flipped on the word
    of its normals.

    Args:
        match: (p,) int the map after the mirror handling.
        symmetry: (n,) int the full shape's left/right self-map.
        refine: (p,) map -> (p,) map, the matcher's refinement from a point map
            (:func:`scanmatch.matching.refine_from_map`).
        agreement: (p,) map -> its :func:`normal_agreement` (both shapes' normals in the shared frame).
        orientation: optional (p,) map -> orientation score in [-1, 1]
            (:func:`scanmatch.correspondence.orientation_scorer`); without it no veto.
        margin: how much higher the mirror's agreement must be.

    Returns:
        The chosen (p,) map and figures: both agreements, the refined mirror's
        orientation score, whether the map was turned back.
    """
    kept = agreement(match)
    mirror = refine(symmetry[match])
    turned = agreement(mirror)
    figures = {"normal_agreement": round(kept, 4), "mirror_normal_agreement": round(turned, 4)}
    take = turned > kept + margin
    if orientation is not None:
        figures["mirror_orientation_score"] = round(orientation(mirror), 4)
        take = take and figures["mirror_orientation_score"] >= 0.0
    figures["turned_back"] = bool(take)
    return (mirror if take else match), figures
