"""The staged pipeline engine: raw scan -> clean mesh -> dense map to a template.

Each stage is a thin adapter over a pure function (``reconstruction``,
``matching``, ``export``). A stage's output is stored under
``OUT/.stages/<stage>-<key>.npz`` where the key hashes the stage's
parameters, its upstream key and the code version: a rerun skips finished
stages, a killed run resumes where it stopped, and since every file is
written to a temporary name and renamed, no stage leaves half a file.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import glob
import hashlib
import inspect
import json
import logging
import os
import re
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import __version__, io
from .config import PipelineConfig, apply_overrides, load_pipeline, validate_config
from .errors import InputError, ScanmatchError
from .matching import PART_AREA_BOUNDS, PreparedShape
from .mesh import Mesh, check_coordinate_range
from .tracking import TemplateOnScan

STAGES = ("load", "clean", "normals", "reconstruct", "remesh", "match", "export")
log = logging.getLogger("scanmatch.pipeline")


def file_digest(path: Path) -> str:
    """sha1 of a file's bytes (inputs are keyed by content, not by name).

    Remembered per process by path, size and modification time: a batch
    asks for the template's digest once per scan, and an edited file
    changes its size or time.
    """
    stat = Path(path).stat()
    return _file_digest(str(Path(path).resolve()), stat.st_size, stat.st_mtime_ns)


@functools.lru_cache(maxsize=64)
def _file_digest(path: str, size: int, mtime_ns: int) -> str:
    del size, mtime_ns  # part of the cache key only
    h = hashlib.sha1()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def resolve_scans(spec: str | list[str] | None) -> list[Path]:
    """Scan paths from a path, a glob, a list of paths, or ``@listfile``."""
    if spec is None:
        raise InputError("inputs.scan is not set (use --set inputs.scan=PATH)")
    items = spec if isinstance(spec, list) else [spec]
    paths: list[Path] = []
    for item in items:
        item = str(item)
        if item.startswith("@"):
            list_file = Path(item[1:])
            if not list_file.is_file():
                raise InputError(f"{list_file}: scan list file not found")
            base = list_file.parent
            try:
                text = list_file.read_text(encoding="utf-8")
            except UnicodeDecodeError as exc:
                raise InputError(f"{list_file}: scan list is not UTF-8 text ({exc.reason} at byte {exc.start})") \
                    from None
            for line in text.splitlines():
                line = line.strip()
                if line and not line.startswith("#"):
                    p = Path(line)
                    paths.append(p if p.is_absolute() else base / p)
        elif any(ch in item for ch in "*?[") and not Path(item).is_file():  # an existing name is taken as it is
            matched = sorted(glob.glob(item))
            if not matched:
                raise InputError(f"inputs.scan: glob {item!r} matches no file")
            paths.extend(Path(m) for m in matched)
        else:
            paths.append(Path(item))
    for p in paths:
        if not p.is_file():
            raise InputError(f"inputs.scan: {p}: no such file")
    seen: dict[Path, Path] = {}
    for p in paths:
        if p.resolve() in seen:
            raise InputError(f"inputs.scan: {p} is listed twice (also as {seen[p.resolve()]})")
        seen[p.resolve()] = p
    return paths


_UNSAFE_NAME_CHARACTERS = re.compile(r"[^A-Za-z0-9._+-]")


def _safe_part(name: str) -> str:
    """One path component as a folder name that stays where it is put.

    Characters other than letters, digits and ``._+-`` become ``_``; a name
    starting with a dot (``.``, ``..``, ``...``, hidden names) gets a ``_``
    in front, so it can neither climb out of its parent nor hide.
    """
    name = _UNSAFE_NAME_CHARACTERS.sub("_", name) or "_"
    return "_" + name if name.startswith(".") else name


def scan_output_dirs(scans: list[Path], out: Path) -> list[Path]:
    """The output folder of each scan: ``out`` for one scan; in a batch, ``out/<path relative
    to the scans' common folder, without its extension>``, every part made safe.

    ``subjA/0001.ply`` and ``subjB/0001.ply`` get ``out/subjA/0001`` and
    ``out/subjB/0001``; names that collide once made safe get ``-2``, ``-3``
    in input order. Every folder is checked to lie inside ``out``.
    """
    if len(scans) == 1:
        return [out]
    absolute = [p.resolve() for p in scans]
    root = Path(os.path.commonpath([str(p.parent) for p in absolute]))
    targets, taken = [], set()
    for path in absolute:
        relative = path.relative_to(root)
        parts = [*relative.parts[:-1], relative.name[: -len(relative.suffix)] if relative.suffix else relative.name]
        target = out.joinpath(*[_safe_part(part) for part in parts])
        unique, n = target, 1
        while str(unique).casefold() in taken:  # case-insensitive file systems collide too
            n += 1
            unique = target.with_name(f"{target.name}-{n}")
        taken.add(str(unique).casefold())
        if not unique.resolve().is_relative_to(out.resolve()):
            raise InputError(f"inputs.scan: {path} would be written outside {out}")
        targets.append(unique)
    return targets


@dataclass
class StageRecord:
    """What the report says about one stage."""

    name: str
    key: str
    cached: bool
    seconds: float
    figures: dict = field(default_factory=dict)


class StageStore:
    """Content-addressed stage outputs in ``root/.stages``."""

    def __init__(self, root: Path):
        self.dir = root / ".stages"

    def path(self, stage: str, key: str) -> Path:
        return self.dir / f"{stage}-{key[:16]}.npz"

    def load(self, stage: str, key: str) -> tuple[dict, dict] | None:
        from .stage_cache import read_entry

        path = self.path(stage, key)
        if not path.exists():
            return None
        try:
            return read_entry(path)
        except Exception:  # unreadable: recompute rather than trust it
            return None

    def figures(self, stage: str, key: str) -> dict | None:
        """A stored stage's figures, its arrays left on disk (None when it is not stored)."""
        from .stage_cache import read_figures

        path = self.path(stage, key)
        return read_figures(path) if path.exists() else None

    def save(self, stage: str, key: str, arrays: dict, figures: dict) -> None:
        """Store a stage's output, compressed (:mod:`scanmatch.stage_cache`; some stages are not stored)."""
        from .stage_cache import UNSTORED_STAGES, write_entry

        if stage in UNSTORED_STAGES:
            return
        self.dir.mkdir(parents=True, exist_ok=True)
        with io.atomic_write(self.path(stage, key), "wb") as fh:
            write_entry(fh, arrays, json.dumps(figures, default=_json_default))


