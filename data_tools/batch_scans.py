"""A batch of small virtual scans of the generated body, for ``scanmatch bench batch``.

``python -m data_tools.batch_scans --out out/batch_inputs --count 20`` writes
``template.ply``, ``template_symmetry.map`` and ``subjNN/NNNN.ply`` (+ ``.gt.txt``):
walking poses scanned from different seeds, several subjects with the same
file names (as a study's folders have). Small enough that a batch of 20
runs in minutes on two cores.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from data_tools.humanoid import named_pose, pose_body, rest_body, symmetry_map
from data_tools.virtual_scan import virtual_scan, write_scan
from scanmatch import io

#: Poses that the small pipeline settings match well (the benchmark measures the batch, not the matcher).
POSES = ("walk", "rest", "wave")


def write_batch(out: Path, count: int, per_subject: int = 4, resolution: tuple[int, int] = (120, 180)) -> list[Path]:
    """Write the template, its symmetry map and ``count`` scans under ``out``; returns the scan paths."""
    out.mkdir(parents=True, exist_ok=True)
    template, skeleton = rest_body(target_vertices=3000)
    io.write_mesh(out / "template.ply", template)
    io.write_map(out / "template_symmetry.map", symmetry_map(template))
    scans = []
    for i in range(count):
        posed = pose_body(template, skeleton, named_pose(POSES[i % len(POSES)]))
        scan = virtual_scan(posed.vertices, posed.faces, resolution=resolution, seed=100 + i)
        folder = out / f"subj{i // per_subject:02d}"
        folder.mkdir(exist_ok=True)
        ply, _ = write_scan(folder / f"{i % per_subject:04d}", scan)
        scans.append(ply)
    return scans


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--count", type=int, default=20)
    args = parser.parse_args()
    scans = write_batch(args.out, args.count)
    print(f"wrote {len(scans)} scans, template.ply and template_symmetry.map under {args.out}")


if __name__ == "__main__":
    main()
