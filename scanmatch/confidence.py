"""How sure a map is: per-vertex confidence, a per-map score and a flag for maps that are probably wrong.

Two failures leave the matcher's own objective looking fine:

- a **limb swap** or a tear (an arm laid on the other arm, thighs crossed):
  the map stays locally smooth but distances from the swapped part to the
  rest of the body come out wrong by about a shoulder or hip width. The
  geodesic distortion of the map (distances on the scan against distances
  between the images on the template, from a few well-spread sources) shows
  it, and shows *where*: it is the per-vertex confidence;
- a **whole-body mirror** (left on right everywhere): a mirror is an
  isometry, so distortion cannot see it; orientation can. The orientation
  score (:func:`scanmatch.correspondence.orientation_scorer`) is near +1 for
  a map that keeps the surface's handedness and negative for a mirrored one.

Pure functions: arrays in, arrays out.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: A vertex whose distances to the sources are off by this much on average (in units of
#: sqrt(template area)) has confidence 0: the scale of a limb laid on its mirror limb.
DISTORTION_ZERO_CONFIDENCE = 0.15
#: A map whose mean distortion reaches the zero-confidence level (its average vertex is off by a
#: limb's width) is flagged. Topological merges of correct maps (a hand glued to the hip, arms fused
#: with the torso) shorten many distances on the scan and raise the mean a lot, so a bar below the
#: zero-confidence level flags correct merged scans as often as wrong maps (docs/benchmarks.md,
#: "Inter-subject and flag (session 10)").
DISTORTION_FLAG = DISTORTION_ZERO_CONFIDENCE
#: A map is flagged when more than this fraction of its vertices has confidence below 1/2. A
#: merge lowers the confidence of the glued limbs and of what they are glued to, but a correct map
#: keeps the rest consistent; a whole-body turn, a torso laid on a leg or a map mirrored in many
#: parts leaves no consistent third.
LOW_CONFIDENCE_FLAG = 2 / 3
#: A map whose orientation score is below this is flagged: a correct map keeps the
#: handedness of most test triangles, a whole-body mirror reverses nearly all of them
#: (the score of correct maps varies with the meshes' quality, so the bar is low).
ORIENTATION_FLAG = 0.1


@dataclass(frozen=True)
class MapAssessment:
    """The confidence of one map.

    Attributes:
        vertex_confidence: (p,) float in [0, 1] per part vertex (1: its
            distances agree with the template's; 0: off by a limb's width).
        score: float in [0, 1] for the whole map.
        flagged: the map is probably wrong (see ``reasons``).
        reasons: what raised the flag, in words (empty when not flagged).
        figures: the measured quantities, for the report.
    """

    vertex_confidence: np.ndarray
    score: float
    flagged: bool
    reasons: tuple[str, ...] = ()
    figures: dict = field(default_factory=dict)

    def report(self) -> dict:
        """The per-map part, for report.json."""
        return {"score": round(self.score, 4), "flagged": self.flagged, "reasons": list(self.reasons),
                **self.figures}


def vertex_distortion(part_distances: np.ndarray, full_distances: np.ndarray, match: np.ndarray,
                      unit: float) -> np.ndarray:
    """Per part vertex, the mean |d_part(s, x) - d_full(m(s), m(x))| over the sources s, in ``unit``.

    Args:
        part_distances: (s, p) float geodesics on the part from s sources.
        full_distances: (s, n) float geodesics on the full shape from the sources' images.
        match: (p,) int full vertex per part vertex.
        unit: the length unit of the result (sqrt of the full shape's area).

    Returns:
        (p,) float; a vertex no source reaches (another component) gets NaN.
    """
    return _mean_over_sources(np.abs(part_distances - full_distances[:, match])) / unit


def contraction_distortion(part_distances: np.ndarray, full_distances: np.ndarray, match: np.ndarray,
                           unit: float) -> np.ndarray:
    """Per part vertex, how much closer the map brings it to the sources than it is on the part:
    ``2 * mean_s max(d_part(s, x) - d_full(m(s), m(x)), 0)``, in ``unit``.

    The distortion that decides between candidate maps of a whole part
    (:meth:`scanmatch.matching.MapJudge.distortion`). A topological merge (a
    hand glued to the hip) only *shortens* the part's distances, so on a
    correct map of a merged scan it only makes image distances too long,
    and those are not counted. What a wrong map does is
    counted in full: a limb laid on the wrong one, or on its intact twin,
    puts its image next to the sources on that limb (image distances far
    too short); a part shrunk onto a smaller region shortens every image
    distance; and a hole or a cut lengthens the part's distances, on the
    right map as on the others. The factor 2 makes an error that goes both
    ways evenly score as :func:`vertex_distortion` does.

    Arguments and result: as :func:`vertex_distortion`.
    """
    return 2.0 * _mean_over_sources(np.maximum(part_distances - full_distances[:, match], 0.0)) / unit


def _mean_over_sources(per_source: np.ndarray) -> np.ndarray:
    """(p,) the mean over the sources (rows) of a (s, p) array, skipping non-finite entries
    (a pair no path joins); NaN for a vertex with none."""
    finite = np.isfinite(per_source)
    counts = finite.sum(axis=0)
    total = np.where(finite, per_source, 0.0).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(counts > 0, total / np.maximum(counts, 1), np.nan)


def mean_distortion(per_vertex: np.ndarray) -> float:
    """The map's distortion: the mean of :func:`vertex_distortion` (p,) over the vertices a source
    reaches (inf when none is)."""
    reached = np.isfinite(per_vertex)
    return float(per_vertex[reached].mean()) if reached.any() else float("inf")


def assess_map(part_distances: np.ndarray, full_distances: np.ndarray, match: np.ndarray, unit: float,
               orientation_score: float | None = None) -> MapAssessment:
    """Confidence of a map from its geodesic distortion and its orientation score.

    Args:
        part_distances: (s, p) float geodesics on the part from s well-spread sources.
        full_distances: (s, n) float geodesics on the full shape from the sources' images.
        match: (p,) int the map.
        unit: sqrt of the full shape's area (the distances' scale).
        orientation_score: the map's orientation score in [-1, 1], or None
            when it cannot be computed (then only distortion is judged).

    Returns:
        :class:`MapAssessment`.
    """
    per_vertex = vertex_distortion(part_distances, full_distances, match, unit)
    distortion = mean_distortion(per_vertex)
    confidence = np.clip(1.0 - np.nan_to_num(per_vertex, nan=DISTORTION_ZERO_CONFIDENCE)
                         / DISTORTION_ZERO_CONFIDENCE, 0.0, 1.0)
    low = float((confidence < 0.5).mean())
    score, reasons = judge_figures(distortion, low, orientation_score)
    figures = {"distortion": round(distortion, 5), "low_confidence_fraction": round(low, 4)}
    if orientation_score is not None:
        figures["orientation_score"] = round(float(orientation_score), 4)
    return MapAssessment(confidence, score, bool(reasons), reasons, figures)


def judge_figures(distortion: float, low_fraction: float,
                  orientation_score: float | None = None) -> tuple[float, tuple[str, ...]]:
    """The per-map score and the flag's reasons from a map's three figures.

    Args:
        distortion: mean per-vertex distortion, in units of sqrt(full area).
        low_fraction: fraction of the part vertices with confidence below 1/2.
        orientation_score: in [-1, 1], or None when it could not be computed.

    Returns:
        The score in [0, 1] (below 1/2 exactly when flagged) and the reasons
        in words (empty: not flagged). Kept apart from :func:`assess_map` so
        stored figures (a report, a benchmark table) can be judged again.
    """
    reasons = []
    if distortion > DISTORTION_FLAG:
        reasons.append(f"geodesic distortion {distortion:.3f} (above {DISTORTION_FLAG:.3g}): the map is torn or "
                       f"folded in many places")
    if low_fraction > LOW_CONFIDENCE_FLAG:
        reasons.append(f"{low_fraction:.0%} of the vertices have low confidence (above {LOW_CONFIDENCE_FLAG:.0%}): "
                       f"no consistent part is left (a turned, torn or largely mirrored map)")
    if orientation_score is not None and orientation_score < ORIENTATION_FLAG:
        reasons.append(f"orientation score {orientation_score:.2f} (below {ORIENTATION_FLAG}): the map is "
                       f"mirrored, wholly or in part")
    # Each measure is 1/2 at its flag level, so the score is below 1/2 exactly when the map is flagged.
    parts = [1.0 - distortion / (2 * DISTORTION_FLAG), 1.0 - low_fraction / (2 * LOW_CONFIDENCE_FLAG)]
    if orientation_score is not None:
        parts.append(0.5 + (orientation_score - ORIENTATION_FLAG) / (2 * (1.0 - ORIENTATION_FLAG)))
    return float(np.clip(min(parts), 0.0, 1.0)), tuple(reasons)
