"""Benchmark scorers and pair lists: known answers on constructed cases, and checks of the real data's layout."""

import csv
import json

import numpy as np
import pytest
from scipy.spatial.distance import cdist

from data_tools.faust_scans import default_pairs, inter_subject_pairs
from data_tools.shapes import flat_grid, ridged_sphere
from scanmatch import io
from scanmatch.bench import (
    flag_precision_recall,
    report_confidence,
    run_flag_check,
    topkids_ground_truth,
    topkids_shapes,
    vertex_map_scores,
    write_rows_csv,
)
from scanmatch.cli import main
from scanmatch.errors import InputError
from scanmatch.evaluation import cached_geodesic_matrix
from scanmatch.export import score_scan_map
from scanmatch.mesh import Mesh, submesh, surface_area


def _grid(nx: int = 5, ny: int = 4) -> tuple[Mesh, np.ndarray]:
    """A flat grid symmetric about x = 0 and its mirror map (column c <-> nx - 1 - c)."""
    vertices, faces = flat_grid(nx, ny)
    vertices[:, 0] -= (nx - 1) / 2
    mirror = np.arange(nx * ny).reshape(nx, ny)[::-1, :].ravel()  # vertex (i, j) -> (nx - 1 - i, j)
    return Mesh(vertices, faces), mirror


def test_topkids_ground_truth_composes_the_kids_self_mirror_with_ref():
    ref = np.array([[0, 10], [1, 11], [2, 12], [3, 13]])
    sym = np.array([[0, 3], [3, 0], [1, 2]])  # vertex 2 has no mirror row
    direct, mirrored = topkids_ground_truth(ref, sym, 4)
    np.testing.assert_array_equal(direct, [10, 11, 12, 13])
    np.testing.assert_array_equal(mirrored, [13, 12, -1, 10])
    with pytest.raises(InputError, match="kid vertex 4"):
        topkids_ground_truth(np.array([[4, 0]]), sym, 4)


def test_vertex_map_scores_identity_and_mirror_have_known_answers():
    grid, mirror = _grid(5, 4)
    geo = cdist(grid.vertices, grid.vertices)  # geodesics on a flat grid are straight lines
    area = surface_area(grid.vertices, grid.faces)
    gt = np.arange(grid.n_vertices)
    identity = vertex_map_scores(geo, gt, gt, mirror, area)
    assert np.nanmax(identity["direct"]) == 0 and not identity["flipped"]
    assert identity["mirror_fraction"] == 0  # ties on the middle column count as not mirrored
    flipped = vertex_map_scores(geo, mirror, gt, mirror, area)
    assert flipped["flipped"] and np.nanmax(flipped["symmetric"]) == 0 and np.nanmax(flipped["pointwise_best"]) == 0
    # Column c lands |2 c - 4| apart from its truth: 4, 2, 0, 2, 4 for the five columns.
    assert np.isclose(np.nanmean(flipped["direct"]), 12 / 5 / np.sqrt(area))
    assert flipped["mirror_fraction"] == pytest.approx(4 / 5)  # every column but the middle one


def test_vertex_map_scores_chooses_on_vertices_both_ground_truths_cover():
    grid, mirror = _grid(5, 4)
    geo = cdist(grid.vertices, grid.vertices)
    area = surface_area(grid.vertices, grid.faces)
    gt = np.arange(grid.n_vertices)
    pred = mirror.copy()
    left = grid.vertices[:, 0] < 0
    pred[left] = gt[left]  # the left columns right, the others mirrored
    mirrored = np.where(left, -1, mirror)  # ... and no mirror ground truth on the left
    s = vertex_map_scores(geo, pred, gt, mirrored, area)
    # Over all vertices the direct map looks half right, but where both are known the mirror wins.
    assert s["flipped"] and np.all(np.isnan(s["symmetric"][left]))
    assert np.nanmax(s["symmetric"]) == 0 and s["mirror_fraction"] == pytest.approx(2 / 3)


