"""What the capture-frame turn test (scanmatch.turns) would do to finished faust-scans runs.

For every pair of a finished ``scanmatch bench faust-scans`` output, the
run's matched mesh (``mesh.ply``) is matched again with the pipeline's
matcher options, so that the refinement runs on the same spectral problem;
:func:`scanmatch.turns.resolve_turn_in_frame` then decides on the stored final
map exactly as the pipeline step would after the joint relabelling (its input
is that map whenever the step does not fire), and both maps are scored per
mesh vertex against the pair's ground truth (each vertex takes the ground
truth of its nearest scan point; geodesic on the template over sqrt(area),
x100: close to, not the same as, the bench's per-point score).

    python -m data_tools.turn_study --data out/hold_inter --runs out/bench_hold [--pairs 027_to_010,...] [--out DIR]

Prints one line per pair and writes ``turn_study.csv`` into ``--out`` (default ``--runs``).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from scanmatch import io
from scanmatch.errors import InputError


def mesh_ground_truth(mesh_vertices: np.ndarray, scan_points: np.ndarray, face: np.ndarray, bary: np.ndarray,
                      template_faces: np.ndarray) -> np.ndarray:
    """(v,) template vertex per mesh vertex: the ground truth of its nearest inlier scan point.

    Args:
        mesh_vertices: (v, 3) float; scan_points: (p, 3) float.
        face: (p,) int template triangle per point (-1: outlier); bary: (p, 3) float weights.
        template_faces: (f, 3) int.
    """
    inlier = face >= 0
    if not inlier.any():
        raise InputError("the scan ground truth has no inlier point")
    vertex = template_faces[face[inlier], np.argmax(bary[inlier], axis=1)]
    _, nearest = cKDTree(scan_points[inlier]).query(mesh_vertices)
    return vertex[nearest]


def study_pair(folder: Path, run: Path) -> dict:
    """The turn test on one finished pair: its figures and the mesh-level direct error before and after."""
    from scanmatch import evaluation as ev
    from scanmatch.config import load_pipeline
    from scanmatch.correspondence import orientation_scorer
    from scanmatch.matching import match_partial, refine_from_map
    from scanmatch.mesh import surface_area, vertex_normals
    from scanmatch.turns import normal_agreement, resolve_turn_in_frame

    mesh = io.read_mesh(run / "mesh.ply")
    template = io.read_mesh(folder / "template.ply")
    symmetry = io.read_map(folder / "template_symmetry.map", n_expected=template.n_vertices,
                           n_target=template.n_vertices)
    stored = io.read_map(run / "mesh_to_template.map", n_expected=mesh.n_vertices, n_target=template.n_vertices)
    face, bary = io.read_scan_gt(folder / "scan.gt.txt")
    truth = mesh_ground_truth(mesh.vertices, io.read_mesh(folder / "scan.ply").vertices, face, bary, template.faces)
    options = dataclasses.replace(load_pipeline("scan_to_template", []).match.matcher_options(), assess=False)
    result = match_partial(mesh, template, options)
    part_normals = vertex_normals(mesh.vertices, mesh.faces)
    full_normals = vertex_normals(template.vertices, template.faces)
    chosen, figures = resolve_turn_in_frame(
        stored, symmetry, lambda m: refine_from_map(result, m, options),
        lambda m: normal_agreement(part_normals, full_normals, m),
        orientation=orientation_scorer(mesh.vertices, mesh.faces, template.vertices, template.faces))
    geo = ev.cached_geodesic_matrix(template.vertices, template.faces)
    unit = float(np.sqrt(surface_area(template.vertices, template.faces)))
    return {"pair": folder.name, **figures,
            "direct_before": round(100 * float(geo[stored, truth].mean()) / unit, 2),
            "direct_after": round(100 * float(geo[chosen, truth].mean()) / unit, 2)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m data_tools.turn_study", description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, help="the pair folders (python -m data_tools.faust_scans)")
    parser.add_argument("--runs", required=True, help="the finished scanmatch bench faust-scans output")
    parser.add_argument("--pairs", help="only these pairs (comma-separated)")
    parser.add_argument("--out", help="folder for turn_study.csv (default: --runs)")
    args = parser.parse_args(argv)
    from scanmatch.bench import write_rows_csv

    try:
        data, runs = Path(args.data), Path(args.runs)
        names = args.pairs.split(",") if args.pairs else sorted(p.name for p in (runs / "runs").iterdir())
        rows = []
        for name in names:
            row = study_pair(data / name, runs / "runs" / name)
            rows.append(row)
            print(", ".join(f"{k} {v}" for k, v in row.items()), flush=True)
        out = Path(args.out or runs)
        out.mkdir(parents=True, exist_ok=True)
        write_rows_csv(out / "turn_study.csv", rows)
    except (InputError, FileNotFoundError) as exc:
        print(f"turn_study: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
