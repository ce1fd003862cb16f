"""``scanmatch bench tracking``: a scanned sequence with ground truth through the sequence pipeline.

The data is a folder made by ``python -m data_tools.sequence`` (raw scans of
each frame, the scans' ground truth, each frame's true mesh in the
template's vertex order, ``sequence.json``). The suite runs the sequence
warm-started and cold (every frame solved alone, the reconstructions
shared so that only the match differs; its pictures and textured exports
skipped), a few frames as independent ``scan_to_template`` runs with the
sequence pipeline's per-frame settings for the throughput comparison, and
scores every frame's template-on-scan against the truth:

- error: for visible template vertices of a fixed well-spread sample, the
  geodesic distance on the frame's true mesh between the true position of
  the vertex and the true-mesh vertex nearest to its tracked position,
  over sqrt(true area), x100 (direct: a point on the wrong side counts);
- misplaced frames: frames where more than :data:`MISPLACED_FRACTION` of
  the visible sample lands farther than :data:`MISPLACED_ERROR` (a limb on
  the wrong limb, or a part on the wrong part); mirrored frames (when the
  template's symmetry is known): more than that fraction closer to the
  mirror image of the truth than to the truth;
- visibility precision and recall against the scan's coverage: a template
  vertex is covered when a scan point's true surface position lies within
  one mean edge length of the true mesh of it.
"""

from __future__ import annotations

import json
import shutil
import statistics
import time
from pathlib import Path

import numpy as np

from . import io
from .errors import InputError
from .mesh import Mesh, mean_edge_length, surface_area

#: Evaluation sample: this many well-spread template vertices (geodesics from each, per frame).
SAMPLE_SIZE = 500
#: A frame is misplaced when more than this fraction of its visible sample ...
MISPLACED_FRACTION = 0.02
#: ... lies farther than this from the truth (units of sqrt(area): about a limb's length away).
MISPLACED_ERROR = 0.15


def load_sequence_manifest(folder: Path) -> dict:
    """``sequence.json`` of a folder made by ``python -m data_tools.sequence``, paths made absolute."""
    path = folder / "sequence.json"
    if not path.is_file():
        raise InputError(f"{folder}: no sequence.json (make the folder with `python -m data_tools.sequence crane "
                         f"--data ../shared/data/vlasic_crane --out {folder}`)")
    manifest = json.loads(path.read_text())
    manifest["template"] = str(folder / manifest["template"])
    if manifest.get("template_symmetry"):
        manifest["template_symmetry"] = str(folder / manifest["template_symmetry"])
    for frame in manifest["frames"]:
        for key in ("scan", "ground_truth", "truth_mesh"):
            frame[key] = str(folder / frame[key])  # an absolute truth path stays as it is
    return manifest


def covered_vertices(truth: Mesh, gt_face: np.ndarray, gt_bary: np.ndarray) -> np.ndarray:
    """(V,) bool: the true-mesh vertices within one mean edge length of a scan point's true position."""
    from scipy.spatial import cKDTree

    inlier = gt_face >= 0
    hits = np.einsum("pj,pja->pa", gt_bary[inlier], truth.vertices[truth.faces[gt_face[inlier]]])
    distance, _ = cKDTree(hits).query(truth.vertices, distance_upper_bound=mean_edge_length(truth.vertices,
                                                                                            truth.faces))
    return np.isfinite(distance)


def frame_scores(tracks: dict[str, np.ndarray], truth: Mesh, covered: np.ndarray, sample: np.ndarray,
                 symmetry: np.ndarray | None) -> dict[str, dict]:
    """Scores of one frame for each named track: {name: (positions (V, 3), visible (V,))}.

    Geodesics on the true mesh are computed once, from the sample (and its mirror images).
    """
    from scipy.spatial import cKDTree

    from .evaluation import geodesic_from_sources

    sources = sample if symmetry is None else np.concatenate([sample, symmetry[sample]])
    geo = geodesic_from_sources(truth.vertices, truth.faces, sources)
    unit = np.sqrt(surface_area(truth.vertices, truth.faces))
    tree = cKDTree(truth.vertices)
    rows = np.arange(len(sample))
    scores = {}
    for name, (positions, visible) in tracks.items():
        _, nearest = tree.query(np.asarray(positions[sample], dtype=np.float64))
        error = geo[rows, nearest] / unit
        seen = visible[sample]
        row = {"error_x100": round(100 * float(error[seen].mean()), 3) if seen.any() else None,
               "misplaced_fraction": round(float((error[seen] > MISPLACED_ERROR).mean()), 4) if seen.any() else None,
               "precision": round(float((visible & covered).sum() / max(1, visible.sum())), 4),
               "recall": round(float((visible & covered).sum() / max(1, covered.sum())), 4),
               "visible_fraction": round(float(visible.mean()), 4)}
        if symmetry is not None and seen.any():
            mirrored = geo[len(sample) + rows, nearest] / unit
            row["mirrored_fraction"] = round(float(((mirrored < error) & (error > MISPLACED_ERROR))[seen].mean()), 4)
        scores[name] = row
    return scores


