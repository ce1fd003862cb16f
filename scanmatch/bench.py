"""Benchmarks: accuracy on SHREC'16 partial and topology, FAUST scans, end-to-end speed, size scaling.

Each suite writes its tables and figures into an output folder and prints a
short summary; the README quotes these outputs.
"""

from __future__ import annotations

import compileall
import csv
import json
import re
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from . import evaluation as ev
from . import io
from .errors import InputError
from .matching import MatchOptions, candidate_map, match_partial
from .mesh import Mesh, decimate, random_rigid_motion, subdivide, surface_area

TIMING_KEYS = ("laplacian", "eigen", "descriptors", "solver", "refine", "map", "zoom", "total")


def write_rows_csv(path: Path, rows: list[dict]) -> None:
    """``rows`` as a CSV table, written atomically.

    The header holds every key in first-seen order: optional columns (a
    figure only some reports carry) stay empty in the rows without them.
    """
    fields = list(dict.fromkeys(key for row in rows for key in row))
    with io.atomic_write(path, "w") as fh:
        writer = csv.DictWriter(fh, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)


def _rigid_motion(seed: int) -> tuple[np.ndarray, np.ndarray]:
    return random_rigid_motion(seed, translation_scale=50.0)


def shrec16_pairs(data: Path, sets: list[str]) -> list[tuple[str, str, Path, Path]]:
    """(set, class, partial .off, null .off) for every shape found, in a stable order."""
    pairs = []
    for set_name in sets:
        folder = data / set_name
        if not folder.is_dir():
            raise InputError(f"{folder}: no such folder (expected SHREC'16 partial layout: cuts/, holes/, null/)")
        for path in sorted(folder.glob("*.off"), key=lambda p: [int(t) if t.isdigit() else t
                                                               for t in re.split(r"(\d+)", p.name)]):
            m = re.match(rf"{set_name}_(\w+?)_shape_\d+\.off$", path.name)
            if not m:
                continue
            null = data / "null" / f"{m.group(1)}.off"
            if not null.exists():
                raise InputError(f"{null}: null shape for {path.name} is missing")
            pairs.append((set_name, m.group(1), path, null))
    if not pairs:
        raise InputError(f"{data}: no SHREC'16 partial shapes found")
    return pairs


def _gt_positions(full: Mesh, face: np.ndarray, bary: np.ndarray) -> np.ndarray:
    tri = full.vertices[full.faces[np.maximum(face, 0)]]
    return np.einsum("pj,pjk->pk", bary, tri)


#: ``--half`` of bench shrec16-partial: the shapes with odd or even numbers in every class.
SHREC16_HALVES = ("odd", "even")


def shrec16_subset(pairs: list[tuple[str, str, Path, Path]], limit: int | None = None, stride: int = 1,
                   half: str | None = None) -> list[tuple[int, tuple[str, str, Path, Path]]]:
    """The pairs a subset run matches, each with its index in ``pairs`` (which seeds its rigid motion,
    so a subset run moves every shape as the run of all of them does).

    Args:
        pairs: :func:`shrec16_pairs`.
        limit: at most this many per set; stride: every stride-th of each set;
        half: ``"odd"`` or ``"even"`` shape numbers only (a tuning half and its hold-out), or None.
    """
    if stride < 1:
        raise InputError(f"--stride must be >= 1, got {stride}")
    if half is not None and half not in SHREC16_HALVES:
        raise InputError(f"--half must be one of {', '.join(SHREC16_HALVES)}, got {half!r}")
    chosen, position, taken = [], {}, {}
    for i, pair in enumerate(pairs):
        set_name = pair[0]
        number = int(re.search(r"_(\d+)$", pair[2].stem).group(1))
        if half is not None and number % 2 != (half == "odd"):
            continue
        at = position[set_name] = position.get(set_name, -1) + 1
        if at % stride or (limit and taken.get(set_name, 0) >= limit):
            continue
        taken[set_name] = taken.get(set_name, 0) + 1
        chosen.append((i, pair))
    return chosen