def _json_default(obj):
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(type(obj).__name__)


# The modules each stage runs (their package imports are followed): editing
# the matcher must not throw away finished reconstructions, which are the
# slow and not bit-reproducible part of a run.
_STAGE_ROOTS = {
    "load": ("io",),
    "clean": ("reconstruction",),
    "normals": ("reconstruction",),
    "reconstruct": ("reconstruction",),
    "remesh": ("reconstruction",),
    "match": ("matching", "mirrors"),
}
_CODE_VERSIONS: dict[str, str] = {}
# ``from .x import a, b`` or ``from .x import (a,\n b)``; ``from . import a as b, c``.
_RELATIVE_IMPORT = re.compile(r"^[ \t]*from \.(\w*) import (?:\(([^)]*)\)|([\w, \t]+))", re.MULTILINE)


def _module_closure(roots: tuple[str, ...]) -> list[str]:
    """The package modules ``roots`` import, directly or not (sorted, roots included)."""
    package = Path(__file__).resolve().parent
    seen: set[str] = set()
    todo = list(roots)
    while todo:
        name = todo.pop()
        if name in seen or not (package / f"{name}.py").exists():
            continue
        seen.add(name)
        for module, wrapped, plain in _RELATIVE_IMPORT.findall((package / f"{name}.py").read_text()):
            names = wrapped or plain
            # ``from . import a as b, c``: the module names are the first word of each item.
            todo.extend([module] if module else [n.split()[0] for n in names.split(",") if n.strip()])
    return sorted(seen)


def code_version(stage: str | None = None) -> str:
    """Package version plus a hash of the source a stage runs (all of the package when None).

    The stage's adapter function is hashed too, so an edit to one adapter
    invalidates only that stage and those downstream of it.
    """
    key = stage or ""
    if key not in _CODE_VERSIONS:
        h = hashlib.sha1(__version__.encode())
        package = Path(__file__).resolve().parent
        if stage is None:
            sources = sorted(package.glob("*.py"))
        else:
            sources = [package / f"{m}.py" for m in _module_closure(_STAGE_ROOTS[stage])]
            h.update(inspect.getsource(globals()[f"_stage_{stage}"]).encode())
        for src in sources:
            h.update(src.name.encode())
            h.update(src.read_bytes())
        _CODE_VERSIONS[key] = f"{__version__}+{h.hexdigest()[:12]}"
    return _CODE_VERSIONS[key]


def _stage_key(stage: str, params: dict, upstream: str) -> str:
    text = json.dumps({"stage": stage, "params": params, "upstream": upstream, "version": code_version(stage)},
                      sort_keys=True, default=str)
    return hashlib.sha1(text.encode()).hexdigest()


# ----------------------------------------------------------------- stage adapters
# Each takes the upstream arrays and the section's parameters, returns
# (arrays, figures). They hold no logic beyond unpacking and naming.

def _stage_load(scan_path: Path, scale: float = 1.0) -> tuple[dict, dict]:
    """The scan's points (times ``scale``: declared units), normals and faces when it has them."""
    mesh = io.read_mesh(scan_path)
    if mesh.n_vertices == 0:
        raise InputError(f"load: {scan_path} holds no points")
    check_coordinate_range(mesh.vertices, str(scan_path))
    arrays = {"points": mesh.vertices * scale if scale != 1.0 else mesh.vertices}
    if "normals" in mesh.extras:
        arrays["normals"] = np.asarray(mesh.extras["normals"], dtype=np.float64)
    if "colors" in mesh.extras:  # the scanner's RGB, baked into the template's texture at export
        arrays["colors"] = np.asarray(mesh.extras["colors"], dtype=np.float64)
    if mesh.n_faces:
        arrays["faces"] = mesh.faces
    figures = {"points": mesh.n_vertices, "faces": mesh.n_faces, "has_normals": "normals" in mesh.extras,
               "has_colors": "colors" in mesh.extras, "scale": scale}
    return arrays, figures


#: A scan mesh is used as a surface when at most this fraction of its edges is non-manifold ...
MAX_NON_MANIFOLD_EDGE_FRACTION = 0.01
#: ... and at least this fraction of its vertices lies on faces (else it is a point cloud with a few faces) ...
MIN_REFERENCED_FRACTION = 0.9
#: ... and at most this fraction of its edges borders a single face: a scanner's mesh is open only along its
#: holes and silhouettes, a triangle soup almost everywhere.
MAX_BOUNDARY_EDGE_FRACTION = 0.2


def _surface_mesh_problem(points: np.ndarray, faces: np.ndarray) -> str | None:
    """Why a scan's own faces cannot serve as its surface, or None when they can.

    The checks are those that would make repairing and remeshing it worse than
    rebuilding it from the points: too few faces for the points, many
    non-manifold edges (a triangle soup), non-finite or zero-area geometry.
    """
    from .mesh import face_areas, unique_edges

    if len(faces) < 100:
        return f"only {len(faces)} faces"
    used = np.zeros(len(points), dtype=bool)
    used[faces.ravel()] = True
    if used.mean() < MIN_REFERENCED_FRACTION:
        return f"only {used.mean():.0%} of the points are on faces"
    if not np.isfinite(points[used]).all():
        return "vertices with NaN or infinite coordinates"
    if not face_areas(points, faces).sum() > 0:
        return "zero surface area"
    _, _, counts = unique_edges(faces)
    non_manifold = float((counts > 2).mean())
    if non_manifold > MAX_NON_MANIFOLD_EDGE_FRACTION:
        return f"{non_manifold:.1%} of the edges are non-manifold"
    open_edges = float((counts == 1).mean())
    if open_edges > MAX_BOUNDARY_EDGE_FRACTION:
        return f"{open_edges:.0%} of the edges are on no second face (a triangle soup)"
    return None