def _sequence_config(manifest: dict, frames: list[dict], start: str, overrides: list[str]):
    from .config import load_pipeline

    sets = [f"inputs.template={manifest['template']}", f"sequence.start={start}", *overrides]
    if manifest.get("template_symmetry"):
        sets.append(f"inputs.template_symmetry={manifest['template_symmetry']}")
    config = load_pipeline("sequence_to_template", sets)
    config.inputs.frames = [f["scan"] for f in frames]
    return config


#: The cold run is scored on its tracks only: its pictures and textured exports (which differ from the
#: warm run's only through the map) are skipped, which keeps a 60-frame suite within a session.
COLD_SKIPS = ("export.textured=false", "export.colored_ply=false", "export.contact_sheet=false",
              "export.scan_colors=false", "sequence.video=false", "sequence.viewer=false",
              "sequence.contact_sheet=false", "sequence.pc2=false")
#: The sections of a frame's work: an independent run does the same work as a sequence frame.
FRAME_SECTIONS = ("clean", "normals", "reconstruct", "remesh", "match", "on_scan", "export")


def _independent_config(manifest: dict, frame: dict, overrides: list[str]):
    """``scan_to_template`` for one frame with the sequence pipeline's per-frame settings (its
    ``clean.max_points`` among them): the throughput ratio then compares the sequence's start and
    sharing, not two sets of defaults."""
    from .config import load_pipeline

    sets = [f"inputs.scan={frame['scan']}", f"inputs.template={manifest['template']}", *overrides]
    if manifest.get("template_symmetry"):
        sets.append(f"inputs.template_symmetry={manifest['template_symmetry']}")
    from .sequence import sequence_config

    config = load_pipeline("scan_to_template", sets)
    sequence = sequence_config(_sequence_config(manifest, [frame], "cold", overrides))
    return config.model_copy(update={name: getattr(sequence, name) for name in FRAME_SECTIONS})


def _share_reconstructions(source: Path, target: Path) -> None:
    """Copy the finished stages before the match of every frame folder of ``source`` to ``target``:
    a second run then differs from the first in its match only."""
    for stages in source.glob("frames/*/.stages"):
        into = target / stages.relative_to(source)
        into.mkdir(parents=True, exist_ok=True)
        for path in stages.glob("*.npz"):
            if not path.name.startswith("match-"):
                shutil.copy2(path, into / path.name)



def score_tracks(manifest: dict, frames: list[dict], tracks: dict) -> list[dict[str, dict]]:
    """Per frame, :func:`frame_scores` of each named track (``tracks``: name -> ``tracks.npz`` contents)
    against the frames' truth meshes (in the template's vertex order) and scan coverage. A track
    with a ``rows`` entry ({frame index: its row}) holds those frames only and is scored on them."""
    from .correspondence import farthest_point_sampling

    template = io.read_mesh(manifest["template"])
    symmetry = io.read_map(manifest["template_symmetry"], n_expected=template.n_vertices,
                           n_target=template.n_vertices) if manifest.get("template_symmetry") else None
    sample = farthest_point_sampling(template.vertices, min(SAMPLE_SIZE, template.n_vertices))
    scored = []
    for t, frame in enumerate(frames):
        truth = io.read_mesh(frame["truth_mesh"])
        if truth.n_vertices != template.n_vertices:
            raise InputError(f"{frame['truth_mesh']}: {truth.n_vertices} vertices, the template has "
                             f"{template.n_vertices} (truth meshes are in the template's vertex order)")
        face, bary = io.read_scan_gt(frame["ground_truth"])
        rows = {name: tr["rows"].get(t) if "rows" in tr else t for name, tr in tracks.items()}
        scored.append(frame_scores({name: (tr["positions"][rows[name]], tr["visible"][rows[name]])
                                    for name, tr in tracks.items() if rows[name] is not None},
                                   truth, covered_vertices(truth, face, bary), sample, symmetry))
    return scored

