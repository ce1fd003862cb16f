"""Part-to-part pairs from FAUST: two people in two poses, both cut, with ground truth kept.

Each pair takes two FAUST_r shapes of different people and poses
(:func:`data_tools.faust_scans.inter_subject_pairs`), gives the second the
first one's surface area (:func:`data_tools.faust_scans.common_metric`), and
cuts both with their own seeded planes: each shape keeps the side of a
random plane holding a drawn fraction of its area (largest component), so
the two parts overlap only partly. Ground truth goes through the ``.vts``
rows, from every vertex of part A to its vertex on the *uncut* shape B (and
to its left/right mirror), so the evaluator measures geodesics on the whole
of B and scores only the A vertices whose match lies on part B.

Files per pair folder: ``a.ply``, ``b.ply`` (the parts), ``b_full.ply``,
``b_vertices.map`` (each part-B vertex's index on b_full), ``gt.map`` and
``gt_sym.map`` (each part-A vertex's b_full vertex), ``pair.json`` (shapes,
kept areas, seed). The same seed gives the same files.

    python -m data_tools.faust_cuts --data ../shared/data/faust_r --out out/faust_cuts --pairs 10
    python -m data_tools.faust_cuts --data ../shared/data/faust_r --out out/faust_cuts_holdout \
        --seed 100 --first 10 --shift 4      # other people pairs, poses and cuts
    scanmatch bench part-to-part --data out/faust_cuts --out out/bench_p2p --methods fspm-p2p,fspm,jad
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

from data_tools.faust_scans import _vertex_correspondence, common_metric, inter_subject_pairs
from scanmatch import io
from scanmatch.errors import InputError
from scanmatch.mesh import Mesh, largest_component_faces, remove_unreferenced_vertices, vertex_areas

#: Fraction of a shape's area each cut keeps, drawn uniformly in this range.
KEPT_AREA = (0.6, 0.85)


def plane_cut(mesh: Mesh, kept_fraction: float, rng: np.random.Generator) -> np.ndarray:
    """(n,) bool vertices of ``mesh`` on the side of a random plane holding ``kept_fraction`` of its area.

    The plane's normal is drawn uniformly on the sphere; its offset is the
    area-weighted quantile of the vertices' heights along it.
    """
    normal = rng.standard_normal(3)
    normal /= np.linalg.norm(normal)
    height = mesh.vertices @ normal
    areas = vertex_areas(mesh.vertices, mesh.faces)
    order = np.argsort(height)
    cumulative = np.cumsum(areas[order]) / areas.sum()
    keep = np.zeros(mesh.n_vertices, dtype=bool)
    keep[order[: int(np.searchsorted(cumulative, kept_fraction)) + 1]] = True
    return keep


def cut_part(mesh: Mesh, keep: np.ndarray, name: str) -> tuple[Mesh, np.ndarray]:
    """The largest connected piece of the faces whose vertices are all kept.

    Returns:
        the part, and (p,) int64 each part vertex's index on ``mesh``.
    """
    faces = mesh.faces[keep[mesh.faces].all(axis=1)]
    largest, _ = largest_component_faces(mesh.n_vertices, faces)
    faces = faces[largest]
    used = np.unique(faces)
    vertices, part_faces = remove_unreferenced_vertices(mesh.vertices, faces)
    return Mesh(vertices, part_faces, name=name), used


def make_pair(data: Path, a_id: int, b_id: int, out: Path, seed: int) -> dict:
    """Write one part-to-part pair folder (see the module doc); returns its ``pair.json`` record."""
    names = [f"tr_reg_{i:03d}" for i in (a_id, b_id)]
    for name in names:
        if not (data / "off" / f"{name}.off").is_file():
            raise InputError(f"{data}/off/{name}.off not found (FAUST_r layout: off/, corres/)")
    shape_a, shape_b = (io.read_mesh(data / "off" / f"{name}.off") for name in names)
    shape_b = dataclasses.replace(shape_b, vertices=common_metric(shape_b.vertices, shape_b.faces, shape_a))
    vts_a = io.read_vts(data / "corres" / f"{names[0]}.vts", n_target=shape_a.n_vertices)
    vts_b = io.read_vts(data / "corres" / f"{names[1]}.vts", n_target=shape_b.n_vertices)
    sym_b = io.read_vts(data / "corres" / f"{names[1]}.sym.vts", n_target=shape_b.n_vertices)
    rng = np.random.default_rng(seed)
    kept = rng.uniform(*KEPT_AREA, size=2)
    part_a, a_vertices = cut_part(shape_a, plane_cut(shape_a, kept[0], rng), f"{names[0]}-cut")
    part_b, b_vertices = cut_part(shape_b, plane_cut(shape_b, kept[1], rng), f"{names[1]}-cut")
    a_to_b = _vertex_correspondence(shape_a.vertices, vts_a, vts_b)[a_vertices]
    a_to_b_sym = _vertex_correspondence(shape_a.vertices, vts_a, sym_b)[a_vertices]
    out.mkdir(parents=True, exist_ok=True)
    io.write_mesh(out / "a.ply", part_a)
    io.write_mesh(out / "b.ply", part_b)
    io.write_mesh(out / "b_full.ply", shape_b)
    io.write_map(out / "b_vertices.map", b_vertices.astype(np.int64))
    io.write_map(out / "gt.map", a_to_b.astype(np.int64))
    io.write_map(out / "gt_sym.map", a_to_b_sym.astype(np.int64))
    on_b = np.isin(a_to_b, b_vertices)
    record = {"a": names[0], "b": names[1], "seed": seed, "kept_area_a": round(float(kept[0]), 4),
              "kept_area_b": round(float(kept[1]), 4), "a_vertices": part_a.n_vertices,
              "b_vertices": part_b.n_vertices, "a_vertices_matchable": int(on_b.sum())}
    io.write_json(out / "pair.json", record)
    return record


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m data_tools.faust_cuts", description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="../shared/data/faust_r", help="FAUST_r folder (off/, corres/)")
    parser.add_argument("--out", required=True, help="output folder (one sub-folder per pair)")
    parser.add_argument("--pairs", type=int, default=10, help="number of pairs")
    parser.add_argument("--seed", type=int, default=0, help="seed of the cuts (pair i uses seed + i)")
    parser.add_argument("--first", type=int, default=0,
                        help="index of the first pair in the inter-subject list (10: each person against the one "
                             "two after, instead of the next; a hold-out of other people pairs)")
    parser.add_argument("--shift", type=int, default=0, help="other poses of the second person (hold-out sets)")
    args = parser.parse_args(argv)
    if args.pairs < 1 or args.first < 0:
        print("faust_cuts: error: --pairs must be >= 1 and --first >= 0", file=sys.stderr)
        return 2
    try:
        pairs = inter_subject_pairs(args.first + args.pairs, shift=args.shift)[args.first:]
        for i, (a_id, b_id) in enumerate(pairs):
            record = make_pair(Path(args.data), a_id, b_id, Path(args.out) / f"pair_{i:02d}", args.seed + i)
            print(json.dumps(record))
    except InputError as exc:
        print(f"faust_cuts: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
