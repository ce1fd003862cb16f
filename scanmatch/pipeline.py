"""The staged pipeline engine: raw scan -> clean mesh -> dense map to a template.

Each stage is a thin adapter over a pure function (``reconstruction``,
``matching``, ``export``). A stage's output is stored under
``OUT/.stages/<stage>-<key>.npz`` where the key hashes the stage's
parameters, its upstream key and the code version: a rerun skips finished
stages, a killed run resumes where it stopped, and since every file is
written to a temporary name and renamed, no stage leaves half a file.
"""

from __future__ import annotations

import glob
import hashlib
import inspect
import json
import logging
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from . import __version__
from . import io
from .config import PipelineConfig
from .errors import InputError, ScanmatchError
from .matching import PART_AREA_BOUNDS
from .mesh import Mesh

STAGES = ("load", "clean", "normals", "reconstruct", "remesh", "match", "export")
log = logging.getLogger("scanmatch.pipeline")


def file_digest(path: Path) -> str:
    """sha1 of a file's bytes (inputs are keyed by content, not by name)."""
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
            for line in list_file.read_text().splitlines():
                line = line.strip()
                if line and not line.startswith("#"):
                    p = Path(line)
                    paths.append(p if p.is_absolute() else base / p)
        elif any(ch in item for ch in "*?["):
            matched = sorted(glob.glob(item))
            if not matched:
                raise InputError(f"inputs.scan: glob {item!r} matches no file")
            paths.extend(Path(m) for m in matched)
        else:
            paths.append(Path(item))
    for p in paths:
        if not p.is_file():
            raise InputError(f"inputs.scan: {p}: no such file")
    return paths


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
        path = self.path(stage, key)
        if not path.exists():
            return None
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {k: data[k] for k in data.files if k != "__figures__"}
                figures = json.loads(str(data["__figures__"]))
            return arrays, figures
        except Exception:  # unreadable: recompute rather than trust it
            return None

    def save(self, stage: str, key: str, arrays: dict, figures: dict) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        with io.atomic_write(self.path(stage, key), "wb") as fh:
            np.savez(fh, __figures__=np.array(json.dumps(figures, default=_json_default)), **arrays)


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
    "match": ("matching",),
}
_CODE_VERSIONS: dict[str, str] = {}
_RELATIVE_IMPORT = re.compile(r"^\s*from \.(\w*) import ([\w, ]+)", re.MULTILINE)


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
        for module, names in _RELATIVE_IMPORT.findall((package / f"{name}.py").read_text()):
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
            sources = sorted(package.glob("*.py")) + sorted((package.parent / "data_tools").glob("*.py"))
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

def _stage_load(scan_path: Path) -> tuple[dict, dict]:
    mesh = io.read_mesh(scan_path)
    if mesh.n_vertices == 0:
        raise InputError(f"load: {scan_path} holds no points")
    arrays = {"points": mesh.vertices}
    if "normals" in mesh.extras:
        arrays["normals"] = np.asarray(mesh.extras["normals"], dtype=np.float64)
    figures = {"points": mesh.n_vertices, "faces": mesh.n_faces, "has_normals": "normals" in mesh.extras}
    return arrays, figures


def _stage_clean(up: dict, params: dict) -> tuple[dict, dict]:
    from .reconstruction import clean_points, surface_variation

    kept, figures = clean_points(up["points"], up.get("normals"), **params)
    variation = surface_variation(up["points"][kept["kept_index"]])
    figures["surface_variation"] = round(variation, 4)
    if variation > 0.15:  # scans score ~0.05 (noise), points filling a volume ~0.3
        raise InputError(f"the kept points do not lie on a surface (median local surface variation "
                         f"{variation:.2f}, expected < 0.15): is the input all outliers?")
    arrays = {"kept_index": kept["kept_index"], "merged_into": kept["merged_into"]}
    return arrays, figures


def _stage_normals(load: dict, clean: dict, params: dict) -> tuple[dict, dict]:
    from .reconstruction import estimate_normals

    idx = clean["kept_index"]
    given = load.get("normals")
    normals, figures = estimate_normals(load["points"][idx], None if given is None else given[idx], **params)
    return {"normals": normals}, figures


def _stage_reconstruct(points: np.ndarray, normals: np.ndarray, params: dict) -> tuple[dict, dict]:
    from .reconstruction import reconstruct_mesh, topology_report

    mesh, figures = reconstruct_mesh(points, normals, **params)
    figures["topology"] = topology_report(mesh)
    return {"vertices": mesh.vertices, "faces": mesh.faces}, figures