def run_shrec16_partial(data: str | None, out: str, options: MatchOptions, sets: list[str] | None = None,
                        limit: int | None = None, seed: int = 0, stride: int = 1, half: str | None = None,
                        remesh: float | None = None) -> int:
    """Match every partial shape to its null shape and score it (Princeton protocol).

    Every partial shape is moved by a seeded random rigid motion first, so
    shapes stored in their null pose cannot profit from extrinsic alignment.
    ``limit``, ``stride`` and ``half`` select a subset (:func:`shrec16_subset`);
    each shape is moved as in the run of every shape of ``sets``.
    ``remesh`` (a fraction in (0, 1)): both shapes of every pair are matched
    as quadric-decimated copies of about that fraction of their vertices,
    another triangulation of the same surfaces (:func:`remeshed_pair`), and
    scored on the originals: how much a map depends on the meshing.
    Writes ``per_shape.csv``, ``summary.json``, ``summary.txt`` and
    ``cumulative.png`` into ``out``.
    """
    from tqdm import tqdm

    if not data:
        raise InputError("--data is required for shrec16-partial (folder with cuts/, holes/, null/)")
    data_dir, out_dir = Path(data), Path(out)
    pairs = shrec16_subset(shrec16_pairs(data_dir, sets or ["cuts", "holes"]), limit, stride, half)
    out_dir.mkdir(parents=True, exist_ok=True)
    nulls: dict[str, tuple[Mesh, np.ndarray, float]] = {}
    rows = []
    errors_by_group: dict[str, list[np.ndarray]] = {}
    bar = tqdm(pairs, desc="shrec16-partial", unit="pair", file=sys.stderr)
    for i, (set_name, cls, partial_path, null_path) in bar:
        if cls not in nulls:
            full = io.read_mesh(null_path)
            bar.set_postfix_str(f"geodesics {cls}")
            geo = ev.cached_geodesic_matrix(full.vertices, full.faces)
            nulls[cls] = (full, geo, surface_area(full.vertices, full.faces),
                          remeshed(full, remesh) if remesh else None)
        full, geo, full_area, full_copy = nulls[cls]
        partial = io.read_mesh(partial_path)
        gt_face, gt_bary = io.read_baryc_gt(partial_path.with_suffix(".baryc_gt"))
        sym_face, sym_bary = io.read_baryc_gt(partial_path.with_suffix(".baryc_gt_sym"))
        valid = gt_face >= 0
        offset = np.linalg.norm(partial.vertices[valid] - _gt_positions(full, gt_face, gt_bary)[valid], axis=1)
        null_pose = bool(np.median(offset) < 1e-3 * np.sqrt(full_area))
        R, t = _rigid_motion(seed * 100003 + i)
        bar.set_postfix_str(partial_path.stem)
        if remesh:
            part_copy = remeshed(partial, remesh)
            moved = Mesh(part_copy.vertices @ R.T + t, part_copy.faces, name=partial.name)
            result = match_partial(moved, full_copy, options)
            on_originals = remeshed_pair(partial, full, part_copy, full_copy)
            result.map = on_originals(result.map)
        else:
            moved = Mesh(partial.vertices @ R.T + t, partial.faces, name=partial.name)
            result = match_partial(moved, full, options)
            on_originals = None
        err_direct = ev.point_errors(geo, full.faces, result.map, gt_face, gt_bary, full_area)
        err_sym = ev.point_errors(geo, full.faces, result.map, sym_face, sym_bary, full_area)
        err, used_sym = ev.symmetric_best(err_direct, err_sym)
        # How good the pick among the candidates is: the first seed alone, and the best candidate in hindsight.
        candidate_errors = []
        for index in range(len(result.candidates)):
            m = candidate_map(result, index, moved, full_copy if remesh else full)
            m = on_originals(m) if on_originals else m
            c_err, _ = ev.symmetric_best(ev.point_errors(geo, full.faces, m, gt_face, gt_bary, full_area),
                                         ev.point_errors(geo, full.faces, m, sym_face, sym_bary, full_area))
            candidate_errors.append(float(np.nanmean(c_err)))
        row = {"set": set_name, "class": cls, "shape": partial_path.stem, "null_pose": null_pose,
               "vertices": partial.n_vertices,
               "area_ratio": round(surface_area(partial.vertices, partial.faces) / full_area, 4),
               "rank": result.rank, "iterations": result.iterations, "refine_iterations": result.refine_iterations,
               "error": float(np.nanmean(err)), "error_direct": float(np.nanmean(err_direct)),
               "error_sym": float(np.nanmean(err_sym)), "used_sym": used_sym,
               "error_first_start": candidate_errors[0], "error_oracle": min(candidate_errors),
               "chosen_candidate": result.chosen,
               "under_0.05": float(np.nanmean(err[~np.isnan(err)] <= 0.05)),
               "under_0.10": float(np.nanmean(err[~np.isnan(err)] <= 0.10)),
               **_confidence_columns(report_confidence(result.report()))}
        row.update({f"t_{k}": round(result.timings.get(k, 0.0), 4) for k in TIMING_KEYS})
        rows.append(row)
        for group in (set_name, f"{set_name}/{cls}", f"{set_name}/{'null' if null_pose else 'other'}-pose"):
            errors_by_group.setdefault(group, []).append(err[~np.isnan(err)])
        bar.set_postfix_str(f"{partial_path.stem} err {100 * row['error']:.1f}")
    bar.close()

    write_rows_csv(out_dir / "per_shape.csv", rows)
    summary = {"options": asdict(options), "pose_seed": seed, "remesh": remesh, "groups": {}}
    for group, errs in sorted(errors_by_group.items()):
        all_err = np.concatenate(errs)
        members = [r for r in rows if group in (r["set"], f"{r['set']}/{r['class']}",
                                                f"{r['set']}/{'null' if r['null_pose'] else 'other'}-pose")]
        summary["groups"][group] = {
            "shapes": len(members),
            # Mean over shapes of the per-shape mean (SHREC'16 style), and over all vertices.
            "mean_error_x100": round(100 * float(np.mean([r["error"] for r in members])), 2),
            "mean_error_x100_vertices": round(100 * float(all_err.mean()), 2),
            # No symmetric forgiveness: a left/right flip counts as an error; and how many flipped.
            "mean_direct_x100": round(100 * float(np.mean([r["error_direct"] for r in members])), 2),
            "flipped_shapes": int(sum(r["used_sym"] for r in members)),
            # The same, had the matcher kept its first start, or picked the best candidate in hindsight.
            "mean_error_x100_first_start": round(100 * float(np.mean([r["error_first_start"] for r in members])), 2),
            "mean_error_x100_oracle": round(100 * float(np.mean([r["error_oracle"] for r in members])), 2),
            "under_0.05": round(float((all_err <= 0.05).mean()), 4),
            "under_0.10": round(float((all_err <= 0.10).mean()), 4),
            "median_time_s": {k: round(statistics.median(r[f"t_{k}"] for r in members), 3) for k in TIMING_KEYS},
        }
    io.write_json(out_dir / "summary.json", summary)
    lines = [f"{'group':28s} {'shapes':>6s} {'err x100':>9s} {'<0.05':>6s} {'<0.10':>6s} {'solver+refine s':>15s} "
             f"{'total s':>8s} {'first start':>11s} {'oracle':>7s} {'direct':>7s} {'flipped':>7s}"]
    for group, s in summary["groups"].items():
        t = s["median_time_s"]
        lines.append(f"{group:28s} {s['shapes']:6d} {s['mean_error_x100']:9.2f} {s['under_0.05']:6.3f} "
                     f"{s['under_0.10']:6.3f} {t['solver'] + t['refine']:15.2f} {t['total']:8.2f} "
                     f"{s['mean_error_x100_first_start']:11.2f} {s['mean_error_x100_oracle']:7.2f} "
                     f"{s['mean_direct_x100']:7.2f} {s['flipped_shapes']:7d}")
    text = "\n".join(lines) + "\n"
    with io.atomic_write(out_dir / "summary.txt", "w") as fh:
        fh.write(text)
    thresholds = np.linspace(0, 0.25, 101)
    curves = {f"{g} ({summary['groups'][g]['mean_error_x100']:.1f})":
              (thresholds, ev.cumulative_curve(np.concatenate(errors_by_group[g]), thresholds))
              for g in sorted(errors_by_group) if "/" not in g or g.endswith("-pose")}
    ev.plot_cumulative_curves(curves, out_dir / "cumulative.png", "SHREC'16 partial: scanmatch FSPM")
    print(text, end="")
    print(f"wrote {out_dir}/per_shape.csv, summary.json, summary.txt, cumulative.png")
    return 0


def remeshed(mesh: Mesh, fraction: float) -> Mesh:
    """A quadric-decimated copy of ``mesh`` with about ``fraction`` of its vertices."""
    return Mesh(*decimate(mesh.vertices, mesh.faces, max(4, round(fraction * mesh.n_vertices))), name=mesh.name)


def remeshed_pair(partial: Mesh, full: Mesh, part_copy: Mesh,
                  full_copy: Mesh) -> Callable[[np.ndarray], np.ndarray]:
    """The function that carries a map between two copies (:func:`remeshed`) to their originals.

    Each original part vertex takes the image of its nearest part-copy vertex, and that image
    its nearest original full vertex: (c,) full-copy vertex per part-copy vertex ->
    (p,) full vertex per part vertex. The SHREC'16 ground truth stays on the originals.
    """
    nearest_copy = cKDTree(part_copy.vertices).query(partial.vertices)[1]
    full_tree = cKDTree(full.vertices)
    return lambda copy_map: full_tree.query(full_copy.vertices[copy_map[nearest_copy]])[1].astype(np.int64)


