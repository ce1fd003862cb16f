"""Size and speed of the pictures on a real sequence: the crane capture as an exactly tracked sequence.

``python -m data_tools.picture_bench --data ../shared/data/vlasic_crane --out out/picture_bench``
builds a sequence folder from the crane frames (``tracks.npz`` holding the
frames themselves: vertex i is the same body point in every frame; each
frame's "scan" is the frame's mesh, matched by the identity), then times
``scanmatch render`` (the MP4), ``scanmatch view`` (the HTML page) and one
contact sheet, each in its own process so that its peak memory is its own,
and prints one JSON line per step. It measures the pictures, not the
matcher: the maps are exact by construction.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from scanmatch import io


def build_sequence(data: Path, out: Path, n_frames: int) -> None:
    """Write ``out/tracks.npz``, ``out/template.ply`` and one run folder per frame from the crane frames."""
    paths = sorted(data.glob("crane_*.off"))[:n_frames]
    if not paths:
        raise SystemExit(f"no crane_*.off in {data}")
    out.mkdir(parents=True, exist_ok=True)
    meshes = [io.read_mesh(p) for p in paths]
    template = meshes[0]
    positions = np.stack([m.vertices for m in meshes]).astype(np.float32)
    # The far side of each frame counts as unseen (a scanner in front sees about half the body).
    visible = positions[:, :, 0] > np.median(positions[:, :, 0], axis=1, keepdims=True) - 0.05
    names = np.array([p.stem for p in paths])
    np.savez(out / "tracks.npz", positions=positions, visible=visible, frames=names, faces=template.faces,
             confidence=visible.astype(np.float32))
    io.write_mesh(out / "template.ply", template)
    io.write_json(out / "report.json", {"template_file": str((out / "template.ply").resolve())})
    for name, mesh in zip(names, meshes):
        folder = out / name
        folder.mkdir(exist_ok=True)
        io.write_mesh(folder / "mesh.ply", mesh)
        io.write_map(folder / "mesh_to_template.map", np.arange(mesh.n_vertices))
        io.write_json(folder / "report.json", {"template_file": str((out / "template.ply").resolve())})


#: Runs one scanmatch command and prints its peak resident memory (KiB) as the last line of stderr. VmHWM
#: is that of the process' own address space; getrusage's ru_maxrss would keep the parent's peak across exec.
_MEASURED = ("import re, sys\n"
             "from scanmatch.cli import main\n"
             "code = main(sys.argv[1:])\n"
             "status = open('/proc/self/status').read()\n"
             "print(re.search(r'VmHWM:\\s*(\\d+)', status).group(1), file=sys.stderr)\n"
             "sys.exit(code)\n")


def timed(args: list[str]) -> dict:
    """Run ``scanmatch ARGS`` in a child process: wall seconds and that process' peak resident memory (MiB)."""
    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, "-c", _MEASURED, *args], check=True, stdout=subprocess.DEVNULL,
                          stderr=subprocess.PIPE, text=True)
    seconds = time.perf_counter() - t0
    peak_kib = int(done.stderr.strip().splitlines()[-1])
    return {"seconds": round(seconds, 2), "peak_mib": round(peak_kib / 1024, 1)}


def contact_sheet_seconds(data: Path, repeats: int = 3) -> dict:
    """Median seconds of one contact sheet in a warm process, at the pipeline's default scan size.

    The scan is a crane frame remeshed as the pipeline does (about 8000
    vertices), the template frame 0 (10,002 vertices): what ``scanmatch run``
    adds to every scan.
    """
    from scipy.spatial import cKDTree

    from scanmatch.export import correspondence_colors
    from scanmatch.reconstruction import repair_and_remesh
    from scanmatch.render import contact_sheet

    template = io.read_mesh(data / "crane_0000.off")
    frame = io.read_mesh(data / "crane_0030.off")
    scan = repair_and_remesh(frame)[0]
    scan_map = cKDTree(frame.vertices).query(scan.vertices)[1]  # same vertex order as frame 0
    colors = correspondence_colors(template.vertices)
    contact_sheet(scan.vertices, scan.faces, template.vertices, template.faces, scan_map, colors)  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        contact_sheet(scan.vertices, scan.faces, template.vertices, template.faces, scan_map, colors)
        times.append(time.perf_counter() - t0)
    return {"seconds_median": round(float(np.median(times)), 3), "scan_vertices": scan.n_vertices,
            "template_vertices": template.n_vertices, "repeats": repeats}


def page_ready_seconds(page_path: Path) -> dict | None:
    """Seconds from opening the viewer page in headless Chromium to its first drawing (None without one)."""
    import shutil

    executable = shutil.which("chromium") or shutil.which("chromium-browser")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        return None
    if executable is None:
        return None
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=executable,
                                    args=["--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--no-sandbox"])
        page = browser.new_page(viewport={"width": 1000, "height": 600})
        t0 = time.perf_counter()
        page.goto(page_path.resolve().as_uri())
        page.wait_for_function("window.scanmatchViewer && window.scanmatchViewer.ready", timeout=300_000)
        seconds = time.perf_counter() - t0
        t0 = time.perf_counter()
        for _ in range(5):
            page.keyboard.press("ArrowRight")
        step = (time.perf_counter() - t0) / 5
        browser.close()
    return {"seconds_to_ready": round(seconds, 2), "seconds_per_frame_step": round(step, 3),
            "renderer": "SwiftShader (software WebGL)"}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, help="the vlasic_crane folder (crane_NNNN.off)")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--frames", type=int, default=60)
    args = parser.parse_args(argv)
    out = Path(args.out)
    build_sequence(Path(args.data), out, args.frames)
    first = sorted(p for p in out.iterdir() if p.is_dir())[0]
    rows = {
        "contact_sheet_in_run": contact_sheet_seconds(Path(args.data)),
        "contact_sheet": timed(["render", str(first), "--out", str(out / "contact_sheet.png")]),
        "video": timed(["render", str(out)]),
        "view": timed(["view", str(out)]),
    }
    rows["contact_sheet"]["note"] = "a new process: imports included"
    rows["video"]["mib"] = round((out / "tracks.mp4").stat().st_size / 2**20, 2)
    rows["view"]["mib"] = round((out / "view.html").stat().st_size / 2**20, 2)
    opened = page_ready_seconds(out / "view.html")
    if opened:
        rows["view_in_chromium"] = opened
    for name, row in rows.items():
        print(json.dumps({"step": name, "frames": args.frames, **row}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
