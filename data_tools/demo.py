"""``make demo`` (``python -m data_tools.demo``): the whole job on an embedded default, no downloads.

Generates the project's own articulated body in a rest pose (the template)
and a short sequence of it walking, swinging its arms and putting its hands
on its hips, virtual-scans every frame (noise, outliers, occlusion holes, no
soles), runs the shipped ``sequence_to_template`` pipeline on the scans and
prints, per frame, the mean geodesic error of the tracked template points
against the ground truth known by construction.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from data_tools.sequence import make_generated
from scanmatch.cli import main as cli_main
from scanmatch.tracking_bench import MISPLACED_FRACTION, load_sequence_manifest, score_tracks


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m data_tools.demo", description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out/demo")
    parser.add_argument("--frames", type=int, default=8, help="frames of the generated sequence")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    out = Path(args.out)
    t0 = time.perf_counter()
    print(f"generating the body and {args.frames} virtually scanned frames of it moving in {out / 'inputs'} ...")
    make_generated(out / "inputs", n_frames=args.frames, seed=args.seed)
    manifest = load_sequence_manifest(out / "inputs")
    print(f"  {time.perf_counter() - t0:.1f} s; tracking the template through the frames ...")
    result = out / "result"
    code = cli_main(["run", "sequence_to_template", "--set", f"inputs.frames={out / 'inputs' / 'frames' / '*.ply'}",
                     "--set", f"inputs.template={manifest['template']}",
                     "--set", f"inputs.template_symmetry={manifest['template_symmetry']}", "--out", str(result)])
    if code != 0:
        return code
    with np.load(result / "tracks.npz") as tracks:
        scores = score_tracks(manifest, manifest["frames"], {"tracked": dict(tracks)})
    errors = [frame["tracked"]["error_x100"] for frame in scores]
    misplaced = sum((frame["tracked"]["misplaced_fraction"] or 0) > MISPLACED_FRACTION for frame in scores)
    print("mean geodesic error x100 of the visible tracked template points, per frame (direct: left is left):")
    print("  " + "  ".join(f"{e:.2f}" for e in errors))
    print(f"mean {np.mean(errors):.2f}; frames with a misplaced limb: {misplaced} of {len(errors)}")
    print(f"outputs: {result} (tracks.npz, tracks.pc2 + template_tracked.ply for Blender, tracks.mp4, view.html, "
          f"contact_sheet.png of the least sure frame; per frame under frames/: mesh_textured.obj, maps, report.json)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