#: Error x100 above which a map counts as failed when checking the matcher's confidence flag.
FAILED_ERROR_X100 = 10.0


def report_confidence(report: dict) -> dict | None:
    """The ``"confidence"`` entry of a match or pipeline report, None when the report has none.

    A pipeline report carries it in its stages: the delivered map's
    (:func:`scanmatch.pipeline.map_confidence`).
    """
    from .pipeline import map_confidence

    confidence = report.get("confidence")
    if confidence is None:
        return map_confidence(report.get("stages", {}))
    return confidence if isinstance(confidence, dict) else None


def _confidence_columns(confidence: dict | None) -> dict:
    """Table columns for a report's confidence (none when it has none)."""
    if confidence is None:
        return {}
    # The flag's inputs go in the table too: a changed flag rule can be judged on stored runs
    # (:func:`run_flag_check`) without rerunning them.
    return {"confidence_score": confidence.get("score"), "flagged": confidence.get("flagged"),
            **{key: confidence.get(key) for key in FLAG_FIGURES}}


def flag_precision_recall(failed: list[bool], flagged: list[bool]) -> dict:
    """How well a per-map flag finds failed maps.

    Args:
        failed: (m,) whether each map failed (the truth).
        flagged: (m,) whether the flag was raised on it.

    Returns:
        ``failed``, ``flagged`` and ``hits`` (counts), ``precision`` (hits /
        flagged) and ``recall`` (hits / failed), rounded; a ratio whose
        denominator is 0 is ``"n/a"``.
    """
    failed_ = np.asarray(failed, dtype=bool)
    flagged_ = np.asarray(flagged, dtype=bool)
    hits = int((failed_ & flagged_).sum())

    def ratio(den: int) -> float | str:
        return round(hits / den, 3) if den else "n/a"

    return {"failed": int(failed_.sum()), "flagged": int(flagged_.sum()), "hits": hits,
            "precision": ratio(int(flagged_.sum())), "recall": ratio(int(failed_.sum()))}


#: The confidence figures :func:`scanmatch.confidence.judge_figures` decides the flag from.
FLAG_FIGURES = ("distortion", "low_confidence_fraction", "orientation_score", "torn_area")
#: The per-map tables of the benchmarks that carry a confidence, and the run folders beside them.
FLAG_TABLES = ("per_pair.csv", "per_shape.csv")


def _stored_flag_rows(folder: Path) -> list[dict]:
    """One row per map of a finished benchmark folder: set, map, direct error x100, stored flag, figures.

    The figures come from the table's columns, or, in tables written before
    they were columns, from ``runs/<map>/report.json``; a map with neither is
    left out (its flag cannot be judged again).

    Raises:
        InputError: the folder holds no benchmark table.
    """
    table = next((folder / name for name in FLAG_TABLES if (folder / name).is_file()), None)
    if table is None:
        raise InputError(f"{folder}: no {' or '.join(FLAG_TABLES)} (a faust-scans, shrec16-partial or "
                         f"shrec16-topology output)")
    with open(table, newline="") as fh:
        rows = list(csv.DictReader(fh))
    out = []
    for row in rows:
        name = row.get("pair") or row.get("kid") or row.get("shape") or ""
        figures = {key: row.get(key) for key in FLAG_FIGURES}
        if not figures["distortion"]:
            report = folder / "runs" / name / "report.json"
            stored = report_confidence(json.loads(report.read_text())) if report.is_file() else None
            if stored is None:
                continue
            figures = {key: stored.get(key) for key in FLAG_FIGURES}
        # shrec16-partial tables hold errors as fractions (error_direct), the others x100 (direct).
        direct = float(row["direct"]) if "direct" in row else 100 * float(row["error_direct"])
        out.append({"set": folder.name, "map": name, "direct": direct,
                    "stored_flag": row.get("flagged") in ("True", "true", "1"),
                    **{key: (float(v) if v not in (None, "") else None) for key, v in figures.items()}})
    return out


def run_flag_check(folders: list[str], out: str) -> int:
    """The confidence flag of the current rule on the maps of finished benchmark runs, without rerunning them.

    Every map's stored figures (:data:`FLAG_FIGURES`) are judged again by
    :func:`scanmatch.confidence.judge_figures` and the flag is checked against
    the maps whose direct error exceeds :data:`FAILED_ERROR_X100`, per folder
    and over their union (the stored flag beside it). Writes ``flags.csv``
    and ``summary.json`` into ``out``.

    Raises:
        InputError: no folder given, or one that is no benchmark output.
    """
    from .confidence import judge_figures

    if not folders:
        raise InputError("--data is required for flag (finished faust-scans / shrec16-topology output folders)")
    rows = [row for folder in folders for row in _stored_flag_rows(Path(folder))]
    if not rows:
        raise InputError("no map in those folders has stored confidence figures")
    for row in rows:
        score, reasons = judge_figures(*(row[key] for key in FLAG_FIGURES))
        row.update(score=round(score, 4), flagged=bool(reasons), reasons="; ".join(reasons))

    def check(group: list[dict], flag_key: str) -> dict:
        return flag_precision_recall([r["direct"] > FAILED_ERROR_X100 for r in group], [r[flag_key] for r in group])

    summary = {"failed_means": f"direct error x100 > {FAILED_ERROR_X100:g}", "maps": len(rows),
               "union": check(rows, "flagged"), "union_stored_flag": check(rows, "stored_flag"),
               "per_set": {name: check([r for r in rows if r["set"] == name], "flagged")
                           for name in dict.fromkeys(r["set"] for r in rows)}}
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    write_rows_csv(out_dir / "flags.csv", rows)
    io.write_json(out_dir / "summary.json", summary)
    print(json.dumps(summary, indent=1))
    return 0


def _flag_summary(rows: list[dict], error_key: str) -> dict | None:
    """:func:`flag_precision_recall` over rows whose report had a confidence flag (None when none had)."""
    scored = [r for r in rows if r.get("flagged") is not None]
    if not scored:
        return None
    return {"failed_means": f"{error_key} error x100 > {FAILED_ERROR_X100:g}", "maps": len(scored),
            **flag_precision_recall([r[error_key] > FAILED_ERROR_X100 for r in scored],
                                    [bool(r["flagged"]) for r in scored])}


def _mean_of(values: list, digits: int) -> float | None:
    """Rounded mean of the values that are numbers (None and NaN are left out); None if there are none."""
    numbers = [v for v in values if v is not None and np.isfinite(v)]
    return round(float(np.mean(numbers)), digits) if numbers else None


