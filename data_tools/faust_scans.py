"""Virtual scans of FAUST shapes with ground truth on a template of the same or another person.

FAUST_r (``../shared/data/faust_r``) holds 10 people x 10 poses
(``tr_reg_XYZ``: person = index // 10, pose = index % 10),
meshed independently; ``corres/*.vts`` rows correspond across all shapes
(every person and pose) and ``*.sym.vts`` give the left/right mirrored rows.
This tool scans pose B with the virtual scanner and expresses each scan
point's ground truth on the template (pose A), so ``scanmatch run`` can score
itself. By default the template is the same person (:func:`default_pairs`);
with ``--inter-subject`` it is a different person (:func:`inter_subject_pairs`).
The scanned body is first given the template's surface area (see
:func:`common_metric`): FAUST_r's unit-height scaling would otherwise hand
the pipeline a scan and a template in different units. FAUST_r shapes are
unit-normalised, so the people's own size differences are gone before that,
and between two people the area rescaling removes what is left of them:
the inter-subject pairs test a change of body shape and pose, not of size.
Scan and template stay in FAUST's frame, which most poses share (same up
axis, the subject facing the same way) but not all (in 008_to_080 the
subject stands turned about 109 degrees): a hint that assumes a shared
capture frame (:mod:`scanmatch.turns`) is measured here with its premise
sometimes false.

    python -m data_tools.faust_scans --data ../shared/data/faust_r --out out/faust_inputs
    scanmatch bench faust-scans --data out/faust_inputs --out out/bench_faust
    python -m data_tools.faust_scans --inter-subject --pairs 20 --out out/faust_inter
    scanmatch bench faust-scans --data out/faust_inter --out out/bench_faust_inter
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


def default_pairs(count: int = 10, shift: int = 0) -> list[tuple[int, int]]:
    """(template, scan) shape indices: pose 0 of each person against another of their poses.

    ``shift`` picks other scan poses for the same people (a hold-out set:
    shift 0 is the benchmark's default, shifts 1-8 give disjoint pose choices);
    beyond 10 pairs the people repeat with the next pose.
    """
    return [(10 * (p % 10), 10 * (p % 10) + 1 + (3 * p + shift + p // 10) % 9) for p in range(count)]


def inter_subject_pairs(count: int = 20, shift: int = 0) -> list[tuple[int, int]]:
    """(template, scan) shape indices: pose 0 of one person against another person's other pose.

    Pair i takes person p = i % 10, pose 0, as the template and person
    (p + 1 + (i // 10) % 9) % 10 as the scan: the first 10 pairs pair each
    person with the next, the next 10 with the one after, so every block of
    10 pairs uses each person once as template and once as scan, and the two
    people always differ. The scan pose is 1 + (3 p + i // 10 + shift) % 9,
    never the template's pose 0; ``shift`` picks other scan poses (hold-out
    sets, as in :func:`default_pairs`). Fixed arithmetic, no randomness: the
    same arguments give the same pairs. Beyond 90 pairs the person pairs
    repeat (with other poses).
    """
    pairs = []
    for i in range(count):
        p, block = i % 10, i // 10
        scan_person = (p + 1 + block % 9) % 10
        pairs.append((10 * p, 10 * scan_person + 1 + (3 * p + block + shift) % 9))
    return pairs


def _vertex_correspondence(src_vertices: np.ndarray, src_vts: np.ndarray, dst_vts: np.ndarray) -> np.ndarray:
    """(n_src,) int: each source vertex -> destination vertex through the nearest ``.vts`` row."""
    _, row = cKDTree(src_vertices[src_vts]).query(src_vertices)
    return dst_vts[row]


def symmetry_from_vts(vertices: np.ndarray, vts: np.ndarray, sym_vts: np.ndarray) -> np.ndarray:
    """(n,) int left/right self-map of a FAUST_r shape from its ``.vts`` and ``.sym.vts``."""
    return _vertex_correspondence(vertices, vts, sym_vts)


def common_metric(vertices: np.ndarray, faces: np.ndarray, template) -> np.ndarray:
    """(n, 3) ``vertices`` rescaled about their centroid to the template's surface area.

    FAUST_r scales every shape to unit height, so a pose with raised arms
    comes out ~18 % smaller than the same person standing (0.66-0.79 of the
    area across the ten people).
    A real scan and its template share metric units (the pipeline's
    contract); a change of pose is near-isometric, so the same person's
    surface area is what restores them.
    """
    from scanmatch.mesh import surface_area

    factor = np.sqrt(surface_area(template.vertices, template.faces) / surface_area(vertices, faces))
    centre = vertices.mean(axis=0)
    return centre + factor * (vertices - centre)


def make_pair(data: Path, template_id: int, scan_id: int, out: Path, seed: int = 0) -> dict[str, Path]:
    """Write template.ply, template_symmetry.map, scan.ply and scan.gt.txt into ``out``."""
    a, b = f"tr_reg_{template_id:03d}", f"tr_reg_{scan_id:03d}"
    for name in (a, b):
        if not (data / "off" / f"{name}.off").exists():
            raise InputError(f"{data}/off/{name}.off not found (FAUST_r layout: off/, corres/)")
    template = io.read_mesh(data / "off" / f"{a}.off")
    body = io.read_mesh(data / "off" / f"{b}.off")
    body = dataclasses.replace(body, vertices=common_metric(body.vertices, body.faces, template))
    vts_a = io.read_vts(data / "corres" / f"{a}.vts", n_target=template.n_vertices)
    vts_b = io.read_vts(data / "corres" / f"{b}.vts", n_target=body.n_vertices)
    sym_a = io.read_vts(data / "corres" / f"{a}.sym.vts", n_target=template.n_vertices)
    body_to_template = _vertex_correspondence(body.vertices, vts_b, vts_a)
    return write_pair(out, template, symmetry_from_vts(template.vertices, vts_a, sym_a),
                      body, body_to_template, seed=seed)


def write_pair(out: Path, template, template_symmetry: np.ndarray, body, body_to_template: np.ndarray,
               seed: int = 0, **scan_options) -> dict[str, Path]:
    """Scan ``body`` virtually and write a pair folder that ``scanmatch bench faust-scans`` scores.

    Args:
        out: the pair folder (created).
        template: the template :class:`scanmatch.mesh.Mesh`.
        template_symmetry: (n_template,) int left/right self-map of the template.
        body: the scanned :class:`scanmatch.mesh.Mesh`, in the template's units.
        body_to_template: (n_body,) int template vertex of every body vertex
            (the ground truth).
        seed, scan_options: passed to :func:`data_tools.virtual_scan.virtual_scan`.

    Returns:
        Paths of template.ply, template_symmetry.map, scan.ply and scan.gt.txt.
    """
    from data_tools.virtual_scan import virtual_scan, write_scan

    out.mkdir(parents=True, exist_ok=True)
    io.write_mesh(out / "template.ply", template)
    io.write_map(out / "template_symmetry.map", template_symmetry)
    scan = virtual_scan(body.vertices, body.faces, seed=seed, **scan_options)
    # Ground truth on the template: the hit's nearest body vertex, mapped through body_to_template.
    inlier = scan.face >= 0
    corner = np.argmax(np.nan_to_num(scan.bary, nan=-1.0), axis=1)
    body_vertex = body.faces[np.maximum(scan.face, 0), corner]
    target = body_to_template[body_vertex]
    # One incident template face per target vertex, with weight 1 on that vertex.
    face_of = np.full(template.n_vertices, -1, dtype=np.int64)
    face_of[template.faces.ravel()] = np.repeat(np.arange(template.n_faces), 3)
    gt_face = np.where(inlier, face_of[target], -1)
    gt_bary = np.full((scan.n_points, 3), np.nan)
    slot = np.argmax(template.faces[np.maximum(gt_face, 0)] == target[:, None], axis=1)
    gt_bary[inlier] = 0.0
    gt_bary[np.flatnonzero(inlier), slot[inlier]] = 1.0
    scan_on_template = dataclasses.replace(scan, face=gt_face, bary=gt_bary)
    ply, gt = write_scan(out / "scan", scan_on_template)
    return {"template": out / "template.ply", "symmetry": out / "template_symmetry.map", "scan": ply, "gt": gt}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m data_tools.faust_scans", description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="../shared/data/faust_r")
    parser.add_argument("--out", default="out/faust_inputs")
    parser.add_argument("--pairs", type=int, default=None,
                        help="number of pairs (default: 10, or 20 with --inter-subject)")
    parser.add_argument("--inter-subject", action="store_true",
                        help="scan a different person than the template's (see inter_subject_pairs)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the virtual scanner")
    parser.add_argument("--pose-shift", type=int, default=0,
                        help="scan other poses (0: the benchmark's pairs; 1-8: hold-out sets)")
    args = parser.parse_args(argv)
    try:
        if args.inter_subject:
            pairs = inter_subject_pairs(args.pairs or 20, args.pose_shift)
        else:
            pairs = default_pairs(args.pairs or 10, args.pose_shift)
        for template_id, scan_id in pairs:
            folder = Path(args.out) / f"{scan_id:03d}_to_{template_id:03d}"
            make_pair(Path(args.data), template_id, scan_id, folder, seed=args.seed)
            print(folder)
    except InputError as exc:
        print(f"faust_scans: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
