"""A normal (non-editable) install: the wheel works outside the repository, without data_tools."""

import subprocess
import sys
import sysconfig
from pathlib import Path

import numpy as np
import pytest

from data_tools.shapes import ridged_sphere
from scanmatch import io
from scanmatch.mesh import Mesh, submesh

REPO = Path(__file__).resolve().parents[1]


def _run(cmd, cwd, timeout=600):
    proc = subprocess.run([str(c) for c in cmd], cwd=cwd, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, f"{cmd}: {proc.stderr[-2000:]}"
    return proc.stdout


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """A fresh venv holding only the built wheel; the dependencies come from this venv's site-packages."""
    root = tmp_path_factory.mktemp("install")
    _run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation", "-w", root / "dist",
          REPO], cwd=root)
    wheel, = (root / "dist").glob("scanmatch-*.whl")
    venv = root / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", venv], cwd=root)
    python = venv / "bin" / "python"
    _run([sys.executable, "-m", "pip", "--python", python, "install", "--quiet", "--no-deps", "--no-index", wheel],
         cwd=root)
    target_site = Path(_run([python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], root).strip())
    # Only the dependencies' folder is added: its .pth files (the editable scanmatch) are not processed.
    (target_site / "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    return venv


def test_wheel_holds_the_package_and_its_pipelines_only(installed, tmp_path):
    python = installed / "bin" / "python"
    out = _run([python, "-c", "import importlib.util, scanmatch, scanmatch.config as c; "
                "print(scanmatch.__file__); print(importlib.util.find_spec('data_tools')); "
                "print(sorted(c.shipped_pipelines()))"], cwd=tmp_path).splitlines()
    assert out[0].startswith(str(installed)), out  # the installed copy, not the repository's
    assert out[1] == "None"
    assert out[2] == "['scan_to_template', 'sequence_to_template']"


def test_installed_commands_run_outside_the_repository(installed, tmp_path):
    v, f = ridged_sphere(4)
    template = Mesh(v, f, name="template")
    io.write_mesh(tmp_path / "template.off", template)
    io.write_mesh(tmp_path / "part.ply", submesh(template, v[:, 0] < 0.5))
    fine_v, fine_f = ridged_sphere(5)
    keep = fine_v[:, 0] < 0.6
    rng = np.random.default_rng(0)
    scan = fine_v[keep] + 0.002 * rng.standard_normal((int(keep.sum()), 3))
    io.write_mesh(tmp_path / "scan.ply", Mesh(scan, np.zeros((0, 3), dtype=np.int64)))
    scanmatch = installed / "bin" / "scanmatch"

    _run([scanmatch, "match", "part.ply", "template.off", "--out", "part.map", "--k", "20", "--no-cache"], tmp_path)
    assert len(io.read_map(tmp_path / "part.map", n_target=template.n_vertices)) > 0
    _run([scanmatch, "run", "scan_to_template", "--out", "run", "--set", "inputs.scan=scan.ply",
          "--set", "inputs.template=template.off", "--set", "remesh.target_vertices=1500", "--set", "match.k=20",
          "--set", "match.starts=1"], tmp_path)
    scan_map = io.read_map(tmp_path / "run" / "scan_to_template.map", n_expected=len(scan),
                           n_target=template.n_vertices)
    assert (scan_map >= 0).mean() > 0.9
    assert "scanmatch 0.1.0" in _run([installed / "bin" / "python", "-m", "scanmatch", "--version"], tmp_path)