def test_flag_precision_recall_counts_and_undefined_ratios():
    r = flag_precision_recall([True, True, False, False], [True, False, True, False])
    assert (r["hits"], r["precision"], r["recall"]) == (1, 0.5, 0.5)
    none_flagged = flag_precision_recall([True, False], [False, False])
    assert none_flagged["precision"] == "n/a" and none_flagged["recall"] == 0.0
    assert flag_precision_recall([False], [True])["recall"] == "n/a"


def test_report_confidence_top_level_then_match_stage():
    assert report_confidence({"k": 50}) is None
    assert report_confidence({"confidence": {"score": 0.3, "flagged": True}})["flagged"] is True
    assert report_confidence({"stages": {"match": {"confidence": {"score": 0.9, "flagged": False}}}})["score"] == 0.9


def test_flag_check_judges_stored_figures_again_from_tables_and_reports(tmp_path):
    # A table with the figures as columns, and an older one whose figures are only in the run reports.
    bench_a, bench_b = tmp_path / "a", tmp_path / "b"
    bench_a.mkdir()
    bench_b.mkdir()
    write_rows_csv(bench_a / "per_shape.csv", [
        {"kid": "kid01", "direct": 3.0, "flagged": True, "distortion": 0.03, "low_confidence_fraction": 0.1,
         "orientation_score": 0.6},
        {"kid": "kid02", "direct": 30.0, "flagged": False, "distortion": 0.2, "low_confidence_fraction": 0.9,
         "orientation_score": 0.5}])
    write_rows_csv(bench_b / "per_pair.csv", [{"pair": "p1", "direct": 20.0, "flagged": False},
                                              {"pair": "p2", "direct": 2.0, "flagged": False}])
    (bench_b / "runs" / "p1").mkdir(parents=True)
    io.write_json(bench_b / "runs" / "p1" / "report.json", {"stages": {"match": {"confidence": {
        "distortion": 0.02, "low_confidence_fraction": 0.0, "orientation_score": -0.8}}}})
    assert run_flag_check([str(bench_a), str(bench_b)], str(tmp_path / "out")) == 0
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    # p2 has no figures anywhere: left out. kid02 (torn) and p1 (mirrored) are flagged, kid01 is not.
    assert summary["maps"] == 3
    assert summary["union"] == {"failed": 2, "flagged": 2, "hits": 2, "precision": 1.0, "recall": 1.0}
    assert summary["union_stored_flag"]["hits"] == 0 and summary["per_set"]["a"]["flagged"] == 1
    with pytest.raises(InputError, match="per_pair.csv or per_shape.csv"):
        run_flag_check([str(tmp_path)], str(tmp_path / "out2"))


