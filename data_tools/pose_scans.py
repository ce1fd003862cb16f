"""Virtual scans of the generated body in an A-pose against a T-pose template, and back.

Users' templates are often a T-pose parametric body of another person than
the scan. FAUST has no T-pose, so this tool builds such pairs from the
project's own rigged body (:mod:`data_tools.humanoid`): the template is the
canonical body (seed 0) in one pose, the scan is the same or another body
shape (seeds 1..N: height +-6 %, girth -10..+12 % per region) in the other
pose (``rest`` is an A-pose, arms 40 degrees down; ``t_pose`` lifts them to
horizontal), virtually scanned with noise, outliers and occlusion holes.
Everything is in metres, each body at its own size. Pair folders have the
layout of :mod:`data_tools.faust_scans`, so ``scanmatch bench faust-scans``
scores them.

Ground truth: posing keeps a body's vertex order, so the same body's pairs
are exact. Between two body shapes it comes from
:func:`data_tools.humanoid.variant_correspondence` (approximate, well within
a limb's radius).

    python -m data_tools.pose_scans --out out/pose_scans
    scanmatch bench faust-scans --data out/pose_scans --out out/bench_pose
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from data_tools.faust_scans import write_pair
from data_tools.humanoid import named_pose, pose_body, rest_body, symmetry_map, variant_correspondence
from scanmatch.errors import InputError

# (scan pose, template pose): an A-pose scan on a T-pose template, and back.
POSE_PAIRS = (("rest", "t_pose"), ("t_pose", "rest"))
SHORT = {"rest": "a", "t_pose": "t"}


def pose_pairs(bodies: int) -> list[tuple[int, str, str]]:
    """(scan body seed, scan pose, template pose) of every pair: body 0, then ``bodies`` other shapes."""
    return [(seed, scan_pose, template_pose) for seed in range(bodies + 1) for scan_pose, template_pose in POSE_PAIRS]


def make_pair(out: Path, scan_seed: int, scan_pose: str, template_pose: str, *,
              target_vertices: int = 8000, seed: int = 0) -> dict[str, Path]:
    """Write one pair folder (template of body 0 in ``template_pose``, scan of body ``scan_seed``)."""
    template_rest, template_skeleton = rest_body(target_vertices=target_vertices, seed=0)
    template = pose_body(template_rest, template_skeleton, named_pose(template_pose))
    body_rest, body_skeleton = rest_body(target_vertices=target_vertices, seed=scan_seed)
    body = pose_body(body_rest, body_skeleton, named_pose(scan_pose))
    if scan_seed == 0:
        body_to_template = np.arange(body.n_vertices, dtype=np.int64)
    else:
        body_to_template = variant_correspondence(body_rest, scan_seed, template_rest, 0)
    # The mirror map is a property of the rest mesh; posing keeps the vertex order.
    return write_pair(out, template, symmetry_map(template_rest), body, body_to_template, seed=seed + scan_seed)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m data_tools.pose_scans", description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out/pose_scans")
    parser.add_argument("--bodies", type=int, default=3, help="other body shapes besides the template's (default 3)")
    parser.add_argument("--first-body", type=int, default=1,
                        help="seed of the first other body shape (hold-out sets: other seeds)")
    parser.add_argument("--vertices", type=int, default=8000, help="vertices of the template and the scanned bodies")
    parser.add_argument("--seed", type=int, default=0, help="seed of the virtual scanner")
    args = parser.parse_args(argv)
    try:
        if args.bodies < 0 or args.first_body < 1:
            raise InputError("--bodies must be >= 0 and --first-body >= 1")
        for seed, scan_pose, template_pose in pose_pairs(args.bodies):
            body = 0 if seed == 0 else args.first_body + seed - 1
            folder = Path(args.out) / f"b{body}_{SHORT[scan_pose]}_to_{SHORT[template_pose]}"
            make_pair(folder, body, scan_pose, template_pose, target_vertices=args.vertices, seed=args.seed)
            print(folder)
    except InputError as exc:
        print(f"pose_scans: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