def _stage_clean_mesh(load: dict) -> tuple[dict, dict]:
    """The clean stage of a scan used as its own surface: every vertex on a face is kept (the
    repair stage removes small pieces and closes holes); vertices on no face are left unmatched
    like outliers."""
    points, faces = load["points"], load["faces"]
    used = np.zeros(len(points), dtype=bool)
    used[faces.ravel()] = True
    kept = np.flatnonzero(used)
    position = -np.ones(len(points), dtype=np.int64)
    position[kept] = np.arange(len(kept))
    return ({"kept_index": kept, "merged_into": position},
            {"kept": int(len(kept)), "removed_unreferenced": int(len(points) - len(kept))})


def _stage_surface_from_faces(load: dict, clean: dict) -> tuple[dict, dict]:
    """The reconstruct stage of a scan used as its own surface: its faces on the kept vertices."""
    vertices = load["points"][clean["kept_index"]]
    return {"vertices": vertices, "faces": clean["merged_into"][load["faces"]]}, {"path": "input mesh"}


def _stage_clean(up: dict, params: dict) -> tuple[dict, dict]:
    from .reconstruction import clean_points, noise_estimate

    kept, figures = clean_points(up["points"], up.get("normals"), **params)
    points = up["points"][kept["kept_index"]]
    # The surface test at the smallest neighbourhood that is wider than the noise (a noisy
    # layer looks like a volume from closer up); a volume of noise looks like one at every size.
    shape = noise_estimate(points)
    variation = shape["variation"]
    figures["surface_variation"] = round(variation, 4)
    figures["surface_variation_k"] = shape["variation_k"]
    if variation > 0.15:  # scans score ~0.05 (noise), points filling a volume ~0.3
        raise InputError(f"the kept points do not lie on a surface (median local surface variation "
                         f"{variation:.2f} at the best neighbourhood size tried, {shape['variation_k']} points; "
                         f"expected < 0.15): is the input all outliers?")
    figures["principal_extent_ratios"] = _check_surface_extent(points)
    arrays = {"kept_index": kept["kept_index"], "merged_into": kept["merged_into"]}
    return arrays, figures


#: A scan whose points spread less than this, relative to their largest spread, along the second or
#: third principal axis is a line or a plane, not a body surface (a single depth view of a body spans
#: a good fraction of its width in depth; a straight wall or a thin stick does not).
MIN_EXTENT_RATIO = 0.02


def _check_surface_extent(points: np.ndarray) -> list[float]:
    """The (2,) spreads along the 2nd and 3rd principal axes over the 1st; refuses a line or a plane."""
    centred = points - points.mean(axis=0)
    spread = np.sqrt(np.maximum(np.linalg.eigvalsh(centred.T @ centred / max(1, len(points)))[::-1], 0.0))
    ratios = spread[1:] / spread[0] if spread[0] > 0 else np.zeros(2)
    if ratios[0] < MIN_EXTENT_RATIO:
        raise InputError(f"the kept points lie along a line (spread across it {ratios[0]:.2g} of the length): "
                         f"not a scanned surface")
    if ratios[1] < MIN_EXTENT_RATIO:
        raise InputError(f"the kept points lie in a plane (thickness {ratios[1]:.2g} of the extent): "
                         f"not a body surface")
    return [round(float(r), 4) for r in ratios]


def _stage_normals(load: dict, clean: dict, params: dict) -> tuple[dict, dict]:
    from .reconstruction import estimate_normals

    idx = clean["kept_index"]
    given = load.get("normals")
    normals, figures = estimate_normals(load["points"][idx], None if given is None else given[idx], **params)
    return {"normals": normals}, figures


def _stage_reconstruct(points: np.ndarray, normals: np.ndarray, params: dict, why: str) -> tuple[dict, dict]:
    """A surface through the cleaned points (``why``: the reason the scan's own faces were not used)."""
    from .reconstruction import reconstruct_mesh, topology_report

    mesh, figures = reconstruct_mesh(points, normals, **params)
    figures["path"] = f"points ({why})"
    figures["topology"] = topology_report(mesh)
    return {"vertices": mesh.vertices, "faces": mesh.faces}, figures


def _stage_remesh(up: dict, params: dict) -> tuple[dict, dict]:
    from .reconstruction import repair_and_remesh, topology_report

    mesh, figures = repair_and_remesh(Mesh(up["vertices"], up["faces"], name="reconstructed"), **params)
    figures["topology"] = topology_report(mesh)
    return {"vertices": mesh.vertices, "faces": mesh.faces}, figures


def _stage_match(up: dict, template: Mesh, symmetry: np.ndarray | None, params: dict,
                 prepared_template: PreparedShape | None = None,
                 start_map: np.ndarray | None = None) -> tuple[dict, dict]:
    """The match stage; ``prepared_template``: the template prepared once (a sequence passes it),
    ``start_map``: a (v,) map to warm-start from (tracking) instead of the solver's starts."""
    from .matching import MatchOptions, match_from_map, match_partial
    from .mirrors import finish_match
    from .template_cache import prepare_template

    params = dict(params)
    orientation = params.pop("orientation")
    shared_frame = params.pop("shared_frame")
    limb_swaps = params.pop("limb_swaps")  # MatchConfig: the one definition of these defaults
    options = MatchOptions(**params)
    mesh = Mesh(up["vertices"], up["faces"], name="mesh.ply")
    # The template's side is prepared once per process and on disk (every scan of a batch shares it).
    if prepared_template is None:
        prepared_template = prepare_template(template, options).shape
    # The map is judged once it is final, after the mirror handling below.
    unassessed = dataclasses.replace(options, assess=False)
    if start_map is None:
        result = match_partial(mesh, template, unassessed, prepared_full=prepared_template)
    else:
        result = match_from_map(mesh, prepared_template, start_map, unassessed)
    figures = result.report()
    figures["start"] = "cold" if start_map is None else "warm"
    match, extra, assessment = finish_match(result, symmetry if orientation == "auto" else None, options,
                                            shared_frame=shared_frame, limb_swaps=limb_swaps)
    figures.update(extra)
    arrays = {"map": match}
    if assessment is not None:
        figures["confidence"] = assessment.report()
        arrays["confidence"] = assessment.vertex_confidence
    return arrays, figures


# ----------------------------------------------------------------- runner

@dataclass
class ScanJob:
    """One scan through the whole pipeline."""

    config: PipelineConfig
    scan: Path
    out: Path
    force: set[str] = field(default_factory=set)
    fingerprint: str = ""  # what the outputs depend on (scanmatch.batch.job_fingerprint): a rerun's test