def test_write_rows_csv_header_holds_optional_columns(tmp_path):
    write_rows_csv(tmp_path / "t.csv", [{"a": 1}, {"a": 2, "flagged": True}])
    with open(tmp_path / "t.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert rows == [{"a": "1", "flagged": ""}, {"a": "2", "flagged": "True"}]


def _grid_scan_pair(folder) -> tuple[Mesh, np.ndarray, np.ndarray]:
    """A scan pair folder (the files of ``bench.SCAN_PAIR_FILES``) on the grid: the scan is the grid's
    vertices, ground truth the identity. Returns the grid, its mirror map and a map whose rightmost
    column lies on its mirror (4 of the 19 scored points) and whose first point is discarded."""
    grid, mirror = _grid(5, 4)
    folder.mkdir(parents=True, exist_ok=True)
    truth = np.arange(grid.n_vertices)
    pred = np.where(grid.vertices[:, 0] > 1, mirror, truth)
    pred[0] = -1
    # Ground truth as weight 1 on a corner of one incident face, as data_tools.faust_scans writes it.
    face = np.array([np.flatnonzero((grid.faces == v).any(axis=1))[0] for v in truth])
    bary = (grid.faces[face] == truth[:, None]).astype(float)
    (folder / "scan.gt.txt").write_text("".join(f"{f} {b[0]} {b[1]} {b[2]}\n" for f, b in zip(face, bary)))
    io.write_mesh(folder / "template.ply", grid)
    io.write_mesh(folder / "scan.ply", grid)
    io.write_map(folder / "template_symmetry.map", mirror)
    return grid, mirror, pred


def test_score_scan_map_mirror_fraction(tmp_path):
    grid, mirror, pred = _grid_scan_pair(tmp_path)
    io.write_map(tmp_path / "scan.map", pred)
    result = score_scan_map(tmp_path / "scan.map", tmp_path / "scan.gt.txt", grid, mirror)
    assert result["points_scored"] == 19 and not result["flipped"]
    assert result["mirror_fraction"] == pytest.approx(4 / 19, abs=1e-4)  # 1 column x 4 rows of 19 points
    assert "mirror_fraction" not in score_scan_map(tmp_path / "scan.map", tmp_path / "scan.gt.txt", grid, None)


@pytest.mark.parametrize("give_symmetry", [True, False])
def test_scan_pair_runs_detected_symmetry_is_scored_with_the_true_one(tmp_path, monkeypatch, give_symmetry):
    import scanmatch.pipeline
    from scanmatch.bench import scan_pair_runs

    _, _, pred = _grid_scan_pair(tmp_path / "data" / "pair")
    seen = []

    def fake_pipeline(name, run, overrides):
        # What the pipeline reports without a given symmetry: no symmetric figures.
        seen.append(overrides)
        run.mkdir(parents=True)
        io.write_map(run / "scan_to_template.map", pred)
        return [(None, {"evaluation": {"error_direct_x100": 1.0}}, None)]

    monkeypatch.setattr(scanmatch.pipeline, "run_pipeline", fake_pipeline)
    (_, _, report), = scan_pair_runs(str(tmp_path / "data"), "faust-scans", tmp_path / "out", None, give_symmetry)
    given = any(item.startswith("inputs.template_symmetry=") for item in seen[0])
    assert given == give_symmetry
    if give_symmetry:  # the pipeline's own evaluation stands
        assert report["evaluation"] == {"error_direct_x100": 1.0}
    else:  # scored here, against the true mirror map the pipeline was not given
        assert report["evaluation"]["mirror_fraction"] == pytest.approx(4 / 19, abs=1e-4)
        assert report["evaluation"]["points_scored"] == 19


def test_bench_symmetry_is_for_faust_scans(capsys):
    assert main(["bench", "shrec16-topology", "--data", "x", "--out", "y", "--symmetry", "detected"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--symmetry is for faust-scans" in err


def test_inter_subject_pairs_differ_in_person_and_are_reproducible():
    pairs = inter_subject_pairs(20)
    assert pairs == inter_subject_pairs(20) and len(set(pairs)) == 20
    templates, scans = [t // 10 for t, _ in pairs], [s // 10 for _, s in pairs]
    assert all(t != s for t, s in zip(templates, scans))
    assert all(t % 10 == 0 and s % 10 != 0 for t, s in pairs)  # template pose 0, scan another pose
    assert sorted(templates) == sorted(scans) == sorted(list(range(10)) * 2)  # each person twice in each role
    assert inter_subject_pairs(20, shift=1) != pairs and inter_subject_pairs(10) == pairs[:10]
    assert all(t // 10 != s // 10 for t, s in inter_subject_pairs(90)) and len(set(inter_subject_pairs(90))) == 90
    assert all(t // 10 == s // 10 for t, s in default_pairs(10))  # the default set stays same-person


def _write_kids(root, full: Mesh, part: Mesh, truth: np.ndarray, mirror: np.ndarray) -> None:
    io.write_mesh(root / "kid00.off", full)
    io.write_mesh(root / "kid01.off", part)
    np.savetxt(root / "kid01_ref.txt", np.column_stack([np.arange(part.n_vertices), truth]) + 1, fmt="%d")
    np.savetxt(root / "kid01_sym.txt", np.column_stack([np.arange(part.n_vertices), mirror]) + 1, fmt="%d")
    io.write_mesh(root / "kid02.off", part)  # no ground truth: skipped


def test_shrec16_topology_bench_end_to_end(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("SCANMATCH_CACHE", str(tmp_path / "cache"))
    v, f = ridged_sphere(3)
    full = Mesh(v, f)
    keep = v[:, 0] < 0.55
    part = submesh(full, keep)
    truth = np.flatnonzero(keep)  # submesh keeps vertex order
    # A self-map of the part (its mirror under y -> -y), as kidXX_sym.txt holds.
    mirror = np.argmin(cdist(part.vertices * [1, -1, 1], part.vertices), axis=1)
    data = tmp_path / "topkids"
    data.mkdir()
    _write_kids(data, full, part, truth, mirror)
    # kid00's own left/right map (kid00_sym.txt, 1-based): the bench's mirror handling uses it.
    np.savetxt(data / "kid00_sym.txt", np.argmin(cdist(v * [1, -1, 1], v), axis=1) + 1, fmt="%d")
    reference, kids, skipped = topkids_shapes(data)
    assert reference.name == "kid00.off" and [k[0] for k in kids] == ["kid01"] and skipped == ["kid02"]
    out = tmp_path / "out"
    code = main(["bench", "shrec16-topology", "--data", str(data), "--out", str(out),
                 "--k", "30", "--starts", "2", "--refine-rounds", "3", "--no-cache"])
    assert code == 0
    assert sorted(p.name for p in out.iterdir()) == ["cumulative.png", "maps", "per_shape.csv", "summary.json",
                                                      "summary.txt"]
    with open(out / "per_shape.csv") as fh:
        (row,) = list(csv.DictReader(fh))
    assert row["kid"] == "kid01" and int(row["vertices"]) == part.n_vertices
    # The stored map is the scored one: rescored against the truth it gives the table's direct error.
    stored = io.read_map(out / "maps" / "kid01.map", part.n_vertices)
    assert stored.min() >= 0 and stored.max() < full.n_vertices
    truths = topkids_ground_truth(io.read_ref_pairs(data / "kid01_ref.txt"), io.read_ref_pairs(data / "kid01_sym.txt"),
                                  part.n_vertices)
    rescored = vertex_map_scores(cached_geodesic_matrix(v, full.faces), stored, *truths, surface_area(v, full.faces))
    assert 100 * np.nanmean(rescored["direct"]) == pytest.approx(float(row["direct"]), abs=0.01)
    assert float(row["symmetric"]) <= float(row["direct"])  # the mirror covers every vertex here
    summary = json.loads((out / "summary.json").read_text())
    assert summary["kids"] == 1 and summary["skipped"] == ["kid02"]
    # The scan pipeline's matcher settings, under the flags given.
    assert summary["options"]["pick"] == "consensus" and summary["options"]["coarse_ks"] == [30]
    assert summary["options"]["starts"] == 2 and summary["options"]["k"] == 30
    assert summary["options"]["refine_orientation"]  # a flag not given keeps the pipeline's value
    assert summary["reference_symmetry"] == {"source": "kid00_sym.txt"}
    assert summary["mean_symmetric_x100"] == pytest.approx(float(row["symmetric"]), abs=0.01)
    assert "kid01" in capsys.readouterr().out
    assert main(["bench", "shrec16-topology", "--data", str(tmp_path / "cache"), "--out", str(out)]) == 2


def test_real_topkids_sym_file_is_the_kids_own_mirror(shared_data):
    folder = shared_data / "topkids"
    if not (folder / "kid00_sym.txt").is_file():
        pytest.skip(f"{folder}: TOPKIDS data not found")
    reference, kids, skipped = topkids_shapes(folder)
    assert len(kids) == 15 and skipped == []
    kid00_mirror = np.loadtxt(folder / "kid00_sym.txt", dtype=np.int64) - 1
    full = io.read_mesh(reference)
    _, path, ref_path, sym_path = kids[0]
    direct, mirrored = topkids_ground_truth(io.read_ref_pairs(ref_path), io.read_ref_pairs(sym_path),
                                            io.read_mesh(path).n_vertices)
    both = (direct >= 0) & (mirrored >= 0)
    # Read as a kid self-map composed with ref, the file lands where kid00's own mirror of ref does.
    gap = np.linalg.norm(full.vertices[mirrored[both]] - full.vertices[kid00_mirror[direct[both]]], axis=1)
    assert np.median(gap) < 1e-3 * np.sqrt(surface_area(full.vertices, full.faces))
    assert both.mean() > 0.9


def test_real_faust_inter_subject_shapes_exist(shared_data):
    folder = shared_data / "faust_r"
    if not (folder / "off").is_dir():
        pytest.skip(f"{folder}: FAUST_r data not found")
    for template_id, scan_id in inter_subject_pairs(20):
        for shape in (template_id, scan_id):
            assert (folder / "off" / f"tr_reg_{shape:03d}.off").is_file()
            assert (folder / "corres" / f"tr_reg_{shape:03d}.vts").is_file()


def test_shrec16_subsets_keep_each_shapes_index():
    """A half, stride or limit run moves every shape as the run of all of them (its index seeds the motion)."""
    from pathlib import Path

    from scanmatch.bench import shrec16_subset
    from scanmatch.errors import InputError

    pairs = [(s, c, Path(f"{s}_{c}_shape_{n}.off"), Path(f"{c}.off"))
             for s in ("cuts", "holes") for c in ("cat", "dog") for n in (1, 2, 3, 4)]
    odd = shrec16_subset(pairs, half="odd")
    assert [i for i, _ in odd] == [0, 2, 4, 6, 8, 10, 12, 14]
    assert all(pairs[i] == p for i, p in odd)
    even = shrec16_subset(pairs, half="even")
    assert sorted(i for i, _ in odd + even) == list(range(len(pairs)))
    assert [i for i, _ in shrec16_subset(pairs, stride=3)] == [0, 3, 6, 8, 11, 14]
    assert [i for i, _ in shrec16_subset(pairs, limit=2, half="even")] == [1, 3, 9, 11]
    with pytest.raises(InputError, match="half"):
        shrec16_subset(pairs, half="third")
    with pytest.raises(InputError, match="stride"):
        shrec16_subset(pairs, stride=0)


def test_remeshed_pair_carries_a_copy_map_to_the_originals():
    """A map between decimated copies comes back as a map between the originals: the copies'
    own correspondence (each part-copy vertex to the full copy's nearest) lands every original
    part vertex within two copy spacings of itself, and copies equal to the originals give the identity."""
    from scipy.spatial import cKDTree

    from scanmatch.bench import remeshed, remeshed_pair

    full = Mesh(*ridged_sphere(4), name="full")
    part = submesh(full, full.vertices[:, 2] > -0.3)
    part_copy, full_copy = remeshed(part, 0.5), remeshed(full, 0.5)
    assert 0.4 * part.n_vertices < part_copy.n_vertices < 0.6 * part.n_vertices
    copy_map = cKDTree(full_copy.vertices).query(part_copy.vertices)[1]
    carried = remeshed_pair(part, full, part_copy, full_copy)(copy_map)
    assert carried.shape == (part.n_vertices,)
    spacing = np.sqrt(surface_area(full_copy.vertices, full_copy.faces) / full_copy.n_vertices)
    offsets = np.linalg.norm(full.vertices[carried] - part.vertices, axis=1)
    assert offsets.mean() < 0.5 * spacing and offsets.max() < 3 * spacing
    on_vertices = cKDTree(full.vertices).query(part.vertices)[1]
    np.testing.assert_array_equal(remeshed_pair(part, full, part, full)(on_vertices), on_vertices)


def test_bench_remesh_fraction_is_checked(capsys):
    for bad in ("1.5", "0", "half"):
        assert main(["bench", "shrec16-partial", "--data", "x", "--out", "y", "--remesh", bad]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "--remesh" in err
    assert main(["bench", "shrec16-topology", "--data", "x", "--out", "y", "--remesh", "0.8"]) == 2
    assert "--remesh is for shrec16-partial" in capsys.readouterr().err


def test_bench_orders_are_checked(capsys):
    for bad in ("0", "two"):
        assert main(["bench", "scaling", "--data", "x", "--out", "y", "--methods", "fspm", "--orders", bad]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "--orders" in err
    assert main(["bench", "shrec16-partial", "--data", "x", "--out", "y", "--orders", "3"]) == 2
    assert "--orders is for scaling with --methods" in capsys.readouterr().err