def _stage_remesh(up: dict, params: dict) -> tuple[dict, dict]:
    from .reconstruction import repair_and_remesh, topology_report

    mesh, figures = repair_and_remesh(Mesh(up["vertices"], up["faces"], name="reconstructed"), **params)
    figures["topology"] = topology_report(mesh)
    return {"vertices": mesh.vertices, "faces": mesh.faces}, figures


def _stage_match(up: dict, template: Mesh, symmetry: np.ndarray | None, params: dict) -> tuple[dict, dict]:
    from .correspondence import orientation_scorer, repair_symmetric_swaps, resolve_orientation
    from .matching import MatchOptions, geodesic_solver, match_partial, part_geodesics

    params = dict(params)
    orientation = params.pop("orientation")
    mesh = Mesh(up["vertices"], up["faces"], name="mesh.ply")
    result = match_partial(mesh, template, MatchOptions(**params))
    figures = result.report()
    match = result.map
    if orientation == "auto" and symmetry is not None:
        # The whole-body mirror test (orientation), then limb swaps (geodesic distortion);
        # the matcher's geodesic solvers are reused.
        part_d, sources = part_geodesics(result.partial, 32)
        full_solver = geodesic_solver(result.full)
        score = orientation_scorer(mesh.vertices, mesh.faces, template.vertices, template.faces)
        match, info = resolve_orientation(match, symmetry, score)
        match, swaps = repair_symmetric_swaps(
            mesh.vertices, part_d, sources, lambda vs: [full_solver.compute_distance(int(v)) for v in vs],
            match, symmetry, orientation=score)
        figures["orientation"] = {**info, **swaps}
    return {"map": match}, figures


# ----------------------------------------------------------------- runner

@dataclass
class ScanJob:
    """One scan through the whole pipeline."""

    config: PipelineConfig
    scan: Path
    out: Path
    force: set[str] = field(default_factory=set)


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
                         f"template must share units (millimetres against metres gives 1000)")


def _template(config: PipelineConfig) -> tuple[Mesh, np.ndarray | None]:
    if not config.inputs.template:
        raise InputError("inputs.template is not set (use --set inputs.template=PATH)")
    template = io.read_mesh(config.inputs.template)
    symmetry = None
    if config.inputs.template_symmetry:
        symmetry = io.read_map(config.inputs.template_symmetry, n_expected=template.n_vertices,
                               n_target=template.n_vertices)
    return template, symmetry


def run_scan(job: ScanJob, progress: Callable[[str], None] | None = None) -> dict:
    """Run every stage for one scan; returns the report (also written to OUT/report.json)."""
    cfg, out = job.config, job.out
    out.mkdir(parents=True, exist_ok=True)
    store = StageStore(out)
    records: list[StageRecord] = []
    forced = False
    t_run = time.perf_counter()
    template, symmetry = _template(cfg)

    def stage(name: str, params: dict, upstream: str, compute: Callable[[], tuple[dict, dict]]):
        nonlocal forced
        forced = forced or name in job.force
        key = _stage_key(name, params, upstream)
        if progress:
            progress(name)
        t0 = time.perf_counter()
        hit = None if forced else store.load(name, key)
        if hit is None:
            try:
                arrays, figures = compute()
            except ScanmatchError as exc:
                raise InputError(f"stage {name}: {exc}") from None
            store.save(name, key, arrays, figures)
            cached = False
        else:
            arrays, figures = hit
            cached = True
        records.append(StageRecord(name, key, cached, time.perf_counter() - t0, figures))
        log.info("%s: %s in %.2f s %s", name, "cached" if cached else "done", records[-1].seconds,
                 json.dumps(figures, default=_json_default))
        return arrays, key

    load, k_load = stage("load", {"scan": file_digest(job.scan)}, "", lambda: _stage_load(job.scan))
    clean_params = cfg.clean.model_dump()
    clean, k_clean = stage("clean", clean_params, k_load, lambda: _stage_clean(load, clean_params))
    points = load["points"][clean["kept_index"]]
    _check_common_units(points, template)
    normal_params = cfg.normals.model_dump()
    normals, k_normals = stage("normals", normal_params, k_clean, lambda: _stage_normals(load, clean, normal_params))
    rec_params = cfg.reconstruct.model_dump()
    recon, k_recon = stage("reconstruct", rec_params, k_normals,
                           lambda: _stage_reconstruct(points, normals["normals"], rec_params))
    remesh_params = cfg.remesh.model_dump()
    remeshed, k_remesh = stage("remesh", remesh_params, k_recon, lambda: _stage_remesh(recon, remesh_params))
    match_params = cfg.match.model_dump()
    template_key = file_digest(Path(cfg.inputs.template))
    sym_key = file_digest(Path(cfg.inputs.template_symmetry)) if cfg.inputs.template_symmetry else ""
    matched, k_match = stage("match", {**match_params, "template": template_key, "symmetry": sym_key}, k_remesh,
                             lambda: _stage_match(remeshed, template, symmetry, match_params))

    if progress:
        progress("export")
    t0 = time.perf_counter()
    from .export import export_results

    mesh = Mesh(remeshed["vertices"], remeshed["faces"], name="mesh")
    export_figures = export_results(out, load["points"], clean["kept_index"], clean["merged_into"], mesh,
                                    matched["map"], template, cfg.export.model_dump())
    records.append(StageRecord("export", "", False, time.perf_counter() - t0, export_figures))
    report = {
        "scan": str(job.scan), "template": str(cfg.inputs.template), "version": code_version(),
        "outputs": str(out),
        "seconds": round(time.perf_counter() - t_run, 3),
        "stages": {r.name: {"seconds": round(r.seconds, 3), "cached": r.cached, **r.figures} for r in records},
    }
    if cfg.inputs.scan_ground_truth:
        from .export import score_scan_map

        report["evaluation"] = score_scan_map(out / "scan_to_template.map", cfg.inputs.scan_ground_truth,
                                              template, symmetry)
    io.write_json(out / "report.json", report)
    return report