def run_tracking(data: str | None, out: str, limit: int | None = None, independent: int = 3,
                 overrides: list[str] | None = None, cold_every: int = 1) -> int:
    """The tracking suite (see the module docstring); ``limit``: the first frames only,
    ``independent``: frames also run as independent scans (throughput), ``cold_every``: the cold
    run solves every n-th frame only (its frames are independent of each other, so a regular subset
    compares warm and cold on those frames at a fraction of the cost)."""
    from .pipeline import run_pipeline
    from .sequence import run_sequence

    if not data:
        raise InputError("--data is required for tracking (a folder made by python -m data_tools.sequence)")
    manifest = load_sequence_manifest(Path(data))
    if cold_every < 1:
        raise InputError(f"--cold-every {cold_every}: expected 1 or more")
    frames = manifest["frames"][:limit]
    solved = {"warm": list(range(len(frames))), "cold": list(range(0, len(frames), cold_every))}
    out_dir = Path(out)
    runs = {}
    for start in ("warm", "cold"):
        target = out_dir / start
        if start == "cold":
            _share_reconstructions(out_dir / "warm", target)
        t0, cpu0 = time.perf_counter(), _cpu_seconds()
        sets = [*(overrides or []), *(COLD_SKIPS if start == "cold" else [])]
        report = run_sequence(_sequence_config(manifest, [frames[t] for t in solved[start]], start, sets), target)
        runs[start] = {"report": report, "wall": time.perf_counter() - t0, "cpu": _cpu_seconds() - cpu0,
                       "stage_cpu": _stage_cpu_seconds(target, report)}
        print(f"{start}: {len(frames)} frames in {runs[start]['wall']:.1f} s", flush=True)

    independent_seconds, independent_cpu = [], []
    for frame in frames[1:1 + independent]:
        target = out_dir / "independent" / Path(frame["scan"]).stem
        shutil.rmtree(target, ignore_errors=True)
        t0, cpu0 = time.perf_counter(), _cpu_seconds()
        (_, _, error), = run_pipeline(_independent_config(manifest, frame, overrides or []), target)
        if error:
            raise InputError(f"{frame['name']}: {error}")
        independent_seconds.append(time.perf_counter() - t0)
        independent_cpu.append(_cpu_seconds() - cpu0)

    tracks = {}
    for start in runs:  # read once: an npz entry is read from the zip again at every access
        with np.load(out_dir / start / "tracks.npz") as stored:
            tracks[start] = {"positions": stored["positions"], "visible": stored["visible"],
                             "rows": {t: row for row, t in enumerate(solved[start])}}
    rows = []
    for t, (frame, scores) in enumerate(zip(frames, score_tracks(manifest, frames, tracks))):
        row = {"frame": frame["name"]}
        for start, score in scores.items():
            frame_row = runs[start]["report"]["per_frame"][tracks[start]["rows"][t]]
            row.update({f"{start}_{key}": value for key, value in score.items()})
            row[f"{start}_seconds"] = frame_row.get("seconds")
            row[f"{start}_match_seconds"] = frame_row.get("match_seconds")
            row[f"{start}_re_solved"] = frame_row.get("re_solved") is not None
        rows.append(row)
        print(f"{frame['name']}: " + "  ".join(f"{s} {scores[s]['error_x100']}" for s in scores), flush=True)
    symmetry = manifest.get("template_symmetry")
    from .bench import write_rows_csv

    write_rows_csv(out_dir / "per_frame.csv", rows)
    summary = _summary(rows, runs, independent_seconds, independent_cpu, bool(symmetry))
    io.write_json(out_dir / "summary.json", summary)
    print(json.dumps(summary, indent=1))
    return 0


def _median(values: list) -> float | None:
    known = [v for v in values if v is not None]
    return round(statistics.median(known), 3) if known else None


def _cpu_seconds() -> float:
    """CPU seconds of this process and of its finished children (a sequence's second process, a
    match's forked helper): the work done, which a loaded machine does not inflate like wall time."""
    import resource

    return sum(u.ru_utime + u.ru_stime for u in (resource.getrusage(resource.RUSAGE_SELF),
                                                 resource.getrusage(resource.RUSAGE_CHILDREN)))


