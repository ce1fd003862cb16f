"""Scan sequences with ground truth, for tracking (``scanmatch run sequence_to_template``).

Two sources, one folder layout:

* ``generated``: the project's articulated body (:mod:`data_tools.humanoid`)
  walking with swinging arms, then bringing its hands to its body (hands on
  the hips, forearms against the waist); small enough to be the embedded
  default of the tests and the demo;
* ``crane``: the captured Vlasic et al. sequence in ``../shared/data/vlasic_crane``
  (its frames share one vertex order, so they are their own ground truth).

Each frame's mesh is scanned by the virtual scanner (noise, outliers,
occlusion holes). The folder holds::

    template.ply             the template (generated: the rest body; crane: frame 0)
    template_symmetry.map    its left/right map (generated body only)
    frames/<name>.ply        the raw scans, in order
    frames/<name>.gt.txt     each scan point's true triangle + barycentric on the frame's mesh
    truth/<name>.ply         the frame's true mesh (generated; crane: the manifest names the source files)
    sequence.json            manifest: frame names, truth meshes, template, symmetry

Vertex i of every truth mesh is template vertex i, so the true position of
template vertex i in frame t is ``truth[t].vertices[i]``.

Command line::

    python -m data_tools.sequence generated --out DIR [--frames 24]
    python -m data_tools.sequence crane --data ../shared/data/vlasic_crane --out DIR [--frames 60]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from data_tools.humanoid import _mirror_pose, named_pose, pose_body, rest_body, symmetry_map
from data_tools.virtual_scan import virtual_scan, write_scan
from scanmatch import io
from scanmatch.errors import InputError

#: Scanner settings of the generated default: coarse enough for tests, every camera kept.
GENERATED_RESOLUTION = (160, 240)


def _blend(a: dict[str, np.ndarray], b: dict[str, np.ndarray], w: float) -> dict[str, np.ndarray]:
    """Joint rotations between two poses (rotation vectors blended linearly: small steps, smooth)."""
    joints = set(a) | set(b)
    return {j: (1 - w) * a.get(j, np.zeros(3)) + w * b.get(j, np.zeros(3)) for j in joints}


def generated_poses(n_frames: int) -> list[dict[str, np.ndarray]]:
    """The generated sequence's poses: two thirds a walking cycle (legs and arms swinging, left leg
    forward, then right, then left again), the last third the hands coming to rest on the hips."""
    if n_frames < 2:
        raise InputError(f"a sequence needs at least 2 frames, got {n_frames}")
    walk, mirrored = named_pose("walk"), _mirror_pose(named_pose("walk"))
    touching = named_pose("hands_on_hips")
    n_walk = max(1, (2 * n_frames) // 3)
    poses = []
    for t in range(n_frames):
        if t < n_walk:
            phase = 2 * np.pi * t / n_walk
            poses.append(_blend(walk, mirrored, 0.5 * (1 - np.cos(phase))))
        else:
            w = (t - n_walk + 1) / (n_frames - n_walk)
            poses.append(_blend(walk, touching, 0.5 * (1 - np.cos(np.pi * w))))
    return poses


def _write_frames(out: Path, meshes, names: list[str], resolution: tuple[int, int], seed: int,
                  keep_truth: bool) -> None:
    """Scan each truth mesh into ``out/frames`` (and write it to ``out/truth`` when asked)."""
    (out / "frames").mkdir(parents=True, exist_ok=True)
    if keep_truth:
        (out / "truth").mkdir(parents=True, exist_ok=True)
    for t, (mesh, name) in enumerate(zip(meshes, names)):
        scan = virtual_scan(mesh.vertices, mesh.faces, resolution=resolution, seed=seed + t)
        write_scan(out / "frames" / name, scan)
        if keep_truth:
            io.write_mesh(out / "truth" / f"{name}.ply", mesh)


def make_generated(out: Path, n_frames: int = 24, target_vertices: int = 4000,
                   resolution: tuple[int, int] = GENERATED_RESOLUTION, seed: int = 0) -> Path:
    """Write the generated sequence into ``out``; returns the manifest's path."""
    out.mkdir(parents=True, exist_ok=True)
    template, skeleton = rest_body(target_vertices=target_vertices)
    io.write_mesh(out / "template.ply", template)
    io.write_map(out / "template_symmetry.map", symmetry_map(template))
    names = [f"frame_{t:04d}" for t in range(n_frames)]
    # Walking forward a little each frame, as a subject on a scanning stage does.
    meshes = (pose_body(template, skeleton, pose, translation=np.array([0.0, 0.0, 0.01 * t]))
              for t, pose in enumerate(generated_poses(n_frames)))
    _write_frames(out, meshes, names, resolution, seed, keep_truth=True)
    return _write_manifest(out, "generated humanoid", names, [out / "truth" / f"{n}.ply" for n in names],
                           out / "template_symmetry.map")


def make_crane(data: Path, out: Path, n_frames: int | None = None, step: int = 1, seed: int = 0) -> Path:
    """Scan the crane sequence's frames into ``out`` (template: its first frame); returns the manifest."""
    sources = sorted(data.glob("crane_*.off"))
    if not sources:
        raise InputError(f"{data}: no crane_*.off frames (the vlasic_crane folder of ../shared/data?)")
    sources = sources[::step][:n_frames]
    out.mkdir(parents=True, exist_ok=True)
    first = io.read_mesh(sources[0])
    io.write_mesh(out / "template.ply", first)
    names = [p.stem for p in sources]
    _write_frames(out, (io.read_mesh(p) for p in sources), names, (320, 480), seed, keep_truth=False)
    return _write_manifest(out, f"vlasic crane ({data})", names, [p.resolve() for p in sources], None)


def _write_manifest(out: Path, source: str, names: list[str], truth: list[Path], symmetry: Path | None) -> Path:
    manifest = {"source": source, "template": "template.ply",
                "template_symmetry": symmetry.name if symmetry else None,
                "frames": [{"name": n, "scan": f"frames/{n}.ply", "ground_truth": f"frames/{n}.gt.txt",
                            "truth_mesh": str(p.relative_to(out) if p.is_relative_to(out) else p)}
                           for n, p in zip(names, truth)]}
    io.write_json(out / "sequence.json", manifest)
    return out / "sequence.json"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m data_tools.sequence", description=__doc__.splitlines()[0])
    parser.add_argument("source", choices=["generated", "crane"])
    parser.add_argument("--out", required=True)
    parser.add_argument("--data", default="../shared/data/vlasic_crane", help="crane: the vlasic_crane folder")
    parser.add_argument("--frames", type=int, default=None, help="number of frames (generated: 24; crane: all)")
    parser.add_argument("--step", type=int, default=1, help="crane: every step-th frame")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    try:
        if args.source == "generated":
            path = make_generated(Path(args.out), args.frames or 24, seed=args.seed)
        else:
            path = make_crane(Path(args.data), Path(args.out), args.frames, args.step, args.seed)
    except InputError as exc:
        print(f"data_tools.sequence: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