#: Scan extent / template extent outside these bounds means different units (mm against m is 1000):
#: the square roots of the matcher's area bounds, so a scan that passes here is not refused there.
UNIT_RATIO_BOUNDS = tuple(float(np.sqrt(b)) for b in PART_AREA_BOUNDS)


def _robust_extent(points: np.ndarray) -> float:
    """Diagonal of the 1st-99th percentile box: stray points left after cleaning do not count."""
    low, high = np.percentile(points, [1, 99], axis=0)
    return float(np.linalg.norm(high - low))


def _check_common_units(points: np.ndarray, template: Mesh) -> None:
    """Fail when the cleaned scan and the template cannot be in the same units.

    The matcher takes both in one unit (the template's area sets it), so a
    scan in millimetres against a template in metres would give a garbage
    map without any error, after the costly stages. The bounds follow the
    matcher's own area bounds (:data:`~scanmatch.matching.PART_AREA_BOUNDS`).
    """
    ratio = _robust_extent(points) / _robust_extent(template.vertices)
    if not UNIT_RATIO_BOUNDS[0] <= ratio <= UNIT_RATIO_BOUNDS[1]:
        raise InputError(f"stage clean: the cleaned scan is {ratio:.3g} x the template's size across "
                         f"(accepted: {UNIT_RATIO_BOUNDS[0]:.3g}-{UNIT_RATIO_BOUNDS[1]:.3g}); scan and "
                         f"template must share units (millimetres against metres gives 1000), or declare them: "
                         f"inputs.scan_units and inputs.template_units")


def _template(config: PipelineConfig) -> tuple[Mesh, np.ndarray | None]:
    if not config.inputs.template:
        raise InputError("inputs.template is not set (use --set inputs.template=PATH)")
    template = io.read_mesh(config.inputs.template)
    symmetry = None
    if config.inputs.template_symmetry:
        symmetry = io.read_map(config.inputs.template_symmetry, n_expected=template.n_vertices,
                               n_target=template.n_vertices)
    return template, symmetry


@functools.lru_cache(maxsize=2)
def _cached_template_atlas(path: str, digest: str, texture_size: int):
    from .export import template_atlas

    del digest  # part of the cache key: an edited template file is read again
    return template_atlas(path, texture_size)


def _template_atlas(config: PipelineConfig):
    """The template's texture atlas, prepared once per process (a batch worker reuses it for every scan)."""
    path = Path(config.inputs.template)
    return _cached_template_atlas(str(path), file_digest(path), config.export.texture_size)


#: A cluster dropped by cleaning that holds more than this fraction of the points is warned about:
#: debris is small, a limb cut off by a gap in a sparse view is not.
DROPPED_CLUSTER_WARNING = 0.05


def scan_warnings(stages: dict[str, dict]) -> list[str]:
    """Things a user must know about a finished scan, one line each, from its stage figures."""
    warnings = []
    fractions = stages.get("clean", {}).get("dropped_cluster_fractions") or []
    sizes = stages.get("clean", {}).get("dropped_clusters") or []
    big = [(n, f) for n, f in zip(sizes, fractions) if f > DROPPED_CLUSTER_WARNING]
    if big:
        listed = ", ".join(f"{n} points ({f:.0%})" for n, f in big)
        warnings.append(f"cleaning dropped {len(big)} large cluster(s) apart from the body: {listed}; a limb "
                        f"separated by a gap in the scan? (clean.keep_largest: false keeps them)")
    return warnings


#: A detected template symmetry of lower quality is not used: the mirror test and the swap repair
#: would follow a wrong self-map (see :class:`scanmatch.symmetry.SymmetryResult`).
MIN_SYMMETRY_QUALITY = 0.3


def _detected_symmetry(config: PipelineConfig, template: Mesh) -> tuple[np.ndarray | None, dict]:
    """The template's left/right map when none is given: (map or None, figures for the report)."""
    if not config.inputs.detect_symmetry or config.match.orientation == "off":
        return None, {"source": "none"}
    from .mesh import validate_mesh
    from .symmetry import cached_symmetry

    try:
        validate_mesh(template)
    except InputError as exc:
        return None, {"source": "none", "why": str(exc)}
    found = cached_symmetry(template.vertices, template.faces)
    used = found.quality >= MIN_SYMMETRY_QUALITY
    figures = {"source": "detected" if used else "none", "quality": round(found.quality, 4), "method": found.method}
    if not used:
        figures["why"] = f"detected map's quality {found.quality:.2f} is below {MIN_SYMMETRY_QUALITY}"
    return (found.map if used else None), figures


@dataclass
class ScanMatch:
    """One scan matched to the template (:func:`match_scan`).

    Attributes:
        mesh: the cleaned, reconstructed and remeshed scan (v vertices).
        mesh_map: (v,) int64, the template vertex of each mesh vertex (read back from the template
            placed on the scan unless ``on_scan.read_back`` is off, as ``scanmatch run`` delivers it).
        scan_map: (p,) int64, the template vertex of each input point, -1 for
            a point discarded as an outlier.
        report: per-stage figures (the ``stages`` part of ``report.json``, ``template_on_scan`` included).
        confidence: (v,) float in [0, 1] per mesh vertex, how sure its match in ``mesh_map``
            is (None with ``match.assess`` off).
    """

    mesh: Mesh
    mesh_map: np.ndarray
    scan_map: np.ndarray
    report: dict
    confidence: np.ndarray | None = None

    @property
    def flagged(self) -> bool:
        """Whether the map is probably wrong (:func:`map_confidence` of ``report`` says why)."""
        return bool((map_confidence(self.report) or {}).get("flagged", False))


#: Runs one stage: (name, parameters, upstream key, compute) -> (arrays, key).
StageRunner = Callable[[str, dict, str, Callable[[], tuple[dict, dict]]], tuple[dict, str]]


#: A match stage in place of the default one: (remeshed arrays, match parameters) -> (arrays, figures).
MatchStage = Callable[[dict, dict], tuple[dict, dict]]