def plan(config: PipelineConfig, out: Path) -> list[dict]:
    """What a run would do, without doing it (``--dry-run``)."""
    scans = resolve_scans(config.inputs.scan)
    _template(config)
    rows = []
    for scan in scans:
        target = out if len(scans) == 1 else out / scan.stem
        done = (target / "report.json").exists()
        rows.append({"scan": str(scan), "out": str(target), "finished_before": done})
    return rows


def _run_job_in_worker(job: ScanJob) -> tuple[str, dict | None, str | None]:
    from threadpoolctl import threadpool_limits

    _setup_log(job.out)
    with threadpool_limits(limits=1):
        try:
            return str(job.scan), run_scan(job), None
        except ScanmatchError as exc:
            return str(job.scan), None, str(exc)


def _setup_log(out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(out / "run.log")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    root = logging.getLogger("scanmatch")
    for h in list(root.handlers):
        root.removeHandler(h)
    root.addHandler(handler)
    root.setLevel(logging.INFO)


def run_pipeline(config: PipelineConfig, out: Path, force: set[str] | None = None,
                 show_progress: bool = True) -> list[tuple[str, dict | None, str | None]]:
    """Run the pipeline over every scan; a batch runs on local processes.

    Returns (scan, report or None, error or None) per scan. One scan's
    failure does not stop the others, and a finished scan's outputs are
    complete on disk before the next one is reported.
    """
    import sys

    from tqdm import tqdm

    scans = resolve_scans(config.inputs.scan)
    _template(config)  # fail fast on a bad template
    force = force or set()
    unknown = force - set(STAGES)
    if unknown:
        raise InputError(f"--force {sorted(unknown)[0]!r}: unknown stage (stages: {', '.join(STAGES)})")
    jobs = [ScanJob(config, s, out if len(scans) == 1 else out / s.stem, force) for s in scans]
    if len({j.out for j in jobs}) != len(jobs):
        raise InputError("two scans share a file name; their output folders would collide")
    results = []
    if len(jobs) == 1:
        _setup_log(jobs[0].out)
        bar = tqdm(total=len(STAGES), desc=scans[0].name, unit="stage", file=sys.stderr, disable=not show_progress)

        def progress(name: str) -> None:
            bar.set_postfix_str(name)
            bar.update(1)

        try:
            from threadpoolctl import threadpool_limits

            with threadpool_limits(limits=1, user_api="blas"):
                results.append((str(scans[0]), run_scan(jobs[0], progress), None))
        finally:
            bar.close()
        return results
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    workers = config.run.jobs or os.cpu_count() or 1
    # Children inherit these before any numerical library starts its threads.
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=mp.get_context("spawn")) as pool:
        futures = [pool.submit(_run_job_in_worker, j) for j in jobs]
        for fut in tqdm(as_completed(futures), total=len(futures), desc="batch", unit="scan", file=sys.stderr,
                        disable=not show_progress):
            results.append(fut.result())
    return results
