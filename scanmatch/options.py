"""Every option of scanmatch and its default, defined once.

Each stage's options are a dataclass whose fields carry their default, a
one-line help text and their valid range (field metadata). Everything else
is derived from these classes:

- the library functions take their keyword defaults from them
  (``reconstruction.clean_points`` & co., ``matching.match_partial``);
- the pipeline file schema (:mod:`scanmatch.config`) builds one pydantic
  section per class;
- the ``scanmatch match`` / ``bench`` flags (:mod:`scanmatch.cli`) are made
  from :class:`MatchOptions`.

Where a command or the pipeline needs another value than the library, the
override is declared here, once, with its reason: :data:`COMMAND_DEFAULTS`
and :data:`PIPELINE_MATCH_DEFAULTS`.

This module imports nothing heavy (no numpy), so ``scanmatch --version`` and
the CLI's argument parsing stay fast.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import typing
from dataclasses import dataclass, field
from typing import Any

from .errors import InputError


def option(default: Any, help: str, *, ge: float | None = None, gt: float | None = None,
           le: float | None = None, lt: float | None = None, choices: tuple[str, ...] | None = None,
           cli: str | None = None) -> Any:
    """A dataclass field with its help text and valid range.

    Args:
        default: the one default of the option.
        help: what the option does, one line (units included).
        ge, gt, le, lt: numeric bounds (for a tuple option: of every item).
        choices: the allowed strings.
        cli: the command-line flag when it differs from ``--name-with-dashes``
            (``""``: no flag; the option is set from Python or the pipeline).
    """
    meta = {"help": help, "ge": ge, "gt": gt, "le": le, "lt": lt, "choices": choices, "cli": cli}
    return field(default=default, metadata=meta)


@dataclass
class CleanOptions:
    """Point-cloud cleaning (:func:`scanmatch.reconstruction.clean_points`); lengths in point spacings."""

    nb_neighbors: int = option(20, "statistical outlier removal: neighbours per point", ge=3)
    std_ratio: float = option(2.0, "statistical outlier removal: standard deviations above the mean distance",
                              gt=0)
    radius_factor: float = option(4.0, "radius outlier removal: search radius in point spacings", gt=0)
    voxel_factor: float = option(0.0, "voxel downsampling edge in point spacings (0 = keep every point)", ge=0)
    voxel: float | None = option(None, "alias of voxel_factor, in point spacings (wins when set)", gt=0)
    max_noise_to_spacing: float = option(1.0, "noise (RMS distance off the local surface) above this many point "
                                              "spacings: downsample to voxels three noise widths across "
                                              "(0 = never)", ge=0)
    dbscan_factor: float = option(4.0, "cluster radius in point spacings (DBSCAN eps)", gt=0)
    min_cluster_fraction: float = option(0.01, "with keep_largest false: smallest cluster kept, as a fraction "
                                               "of the points", ge=0, le=1)
    keep_largest: bool = option(True, "keep only the largest cluster (drops floating debris)")
    reattach_factor: float = option(4.0, "filtered points this close to a kept point (spacings) inherit its match",
                                    ge=0)
    min_points: int = option(1000, "fewest points left after cleaning", ge=3)
    max_points: int = option(0, "denser scans are first voxel-downsampled to about this many points, before "
                                "the outlier tests (0 = keep every point): it cuts the cleaning and normals time of "
                                "dense scans; a sequence's frames default to 60000 (SEQUENCE_CLEAN_DEFAULTS), single "
                                "scans to 0 because on FAUST scans it turned one good cold map wrong and let wrong "
                                "ones pass unflagged (docs/design.md, thinning sequence frames)", ge=0)


@dataclass
class NormalsOptions:
    """Normal estimation and orientation (:func:`scanmatch.reconstruction.estimate_normals`)."""

    k: int = option(30, "neighbours for the PCA normal", ge=5)
    radius_factor: float = option(8.0, "PCA search radius cap in point spacings", gt=0)
    orient: str = option("outward", "outward: consistent outward signs; keep: the PCA or scanner signs",
                         choices=("outward", "keep"))
    coarse_target: int = option(250_000, "larger clouds are oriented on a voxel subset of about this many points",
                                ge=1000)
    graph_k: int = option(8, "neighbours in the sign-propagation graph", ge=3)


@dataclass
class ReconstructOptions:
    """Surface reconstruction (:func:`scanmatch.reconstruction.reconstruct_mesh`)."""

    method: str = option("poisson", "poisson (watertight, trimmed to the data) or ball_pivoting",
                         choices=("poisson", "ball_pivoting"))
    depth: int = option(8, "Poisson octree depth", ge=5, le=12)
    density_quantile: float = option(0.02, "Poisson: trim faces whose vertices are all below this density "
                                           "quantile", ge=0, lt=1)
    density_margin: float = option(0.5, "Poisson: ... and below the median density minus this (log2 units)",
                                   ge=0)
    max_distance: float = option(3.0, "Poisson: trim faces farther than this from the points (spacings)", gt=0)
    scale: float = option(1.1, "Poisson bounding-box scale", gt=1)
    radii: tuple[float, ...] = option((1.5, 3.0, 6.0), "ball pivoting radii in point spacings", gt=0)


@dataclass
class RemeshOptions:
    """Mesh repair and remeshing (:func:`scanmatch.reconstruction.repair_and_remesh`)."""

    target_vertices: int = option(8000, "vertices of the remeshed scan", ge=500)
    method: str = option("isotropic", "isotropic remeshing or decimate (quadric edge collapse)",
                         choices=("isotropic", "decimate"))
    close_holes_max_edges: int | None = option(None, "largest hole closed, in boundary edges (None: by perimeter)",
                                               ge=3)
    close_holes_max_perimeter: float = option(0.1, "largest hole closed, as a fraction of the mesh's extent",
                                              ge=0)
    min_component_fraction: float = option(0.05, "components with fewer faces than this fraction are removed",
                                           ge=0, le=1)
    tolerance: float = option(0.15, "remeshing: accepted miss of the target vertex count (fraction)", gt=0, lt=1)
    iterations: int = option(5, "isotropic remeshing iterations", ge=1)


#: The matching methods (:mod:`scanmatch.baselines` has all but fspm, the matcher's own).
MATCH_METHODS = ("fspm", "fspm-p2p", "pfm", "jad", "fmap")


@dataclass
class MatchOptions:
    """Every knob of :func:`scanmatch.matching.match_partial` (defaults measured on SHREC'16 partial)."""

    method: str = option("fspm", "fspm (part-to-full, eq. 14), fspm-p2p (part-to-part, eq. 16), pfm (partial "
                                 "functional maps), jad (joint diagonalisation, eq. 8), fmap (eq. 5 + ZoomOut)",
                         choices=MATCH_METHODS)
    k: int = option(50, "eigenbasis size", ge=5, le=300)
    laplacian: str = option("cotangent", "cotangent, or robust (tufted Laplacian for non-manifold meshes)",
                            choices=("cotangent", "robust"))
    rank_rule: str = option("area", "rank of the partial map: area ratio x k, eigenvalues below the full "
                                    "shape's largest, or full k", choices=("area", "eigenvalues", "full"))
    rank_cap: float = option(0.9, "rank at most this fraction of k (the area ratio may exceed 1)", gt=0, le=1)
    shot_radius: float | None = option(None, "SHOT radius relative to sqrt(full area) (None: from the area "
                                             "and the mesh resolution)", gt=0)
    mu: float = option(1.0, "weight of the descriptor data term", gt=0)
    max_iter: int = option(150, "MADMM iterations of the descriptor solve", ge=1)
    inner_iter: int = option(4, "manifold steps per MADMM iteration", ge=1)
    starts: int = option(6, "solver starts, one candidate each: the descriptor fit, then seeded random "
                            "points (see pick and agreement; fspm-p2p: the same starts of the second shape's "
                            "transform, every one solved and refined, at the rank the descriptor start chose)",
                         ge=1)
    coarse_ks: tuple[int, ...] = option((), "also start every seed from these coarse basis sizes, refined and "
                                            "lifted to k (a size >= k adds nothing)", ge=2, cli="--coarse-k")
    coarse_rounds: int = option(2, "refinement rounds of coarse candidates before they are lifted to k", ge=0)
    refine_rounds: int = option(5, "refinement rounds (matched anchors -> heat kernels -> re-solve)", ge=0)
    refine_iter: int = option(15, "MADMM iterations per refinement round", ge=1)
    refine_fraction: float = option(0.1, "refinement anchors: this fraction of the part's vertices", gt=0, le=1)
    refine_max_anchors: int = option(1000, "at most this many anchors, so refinement cost does not grow with "
                                           "the mesh", ge=1)
    refine_keep: float = option(0.9, "anchors kept per round: the best-matched fraction", gt=0, le=1)
    refine_orientation: bool = option(False, "the orientation term in the refinement rounds too")
    zoom_k: int = option(200, "final map: ZoomOut along the slanted diagonal from the winner's map up to this many "
                              "full-shape eigenfunctions (rank / k part functions for each, from a larger basis of the "
                              "part's own where it needs more than k), so a part's map is not limited to its "
                              "r-dimensional embedding (fspm-p2p: the area ratio of first-shape functions for each, "
                              "fitted on its round-trip-consistent vertices) (0 = off: the winner's map at k; a "
                              "match from a given map, such as a sequence's warm start, keeps its map at k)",
                      ge=0, le=500)
    heat_time: float = option(3.0, "heat-kernel time in units of 1 / (largest full eigenvalue)", gt=0)
    agreement: float = option(0.05, "objective and distortion picks: starts beyond two only if the first two maps "
                                    "differ by more (mean distance, units of sqrt(full area); 0 = every start)",
                              ge=0)
    further_distortion: float = option(0.05, "distortion pick: starts beyond two also when the first two maps' "
                                             "lowest geodesic distortion is above this (units of sqrt(full area))",
                                       ge=0)
    distorted_starts: int = option(6, "distortion pick: this many more starts when every candidate's map is still "
                                      "distorted by more than further_distortion (no start found the right basin; "
                                      "0 = none)", ge=0)
    pick: str = option("distortion", "the winning candidate: lowest geodesic distortion of its map (see "
                                     "confidence), lowest eq. 14 objective, or consensus (the medoid map; needs 3+ "
                                     "candidates); fspm-p2p: the distortion on the first shape's "
                                     "round-trip-consistent vertices, the eq. 16 objective",
                       choices=("distortion", "objective", "consensus"))
    orientation_weight: float = option(2.0, "weight of the orientation-preserving term (0 = off)", ge=0)
    orientation_functions: int = option(8, "descriptor directions the orientation term uses", ge=1)
    seed: int = option(0, "seed of the random starts")
    pfm_k: int = option(90, "pfm: eigenbasis size (its released code's 90)", ge=5, le=300)
    pfm_alternations: int = option(6, "pfm: alternations of the map and part steps (its released code's 6)",
                                   ge=1)
    p2p_rank_sweep: tuple[float, ...] = option((), "fspm-p2p: also solve at these multiples of the area-ratio "
                                                   "rank and keep the lowest objective per basis function "
                                                   "(empty: the area-ratio rank alone)", gt=0)
    p2p_refine_rounds: int = option(10, "fspm-p2p: refinement rounds (both bases move, so from the descriptor "
                                        "solve it takes more rounds to settle than fspm's)", ge=0)
    working_copies: bool = option(True, "fspm: a pair with a shape of twice the vertices of a mesh spaced at the "
                                        "SHOT radius / 4 or more (a full shape beyond about 20,000 at the default "
                                        "radius) is matched on copies decimated to that spacing and the map carried "
                                        "back to every vertex, so a dense pair costs about what one at that density "
                                        "does", cli="--no-working-copies")
    assess: bool = option(True, "measure how sure the map is (geodesic distortion, orientation) and flag a map "
                                "that is probably wrong", cli="--no-assess")
    cache: bool = option(True, "read and write the eigenbasis cache", cli="--no-cache")
    cache_dir: str | None = option(None, "eigenbasis cache folder (None: the user cache folder)", cli="")
    allow_disconnected: bool = option(False, "accept meshes with several components (each gets its own "
                                             "spectrum)")
    workers: int = option(1, "processes per match: 1, or 2 (a forked child prepares half of the shapes and "
                             "solves the further starts); 0 = 2 on a multi-core machine unless this is a batch "
                             "worker", ge=0, le=2)

    def validate(self) -> None:
        """Raise :class:`InputError` naming the first option outside its range."""
        check_options(self)


@dataclass
class ExportOptions:
    """The files written for every scan (:func:`scanmatch.export.export_results`)."""

    colored_ply: bool = option(True, "mesh_colored.ply + template_colored.ply: same colour = same point")
    corr: bool = option(False, "also write mesh_to_template.corr (SHREC'16 format)")
    textured: bool = option(True, "mesh_textured.obj + .mtl + .png: the scan mesh wearing the template's texture "
                                  "through the map")
    texture_size: int = option(1024, "side in texels of the texture generated for a template without one (an "
                                     "xatlas atlas painted with the correspondence colours and grid lines)",
                               ge=64, le=8192)
    scan_colors: bool = option(True, "when the scan has per-point RGB: bake it into the template's texture space "
                                     "(template_scan_colors.png, unseen texels transparent, and a mask)")
    # On by default: a picture is what a person checks first, and it costs about a second.
    contact_sheet: bool = option(True, "write contact_sheet.png: scan and template side by side, front and back, "
                                       "corresponding points in the same colour")


@dataclass
class OnScanOptions:
    """The template placed on the scan (:func:`scanmatch.tracking.template_on_scan`)."""

    smoothness: float = option(10.0, "smoothness weight of the template's displacement field onto the scan "
                                     "(dimensionless; 1 smooths over about one ring of template vertices)", gt=0)
    coverage_radius: float = option(3.0, "a template vertex is visible when inlier matches land within this many "
                                         "scan edge lengths of it on the template", gt=0)
    surface_tolerance: float = option(1.5, "... and its displaced position lies within this many scan edge "
                                           "lengths of the scan's surface", gt=0)
    rounds: int = option(3, "reweighting rounds of the robust fit (matches no smooth motion explains count less)",
                         ge=0)
    closest_rounds: int = option(2, "then refits to the placed template's closest points on the scan (of the "
                                    "template vertices placed nearest to a scan vertex): fills the template regions "
                                    "a many-to-one map leaves without matches although the scan covers them "
                                    "(0 = never)", ge=0)
    read_back: bool = option(True, "the map delivered is read back from the placed template: each scan vertex "
                                   "takes the nearest visible placed template vertex that faces its way (the smooth "
                                   "placement averages out the matcher's local slips); false: the matcher's own map")


@dataclass
class SequenceOptions:
    """Tracking over a sequence of scans (:mod:`scanmatch.sequence`)."""

    start: str = option("warm", "warm: frame t starts from frame t-1's map carried over by the small motion "
                                "between frames (cold for the first frame); cold: every frame solved alone",
                        choices=("warm", "cold"))
    resolve_gap: float = option(0.05, "a warm frame whose map moves farther than this from the carried map (mean, "
                                      "units of sqrt(template area)), or is flagged, is also solved cold; when "
                                      "the two maps differ by more than this, the more confident one is kept",
                                gt=0)
    audit_every: int = option(10, "also solve frame 1 and every n-th frame cold, to catch a wrong map the warm "
                                  "start would carry on (0 = never)", ge=0)
    workers: int = option(0, "processes: 2 = the next frames are reconstructed (clean to remesh) in a second "
                             "process while this one matches and exports; 1 = all in this one; 0 = 2 when this "
                             "process may use two CPUs and is not a batch worker (the process is spawned: a "
                             "script calling run_sequence needs the if __name__ == '__main__' guard)",
                      ge=0, le=2)
    pc2: bool = option(True, "write tracks.pc2 (Blender's Mesh Cache modifier) and template_tracked.ply")
    # On by default: what a person looks at first; the video costs about a second per frame.
    video: bool = option(True, "write tracks.mp4: the tracked template next to each frame's scan")
    viewer: bool = option(True, "write view.html: the sequence in a browser (orbit, pick a point, step frames)")
    contact_sheet: bool = option(True, "write contact_sheet.png of the least sure frame (lowest confidence score; "
                                       "frames get none each unless export.contact_sheet is set)")


#: The commands (``scanmatch match``, ``run``, ``bench``) own their process, so
#: they may fork a helper onto the second core; a library call must not unless
#: asked (forking once BLAS, OpenMP or Open3D threads run is unsafe).
COMMAND_DEFAULTS: dict[str, Any] = {"workers": 0}

#: The scan pipeline's matcher differs from ``scanmatch match``'s (whose
#: defaults fit SHREC'16's clean meshes): a reconstructed scan against a
#: template of another pose starts farther from its solution, so its
#: descriptor solves and refinement rounds run longer; every seed also starts
#: from a coarse basis, whose maps are smoother and rarely tear limbs apart;
#: the winner is the candidate the others agree with, because the objective
#: alone picks mirrored maps too often on bodies; and the orientation term
#: stays on in refinement so that the rounds cannot undo the left/right
#: choice of the descriptor solve. The final map gets the ZoomOut ``match``
#: has (``zoom_k``; shorter for sequences: :data:`SEQUENCE_MATCH_DEFAULTS`).
PIPELINE_MATCH_DEFAULTS: dict[str, Any] = {
    **COMMAND_DEFAULTS,
    "max_iter": 300,
    "refine_iter": 60,
    "coarse_ks": (30,),
    "starts": 3,  # x 2 basis sizes: six candidates for the medoid (measured so; match's six are for its own pick)
    "pick": "consensus",
    "refine_orientation": True,
}


#: A sequence's frames (``inputs.frames``) differ from single scans in their cleaning: a dense frame
#: is thinned first, which cuts its reconstruction time by about half. Safe where the map starts from
#: the previous frame's (a warm frame picks no basin, and a wrong one shows as a gap from the map
#: carried over, not only in the flag); single scans keep every point, because on FAUST a thinned
#: scan's cold solve turned a good map wrong and wrong maps lost their flag (docs/design.md,
#: "Thinning sequence frames"). Applied by :func:`scanmatch.sequence.sequence_config` to the keys a
#: pipeline does not set itself.
SEQUENCE_CLEAN_DEFAULTS: dict[str, Any] = {"max_points": 60_000}
#: ... in their matcher: a shorter ZoomOut of the final map (warm frames too:
#: :func:`scanmatch.matching.match_from_map`). It sharpens a warm map that slid along a limb the way
#: it sharpens a cold one, and both directions then compare at one resolution; the scan's larger basis
#: of a full ZoomOut would cost more than the per-frame budget allows (docs/benchmarks.md, "ZoomOut
#: in sequences").
SEQUENCE_MATCH_DEFAULTS: dict[str, Any] = {"zoom_k": 100}
#: ... and in their export: no contact sheet per frame (about a second each). The sequence draws one
#: of its least sure frame (``sequence.contact_sheet``) beside its video and viewer.
SEQUENCE_EXPORT_DEFAULTS: dict[str, Any] = {"contact_sheet": False}


#: Where a batch's scans run (the pipeline's ``run.executor``).
EXECUTORS = ("local", "dask")
#: The help of the pipeline's ``run`` keys that ``scanmatch run`` also takes as flags (``--executor``,
#: ``--scheduler``): here, with no pydantic, so that parsing the command line stays fast.
RUN_KEY_HELP = {
    "executor": "where a batch's scans run: local worker processes, or a Dask cluster",
    "scheduler": "dask: the address of a running scheduler (tcp://host:8786) or its scheduler file (.json); "
                 "unset: a LocalCluster of `jobs` worker processes, or run.cluster",
    "worker_scans": "local: a worker process is replaced by a fresh one after this many scans, so a long "
                    "batch's memory stays bounded (0 = never; Python 3.11+); on Dask, the cluster's worker "
                    "lifetime options do this",
}


def option_fields(cls: type) -> list[tuple[dataclasses.Field, Any]]:
    """The fields of an options class with their resolved type hints."""
    hints = typing.get_type_hints(cls)
    return [(f, hints[f.name]) for f in dataclasses.fields(cls)]


def defaults(cls: type, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """Every option of ``cls`` and its default (``overrides`` applied)."""
    values = {f.name: f.default for f in dataclasses.fields(cls)}
    values.update(overrides or {})
    return values


def _is_number(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def check_value(name: str, value: Any, meta: dict, hint: Any) -> None:
    """Raise :class:`InputError` when ``value`` is not a valid ``name`` (its type, range or choices)."""
    args = typing.get_args(hint)
    if value is None:
        if type(None) in args:
            return
        raise InputError(f"{name} must be set, got None")
    base = next((a for a in args if a is not type(None)), hint) if args and type(None) in args else hint
    origin = typing.get_origin(base)
    if origin is tuple:
        if not isinstance(value, (tuple, list)):
            raise InputError(f"{name} must be a list, got {value!r}")
        item_type = typing.get_args(base)[0]
        for item in value:
            check_value(name, item, meta, item_type)
        return
    if base is bool:
        if not isinstance(value, bool):
            raise InputError(f"{name} must be true or false, got {value!r}")
        return
    if base is int:
        if not isinstance(value, numbers.Integral) or isinstance(value, bool):
            raise InputError(f"{name} must be a whole number, got {value!r}")
    elif base is float:
        if not _is_number(value) or not math.isfinite(value):
            raise InputError(f"{name} must be a finite number, got {value!r}")
    elif base is str:
        if not isinstance(value, str):
            raise InputError(f"{name} must be a string, got {value!r}")
    if meta.get("choices") and value not in meta["choices"]:
        raise InputError(f"{name} must be one of {', '.join(meta['choices'])}; got {value!r}")
    for key, holds, word in (("ge", lambda v, b: v >= b, ">="), ("gt", lambda v, b: v > b, ">"),
                             ("le", lambda v, b: v <= b, "<="), ("lt", lambda v, b: v < b, "<")):
        bound = meta.get(key)
        if bound is not None and not holds(value, bound):
            raise InputError(f"{name} must be {word} {bound}, got {value!r}")


def check_options(options: Any) -> None:
    """Validate every field of an options dataclass against its metadata.

    Raises:
        InputError: naming the first option outside its type, range or choices.
    """
    for f, hint in option_fields(type(options)):
        check_value(f.name, getattr(options, f.name), f.metadata, hint)
