"""The baseline methods: their numerical cores on problems with known answers, and end to end."""

import json

import numpy as np
import pytest

from data_tools.shapes import icosphere, ridged_sphere
from scanmatch import baselines as bl
from scanmatch.cli import main
from scanmatch.comparison import parse_methods
from scanmatch.errors import InputError
from scanmatch.matching import MatchOptions, match_partial
from scanmatch.mesh import Mesh, submesh, surface_area
from scanmatch.solver import random_stiefel


def _rotation_near_identity(k: int, angle: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    S = rng.standard_normal((k, k))
    S = angle * (S - S.T) / np.linalg.norm(S - S.T)
    w, V = np.linalg.eigh(1j * S)  # expm of a skew matrix, without scipy.linalg
    return np.real(V @ np.diag(np.exp(-1j * w)) @ V.conj().T)


def test_jad_recovers_a_rotation_of_the_data():
    k, q = 12, 40
    rng = np.random.default_rng(0)
    B = rng.standard_normal((k, q))
    Q_true = _rotation_near_identity(k, 0.3, 1)
    A = Q_true.T @ B
    evals = np.linspace(0.0, 1.0, k)
    Q = bl.solve_jad(evals, A, B, mu=100.0, Q0=np.eye(k), steps=500)
    np.testing.assert_allclose(Q.T @ Q, np.eye(k), atol=1e-9)
    assert np.linalg.norm(A - Q.T @ B) < 0.05 * np.linalg.norm(A - B)


@pytest.mark.parametrize("barzilai_borwein", [False, True])
def test_part_to_part_finds_the_shared_subspace(barzilai_borwein):
    k, r, q = 14, 5, 60
    rng = np.random.default_rng(2)
    P_true, Q_true = random_stiefel(k, r, 3), random_stiefel(k, r, 4)
    shared = rng.standard_normal((r, q))
    # Each shape's data: the shared part along its own r directions, plus its own rest.
    A = P_true @ shared + (np.eye(k) - P_true @ P_true.T) @ rng.standard_normal((k, q))
    B = Q_true @ shared + (np.eye(k) - Q_true @ Q_true.T) @ rng.standard_normal((k, q))
    evals = np.zeros(k)  # no smoothness term: the data alone decide
    start = [bl.polar_retraction(X + 0.2 * rng.standard_normal(X.shape)) for X in (P_true, Q_true)]
    res = bl.solve_part_to_part(evals, evals, A, B, r, mu=1.0, P0=start[0], Q0=start[1], max_iter=300,
                                barzilai_borwein=barzilai_borwein)
    start_residual = np.linalg.norm(start[0].T @ A - start[1].T @ B, axis=0).sum()
    assert res.objective < 0.02 * start_residual
    for X in (res.P, res.Q):
        np.testing.assert_allclose(X.T @ X, np.eye(r), atol=1e-9)


def test_part_to_part_orientation_term_and_its_gradient():
    k, r, m = 7, 3, 2
    rng = np.random.default_rng(0)
    O = rng.standard_normal((m, k, k))
    O = O - O.transpose(0, 2, 1)
    P = random_stiefel(k, r, 1)
    # The same operators seen through the same basis agree; mirrored (negated) ones do not.
    assert bl.part_to_part_orientation(P, P, O, O)[0] < 1e-20
    assert bl.part_to_part_orientation(P, P, O, -O)[0] > 1.0
    Q, E, F, h = random_stiefel(k, r, 2), rng.standard_normal((k, r)), rng.standard_normal((k, r)), 1e-6
    value, grad_p, grad_q = bl.part_to_part_orientation(P, Q, O, O[::-1])
    numeric = (bl.part_to_part_orientation(P + h * E, Q + h * F, O, O[::-1])[0]
               - bl.part_to_part_orientation(P - h * E, Q - h * F, O, O[::-1])[0]) / (2 * h)
    assert numeric == pytest.approx(np.vdot(grad_p, E) + np.vdot(grad_q, F), rel=1e-6)


def test_round_trip_consistency_keeps_the_samples_that_come_back():
    positions = np.array([[0.0, 0, 0], [0.05, 0, 0], [1.0, 0, 0], [2.0, 0, 0], [2.02, 0, 0]])
    samples = np.array([0, 2, 3])
    # 0 comes back to its neighbour 1 (0.05 away), 2 to 0 (1.0 away), 3 to 4 (0.02 away).
    back = np.array([1, 0, 4])
    np.testing.assert_array_equal(bl.round_trip_consistent(positions, samples, back, tolerance=0.1),
                                  [True, False, True])
    # None passes a tight tolerance: the most consistent fraction is kept all the same.
    np.testing.assert_array_equal(
        bl.round_trip_consistent(positions, samples, back, tolerance=0.001, min_fraction=0.3),
        [False, False, True])


def test_part_to_part_rank_is_the_area_ratio_of_the_smaller_shape():
    assert bl.part_to_part_rank(1.0, 0.5, 50) == 25
    assert bl.part_to_part_rank(0.5, 1.0, 50) == 25
    assert bl.part_to_part_rank(1.0, 1.0, 50) == 50


def test_functional_map_fit_is_exact_on_consistent_data():
    rng = np.random.default_rng(5)
    C_true, B = rng.standard_normal((10, 10)), rng.standard_normal((10, 30))
    np.testing.assert_allclose(bl.fit_functional_map(C_true @ B, B), C_true, atol=1e-9)


def test_slanted_mask_vanishes_on_its_line_and_grows_away_from_it():
    W = bl.slanted_mask(8, 4, sigma=0.0)
    # 1-based (i, j) = (2, 1), (4, 2), ...: j = (4 / 8) i.
    assert W[1, 0] == pytest.approx(0.0) and W[3, 1] == pytest.approx(0.0)
    assert W[0, 7] > W[0, 3] > W[0, 1]


def _pfm_shape():
    v, f = icosphere(2)
    from scanmatch.laplacian import cotangent_laplacian, eigenbasis

    L, mass = cotangent_laplacian(v, f)
    basis = eigenbasis(L, mass, 8)
    return bl.PfmShape.of(basis.evecs, basis.mass, v, f), v


def _check_gradient(fun, x, seed):
    rng = np.random.default_rng(seed)
    direction = rng.standard_normal(x.shape)
    _, grad = fun(x)
    h = 1e-6
    numeric = (fun(x + h * direction)[0] - fun(x - h * direction)[0]) / (2 * h)
    assert numeric == pytest.approx(float(grad.ravel() @ direction.ravel()), rel=1e-3, abs=1e-6)


def test_pfm_steps_descend_along_their_analytic_gradients(monkeypatch):
    """Both PFM steps hand scipy a cost and its gradient: the gradients match finite differences,
    and each step lowers its cost."""
    shape, v = _pfm_shape()
    rng = np.random.default_rng(6)
    k, q = 8, 12
    G = rng.standard_normal((len(v), q))
    A = rng.standard_normal((k, q))
    weights = bl.pfm_weights(q)
    captured = {}
    real_minimize = bl.minimize

    def spy(fun, x0, **kwargs):
        captured.setdefault(kwargs["method"], (fun, x0.copy()))
        return real_minimize(fun, x0, **kwargs)

    monkeypatch.setattr(bl, "minimize", spy)
    C = bl.pfm_c_step(shape.psi.T @ (shape.mass[:, None] * G), A, np.eye(k), bl.slanted_mask(k, 4), 4, weights)
    v = bl.pfm_v_step(C @ A, G, shape, 0.5, np.ones(len(v)), weights)
    for method, (fun, x0) in captured.items():
        x0 = x0 + 0.1 * rng.standard_normal(x0.shape)
        if method == "CG":
            _check_gradient(fun, x0, 7)
        else:  # the v-step computes its products in float32: a looser check, at a larger step
            _, grad = fun(x0)
            d = rng.standard_normal(x0.shape)
            numeric = (fun(x0 + 1e-3 * d)[0] - fun(x0 - 1e-3 * d)[0]) / 2e-3
            assert numeric == pytest.approx(float(grad @ d), rel=2e-2)
    assert captured["CG"][0](C.ravel())[0] < captured["CG"][0](np.eye(k).ravel())[0]
    assert captured["L-BFGS-B"][0](v)[0] <= captured["L-BFGS-B"][0](np.ones(len(v)))[0]


@pytest.fixture(scope="module")
def bumpy():
    v, f = ridged_sphere(4)
    return Mesh(v, f, name="bumpy")


@pytest.mark.parametrize("method", ["jad", "fmap", "fspm-p2p"])
def test_every_method_maps_a_shape_onto_itself(bumpy, method):
    # Without fspm-p2p's ZoomOut (two 200-function bases: most of the time here; it has its own tests)
    # and with one start (the pick has its own test).
    res = match_partial(bumpy, bumpy, MatchOptions(method=method, k=30, cache=False, refine_rounds=2,
                                                   assess=False, zoom_k=0, starts=1))
    assert res.method == method and res.map.shape == (bumpy.n_vertices,)
    area = surface_area(bumpy.vertices, bumpy.faces)
    error = np.linalg.norm(bumpy.vertices[res.map] - bumpy.vertices, axis=1).mean() / np.sqrt(area)
    assert error < 0.05
    assert res.report()["method"] == method


def test_part_to_part_matches_the_overlap_of_two_parts(scan_inputs):
    from data_tools.faust_cuts import cut_part
    from scanmatch import io

    # The generated body cut twice across its height: the upper and the lower 70 %, overlapping
    # in the middle 40 %; only that band has true matches.
    body = io.read_mesh(scan_inputs["template"])
    height = body.vertices[:, 1]
    low, high = np.quantile(height, [0.3, 0.7])
    (part_a, _), (part_b, _) = cut_part(body, height < high, "a"), cut_part(body, height > low, "b")
    res = match_partial(part_a, part_b, MatchOptions(method="fspm-p2p", k=30, cache=False, p2p_refine_rounds=3,
                                                     assess=False, starts=1))
    assert res.P.shape == res.Q.shape == (30, res.rank)
    lookup = {tuple(p): i for i, p in enumerate(part_b.vertices)}
    rows, truth = np.array([(i, lookup[tuple(p)]) for i, p in enumerate(part_a.vertices) if tuple(p) in lookup]).T
    area = surface_area(body.vertices, body.faces)
    own, zoomed = (np.linalg.norm(part_b.vertices[m[rows]] - part_b.vertices[truth], axis=1) / np.sqrt(area)
                   for m in (res.unzoomed_map, res.map))
    assert np.median(own) < 0.05
    # The final map's ZoomOut (zoom_k's default), fitted on the band where the round trip is consistent.
    assert res.details["zoom_k"] > 30 and "zoom" in res.timings
    assert zoomed.mean() < 0.5 * own.mean() and np.median(zoomed) < 0.01


def test_pfm_matches_a_part(bumpy):
    part = submesh(bumpy, bumpy.vertices[:, 0] < 0.55)
    res = match_partial(part, bumpy, MatchOptions(method="pfm", pfm_k=20, pfm_alternations=2, cache=False,
                                                  refine_rounds=1, assess=False))
    assert res.k == 20 and res.Q.shape == (20, 20)
    lookup = {tuple(p): i for i, p in enumerate(bumpy.vertices)}
    truth = np.array([lookup[tuple(p)] for p in part.vertices])
    area = surface_area(bumpy.vertices, bumpy.faces)
    error = np.linalg.norm(bumpy.vertices[res.map] - bumpy.vertices[truth], axis=1).mean() / np.sqrt(area)
    assert error < 0.1


def test_methods_are_parsed_and_checked():
    assert parse_methods("fspm, pfm,fspm") == ["fspm", "pfm"]
    with pytest.raises(InputError, match="unknown method"):
        parse_methods("fspm,spectral")


def test_cli_match_with_a_method_and_a_bad_method(bumpy, tmp_path, capsys):
    from scanmatch import io

    io.write_mesh(tmp_path / "a.ply", bumpy)
    out, report = tmp_path / "a.map", tmp_path / "r.json"
    assert main(["match", str(tmp_path / "a.ply"), str(tmp_path / "a.ply"), "--out", str(out), "--method", "jad",
                 "--k", "20", "--no-cache", "--report", str(report)]) == 0
    assert json.loads(report.read_text())["method"] == "jad"
    assert len(io.read_map(out)) == bumpy.n_vertices
    assert main(["match", str(tmp_path / "a.ply"), str(tmp_path / "a.ply"), "--out", str(out),
                 "--method", "nope"]) == 2
    assert main(["bench", "speed", "--out", str(tmp_path / "b"), "--methods", "fspm"]) == 2
    assert "--methods is for" in capsys.readouterr().err


def test_faust_cut_pairs_are_reproducible_and_their_truth_scores_zero(shared_data, tmp_path):
    from data_tools.faust_cuts import KEPT_AREA, make_pair
    from scanmatch import io
    from scanmatch.comparison import part_to_part_pairs

    faust = shared_data / "faust_r"
    if not (faust / "off").is_dir():
        pytest.skip("faust_r not in the shared data")
    first = make_pair(faust, 0, 11, tmp_path / "p" / "pair_00", seed=3)
    again = make_pair(faust, 0, 11, tmp_path / "q", seed=3)
    assert first == again
    assert (tmp_path / "p" / "pair_00" / "gt.map").read_text() == (tmp_path / "q" / "gt.map").read_text()
    assert all(KEPT_AREA[0] <= first[key] <= KEPT_AREA[1] for key in ("kept_area_a", "kept_area_b"))
    assert 0 < first["a_vertices_matchable"] < first["a_vertices"]
    (pair,) = part_to_part_pairs(str(tmp_path / "p"))
    folder = tmp_path / "p" / "pair_00"
    b_vertices = io.read_map(folder / "b_vertices.map")
    gt = io.read_map(folder / "gt.map")
    on_b = np.isin(gt, b_vertices)
    truth = np.zeros(pair.partial.n_vertices, dtype=np.int64)
    truth[on_b] = np.searchsorted(b_vertices, gt[on_b])  # b_vertices is sorted (np.unique)
    direct, forgiven, flipped = pair.score(truth)
    assert np.nanmax(direct) == 0.0 and not flipped
    assert np.isfinite(direct).sum() == on_b.sum()


def test_faust_cuts_hold_out_takes_other_people_pairs_and_poses(shared_data, tmp_path, capsys):
    from data_tools.faust_cuts import main as faust_cuts

    faust = shared_data / "faust_r"
    if not (faust / "off").is_dir():
        pytest.skip("faust_r not in the shared data")
    assert faust_cuts(["--data", str(faust), "--out", str(tmp_path), "--pairs", "1", "--first", "10",
                       "--shift", "4", "--seed", "100"]) == 0
    record = json.loads((tmp_path / "pair_00" / "pair.json").read_text())
    # Pair 10 of the inter-subject list: person 0 against person 2, whose pose moves with the shift.
    assert (record["a"], record["b"], record["seed"]) == ("tr_reg_000", "tr_reg_026", 100)
    assert faust_cuts(["--data", str(faust), "--out", str(tmp_path), "--first", "-1"]) == 2
    assert "--first" in capsys.readouterr().err


def test_dense_final_map_agrees_with_the_exhaustive_one():
    from scanmatch.correspondence import spectral_map, spectral_map_dense
    from scanmatch.laplacian import cotangent_laplacian, eigenbasis

    v, f = ridged_sphere(4)
    L, mass = cotangent_laplacian(v, f)
    psi = eigenbasis(L, mass, 20).evecs
    rng = np.random.default_rng(8)
    Q = np.linalg.qr(rng.standard_normal((20, 20)))[0][:, :12]
    phi = (psi @ Q)[::3] + 1e-3 * rng.standard_normal((len(v[::3]), 12))
    exhaustive, _ = spectral_map(phi, psi, Q)
    dense, residual = spectral_map_dense(phi, psi, Q, v, np.arange(0, len(v), 5))
    assert np.mean(dense == exhaustive) > 0.98
    assert residual.shape == dense.shape


def test_compare_methods_writes_both_figures_and_the_direct_error(bumpy, tmp_path):
    from scanmatch import evaluation as ev
    from scanmatch.comparison import ScoredPair, compare_methods, vertex_scorer

    part = submesh(bumpy, bumpy.vertices[:, 0] < 0.55)
    lookup = {tuple(p): i for i, p in enumerate(bumpy.vertices)}
    truth = np.array([lookup[tuple(p)] for p in part.vertices])
    geo = ev.geodesic_matrix(bumpy.vertices, bumpy.faces)
    everything = np.arange(bumpy.n_vertices)
    score = vertex_scorer(geo, surface_area(bumpy.vertices, bumpy.faces), everything, truth, truth)
    pair = ScoredPair("test", "bumpy-part", part, bumpy, score, 0.3)
    summary = compare_methods([pair], ["fspm", "jad"], MatchOptions(k=20, starts=1, refine_rounds=1, cache=False,
                                                                     assess=False), str(tmp_path), "test")
    for name in ("per_pair.csv", "summary.json", "summary.txt", "cumulative_test.png", "missing_area.png"):
        assert (tmp_path / name).stat().st_size > 0
    fspm = summary["results"]["fspm"]["test"]
    assert fspm["pairs"] == 1 and fspm["mean_direct_x100"] == fspm["mean_error_x100"] < 5.0
    assert summary["results"]["jad"]["test"]["median_seconds"] > 0


def test_part_to_part_pick_judges_maps_on_the_overlap_only(bumpy):
    from scanmatch import correspondence as corr
    from scanmatch.matching import MapJudge

    # Two pieces of the bumpy sphere overlapping in the band |x| < 0.4.
    part_a, part_b = submesh(bumpy, bumpy.vertices[:, 0] < 0.4), submesh(bumpy, bumpy.vertices[:, 0] > -0.4)
    lookup = {tuple(p): i for i, p in enumerate(part_b.vertices)}
    on_b = np.array([tuple(p) in lookup for p in part_a.vertices])
    truth = np.array([lookup.get(tuple(p), 0) for p in part_a.vertices])
    # The true map on the overlap, every other vertex of A sent to one vertex of B (a part-to-part
    # map's arbitrary matches): distorted as a whole, not where it is meaningful.
    judge = MapJudge(part_a, part_b)
    assert judge.distortion(truth, within=on_b) < 0.2 * judge.distortion(truth)
    assert judge.distortion(truth, within=np.zeros_like(on_b)) == float("inf")

    # End to end: every start a candidate, the least distorted on its own overlap wins.
    res = match_partial(part_a, part_b, MatchOptions(method="fspm-p2p", k=20, cache=False, starts=3,
                                                     p2p_refine_rounds=2, assess=False, zoom_k=0))
    assert res.candidates.shape == (3, 20, res.rank) and res.candidate_distortions.shape == (3,)
    assert res.chosen == int(np.argmin(res.candidate_distortions))
    np.testing.assert_allclose(res.Q, res.candidates[res.chosen])
    phi, psi = res.partial.basis, res.full.basis
    np.testing.assert_array_equal(res.map, corr.nearest_rows(phi.evecs @ res.P, psi.evecs @ res.Q)[0])
    assert res.objective == pytest.approx(res.candidate_objectives[res.chosen])