def _scan_stages(cfg: PipelineConfig, load: dict, load_key: str, template: Mesh, symmetry: np.ndarray | None,
                 template_key: str, stage: StageRunner, matcher: MatchStage | None = None,
                 matcher_key: str = "") -> tuple[dict, Mesh, dict]:
    """clean -> normals -> reconstruct -> remesh -> match, each through ``stage``.

    ``matcher`` replaces the match stage's computation (a sequence's warm start); ``matcher_key``
    names what it depends on beyond the parameters (the previous frame's map), for the stage cache.

    Returns the cleaning arrays (kept_index, merged_into), the scan mesh and
    the match arrays (``map``: its (v,) map to the template; ``confidence``:
    (v,) per-vertex confidence when assessed).
    """
    problem = "scan_faces is ignore" if cfg.inputs.scan_faces == "ignore" else \
        "a point cloud" if "faces" not in load else _surface_mesh_problem(load["points"], load["faces"])
    if problem is None:
        # A finished scanner mesh: rebuilding it from its vertices would only lose detail and open holes.
        clean, k_clean = stage("clean", {"path": "input mesh"}, load_key, lambda: _stage_clean_mesh(load))
        _check_common_units(load["points"][clean["kept_index"]], template)
        recon, k_recon = stage("reconstruct", {"path": "input mesh"}, k_clean,
                               lambda: _stage_surface_from_faces(load, clean))
    else:
        clean_params = cfg.clean.model_dump()
        clean, k_clean = stage("clean", clean_params, load_key, lambda: _stage_clean(load, clean_params))
        points = load["points"][clean["kept_index"]]
        _check_common_units(points, template)
        normal_params = cfg.normals.model_dump()
        normals, k_normals = stage("normals", normal_params, k_clean,
                                   lambda: _stage_normals(load, clean, normal_params))
        rec_params = cfg.reconstruct.model_dump()
        recon, k_recon = stage("reconstruct", rec_params, k_normals,
                               lambda: _stage_reconstruct(points, normals["normals"], rec_params, problem))
    remesh_params = cfg.remesh.model_dump()
    remeshed, k_remesh = stage("remesh", remesh_params, k_recon, lambda: _stage_remesh(recon, remesh_params))
    match_params = cfg.match.model_dump()
    match = matcher or (lambda up, params: _stage_match(up, template, symmetry, params))
    matched, _ = stage("match", {**match_params, "template": template_key, "matcher": matcher_key}, k_remesh,
                       lambda: match(remeshed, match_params))
    return clean, Mesh(remeshed["vertices"], remeshed["faces"], name="mesh"), matched


def match_scan(points: np.ndarray, template: Mesh, *, faces: np.ndarray | None = None,
               template_symmetry: np.ndarray | None = None,
               normals: np.ndarray | None = None, config: PipelineConfig | None = None,
               overrides: list[str] | None = None) -> ScanMatch:
    """The scan pipeline in memory: raw points in, the reconstructed mesh and its maps out.

    The same stages and defaults as ``scanmatch run`` (see
    :mod:`scanmatch.options`), without files or a stage cache. Runs in this
    process only, unless ``match.workers`` is set to 2 (or 0, automatic).

    Args:
        points: (p, 3) float raw scan points (a point cloud, or a mesh's vertices), in the
            template's units; non-finite rows are dropped as outliers.
        template: the full template mesh.
        faces: optional (m, 3) int faces when the scan is a mesh: a good surface
            mesh is repaired and remeshed instead of rebuilt (``inputs.scan_faces``).
        template_symmetry: optional (n,) int left/right self-map of the template
            (enables the mirror test and limb-swap repair).
        normals: optional (p, 3) scanner normals.
        config: pipeline configuration (default: the schema's defaults, with
            ``match.workers = 1``); ``inputs``, ``export`` and ``run`` are ignored.
        overrides: ``section.key=value`` strings applied on top (as ``--set``).

    Returns:
        :class:`ScanMatch`.

    Raises:
        InputError: bad arrays or options, or a stage that cannot go on (one line).
    """
    base = (config or PipelineConfig(match={"workers": 1})).model_dump()
    cfg = validate_config(apply_overrides(base, overrides or []), "match_scan")
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise InputError(f"points must be a non-empty (p, 3) array, got shape {points.shape}")
    points = points * cfg.inputs.scan_scale()
    figures: dict[str, dict] = {}
    if template_symmetry is None:
        template_symmetry, figures["template_symmetry"] = _detected_symmetry(cfg, template)
    else:
        template_symmetry = np.asarray(template_symmetry, dtype=np.int64)
        if template_symmetry.shape != (template.n_vertices,) or template_symmetry.min() < 0 or \
                template_symmetry.max() >= template.n_vertices:
            raise InputError(f"template_symmetry must hold one template vertex (0-{template.n_vertices - 1}) "
                             f"per template vertex")
        figures["template_symmetry"] = {"source": "given"}
    load = {"points": points}
    if normals is not None:
        load["normals"] = np.asarray(normals, dtype=np.float64)
    if faces is not None:
        faces = np.asarray(faces, dtype=np.int64)
        if faces.ndim != 2 or faces.shape[1] != 3 or (len(faces) and (faces.min() < 0 or faces.max() >= len(points))):
            raise InputError(f"faces must be an (m, 3) array of 0-based indices into the {len(points)} points")
        load["faces"] = faces

    def stage(name: str, params: dict, upstream: str, compute: Callable[[], tuple[dict, dict]]) -> tuple[dict, str]:
        try:
            arrays, figures[name] = compute()
        except ScanmatchError as exc:
            raise InputError(f"stage {name}: {exc}") from None
        return arrays, ""

    clean, mesh, matched = _scan_stages(cfg, load, "", template, template_symmetry, "", stage)
    from .export import scan_point_map

    delivered = _placed_and_read_back(cfg, mesh, template, matched)
    figures["template_on_scan"] = delivered.figures
    scan_map = scan_point_map(points, clean["kept_index"], clean["merged_into"], mesh.vertices, delivered.map)
    figures["warnings"] = scan_warnings(figures)
    return ScanMatch(mesh, delivered.map, scan_map, figures, delivered.confidence)


@dataclass
class DeliveredMap:
    """The map a scan gets, and how sure it is.

    Attributes:
        on_scan: the template placed on the scan mesh from the matcher's map.
        map: (v,) int64 the template vertex of each mesh vertex: read back from ``on_scan``, or the
            matcher's with ``on_scan.read_back`` off.
        confidence: (v,) float in [0, 1] per mesh vertex, of ``map`` (None with ``match.assess`` off).
        figures: the ``template_on_scan`` stage's figures; ``confidence`` among them when the read-back
            changed the map and it was judged again (the one :func:`map_confidence` reports).
    """

    on_scan: TemplateOnScan
    map: np.ndarray
    confidence: np.ndarray | None
    figures: dict


