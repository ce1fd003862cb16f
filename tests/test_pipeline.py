"""The YAML pipeline end to end on a small generated scan: contract, cache, errors."""

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import SMALL_RUN

from scanmatch import io
from scanmatch.cli import main
from scanmatch.matching import assess_match
from scanmatch.pipeline import map_confidence

REPO = Path(__file__).resolve().parents[1]
PIPELINE = REPO / "pipelines" / "scan_to_template.yaml"
SMALL = SMALL_RUN


@pytest.fixture(scope="module")
def run_small(small_run_sets):
    """``run(out, *extra)``: the pipeline on the small generated scan, through the CLI."""
    return lambda out, *extra: main(["run", str(PIPELINE), "--out", str(out), *small_run_sets, *extra])


@pytest.fixture(scope="module")
def finished_run(run_small, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    assert run_small(out) == 0
    return out


def test_output_contract(finished_run, scan_inputs):
    out = finished_run
    mesh = io.read_mesh(out / "mesh.ply")
    mesh_map = io.read_map(out / "mesh_to_template.map", n_expected=mesh.n_vertices,
                           n_target=scan_inputs["n_template"])
    assert mesh_map.min() >= 0
    scan_map = io.read_map(out / "scan_to_template.map", n_expected=scan_inputs["n_points"],
                           n_target=scan_inputs["n_template"])
    discarded = int((scan_map < 0).sum())
    assert 0 < discarded < 0.1 * len(scan_map)  # outliers are -1, the body is matched
    on_scan = np.load(out / "template_on_scan.npz")
    assert on_scan["positions"].shape == (scan_inputs["n_template"], 3) and on_scan["visible"].mean() > 0.5
    assert (on_scan["face"][on_scan["visible"]] < mesh.n_faces).all()
    colored = io.read_mesh(out / "mesh_colored.ply")
    assert colored.n_vertices == mesh.n_vertices and "colors" in colored.extras
    report = json.loads((out / "report.json").read_text())
    for stage in ("load", "clean", "normals", "reconstruct", "remesh", "match", "export"):
        assert report["stages"][stage]["seconds"] > 0 and not report["stages"][stage].get("cached"), stage
    assert report["stages"]["match"]["rank"] > 0
    assert "genus" in report["stages"]["remesh"]["topology"]
    # A real map with left and right kept apart: a random map scores ~61 on this
    # body, and a mirrored one well above 15 (direct score); this run measured
    # 5.2. The FAUST benchmark measures accuracy and flips on real bodies.
    assert report["evaluation"]["error_direct_x100"] < 15
    assert "regions_mirrored" in report["stages"]["match"]["orientation"]
    # The read-back changed the map, so the delivered map was judged again and that is what is reported.
    on_scan_figures = report["stages"]["template_on_scan"]
    assert on_scan_figures["read_back_changed_fraction"] > 0
    assert map_confidence(report["stages"]) == on_scan_figures["confidence"] != report["stages"]["match"]["confidence"]
    assert (out / "run.log").read_text().count("done") >= 6
    assert not list(out.rglob("*.tmp*"))


def test_textured_outputs(finished_run):
    """The scan wears the (generated) template texture: OBJ + MTL + PNG, vertices and faces as mesh.ply."""
    out = finished_run
    mesh = io.read_mesh(out / "mesh.ply")
    textured, face_uv, material, materials = io.read_obj_materials(out / "mesh_textured.obj")
    np.testing.assert_allclose(textured.vertices, mesh.vertices)
    assert np.array_equal(textured.faces, mesh.faces)
    figures = json.loads((out / "report.json").read_text())["stages"]["export"]["texture"]
    assert figures["generated_template_texture"] is True
    names = [name for name, _ in materials]
    assert int((material == names.index("seams")).sum() if "seams" in names else 0) == figures["straddling_faces"]
    assert all(path is not None and path.is_file() for _, path in materials)
    assert np.isfinite(face_uv).all()


def test_scanner_colours_are_kept_from_load(tmp_path):
    from scanmatch.pipeline import _stage_load

    points = np.random.default_rng(0).normal(size=(50, 3))
    io.write_mesh(tmp_path / "scan.ply", io.Mesh(points, np.zeros((0, 3))), colors=np.full((50, 3), 0.5))
    arrays, figures = _stage_load(tmp_path / "scan.ply")
    assert figures["has_colors"] and arrays["colors"].shape == (50, 3)
    np.testing.assert_allclose(arrays["colors"], 128 / 255)


def test_rerun_uses_cache_and_force_recomputes(finished_run, run_small):
    before = (finished_run / "mesh_to_template.map").read_text()
    assert run_small(finished_run) == 0
    report = json.loads((finished_run / "report.json").read_text())
    assert all(report["stages"][s]["cached"] for s in ("clean", "remesh", "match"))
    # The scan file is the load stage's cache; the stages before a cached one are not even read.
    assert not report["stages"]["load"]["cached"]
    assert report["stages"]["normals"]["used"] is False and report["stages"]["reconstruct"]["used"] is False
    # A cached stage reports this run's time (loading it) and, apart, what computing it took.
    assert report["stages"]["match"]["seconds"] < report["stages"]["match"]["computed_seconds"]
    assert (finished_run / "mesh_to_template.map").read_text() == before
    assert run_small(finished_run, "--force", "match") == 0
    report = json.loads((finished_run / "report.json").read_text())
    assert report["stages"]["remesh"]["cached"] and not report["stages"]["match"]["cached"]


def test_killed_run_resumes_from_finished_stages(finished_run, run_small, tmp_path):
    # A run killed after 'remesh' left only the finished stages' files behind.
    out = tmp_path / "resumed"
    (out / ".stages").mkdir(parents=True)
    for f in (finished_run / ".stages").glob("*.npz"):
        if not f.name.startswith("match-"):
            (out / ".stages" / f.name).write_bytes(f.read_bytes())
    assert run_small(out) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["stages"]["remesh"]["cached"] and not report["stages"]["match"]["cached"]


def test_dry_run_and_errors(scan_inputs, run_small, tmp_path, capsys):
    assert run_small(tmp_path / "dry", "--dry-run") == 0
    assert not (tmp_path / "dry" / "report.json").exists()
    bad = tmp_path / "bad.yaml"
    bad.write_text("match:\n  k: [\n")
    assert main(["run", str(bad)]) == 2
    assert main(["run", str(PIPELINE), "--set", "match.nosuch=1"]) == 2
    assert main(["run", str(PIPELINE), "--set", "inputs.scan=/no/such.ply", "--set",
                 f"inputs.template={scan_inputs['template']}"]) == 2
    err = capsys.readouterr().err
    assert "unknown key 'match.nosuch'" in err and "/no/such.ply" in err
    assert "Traceback" not in err


def test_all_outlier_scan_fails_naming_the_stage(scan_inputs, tmp_path, capsys):
    rng = np.random.default_rng(0)
    junk = io.Mesh(rng.uniform(-1, 1, (3000, 3)), np.zeros((0, 3), int))
    io.write_mesh(tmp_path / "junk.ply", junk)
    code = main(["run", str(PIPELINE), "--out", str(tmp_path / "o"), "--set", f"inputs.scan={tmp_path / 'junk.ply'}",
                 "--set", f"inputs.template={scan_inputs['template']}", *sum([["--set", s] for s in SMALL], [])])
    err = capsys.readouterr().err
    assert code == 2 and "stage" in err
    assert not (tmp_path / "o" / "mesh_to_template.map").exists()


def test_scan_in_other_units_than_the_template_fails(scan_inputs, tmp_path, capsys):
    scan = io.read_mesh(scan_inputs["scan"])
    scan.vertices = scan.vertices * 1000.0  # millimetres against a template in metres
    io.write_mesh(tmp_path / "scan_mm.ply", scan)
    code = main(["run", str(PIPELINE), "--out", str(tmp_path / "o"), "--set", f"inputs.scan={tmp_path / 'scan_mm.ply'}",
                 "--set", f"inputs.template={scan_inputs['template']}", *sum([["--set", s] for s in SMALL], [])])
    err = capsys.readouterr().err
    assert code == 2 and "stage clean" in err and "share units" in err and "Traceback" not in err
    assert not (tmp_path / "o" / "mesh.ply").exists()


def test_stage_versions_follow_only_the_code_each_stage_runs():
    from scanmatch.pipeline import _STAGE_ROOTS, _module_closure, code_version

    reconstruction = _module_closure(_STAGE_ROOTS["remesh"])
    matcher = _module_closure(_STAGE_ROOTS["match"])
    assert "matching" not in reconstruction and "solver" not in reconstruction
    assert {"solver", "orientation", "laplacian", "descriptors", "correspondence", "mesh"} <= set(matcher)
    assert code_version("remesh") != code_version("reconstruct")  # the adapters differ


def test_in_memory_entry_gives_the_runs_maps(finished_run, scan_inputs):
    """``scanmatch.match_scan`` (arrays in, arrays out, one process) = ``scanmatch run`` (files, two cores)."""
    import scanmatch

    scan = scanmatch.read_mesh(scan_inputs["scan"])
    template = scanmatch.read_mesh(scan_inputs["template"])
    symmetry = scanmatch.read_map(scan_inputs["symmetry"])
    result = scanmatch.match_scan(scan.vertices, template, normals=scan.extras["normals"],
                                  template_symmetry=symmetry, overrides=SMALL)
    assert np.array_equal(result.mesh_map, io.read_map(finished_run / "mesh_to_template.map"))
    assert np.array_equal(result.scan_map, io.read_map(finished_run / "scan_to_template.map"))
    assert result.mesh.n_vertices == io.read_mesh(finished_run / "mesh.ply").n_vertices
    assert set(result.report) == {"template_symmetry", "clean", "normals", "reconstruct", "remesh", "match",
                                  "template_on_scan", "warnings"}
    # The confidence is the delivered map's, as the run wrote it, not the matcher's.
    judged = assess_match(result.mesh, template, result.mesh_map)
    np.testing.assert_array_equal(result.confidence, judged.vertex_confidence)
    np.testing.assert_allclose(io.read_values(finished_run / "mesh_to_template.confidence"), result.confidence,
                               atol=1e-4)
    assert result.flagged == judged.flagged
    assert result.report["template_on_scan"]["confidence"]["score"] == round(judged.score, 4)


def test_the_reported_confidence_is_the_delivered_maps():
    matcher = {"score": 0.3, "flagged": True, "reasons": ["torn"]}
    delivered = {"score": 0.8, "flagged": False, "reasons": []}
    assert map_confidence({"match": {"confidence": matcher}, "template_on_scan": {"confidence": delivered}}) \
        == delivered
    # Read-back off (or a map it left as it was): the matcher's map is the delivered one.
    assert map_confidence({"match": {"confidence": matcher}, "template_on_scan": {}}) == matcher
    assert map_confidence({"match": {}}) is None


@pytest.mark.parametrize("points, message", [
    (np.zeros((0, 3)), "non-empty"), (np.zeros((10, 2)), r"\(p, 3\)"),
])
def test_in_memory_entry_rejects_bad_arrays(points, message, scan_inputs):
    import scanmatch

    with pytest.raises(scanmatch.InputError, match=message):
        scanmatch.match_scan(points, scanmatch.read_mesh(scan_inputs["template"]))


def test_a_finished_scan_mesh_is_remeshed_not_rebuilt(scan_inputs):
    """A scanner's own mesh keeps its surface (no Poisson), and the map is right."""
    import scanmatch
    from data_tools.humanoid import named_pose, pose_body, rest_body

    template, skeleton = rest_body(target_vertices=3000)
    posed = pose_body(template, skeleton, named_pose("walk"))  # same vertex order: truth is the identity
    result = scanmatch.match_scan(posed.vertices, template, faces=posed.faces,
                                  template_symmetry=scanmatch.read_map(scan_inputs["symmetry"]), overrides=SMALL)
    assert result.report["reconstruct"]["path"] == "input mesh"
    assert "normals" not in result.report  # no normals are estimated for a mesh
    height = np.ptp(template.vertices, axis=0).max()
    miss = np.linalg.norm(template.vertices[result.scan_map] - template.vertices, axis=1)
    assert (result.scan_map >= 0).all() and np.median(miss) < 0.05 * height


def test_a_triangle_soup_is_rebuilt_from_its_points(scan_inputs):
    from scanmatch.pipeline import _surface_mesh_problem

    points = io.read_mesh(scan_inputs["scan"]).vertices
    rng = np.random.default_rng(0)
    soup = rng.integers(0, len(points), size=(len(points), 3))
    assert "triangle soup" in _surface_mesh_problem(points, soup)
    assert "on faces" in _surface_mesh_problem(points, soup[:200])
    body = io.read_mesh(scan_inputs["template"])
    assert _surface_mesh_problem(body.vertices, body.faces) is None
    assert "non-manifold" in _surface_mesh_problem(body.vertices, np.concatenate([body.faces] * 3))


def test_a_large_dropped_cluster_is_warned_about():
    from scanmatch.pipeline import scan_warnings

    assert scan_warnings({"clean": {"dropped_clusters": [40, 3], "dropped_cluster_fractions": [0.01, 0.001]}}) == []
    warned, = scan_warnings({"clean": {"dropped_clusters": [9000, 40], "dropped_cluster_fractions": [0.12, 0.01]}})
    assert "9000 points (12%)" in warned and "40 points" not in warned
