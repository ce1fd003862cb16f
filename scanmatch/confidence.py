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
  a map that keeps the surface's handedness and negative for a mirrored one;
- a **torn-off block** (the hips and legs turned half a turn against the
  torso, both legs laid on each other): every piece keeps its handedness and
  its own distances, and the few distances across the tear do not move the
  mean distortion much. The map is torn along a closed line all the same:
  neighbouring vertices there land far apart. :func:`torn_area` measures how
  much of the surface such lines cut off the rest.

Pure functions: arrays in, arrays out.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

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
#: An edge is torn by a map when its endpoints' images lie this many times farther apart than the
#: edge is long (or than a typical edge of the full shape, when that is longer: a finer part's
#: neighbours may land on neighbouring full vertices). A smooth map, even between different bodies,
#: stretches an edge by a small factor; a tear moves its images by a limb's width.
TEAR_STRETCH = 5.0
#: Pieces cut off with less than this share of the part's area are not counted: single vertices
#: and slivers that a noisy map isolates, or a finger.
TORN_PIECE_MIN_AREA = 0.01
#: A map is flagged when the pieces its tears cut off the largest one hold this share of the part's
#: area: more than a limb. A map is continuous on a connected surface, so a correct one cuts no block
#: off (a glued limb's bridge is torn along a loop that cuts nothing off); a hand or the head mapped
#: apart is a local error, below this.
TORN_AREA_FLAG = 0.15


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


def torn_pieces(edges: np.ndarray, edge_lengths: np.ndarray, vertex_area: np.ndarray,
                full_vertices: np.ndarray, full_edge_length: float, match: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The pieces a map's tears cut the part into.

    Args:
        edges: (E, 2) int the part's edges.
        edge_lengths: (E,) float their lengths, in the full shape's units.
        vertex_area: (p,) float the part's vertex areas (any scale).
        full_vertices: (n, 3) float the full shape's vertices.
        full_edge_length: a typical (median) edge length of the full shape.
        match: (p,) int full vertex per part vertex (-1: unmatched, never torn).

    Returns:
        ``(labels, shares)``: labels (p,) int the piece of every part vertex
        (edges torn by :data:`TEAR_STRETCH` removed); shares (k,) float each
        piece's share of the part's area, the largest first (labels are
        ranks into it).
    """
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    match = np.asarray(match)
    n = len(match)
    a, b = match[edges[:, 0]], match[edges[:, 1]]
    matched = (a >= 0) & (b >= 0)
    jump = np.zeros(len(edges))
    jump[matched] = np.linalg.norm(full_vertices[a[matched]] - full_vertices[b[matched]], axis=1)
    kept = edges[jump <= TEAR_STRETCH * np.maximum(edge_lengths, full_edge_length)]
    graph = sp.coo_matrix((np.ones(len(kept)), (kept[:, 0], kept[:, 1])), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    area = np.bincount(labels, weights=vertex_area, minlength=labels.max(initial=-1) + 1)
    order = np.argsort(-area, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    total = float(area.sum())
    return rank[labels], area[order] / total if total > 0 else area[order]


def torn_area(shares: np.ndarray) -> float:
    """The share of the part's area that a map's tears cut off its largest piece, from the
    :func:`torn_pieces` shares (k,): the pieces of at least :data:`TORN_PIECE_MIN_AREA` after the first."""
    rest = np.asarray(shares, dtype=float)[1:]
    return float(rest[rest >= TORN_PIECE_MIN_AREA].sum())


def assess_map(part_distances: np.ndarray, full_distances: np.ndarray, match: np.ndarray, unit: float,
               orientation_score: float | None = None, torn: float | None = None) -> MapAssessment:
    """Confidence of a map from its geodesic distortion and its orientation score.

    Args:
        part_distances: (s, p) float geodesics on the part from s well-spread sources.
        full_distances: (s, n) float geodesics on the full shape from the sources' images.
        match: (p,) int the map.
        unit: sqrt of the full shape's area (the distances' scale).
        orientation_score: the map's orientation score in [-1, 1], or None
            when it cannot be computed (then only distortion is judged).
        torn: the map's :func:`torn_area`, or None when not measured.

    Returns:
        :class:`MapAssessment`.
    """
    per_vertex = vertex_distortion(part_distances, full_distances, match, unit)
    distortion = mean_distortion(per_vertex)
    confidence = np.clip(1.0 - np.nan_to_num(per_vertex, nan=DISTORTION_ZERO_CONFIDENCE)
                         / DISTORTION_ZERO_CONFIDENCE, 0.0, 1.0)
    low = float((confidence < 0.5).mean())
    score, reasons = judge_figures(distortion, low, orientation_score, torn)
    figures = {"distortion": round(distortion, 5), "low_confidence_fraction": round(low, 4)}
    if orientation_score is not None:
        figures["orientation_score"] = round(float(orientation_score), 4)
    if torn is not None:
        figures["torn_area"] = round(float(torn), 4)
    return MapAssessment(confidence, score, bool(reasons), reasons, figures)


def judge_figures(distortion: float, low_fraction: float, orientation_score: float | None = None,
                  torn: float | None = None) -> tuple[float, tuple[str, ...]]:
    """The per-map score and the flag's reasons from a map's figures.

    Args:
        distortion: mean per-vertex distortion, in units of sqrt(full area).
        low_fraction: fraction of the part vertices with confidence below 1/2.
        orientation_score: in [-1, 1], or None when it could not be computed.
        torn: :func:`torn_area`, or None when not measured (a stored figure
            of a run before it was).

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
    if torn is not None and torn >= TORN_AREA_FLAG:
        reasons.append(f"{torn:.0%} of the surface is torn off the rest (at least {TORN_AREA_FLAG:.0%}): a block "
                       f"mapped apart from its neighbours (turned, or laid on another limb)")
    # Each measure is 1/2 at its flag level, so the score is below 1/2 exactly when the map is flagged.
    parts = [1.0 - distortion / (2 * DISTORTION_FLAG), 1.0 - low_fraction / (2 * LOW_CONFIDENCE_FLAG)]
    if orientation_score is not None:
        parts.append(0.5 + (orientation_score - ORIENTATION_FLAG) / (2 * (1.0 - ORIENTATION_FLAG)))
    if torn is not None:
        parts.append(1.0 - torn / (2 * TORN_AREA_FLAG))
    return float(np.clip(min(parts), 0.0, 1.0)), tuple(reasons)