def _placed_and_read_back(cfg: PipelineConfig, mesh: Mesh, template: Mesh, matched: dict) -> DeliveredMap:
    """The template placed on the scan mesh from the match, and the map delivered from it.

    The confidence the matcher gave describes its own map; a read-back map is judged again (one
    :class:`~scanmatch.matching.MapJudge` pass), so that the per-vertex confidence, the score and
    the flag speak for the map the user gets.
    """
    from .matching import assess_match
    from .tracking import read_back_map, template_on_scan

    matcher_map, matcher_confidence = matched["map"], matched.get("confidence")
    on_scan = template_on_scan(mesh.vertices, mesh.faces, matcher_map, template.vertices, template.faces,
                               matcher_confidence, **cfg.on_scan.model_dump(exclude={"read_back"}))
    figures = on_scan.report()
    if not cfg.on_scan.read_back:
        return DeliveredMap(on_scan, matcher_map, matcher_confidence, figures)
    delivered = read_back_map(mesh.vertices, mesh.faces, on_scan, template.faces, matcher_map)
    changed = delivered != matcher_map
    figures["read_back_changed_fraction"] = round(float(changed.mean()), 4)
    if matcher_confidence is None or not changed.any():
        return DeliveredMap(on_scan, delivered, matcher_confidence, figures)
    assessment = assess_match(mesh, template, delivered)
    figures["confidence"] = assessment.report()
    return DeliveredMap(on_scan, delivered, assessment.vertex_confidence, figures)


def map_confidence(stages: dict) -> dict | None:
    """The confidence figures (score, flag, reasons) of the map a scan was given, from a report's
    ``stages``: the read-back map's when it was judged again, else the matcher's (None when the
    map was not assessed)."""
    confidence = stages.get("template_on_scan", {}).get("confidence") or stages.get("match", {}).get("confidence")
    return confidence if isinstance(confidence, dict) else None


@dataclass
class TemplateContext:
    """A run's template, read once: the mesh, its left/right map (given, detected or None),
    what the report says about that map, and the key of both for the stage cache."""

    mesh: Mesh
    symmetry: np.ndarray | None
    symmetry_figures: dict
    key: str


def template_context(cfg: PipelineConfig) -> TemplateContext:
    """The :class:`TemplateContext` of a configuration (reads the template, detects its symmetry).

    Kept per process for the last few templates, by the files' contents and
    the settings the symmetry depends on: a batch worker reads its template
    once, not once per scan. Callers must not modify the returned arrays.
    """
    if not cfg.inputs.template:
        raise InputError("inputs.template is not set (use --set inputs.template=PATH)")
    template_key = file_digest(Path(cfg.inputs.template))
    sym_file_key = file_digest(Path(cfg.inputs.template_symmetry)) if cfg.inputs.template_symmetry else ""
    return _template_context(cfg, (template_key, sym_file_key, cfg.inputs.template, cfg.inputs.template_symmetry,
                                   cfg.inputs.detect_symmetry, cfg.match.orientation))


_template_contexts: dict[tuple, TemplateContext] = {}


def _template_context(cfg: PipelineConfig, key: tuple) -> TemplateContext:
    context = _template_contexts.get(key)
    if context is None:
        template, symmetry = _template(cfg)
        template_key, sym_file_key = key[:2]
        if cfg.inputs.template_symmetry:
            sym_key, symmetry_figures = sym_file_key, {"source": "file"}
        else:
            symmetry, symmetry_figures = _detected_symmetry(cfg, template)
            sym_key = hashlib.sha1(symmetry.tobytes()).hexdigest() if symmetry is not None else ""
        context = TemplateContext(template, symmetry, symmetry_figures, f"{template_key}:{sym_key}")
        _template_contexts[key] = context
        while len(_template_contexts) > 2:
            _template_contexts.pop(next(iter(_template_contexts)))
    return context


@dataclass
class ScanOutputs:
    """What one finished scan hands to a caller beyond its report (a sequence's next frame).

    Attributes:
        mesh: the scan mesh (v vertices); map: (v,) int64 its template vertices (the map delivered:
        read back from ``on_scan`` unless ``on_scan.read_back`` is false); confidence: (v,) float or
        None, that map's (:class:`DeliveredMap`); on_scan: the template on the scan.
    """

    mesh: Mesh
    map: np.ndarray
    confidence: np.ndarray | None
    on_scan: TemplateOnScan


def run_scan(job: ScanJob, progress: Callable[[str], None] | None = None) -> dict:
    """Run every stage for one scan; returns the report (also written to OUT/report.json)."""
    return run_scan_outputs(job, progress)[0]