def topkids_shapes(data: Path) -> tuple[Path, list[tuple[str, Path, Path, Path]], list[str]]:
    """The SHREC'16 topology (TOPKIDS) shapes of a folder.

    Returns:
        ``kid00.off`` (the reference), (kid, ``kidXX.off``, ``kidXX_ref.txt``,
        ``kidXX_sym.txt``) for every other kid with both ground-truth files,
        in natural order, and the kids skipped for lacking them.

    Raises:
        InputError: no folder, no ``kid00.off``, or no kid with ground truth.
    """
    reference = data / "kid00.off"
    if not reference.is_file():
        raise InputError(f"{data}: no kid00.off (expected the SHREC'16 topology layout: kid00.off, kidXX.off, "
                         f"kidXX_ref.txt, kidXX_sym.txt)")
    kids, skipped = [], []
    for path in sorted(data.glob("kid*.off"), key=lambda p: [int(t) if t.isdigit() else t
                                                            for t in re.split(r"(\d+)", p.name)]):
        if path == reference:
            continue
        ref, sym = data / f"{path.stem}_ref.txt", data / f"{path.stem}_sym.txt"
        if ref.is_file() and sym.is_file():
            kids.append((path.stem, path, ref, sym))
        else:
            skipped.append(path.stem)
    if not kids:
        raise InputError(f"{data}: no kidXX.off with kidXX_ref.txt and kidXX_sym.txt")
    return reference, kids, skipped