def _stage_cpu_seconds(run_dir: Path, report: dict) -> dict[str, float]:
    """Median CPU seconds per frame of each stage over the frames after the first (each frame's
    ``report.json``: a stage's ``computed_cpu_seconds`` when it was computed, also in another
    process; export and template_on_scan their ``cpu_seconds``). The normals stage is not stored:
    computed in the second process, its figures stay there (its CPU is in the frame's total)."""
    per_stage: dict[str, list[float]] = {}
    for row in report["per_frame"][1:]:
        path = run_dir / "frames" / row["frame"] / "report.json"
        if "error" in row or not path.is_file():
            continue
        for name, stage in json.loads(path.read_text())["stages"].items():
            cpu = stage.get("computed_cpu_seconds", stage.get("cpu_seconds"))
            if cpu is not None:
                per_stage.setdefault(name, []).append(float(cpu))
    return {name: round(statistics.median(values), 3) for name, values in per_stage.items()}


def _summary(rows: list[dict], runs: dict, independent_seconds: list[float], independent_cpu: list[float],
             has_symmetry: bool) -> dict:
    def mean(key: str, digits: int = 3) -> float | None:
        values = [r[key] for r in rows if r.get(key) is not None]
        return round(float(np.mean(values)), digits) if values else None

    summary: dict = {"frames": len(rows)}
    cold_rows = [r for r in rows if r.get("cold_error_x100") is not None]
    if len(cold_rows) < len(rows) and cold_rows:  # a cold subset: warm on the same frames, side by side
        summary["warm_on_cold_frames"] = {
            "frames": len(cold_rows),
            "mean_error_x100": round(float(np.mean([r["warm_error_x100"] for r in cold_rows])), 3),
            "visible_recall": round(float(np.mean([r["warm_recall"] for r in cold_rows])), 4)}
    for start, run in runs.items():
        report = run["report"]
        frames = report["per_frame"]
        # Frame 0 is cold in both runs; the cold run reuses the warm run's reconstructions, so
        # only its match times compare. A frame's wall time is the interval from the frame before to
        # it (a second process reconstructs ahead: the frame's own seconds leave that out).
        later = [r.get("interval_seconds", r["seconds"]) for r in frames[1:] if "seconds" in r] \
            if start == "warm" else []
        summary[start] = {
            "mean_error_x100": mean(f"{start}_error_x100"),
            "frames": sum(r.get(f"{start}_error_x100") is not None for r in rows),
            "worst_frame_error_x100": max((r.get(f"{start}_error_x100") or 0) for r in rows),
            "misplaced_frames": sum((r.get(f"{start}_misplaced_fraction") or 0) > MISPLACED_FRACTION for r in rows),
            "visible_precision": mean(f"{start}_precision", 4), "visible_recall": mean(f"{start}_recall", 4),
            "median_seconds_per_frame": round(statistics.median(later), 3) if later else None,
            "median_match_seconds": _median([r.get(f"{start}_match_seconds") for r in rows[1:]]),
            "frames_re_solved": report["frames_re_solved"], "frames_flagged": report["frames_flagged"],
            "temporal_consistency": report["temporal_consistency"], "peak_memory_mb": report["peak_memory_mb"],
            "wall_seconds": round(run["wall"], 1), "cpu_seconds": round(run["cpu"], 1),
            "frames_reconstructed_ahead": report.get("reconstructed_ahead", 0),
            "median_stage_cpu_seconds": run["stage_cpu"]}
        if start == "warm":
            summary[start]["median_cpu_seconds_per_frame"] = report.get("median_cpu_seconds_per_frame")
        if has_symmetry:
            summary[start]["mirrored_frames"] = sum((r.get(f"{start}_mirrored_fraction") or 0) > MISPLACED_FRACTION
                                                    for r in rows)
    if independent_seconds and summary["warm"]["median_seconds_per_frame"]:
        median_independent = statistics.median(independent_seconds)
        summary["independent"] = {"frames": len(independent_seconds),
                                  "median_seconds_per_frame": round(median_independent, 3),
                                  "median_cpu_seconds_per_frame": round(statistics.median(independent_cpu), 3),
                                  "warm_throughput_ratio": round(median_independent
                                                                 / summary["warm"]["median_seconds_per_frame"], 2)}
    return summary
