"""``make demo`` (``python -m data_tools.demo``): the whole job on an embedded default, no downloads.

Generates the project's own articulated body in a rest pose (the template)
and in a pose whose arms touch the body, virtual-scans the posed body
(noise, outliers, occlusion holes, no soles), runs
the shipped ``scan_to_template`` pipeline on the scan and prints the mean
geodesic error against the ground truth known by construction.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from data_tools.humanoid import named_pose, pose_body, rest_body, symmetry_map
from data_tools.virtual_scan import virtual_scan, write_scan
from scanmatch import io
from scanmatch.cli import main as cli_main


def prepare_inputs(out: Path, pose: str, seed: int) -> dict[str, Path]:
    """Write template, symmetry map, raw scan and its ground truth into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    template, skeleton = rest_body()
    posed = pose_body(template, skeleton, named_pose(pose))
    io.write_mesh(out / "template.ply", template)
    io.write_map(out / "template_symmetry.map", symmetry_map(template))
    # Posing keeps vertex order and faces, so the scan's ground truth on the
    # posed body (triangle + barycentric) is its ground truth on the template.
    scan = virtual_scan(posed.vertices, posed.faces, seed=seed)
    ply, gt = write_scan(out / "scan", scan)
    return {"template": out / "template.ply", "symmetry": out / "template_symmetry.map", "scan": ply, "gt": gt}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m data_tools.demo", description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out/demo")
    parser.add_argument("--pose", default="arms_down_touching")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    out = Path(args.out)
    t0 = time.perf_counter()
    print(f"generating the body (pose {args.pose!r}) and a virtual scan in {out} ...")
    paths = prepare_inputs(out / "inputs", args.pose, args.seed)
    print(f"  {time.perf_counter() - t0:.1f} s; running the pipeline ...")
    code = cli_main(["run", "scan_to_template",
                     "--set", f"inputs.scan={paths['scan']}", "--set", f"inputs.template={paths['template']}",
                     "--set", f"inputs.template_symmetry={paths['symmetry']}",
                     "--set", f"inputs.scan_ground_truth={paths['gt']}", "--out", str(out / "result")])
    if code == 0:
        print(f"outputs: {out / 'result'} (mesh.ply, mesh_to_template.map, scan_to_template.map, "
              "mesh_colored.ply + template_colored.ply for MeshLab, report.json)")
    return code


if __name__ == "__main__":
    sys.exit(main())
