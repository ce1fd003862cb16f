"""Shared pytest fixtures."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from data_tools.humanoid import named_pose, pose_body, rest_body, symmetry_map
from data_tools.virtual_scan import virtual_scan, write_scan
from scanmatch import io

REPO = Path(__file__).resolve().parents[1]


def locate_shared_data() -> Path | None:
    """The benchmark data directory: ``$SCANMATCH_DATA`` or ``<repo>/../shared/data``."""
    env = os.environ.get("SCANMATCH_DATA")
    candidates = [Path(env)] if env else []
    candidates.append(REPO.parent / "shared" / "data")
    for c in candidates:
        if c.is_dir():
            return c
    return None


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Path of the read-only benchmark data; skips the test when it is absent."""
    path = locate_shared_data()
    if path is None:
        pytest.skip("benchmark data not found: set SCANMATCH_DATA or provide <repo>/../shared/data")
    return path


@pytest.fixture(scope="session")
def scan_inputs(tmp_path_factory) -> dict:
    """A small generated body (template, symmetry map) and a virtual scan of it in another pose, with
    ground truth: the pipeline's inputs, made in a few seconds."""
    root = tmp_path_factory.mktemp("inputs")
    template, skeleton = rest_body(target_vertices=3000)
    posed = pose_body(template, skeleton, named_pose("walk"))
    io.write_mesh(root / "template.ply", template)
    io.write_map(root / "symmetry.map", symmetry_map(template))
    scan = virtual_scan(posed.vertices, posed.faces, resolution=(120, 180), seed=1)
    ply, gt = write_scan(root / "scan", scan)
    return {"scan": ply, "gt": gt, "template": root / "template.ply", "symmetry": root / "symmetry.map",
            "n_points": scan.n_points, "outliers": int(scan.is_outlier.sum()), "n_template": template.n_vertices}


#: Pipeline overrides that keep a test run on the small generated body fast.
SMALL_RUN = ["remesh.target_vertices=2500", "match.k=30", "match.starts=1", "match.refine_rounds=2"]


@pytest.fixture(scope="session")
def small_run_sets(scan_inputs) -> list[str]:
    """``--set`` arguments for a fast pipeline run on :func:`scan_inputs` (inputs included)."""
    sets = [f"inputs.scan={scan_inputs['scan']}", f"inputs.template={scan_inputs['template']}",
            f"inputs.template_symmetry={scan_inputs['symmetry']}",
            f"inputs.scan_ground_truth={scan_inputs['gt']}", *SMALL_RUN]
    return [arg for s in sets for arg in ("--set", s)]


@pytest.fixture(scope="session")
def finished_scan_run(small_run_sets, tmp_path_factory) -> Path:
    """The folder of a finished small pipeline run on :func:`scan_inputs` (for tests that read run folders)."""
    from scanmatch.cli import main

    out = tmp_path_factory.mktemp("finished_scan_run")
    assert main(["run", str(REPO / "pipelines" / "scan_to_template.yaml"), "--out", str(out), *small_run_sets]) == 0
    return out