def run_scan_outputs(job: ScanJob, progress: Callable[[str], None] | None = None,
                     context: TemplateContext | None = None, matcher: MatchStage | None = None,
                     matcher_key: str = "") -> tuple[dict, ScanOutputs]:
    """:func:`run_scan`, also returning the scan's arrays; ``context``: the template read once
    (a sequence), ``matcher``/``matcher_key``: the match stage's replacement (see :func:`_scan_stages`)."""
    cfg, out = job.config, job.out
    out.mkdir(parents=True, exist_ok=True)
    store = StageStore(out)
    records: list[StageRecord] = []
    forced = False
    t_run = time.perf_counter()
    context = context or template_context(cfg)
    template, symmetry = context.mesh, context.symmetry
    if cfg.export.textured:  # a bad template texture fails now, not after the costly stages
        _template_atlas(cfg)

    lazy: dict[str, tuple[str, _LazyArrays]] = {}
    # A stage computed while another computes (a lazy upstream) counts its CPU seconds here, so that
    # each stage's computed_cpu_seconds is its own (CPU time: what the work costs on a loaded machine).
    nested_cpu: list[float] = []

    def stage(name: str, params: dict, upstream: str, compute: Callable[[], tuple[dict, dict]]) -> tuple[dict, str]:
        nonlocal forced
        forced = forced or name in job.force
        key, is_forced = _stage_key(name, params, upstream), forced

        def materialize() -> dict:
            if progress:
                progress(name)
            t0, cpu0 = time.perf_counter(), time.process_time()
            hit = None if is_forced else store.load(name, key)
            if hit is None:
                nested_cpu.append(0.0)
                try:
                    arrays, figures = compute()
                except ScanmatchError as exc:
                    raise InputError(f"stage {name}: {exc}") from None
                cpu = time.process_time() - cpu0
                inner = nested_cpu.pop()
                if nested_cpu:
                    nested_cpu[-1] += cpu
                # Kept with the stage's output, so that a later run loading it can tell what it saved.
                figures["computed_seconds"] = round(time.perf_counter() - t0, 3)
                figures["computed_cpu_seconds"] = round(cpu - inner, 3)
                store.save(name, key, arrays, figures)
                cached = False
            else:
                arrays, figures = hit
                cached = True
            records.append(StageRecord(name, key, cached, time.perf_counter() - t0, figures))
            log.info("%s: %s in %.2f s %s", name, "cached" if cached else "done", records[-1].seconds,
                     json.dumps(figures, default=_json_default))
            return arrays

        # Loaded or computed when first read: the stages before a cached one are then not needed at all.
        lazy[name] = (key, _LazyArrays(materialize))
        return lazy[name][1], key

    scale = cfg.inputs.scan_scale()
    load, k_load = stage("load", {"scan": file_digest(job.scan), "scale": scale}, "",
                         lambda: _stage_load(job.scan, scale))
    if cfg.inputs.scan_ground_truth:  # checked now, not after the costly stages
        gt_rows = len(io.read_scan_gt(cfg.inputs.scan_ground_truth)[0])
        if gt_rows != len(load["points"]):
            raise InputError(f"inputs.scan_ground_truth: {cfg.inputs.scan_ground_truth} has {gt_rows} rows for "
                             f"the {len(load['points'])} points of {job.scan}")
    symmetry_figures = context.symmetry_figures
    clean, mesh, matched = _scan_stages(cfg, load, k_load, template, symmetry, context.key, stage, matcher,
                                        matcher_key)
    matched["map"]  # the match's work (or its loading) is done here, not inside the placement's time
    t0, cpu0 = time.perf_counter(), time.process_time()
    # Before the export: its contact sheet shows the template's coverage from this file.
    delivered = _placed_and_read_back(cfg, mesh, template, matched)
    io.write_npz(out / "template_on_scan.npz", delivered.on_scan.arrays())
    on_scan_record = StageRecord("template_on_scan", "", False, time.perf_counter() - t0,
                                 {**delivered.figures, "cpu_seconds": round(time.process_time() - cpu0, 3)})

    if progress:
        progress("export")
    t0, cpu0 = time.perf_counter(), time.process_time()
    from .export import export_results

    atlas = _template_atlas(cfg) if cfg.export.textured or (cfg.export.scan_colors and "colors" in load) else None
    export_figures = export_results(out, load["points"], clean["kept_index"], clean["merged_into"], mesh,
                                    delivered.map, template, cfg.export.model_dump(), delivered.confidence,
                                    atlas=atlas, point_colors=load.get("colors"))
    export_figures["cpu_seconds"] = round(time.process_time() - cpu0, 3)
    records.append(StageRecord("export", "", False, time.perf_counter() - t0, export_figures))
    for name, (key, arrays) in lazy.items():
        if not arrays.materialized:  # a stage whose output no later stage needed this time
            records.append(StageRecord(name, key, False, 0.0, {**(store.figures(name, key) or {}), "used": False}))
    records.sort(key=lambda r: STAGES.index(r.name))
    records.append(on_scan_record)
    report = {
        "scan": str(job.scan), "template": str(cfg.inputs.template), "version": code_version(),
        # Absolute, so that tools reading the folder later (scanmatch view) find the template from anywhere.
        "template_file": str(Path(cfg.inputs.template).resolve()),
        "outputs": str(out), "template_symmetry": symmetry_figures,
        "seconds": round(time.perf_counter() - t_run, 3),
        "stages": {r.name: {"seconds": round(r.seconds, 3), "cached": r.cached, **r.figures, "key": r.key[:16]}
                   for r in records},
        "template_vertices": template.n_vertices, "fingerprint": job.fingerprint,
    }
    report["warnings"] = scan_warnings(report["stages"])
    for warning in report["warnings"]:
        log.warning(warning)
    if cfg.inputs.scan_ground_truth:
        from .export import score_scan_map

        # The symmetric score needs the true mirror map: a detected one would grade itself.
        given = symmetry if cfg.inputs.template_symmetry else None
        report["evaluation"] = score_scan_map(out / "scan_to_template.map", cfg.inputs.scan_ground_truth,
                                              template, given)
    from .stage_cache import stage_bytes

    report["cache_bytes"] = stage_bytes(out)
    io.write_json(out / "report.json", report)
    return report, ScanOutputs(mesh, delivered.map, delivered.confidence, delivered.on_scan)


class _LazyArrays(Mapping):
    """A stage's arrays, loaded or computed by ``materialize`` when first read."""

    def __init__(self, materialize: Callable[[], dict]) -> None:
        self._materialize = materialize
        self._arrays: dict | None = None

    @property
    def materialized(self) -> bool:
        return self._arrays is not None

    def _get(self) -> dict:
        if self._arrays is None:
            self._arrays = self._materialize()
        return self._arrays

    def __getitem__(self, name: str) -> np.ndarray:
        return self._get()[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._get())

    def __len__(self) -> int:
        return len(self._get())


def plan(config: PipelineConfig, out: Path) -> list[dict]:
    """What a run would do, without doing it (``--dry-run``): per scan, ``state`` is ``skip``
    (a batch's scan finished before with the same inputs, options and code: the test the run
    itself makes, :func:`scanmatch.batch.finished_report`), ``rerun`` (earlier outputs there:
    cached stages are reused) or ``run``."""
    from .batch import finished_report, job_fingerprint

    scans = resolve_scans(config.inputs.scan)
    _template(config)
    rows = []
    for scan, target in zip(scans, scan_output_dirs(scans, out)):
        skip = len(scans) > 1 and finished_report(target, job_fingerprint(ScanJob(config, scan, target))) is not None
        state = "skip" if skip else "rerun" if (target / "report.json").exists() else "run"
        rows.append({"scan": str(scan), "out": str(target), "state": state})
    return rows