def topkids_ground_truth(ref: np.ndarray, sym: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Direct and mirrored ground truth on kid00 for every vertex of a kid.

    Args:
        ref: (p, 2) int 0-based rows (kid vertex, kid00 vertex), as
            :func:`io.read_ref_pairs` reads ``kidXX_ref.txt``.
        sym: (q, 2) int 0-based rows (kid vertex, its left/right mirror on
            the same kid) from ``kidXX_sym.txt``. The file is a self-map of
            the kid, not a second map to kid00: on the data, ref[sym[i]]
            lands on kid00's own mirror of ref[i] (``kid00_sym.txt``) at a
            median distance of 0, while sym[i] read as a kid00 vertex is
            ~20-45 units (about the body's half width) away from it. It
            leaves out a few percent of the vertices.
        n: vertex count of the kid.

    Returns:
        (n,) direct and (n,) mirrored int64 kid00 vertices; -1 = none.

    Raises:
        InputError: a kid vertex index outside [0, n).
    """
    for name, kid_vertices in (("ref", ref[:, 0]), ("sym", sym)):
        if kid_vertices.size and kid_vertices.max() >= n:
            raise InputError(f"{name}: kid vertex {int(kid_vertices.max())} >= the kid's {n} vertices "
                             f"(pairs of another kid?)")
    direct = np.full(n, -1, dtype=np.int64)
    rows = ref[:, 0] >= 0
    direct[ref[rows, 0]] = ref[rows, 1]
    mirrored = np.full(n, -1, dtype=np.int64)
    rows = (sym >= 0).all(axis=1)
    mirrored[sym[rows, 0]] = direct[sym[rows, 1]]
    return direct, mirrored


def topkids_reference_symmetry(reference: Path, full: Mesh) -> tuple[np.ndarray | None, dict]:
    """kid00's left/right self-map for the mirror handling: ``kid00_sym.txt`` (1-based, one
    kid00 vertex per kid00 vertex) when present, else one detected on kid00 as the pipeline
    does without ``inputs.template_symmetry`` (not used below the pipeline's quality floor).

    Returns:
        (n,) int64 map or None, and figures saying where it came from.
    """
    from .pipeline import MIN_SYMMETRY_QUALITY
    from .symmetry import cached_symmetry

    path = reference.with_name(f"{reference.stem}_sym.txt")
    if path.is_file():
        symmetry = io.read_vts(path, n_target=full.n_vertices)
        if len(symmetry) != full.n_vertices:
            raise InputError(f"{path}: {len(symmetry)} rows, expected one per {reference.name} vertex "
                             f"({full.n_vertices})")
        return symmetry, {"source": path.name}
    found = cached_symmetry(full.vertices, full.faces)
    used = found.quality >= MIN_SYMMETRY_QUALITY
    return (found.map if used else None), {"source": "detected" if used else "none",
                                           "quality": round(found.quality, 4)}


def vertex_map_scores(geo: np.ndarray, pred: np.ndarray, gt: np.ndarray, gt_mirrored: np.ndarray,
                      area: float) -> dict:
    """Princeton scores of a vertex map against direct and mirrored vertex ground truth.

    Args:
        geo: (n, n) float geodesic matrix of the full shape.
        pred: (p,) int predicted full vertex per part vertex; < 0 = unmatched.
        gt, gt_mirrored: (p,) int direct and mirrored ground-truth full
            vertices; < 0 = none.
        area: surface area of the full shape.

    Returns:
        ``direct``, ``mirrored`` and ``pointwise_best`` (p,) float errors
        (NaN = not scored); ``symmetric``: the protocol's errors, those of the
        better ground truth for the whole shape; ``flipped``: the mirrored one
        was better; ``mirror_fraction``: the fraction of points scored against
        both that are strictly closer to the mirrored ground truth (NaN if
        none).
    """
    direct = ev.vertex_gt_errors(geo, pred, gt, area)
    mirrored = ev.vertex_gt_errors(geo, pred, gt_mirrored, area)
    # The whole-shape choice is made on the vertices both ground truths cover, so the
    # few without a mirror do not tilt the comparison.
    _, flipped = ev.symmetric_best(np.where(np.isnan(mirrored), np.nan, direct), mirrored)
    both = np.isfinite(direct) & np.isfinite(mirrored)
    return {"direct": direct, "mirrored": mirrored, "pointwise_best": np.fmin(direct, mirrored),
            "symmetric": mirrored if flipped else direct, "flipped": flipped,
            "mirror_fraction": float(np.mean(mirrored[both] < direct[both])) if both.any() else float("nan")}


def run_shrec16_topology(data: str | None, out: str, options: MatchOptions, limit: int | None = None,
                         seed: int = 0) -> int:
    """Match every kid of SHREC'16 topology (TOPKIDS) to kid00 and score it (Princeton protocol).

    Each kidXX (touching parts glued) is the partial shape and kid00 the
    full one; errors are geodesic on kid00 over sqrt(area). The benchmark
    forgives symmetric solutions (the better of direct and mirrored ground
    truth per shape: ``symmetric``); the direct error is reported beside it.
    As in shrec16-partial, every kid is first moved by a seeded random rigid
    motion. Each kid is matched as the scan pipeline's match stage does: with
    its solver settings (``scanmatch bench`` passes
    :data:`~scanmatch.options.PIPELINE_MATCH_DEFAULTS` under the flags given:
    coarse-basis starts, longer solves, the consensus pick, the orientation
    term kept in refinement), then :func:`scanmatch.mirrors.finish_match`
    (the mirror handling with kid00's left/right map, ``kid00_sym.txt`` when
    present, else one detected on kid00 as the pipeline does). Writes
    ``per_shape.csv``, ``summary.json``, ``summary.txt``,
    ``cumulative.png`` and every kid's map (``maps/kidXX.map``, a kid00
    vertex per kid vertex, 0-based) into ``out``, so a new confidence or
    scoring can be tried on the maps without matching again.
    """
    from tqdm import tqdm

    from .config import MatchConfig
    from .mirrors import finish_match
    from .template_cache import prepare_template

    limb_swaps = MatchConfig.model_fields["limb_swaps"].default  # the pipeline's mirror handling, as users run it
    if not data:
        raise InputError("--data is required for shrec16-topology (folder with kid00.off, kidXX.off, "
                         "kidXX_ref.txt, kidXX_sym.txt)")
    out_dir = Path(out)
    reference, kids, skipped = topkids_shapes(Path(data))
    kids = kids[:limit] if limit else kids
    (out_dir / "maps").mkdir(parents=True, exist_ok=True)
    full = io.read_mesh(reference)
    area = surface_area(full.vertices, full.faces)
    geo = ev.cached_geodesic_matrix(full.vertices, full.faces)
    symmetry, symmetry_source = topkids_reference_symmetry(reference, full)
    prepared_full = prepare_template(full, options).shape
    unassessed = replace(options, assess=False)  # judged once final, as in the pipeline
    rows, errors = [], {"symmetric": [], "direct": [], "pointwise_best": []}
    bar = tqdm(kids, desc="shrec16-topology", unit="kid", file=sys.stderr)
    for i, (kid, path, ref_path, sym_path) in enumerate(bar):
        part = io.read_mesh(path)
        gt, gt_mirrored = topkids_ground_truth(io.read_ref_pairs(ref_path), io.read_ref_pairs(sym_path),
                                               part.n_vertices)
        R, t = _rigid_motion(seed * 100003 + i)
        t0 = time.perf_counter()
        result = match_partial(Mesh(part.vertices @ R.T + t, part.faces, name=part.name), full, unassessed,
                               prepared_full=prepared_full)
        match, extra, assessment = finish_match(result, symmetry, options, limb_swaps=limb_swaps)
        seconds = time.perf_counter() - t0
        io.write_map(out_dir / "maps" / f"{kid}.map", match)
        s = vertex_map_scores(geo, match, gt, gt_mirrored, area)
        scored = s["symmetric"][np.isfinite(s["symmetric"])]
        row = {"kid": kid, "vertices": part.n_vertices,
               "direct": round(100 * float(np.nanmean(s["direct"])), 3),
               "symmetric": round(100 * float(scored.mean()), 3),
               "pointwise_best": round(100 * float(np.nanmean(s["pointwise_best"])), 3),
               "mirror_fraction": round(s["mirror_fraction"], 4), "flipped": s["flipped"],
               "under_0.05": round(float(np.mean(scored <= 0.05)), 4),
               "under_0.10": round(float(np.mean(scored <= 0.10)), 4),
               "seconds": round(seconds, 2),
               "whole_body_mirrored": bool(extra.get("orientation", {}).get("flipped", False)),
               "relabelled_fraction": extra.get("orientation", {}).get("joint_relabelling", {})
               .get("mirrored_fraction", 0.0),
               **_confidence_columns(assessment.report() if assessment is not None else None)}
        rows.append(row)
        for key in errors:
            errors[key].append(s[key][np.isfinite(s[key])])
        bar.set_postfix_str(f"{kid} sym {row['symmetric']:.1f} direct {row['direct']:.1f}")
    bar.close()

    write_rows_csv(out_dir / "per_shape.csv", rows)
    all_errors = {key: np.concatenate(e) for key, e in errors.items()}
    summary = {"reference": reference.name, "kids": len(rows), "skipped": skipped, "options": asdict(options),
               "pose_seed": seed, "reference_symmetry": symmetry_source,
               # Means over kids of the per-kid mean (SHREC'16 style), then the symmetric one over all vertices.
               **{f"mean_{key}_x100": round(float(np.mean([r[key] for r in rows])), 2)
                  for key in ("symmetric", "direct", "pointwise_best")},
               "mean_symmetric_x100_vertices": round(100 * float(all_errors["symmetric"].mean()), 2),
               "under_0.05": round(float(np.mean(all_errors["symmetric"] <= 0.05)), 4),
               "under_0.10": round(float(np.mean(all_errors["symmetric"] <= 0.10)), 4),
               "mean_mirror_fraction": _mean_of([r["mirror_fraction"] for r in rows], 4),
               "flipped_shapes": int(sum(r["flipped"] for r in rows)),
               "median_seconds": round(statistics.median(r["seconds"] for r in rows), 2)}
    # A flip is no failure in this benchmark: the flag is checked against the symmetric error.
    flag = _flag_summary(rows, "symmetric")
    if flag:
        summary["flag"] = flag
    io.write_json(out_dir / "summary.json", summary)
    lines = [f"{'kid':6s} {'vertices':>8s} {'symmetric':>9s} {'direct':>7s} {'pw best':>7s} {'mirror':>6s} "
             f"{'flipped':>7s} {'seconds':>7s}"]
    lines += [f"{r['kid']:6s} {r['vertices']:8d} {r['symmetric']:9.2f} {r['direct']:7.2f} {r['pointwise_best']:7.2f} "
              f"{r['mirror_fraction']:6.3f} {str(r['flipped']):>7s} {r['seconds']:7.1f}" for r in rows]
    lines.append(f"{'mean':6s} {'':8s} {summary['mean_symmetric_x100']:9.2f} {summary['mean_direct_x100']:7.2f} "
                 f"{summary['mean_pointwise_best_x100']:7.2f} {summary['mean_mirror_fraction']:6.3f} "
                 f"{summary['flipped_shapes']:7d} {summary['median_seconds']:7.1f}")
    if flag:
        lines.append(f"flag ({flag['failed_means']}): precision {flag['precision']}, recall {flag['recall']} "
                     f"({flag['hits']} of {flag['failed']} failed maps flagged, {flag['flagged']} flagged)")
    text = "\n".join(lines) + "\n"
    with io.atomic_write(out_dir / "summary.txt", "w") as fh:
        fh.write(text)
    thresholds = np.linspace(0, 0.25, 101)
    curves = {f"{key} ({summary[f'mean_{key}_x100']:.1f})": (thresholds, ev.cumulative_curve(e, thresholds))
              for key, e in all_errors.items()}
    ev.plot_cumulative_curves(curves, out_dir / "cumulative.png", "SHREC'16 topology: scanmatch FSPM")
    print(text, end="")
    print(f"wrote {out_dir}/per_shape.csv, summary.json, summary.txt, cumulative.png")
    return 0


def _median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def run_speed(data: str | None, out: str, repeats: int = 5) -> int:
    """``scanmatch match`` end to end (a fresh process, no cache) against eigsh alone.

    Alternates the two measurements in one run so machine load hits both
    alike; reports medians and their ratio, per pair.
    """
    import scipy.sparse as sp
    import scipy.sparse.linalg as sla

    from .laplacian import cotangent_laplacian, spectral_shift

    if not data:
        raise InputError("--data is required for speed (SHREC'16 partial folder)")
    data_dir, out_dir = Path(data), Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    pairs = [p for p in shrec16_pairs(data_dir, ["cuts", "holes"]) if p[1] != "wolf"]
    chosen = [pairs[0], pairs[len(pairs) // 3], pairs[-1]]
    # Python caches bytecode on a module's first import; with PYTHONDONTWRITEBYTECODE set
    # (as on some CI machines) it would recompile the package in every timed run.
    # Compiling it once here makes each run start like a user's second one.
    compileall.compile_dir(str(Path(__file__).parent), quiet=2)  # a read-only install: nothing lost
    results = []
    for _, cls, partial_path, null_path in chosen:
        full = io.read_mesh(null_path)
        eig_times, match_times, reports = [], [], []
        for _ in range(repeats):
            t0 = time.perf_counter()
            L, mass = cotangent_laplacian(full.vertices, full.faces)
            t1 = time.perf_counter()
            # The reference is scipy's eigsh as it comes (its own LU, tol = 0), not the
            # matcher's tuned call, so a faster eigenbasis does not move the yardstick.
            sla.eigsh(L.tocsc(), k=50, M=sp.diags(mass).tocsc(), sigma=spectral_shift(L, mass), which="LM")
            eig_times.append(time.perf_counter() - t1)
            report = out_dir / f"report_{partial_path.stem}.json"
            t0 = time.perf_counter()
            proc = subprocess.run([sys.executable, "-m", "scanmatch.cli", "match", str(partial_path), str(null_path),
                                   "--out", str(out_dir / f"{partial_path.stem}.map"), "--report", str(report),
                                   "--no-cache"], capture_output=True, text=True)
            match_times.append(time.perf_counter() - t0)
            if proc.returncode != 0:
                raise InputError(f"scanmatch match failed on {partial_path.name}: {proc.stderr.strip()}")
            reports.append(json.loads(report.read_text())["timings"])
        med = {k: round(statistics.median(r[k] for r in reports), 3) for k in reports[0]}
        row = {"pair": f"{partial_path.stem} -> {cls}", "eigsh_full_s": round(statistics.median(eig_times), 3),
               "match_end_to_end_s": round(statistics.median(match_times), 3), "stage_medians_s": med}
        row["ratio"] = round(row["match_end_to_end_s"] / row["eigsh_full_s"], 2)
        results.append(row)
        print(f"{row['pair']:32s} eigsh {row['eigsh_full_s']:.3f} s  match {row['match_end_to_end_s']:.3f} s  "
              f"ratio {row['ratio']:.2f}  solver+refine {med['solver'] + med['refine']:.3f} s")
    io.write_json(out_dir / "speed.json", {"repeats": repeats, "pairs": results})
    print(f"wrote {out_dir}/speed.json")
    return 0


def run_scaling(out: str, data: str | None = None, repeats: int = 3) -> int:
    """Solver time (one start, all refinement rounds) at ~10k and ~160k vertices (paper Fig. 13).

    The big meshes are the same shapes midpoint-subdivided twice, so only the
    vertex count changes: the original vertices keep their indices, so both
    levels use the same refinement anchors, and descriptors on the fine
    meshes are copied from the nearest coarse vertex (SHOT at 160k vertices
    is a descriptor cost, not the solver's). Eigenbases are computed anew.
    The vertex-sized set-up (projecting descriptors, orientation operators)
    is done once per level outside the timed solve, as in the matcher, where
    it is part of preparing the shapes. Times are medians of ``repeats``
    runs; the MADMM iteration counts are reported so per-iteration costs
    can be compared too.
    """
    from threadpoolctl import threadpool_limits

    from .laplacian import cached_eigenbasis
    from .matching import (
        PreparedShape,
        common_unit,
        descriptor_radius,
        prepare_shape,
        refinement_samples,
        solve_and_refine,
        spectral_problem,
    )
    from .mesh import canonical_coordinates

    if not data or not (Path(data) / "null" / "david.off").exists():
        raise InputError("--data is required for scaling (the SHREC'16 partial folder, holding null/david.off)")
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    base = io.read_mesh(Path(data) / "null" / "david.off")
    part = io.read_mesh(Path(data) / "cuts" / "cuts_david_shape_1.off")
    label = "SHREC'16 cuts_david_shape_1 -> david"
    opts = MatchOptions(cache=False)
    unit = common_unit(base)
    radius = descriptor_radius(base, opts, unit)
    coarse = [prepare_shape(m, opts, unit, radius) for m in (part, base)]
    samples = refinement_samples(coarse[0], opts)
    results = []
    for level in (0, 2):
        prepared = []
        for mesh, c in zip((part, base), coarse):
            if level == 0:
                prepared.append(c)
                continue
            fine = Mesh(*subdivide(mesh.vertices, mesh.faces, level), name=f"{mesh.name}-x{4 ** level}")
            vertices = canonical_coordinates(fine.vertices, unit)
            basis = cached_eigenbasis(vertices, fine.faces, opts.k, cache_dir=False)
            _, nearest = cKDTree(mesh.vertices).query(fine.vertices)
            prepared.append(PreparedShape(fine, basis, surface_area(vertices, fine.faces), c.descriptors[nearest],
                                          points=vertices))
        solver_times, iterations = [], 0
        with threadpool_limits(limits=1, user_api="blas"):
            # The coarse mesh's samples at every level: the subdivision keeps their indices.
            problem = spectral_problem(prepared[0], prepared[1], opts, samples=samples)
            for _ in range(repeats):
                t0 = time.perf_counter()
                _, iterations = solve_and_refine(prepared[0], prepared[1], opts, problem)
                solver_times.append(time.perf_counter() - t0)
        median = statistics.median(solver_times)
        results.append({"vertices_full": prepared[1].mesh.n_vertices, "vertices_partial": prepared[0].mesh.n_vertices,
                        "anchors": len(samples), "iterations": iterations, "solver_plus_refine_s": round(median, 3),
                        "ms_per_iteration": round(1000 * median / iterations, 3),
                        "runs_s": [round(t, 3) for t in solver_times]})
        print(f"{prepared[1].mesh.n_vertices:7d} vertices: solver + refinement median {median:.3f} s over "
              f"{repeats} runs, {iterations} MADMM iterations", flush=True)
    ratio = results[1]["solver_plus_refine_s"] / results[0]["solver_plus_refine_s"]
    per_iteration = results[1]["ms_per_iteration"] / results[0]["ms_per_iteration"]
    io.write_json(out_dir / "scaling.json", {"shape": label, "repeats": repeats, "levels": results,
                                             "ratio": round(ratio, 3), "ratio_per_iteration": round(per_iteration, 3)})
    print(f"ratio {results[1]['vertices_full']} / {results[0]['vertices_full']} vertices: {ratio:.2f} "
          f"({per_iteration:.2f} per iteration); wrote {out_dir}/scaling.json")
    return 0


#: The files of one pair in a scan benchmark folder (``python -m data_tools.faust_scans`` writes them).
SCAN_PAIR_FILES = {"scan": "scan.ply", "template": "template.ply", "template_symmetry": "template_symmetry.map",
                   "scan_ground_truth": "scan.gt.txt"}


def scan_pairs(data: Path) -> list[Path]:
    """The pair folders of a scan benchmark folder, in natural order.

    Raises:
        InputError: no folder, or a pair folder missing one of :data:`SCAN_PAIR_FILES`.
    """
    if not data.is_dir():
        raise InputError(f"{data}: no such folder (make one with `python -m data_tools.faust_scans --data "
                         f"../shared/data/faust_r --out {data}`)")
    folders = sorted((p for p in data.iterdir() if p.is_dir()),
                     key=lambda p: [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", p.name)])
    for folder in folders:
        missing = [name for name in SCAN_PAIR_FILES.values() if not (folder / name).is_file()]
        if missing:
            raise InputError(f"{folder}: a scan pair needs {', '.join(SCAN_PAIR_FILES.values())}; missing "
                             f"{', '.join(missing)}")
    if not folders:
        raise InputError(f"{data}: no pair folders (each holds {', '.join(SCAN_PAIR_FILES.values())})")
    return folders


def scan_pair_runs(data: str | None, suite: str, out_dir: Path, overrides: list[str] | None,
                   give_symmetry: bool = True) -> Iterator[tuple[Path, Path, dict]]:
    """Every pair folder of a scan benchmark through the scan pipeline: (pair folder, run folder, report).

    ``give_symmetry`` False runs the pipeline without the pair's template symmetry, as most users run
    it (the pipeline then detects its own); the report is then scored here with the true symmetry,
    so its symmetric figures and mirror fraction are measured against the truth all the same.

    Raises:
        InputError: no ``data``, a bad pair folder, or a pair whose run failed (naming it).
    """
    from .pipeline import run_pipeline

    if not data:
        raise InputError(f"--data is required for {suite} (a folder made by python -m data_tools.faust_scans)")
    for folder in scan_pairs(Path(data)):
        run = out_dir / "runs" / folder.name
        inputs = [f"inputs.{key}={folder / file}" for key, file in SCAN_PAIR_FILES.items()
                  if give_symmetry or key != "template_symmetry"]
        (_, report, error), = run_pipeline("scan_to_template", run, overrides=[*inputs, *(overrides or [])])
        if error:
            raise InputError(f"{folder.name}: {error}")
        if not give_symmetry:
            from .export import score_scan_map

            template = io.read_mesh(folder / SCAN_PAIR_FILES["template"])
            symmetry = io.read_map(folder / SCAN_PAIR_FILES["template_symmetry"], n_expected=template.n_vertices,
                                   n_target=template.n_vertices)
            report["evaluation"] = score_scan_map(run / "scan_to_template.map",
                                                  folder / SCAN_PAIR_FILES["scan_ground_truth"], template, symmetry)
        yield folder, run, report


def run_faust_scans(data: str | None, out: str, overrides: list[str] | None = None,
                    give_symmetry: bool = True) -> int:
    """Every scan pair of a benchmark folder through the whole scan pipeline, scored.

    ``data`` holds one folder per pair with :data:`SCAN_PAIR_FILES` (made
    from FAUST by ``python -m data_tools.faust_scans``: a virtual scan of one
    pose against another pose as the template). Scores ``scan_to_template.map``
    against the direct ground truth (a left/right flip counts as an error),
    and also reports the symmetric and point-wise-best scores, how many
    pairs came out flipped, and the mirror fraction (scored points closer to
    the mirrored ground truth than to the direct one). When the reports carry
    the matcher's confidence, its flag is checked against the pairs whose
    direct error exceeds :data:`FAILED_ERROR_X100`. ``give_symmetry`` False: the pipeline gets no
    template symmetry and detects its own (:func:`scan_pair_runs`).
    """
    out_dir = Path(out)
    rows = []
    for folder, _, report in scan_pair_runs(data, "faust-scans", out_dir, overrides, give_symmetry):
        name = folder.name
        ev_ = report["evaluation"]
        row = {"pair": name, "scan_points": report["stages"]["load"]["points"], "seconds": report["seconds"],
               "direct": ev_["error_direct_x100"], "symmetric": ev_["error_symmetric_x100"],
               "pointwise_best": ev_["error_pointwise_best_x100"], "flipped": ev_["flipped"],
               "mirror_fraction": ev_.get("mirror_fraction"), **_confidence_columns(report_confidence(report)),
               "genus": report["stages"]["remesh"]["topology"].get("genus"),
               # A rerun reuses finished stages: their times are then cache loads.
               "cached_stages": sum(bool(st.get("cached")) for st in report["stages"].values()),
               **{f"t_{s}": report["stages"][s]["seconds"] for s in report["stages"]}}
        rows.append(row)
        print(f"{name}: direct {row['direct']:.2f}  symmetric {row['symmetric']:.2f}  point-wise best "
              f"{row['pointwise_best']:.2f}  mirror fraction {row['mirror_fraction']}  flipped {row['flipped']}  "
              f"{row['seconds']:.1f} s", flush=True)
    write_rows_csv(out_dir / "per_pair.csv", rows)
    summary = {"pairs": len(rows),
               "mean_direct_x100": round(float(np.mean([r["direct"] for r in rows])), 2),
               "mean_symmetric_x100": round(float(np.mean([r["symmetric"] for r in rows])), 2),
               "mean_pointwise_best_x100": round(float(np.mean([r["pointwise_best"] for r in rows])), 2),
               "mean_mirror_fraction": _mean_of([r["mirror_fraction"] for r in rows], 4),
               "flipped_pairs": int(sum(r["flipped"] for r in rows)),
               "median_seconds": round(statistics.median(r["seconds"] for r in rows), 2),
               "median_stage_seconds": {k[2:]: round(statistics.median(r[k] for r in rows), 2)
                                        for k in rows[0] if k.startswith("t_")}}
    flag = _flag_summary(rows, "direct")
    if flag:
        summary["flag"] = flag
    io.write_json(out_dir / "summary.json", summary)
    print(json.dumps(summary, indent=1))
    return 0


def exported_scan_texture(run: Path):
    """The textured scan a run wrote (``mesh_textured.obj`` and its images), read back from the files."""
    from . import texture as tx

    mesh, face_uv, material, materials = io.read_obj_materials(run / "mesh_textured.obj")
    names = [name for name, _ in materials]
    seam = material == names.index("seams") if "seams" in names else np.zeros(len(material), dtype=bool)
    seam_image = io.read_image(dict(materials)["seams"]) if seam.any() else None
    return mesh, tx.ScanTexture(face_uv, seam.astype(np.int64), seam_image, int(seam.sum()))


def scan_colour_check(atlas, mesh: Mesh, mesh_map: np.ndarray, scan_texture, points: np.ndarray,
                      gt_face: np.ndarray, gt_bary: np.ndarray) -> dict:
    """Scanner colours with a known answer: each point coloured by the template texture at its ground truth.

    Baked back into the template's texture space
    (:func:`scanmatch.texture.bake_scan_colors`), a perfect map gives the
    template's own texture on every seen texel. Returns the fraction of the
    atlas' texels seen and the median difference (0-255, largest channel)
    from the template's texture on them.
    """
    from . import texture as tx

    known = gt_face >= 0
    image = atlas.texture.image
    colours = tx.sample_image(image, np.einsum("pi,pij->pj", gt_bary[known], atlas.texture.face_uv[gt_face[known]]))
    h, w = image.shape[:2]
    rgba, seen = tx.bake_scan_colors(mesh.vertices, mesh.faces, scan_texture.face_uv, scan_texture.face_material == 0,
                                     points[known], colours[:, :3] / 255, h, w, mesh_map=mesh_map, atlas=atlas)
    on_atlas = tx.rasterize_uv(atlas.texture.face_uv, h, w)[0] >= 0
    difference = np.abs(rgba[..., :3].astype(np.float64) - image[..., :3]).max(axis=2)[seen & on_atlas]
    return {"scan_colors_seen_fraction": round(float(seen[on_atlas].mean()), 4),
            "scan_colors_median_difference": float(np.median(difference)) if difference.size else None}


def run_texture(data: str | None, out: str, overrides: list[str] | None = None, samples: int = 5000) -> int:
    """Texture fidelity on scan pairs: does the exported textured scan show what the map says?

    Every pair of ``data`` (as for :func:`run_faust_scans`) runs through the
    scan pipeline; the textured OBJ it wrote is read back and scored by
    :func:`scanmatch.evaluation.texture_fidelity`: the texture's error
    (geodesic distance of the template point the UV names to the ground
    truth) against the map's own at the same scanner points (target: within
    10 %), and the faces that straddle a seam (target 0).
    """
    from .config import load_pipeline
    from .evaluation import texture_fidelity
    from .export import template_atlas
    out_dir = Path(out)
    rows = []
    size = load_pipeline("scan_to_template", overrides or []).export.texture_size
    for folder, run, report in scan_pair_runs(data, "texture", out_dir, overrides):
        name = folder.name
        atlas = template_atlas(folder / SCAN_PAIR_FILES["template"], size)
        mesh, scan_texture = exported_scan_texture(run)
        mesh_map = io.read_map(run / "mesh_to_template.map", n_expected=mesh.n_vertices,
                               n_target=len(atlas.vertices))
        points = io.read_mesh(folder / SCAN_PAIR_FILES["scan"]).vertices
        gt_face, gt_bary = io.read_scan_gt(folder / SCAN_PAIR_FILES["scan_ground_truth"])
        point_map = io.read_map(run / "scan_to_template.map", n_expected=len(points))
        fig = texture_fidelity(atlas.vertices, atlas.faces, mesh.vertices, mesh.faces, mesh_map, scan_texture,
                               atlas, points, gt_face, gt_bary, point_map, samples=samples)
        fig.update(scan_colour_check(atlas, mesh, mesh_map, scan_texture, points, gt_face, gt_bary))
        row = {"pair": name, **fig, "baked_fraction": round(fig["baked_faces"] / max(fig["faces"], 1), 4),
               "pipeline_error_direct_x100": report["evaluation"]["error_direct_x100"],
               "export_seconds": report["stages"]["export"]["seconds"]}
        rows.append(row)
        print(f"{name}: texture {fig['texture_error_x100']:.3f}  map {fig['map_error_x100']:.3f}  ratio "
              f"{fig['ratio']}  straddling {fig['straddling_faces']}  baked {fig['baked_faces']}/{fig['faces']}",
              flush=True)
    write_rows_csv(out_dir / "per_pair.csv", rows)
    texture_mean = float(np.mean([r["texture_error_x100"] for r in rows]))
    map_mean = float(np.mean([r["map_error_x100"] for r in rows]))
    summary = {"pairs": len(rows), "samples_per_pair": samples,
               "mean_texture_error_x100": round(texture_mean, 3), "mean_map_error_x100": round(map_mean, 3),
               "ratio_of_means": round(texture_mean / map_mean, 4), "max_ratio": max(r["ratio"] for r in rows),
               "pairs_within_10_percent": int(sum(r["ratio"] <= 1.1 for r in rows)),
               "straddling_faces": int(sum(r["straddling_faces"] for r in rows)),
               "median_baked_fraction": round(statistics.median(r["baked_fraction"] for r in rows), 4),
               "median_scan_colors_seen_fraction": round(statistics.median(r["scan_colors_seen_fraction"]
                                                                           for r in rows), 4),
               "median_scan_colors_difference": statistics.median(r["scan_colors_median_difference"] for r in rows),
               "median_export_seconds": round(statistics.median(r["export_seconds"] for r in rows), 2)}
    io.write_json(out_dir / "summary.json", summary)
    print(json.dumps(summary, indent=1))
    return 0
def run_batch(data: str | None, out: str, count: int | None = None, overrides: list[str] | None = None) -> int:
    """The ``batch`` suite: throughput, memory, cache and recovery of a batch (:mod:`scanmatch.bench_batch`)."""
    from .bench_batch import run_batch_bench

    return run_batch_bench(data, out, count or 20, overrides)
