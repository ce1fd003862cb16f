"""Benchmarks: accuracy on SHREC'16 partial, end-to-end speed, size scaling.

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
from dataclasses import asdict
from pathlib import Path

import numpy as np

from . import evaluation as ev
from . import io
from .correspondence import spectral_map
from .errors import InputError
from .matching import MatchOptions, match_partial
from .mesh import Mesh, random_rigid_motion, subdivide, surface_area

TIMING_KEYS = ("laplacian", "eigen", "descriptors", "solver", "refine", "map", "total")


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


def run_shrec16_partial(data: str | None, out: str, options: MatchOptions, sets: list[str] | None = None,
                        limit: int | None = None, seed: int = 0) -> int:
    """Match every partial shape to its null shape and score it (Princeton protocol).

    Every partial shape is moved by a seeded random rigid motion first, so
    shapes stored in their null pose cannot profit from extrinsic alignment.
    Writes ``per_shape.csv``, ``summary.json``, ``summary.txt`` and
    ``cumulative.png`` into ``out``.
    """
    from tqdm import tqdm

    if not data:
        raise InputError("--data is required for shrec16-partial (folder with cuts/, holes/, null/)")
    data_dir, out_dir = Path(data), Path(out)
    pairs = shrec16_pairs(data_dir, sets or ["cuts", "holes"])
    if limit:
        by_set: dict[str, list] = {}
        for p in pairs:
            by_set.setdefault(p[0], []).append(p)
        pairs = [p for group in by_set.values() for p in group[:limit]]
    out_dir.mkdir(parents=True, exist_ok=True)
    nulls: dict[str, tuple[Mesh, np.ndarray, float]] = {}
    rows = []
    errors_by_group: dict[str, list[np.ndarray]] = {}
    bar = tqdm(pairs, desc="shrec16-partial", unit="pair", file=sys.stderr)
    for i, (set_name, cls, partial_path, null_path) in enumerate(bar):
        if cls not in nulls:
            full = io.read_mesh(null_path)
            bar.set_postfix_str(f"geodesics {cls}")
            geo = ev.cached_geodesic_matrix(full.vertices, full.faces)
            nulls[cls] = (full, geo, surface_area(full.vertices, full.faces))
        full, geo, full_area = nulls[cls]
        partial = io.read_mesh(partial_path)
        gt_face, gt_bary = io.read_baryc_gt(partial_path.with_suffix(".baryc_gt"))
        sym_face, sym_bary = io.read_baryc_gt(partial_path.with_suffix(".baryc_gt_sym"))
        valid = gt_face >= 0
        offset = np.linalg.norm(partial.vertices[valid] - _gt_positions(full, gt_face, gt_bary)[valid], axis=1)
        null_pose = bool(np.median(offset) < 1e-3 * np.sqrt(full_area))
        R, t = _rigid_motion(seed * 100003 + i)
        moved = Mesh(partial.vertices @ R.T + t, partial.faces, name=partial.name)
        bar.set_postfix_str(partial_path.stem)
        result = match_partial(moved, full, options)
        err_direct = ev.point_errors(geo, full.faces, result.map, gt_face, gt_bary, full_area)
        err_sym = ev.point_errors(geo, full.faces, result.map, sym_face, sym_bary, full_area)
        err, used_sym = ev.symmetric_best(err_direct, err_sym)
        # How good the pick among the candidates is: the first seed alone, and the best candidate in hindsight.
        candidate_errors = []
        for Q in result.candidates:
            m, _ = spectral_map(result.partial.basis.evecs, result.full.basis.evecs, Q)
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
               "under_0.10": float(np.nanmean(err[~np.isnan(err)] <= 0.10))}
        row.update({f"t_{k}": round(result.timings.get(k, 0.0), 4) for k in TIMING_KEYS})
        rows.append(row)
        for group in (set_name, f"{set_name}/{cls}", f"{set_name}/{'null' if null_pose else 'other'}-pose"):
            errors_by_group.setdefault(group, []).append(err[~np.isnan(err)])
        bar.set_postfix_str(f"{partial_path.stem} err {100 * row['error']:.1f}")
    bar.close()

    with io.atomic_write(out_dir / "per_shape.csv", "w") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    summary = {"options": asdict(options), "pose_seed": seed, "groups": {}}
    for group, errs in sorted(errors_by_group.items()):
        all_err = np.concatenate(errs)
        members = [r for r in rows if group in (r["set"], f"{r['set']}/{r['class']}",
                                                f"{r['set']}/{'null' if r['null_pose'] else 'other'}-pose")]
        summary["groups"][group] = {
            "shapes": len(members),
            # Mean over shapes of the per-shape mean (SHREC'16 style), and over all vertices.
            "mean_error_x100": round(100 * float(np.mean([r["error"] for r in members])), 2),
            "mean_error_x100_vertices": round(100 * float(all_err.mean()), 2),
            # The same, had the matcher kept its first start, or picked the best candidate in hindsight.
            "mean_error_x100_first_start": round(100 * float(np.mean([r["error_first_start"] for r in members])), 2),
            "mean_error_x100_oracle": round(100 * float(np.mean([r["error_oracle"] for r in members])), 2),
            "under_0.05": round(float((all_err <= 0.05).mean()), 4),
            "under_0.10": round(float((all_err <= 0.10).mean()), 4),
            "median_time_s": {k: round(statistics.median(r[f"t_{k}"] for r in members), 3) for k in TIMING_KEYS},
        }
    io.write_json(out_dir / "summary.json", summary)
    lines = [f"{'group':28s} {'shapes':>6s} {'err x100':>9s} {'<0.05':>6s} {'<0.10':>6s} {'solver+refine s':>15s} "
             f"{'total s':>8s} {'first start':>11s} {'oracle':>7s}"]
    for group, s in summary["groups"].items():
        t = s["median_time_s"]
        lines.append(f"{group:28s} {s['shapes']:6d} {s['mean_error_x100']:9.2f} {s['under_0.05']:6.3f} "
                     f"{s['under_0.10']:6.3f} {t['solver'] + t['refine']:15.2f} {t['total']:8.2f} "
                     f"{s['mean_error_x100_first_start']:11.2f} {s['mean_error_x100_oracle']:7.2f}")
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
    # (as on some CI machines) it would recompile the package in every timed run (~0.08 s).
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
    from scipy.spatial import cKDTree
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


def run_faust_scans(data: str | None, out: str, overrides: list[str] | None = None) -> int:
    """Every scan pair of a benchmark folder through the whole scan pipeline, scored.

    ``data`` holds one folder per pair with :data:`SCAN_PAIR_FILES` (made
    from FAUST by ``python -m data_tools.faust_scans``: a virtual scan of one
    pose against another pose as the template). Scores ``scan_to_template.map``
    against the direct ground truth (a left/right flip counts as an error),
    and also reports the symmetric and point-wise-best scores and how many
    pairs came out flipped.
    """
    from .pipeline import run_pipeline

    if not data:
        raise InputError("--data is required for faust-scans (a folder made by python -m data_tools.faust_scans)")
    out_dir = Path(out)
    rows = []
    for folder in scan_pairs(Path(data)):
        name = folder.name
        inputs = [f"inputs.{key}={folder / file}" for key, file in SCAN_PAIR_FILES.items()]
        (_, report, error), = run_pipeline("scan_to_template", out_dir / "runs" / name,
                                           overrides=[*inputs, *(overrides or [])])
        if error:
            raise InputError(f"{name}: {error}")
        ev_ = report["evaluation"]
        row = {"pair": name, "scan_points": report["stages"]["load"]["points"], "seconds": report["seconds"],
               "direct": ev_["error_direct_x100"], "symmetric": ev_["error_symmetric_x100"],
               "pointwise_best": ev_["error_pointwise_best_x100"], "flipped": ev_["flipped"],
               "genus": report["stages"]["remesh"]["topology"].get("genus"),
               # A rerun reuses finished stages: their times are then cache loads.
               "cached_stages": sum(bool(st.get("cached")) for st in report["stages"].values()),
               **{f"t_{s}": report["stages"][s]["seconds"] for s in report["stages"]}}
        rows.append(row)
        print(f"{name}: direct {row['direct']:.2f}  symmetric {row['symmetric']:.2f}  point-wise best "
              f"{row['pointwise_best']:.2f}  flipped {row['flipped']}  {row['seconds']:.1f} s", flush=True)
    with io.atomic_write(out_dir / "per_pair.csv", "w") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    summary = {"pairs": len(rows),
               "mean_direct_x100": round(float(np.mean([r["direct"] for r in rows])), 2),
               "mean_symmetric_x100": round(float(np.mean([r["symmetric"] for r in rows])), 2),
               "mean_pointwise_best_x100": round(float(np.mean([r["pointwise_best"] for r in rows])), 2),
               "flipped_pairs": int(sum(r["flipped"] for r in rows)),
               "median_seconds": round(statistics.median(r["seconds"] for r in rows), 2),
               "median_stage_seconds": {k[2:]: round(statistics.median(r[k] for r in rows), 2)
                                        for k in rows[0] if k.startswith("t_")}}
    io.write_json(out_dir / "summary.json", summary)
    print(json.dumps(summary, indent=1))
    return 0