@contextlib.contextmanager
def _run_log(out: Path) -> Iterator[None]:
    """Log to ``out/run.log`` while the block runs: this package's messages and Python
    warnings (NumPy's RuntimeWarnings among them), which would otherwise add
    lines to stderr; Open3D's own messages are limited to errors. Restored after."""
    import open3d as o3d

    out.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(out / "run.log")
    handler.setFormatter(logging.Formatter("%(asctime)s pid %(process)d %(levelname)s %(name)s: %(message)s"))
    loggers = [logging.getLogger(name) for name in ("scanmatch", "py.warnings")]
    saved = [(lg.level, lg.propagate) for lg in loggers]
    for lg in loggers:
        lg.addHandler(handler)
        lg.setLevel(logging.INFO)
        lg.propagate = False
    logging.captureWarnings(True)
    verbosity = o3d.utility.get_verbosity_level()
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    try:
        yield
    finally:
        o3d.utility.set_verbosity_level(verbosity)
        logging.captureWarnings(False)
        for lg, (level, propagate) in zip(loggers, saved):
            lg.removeHandler(handler)
            lg.setLevel(level)
            lg.propagate = propagate
        handler.close()


class OutputLock:
    """An exclusive lock on an output folder for one run (``OUT/.scanmatch.lock``).

    A second run into the same folder stops at once with a clear message
    instead of computing everything again and interleaving the logs. The
    lock is the kernel's (``flock``): it is released when the process ends,
    however it ends, so a killed run never leaves a stale lock.
    """

    def __init__(self, out: Path) -> None:
        self.path = out / ".scanmatch.lock"
        self._fh = None

    def __enter__(self) -> OutputLock:
        import fcntl

        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "a+")  # noqa: SIM115 - held for the whole run
        try:
            fcntl.flock(self._fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._fh.seek(0)
            holder = self._fh.read().strip() or "another process"
            self._fh.close()
            raise InputError(f"{self.path.parent}: another scanmatch run ({holder}) is writing there; wait for it "
                             f"or choose another --out") from None
        self._fh.seek(0)
        self._fh.truncate()
        self._fh.write(f"pid {os.getpid()}\n")
        self._fh.flush()
        return self

    def __exit__(self, *exc_info: object) -> None:
        if self._fh:
            self._fh.close()  # closing releases the lock


def run_pipeline(pipeline: PipelineConfig | str | Path, out: str | Path, *, overrides: list[str] | None = None,
                 force: set[str] | None = None, show_progress: bool = False,
                 on_result: Callable[[tuple[str, dict | None, str | None]], None] | None = None,
                 ) -> list[tuple[str, dict | None, str | None]]:
    """Run a pipeline over every scan of its ``inputs.scan``; a batch runs on ``run.executor``
    (:mod:`scanmatch.batch`, which also writes ``OUT/batch.csv``).

    Args:
        pipeline: a loaded configuration, a pipeline file, or the name of a
            shipped pipeline (``"scan_to_template"``).
        out: output folder (one sub-folder per scan in a batch).
        overrides: ``section.key=value`` strings (as ``--set``), applied to a
            file or name before validation.
        force: stages to recompute, with everything after them (a batch then
            reruns its finished scans too, instead of skipping them).
        show_progress: progress bars on stderr.
        on_result: called with each scan's (scan, report, error) as it
            finishes (in a batch: in completion order).

    Returns:
        (scan, report or None, error or None) per scan, in input order. One
        scan's failure does not stop the others, and a finished scan's
        outputs are complete on disk before it is reported.
    """
    if isinstance(pipeline, PipelineConfig):
        if overrides:
            pipeline = validate_config(apply_overrides(pipeline.model_dump(), overrides), "run_pipeline")
        config = pipeline
    else:
        config = load_pipeline(pipeline, overrides)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: exists and is not a folder")
    if config.inputs.frames is not None and config.inputs.scan is None:
        raise InputError("this pipeline tracks a sequence (inputs.frames): run it with scanmatch.sequence.run_sequence "
                         "(scanmatch run does)")
    scans = resolve_scans(config.inputs.scan)
    _template(config)  # fail fast on a bad template
    force = force or set()
    unknown = force - set(STAGES)
    if unknown:
        raise InputError(f"--force {sorted(unknown)[0]!r}: unknown stage (stages: {', '.join(STAGES)})")
    jobs = [ScanJob(config, s, target, force) for s, target in zip(scans, scan_output_dirs(scans, out))]
    with OutputLock(out):
        if len(jobs) == 1:
            result = _run_single(jobs[0], show_progress)
            if on_result:
                on_result(result)
            return [result]
        from .batch import BATCH_TABLE, job_fingerprint, run_batch

        for job in jobs:
            job.fingerprint = job_fingerprint(job)
        _prepare_batch_template(config)

        def outcome_tuple(outcome) -> tuple[str, dict | None, str | None]:
            return outcome.scan, outcome.report if outcome.status != "failed" else None, outcome.error

        outcomes = run_batch(jobs, config.run, show_progress, on_result=on_result and (
            lambda outcome: on_result(outcome_tuple(outcome))), table_path=out / BATCH_TABLE, resume=not force)
        return [outcome_tuple(o) for o in outcomes]


def _prepare_batch_template(config: PipelineConfig) -> None:
    """The template's side of every match, prepared here once before the workers start: they
    load it from the disk cache (:mod:`scanmatch.template_cache`) instead of each preparing it."""
    from threadpoolctl import threadpool_limits

    from .template_cache import prepare_template

    with threadpool_limits(limits=1, user_api="blas"):
        prepare_template(_template(config)[0], config.match.matcher_options())


def _run_single(job: ScanJob, show_progress: bool) -> tuple[str, dict | None, str | None]:
    """One scan in this process (with a stage progress bar when asked)."""
    import sys

    from threadpoolctl import threadpool_limits
    from tqdm import tqdm

    bar = tqdm(total=len(STAGES), desc=job.scan.name, unit="stage", file=sys.stderr, disable=not show_progress)

    def progress(name: str) -> None:
        bar.set_postfix_str(name)
        bar.update(1)

    try:
        with _run_log(job.out), threadpool_limits(limits=1, user_api="blas"):
            return str(job.scan), run_scan(job, progress), None
    finally:
        bar.close()
