"""End-to-end matcher behaviour on generated shapes with known answers, and one real pair."""

import numpy as np
import pytest

from data_tools.shapes import ridged_sphere
from scanmatch import evaluation as ev
from scanmatch import io
from scanmatch.errors import InputError
from scanmatch.matching import MatchOptions, match_partial
from scanmatch.mesh import Mesh, random_rigid_motion, submesh, surface_area

FAST = dict(k=30, cache=False, refine_rounds=3, starts=2)


@pytest.fixture(scope="module")
def bumpy():
    v, f = ridged_sphere(4)
    return Mesh(v, f, name="bumpy")


@pytest.fixture(scope="module")
def bumpy_part(bumpy):
    return submesh(bumpy, bumpy.vertices[:, 0] < 0.55)


def _mean_euclidean_error(full: Mesh, match: np.ndarray, truth: np.ndarray) -> float:
    area = surface_area(full.vertices, full.faces)
    return float(np.linalg.norm(full.vertices[match] - full.vertices[truth], axis=1).mean() / np.sqrt(area))


def _part_truth(full: Mesh, part: Mesh) -> np.ndarray:
    # submesh keeps vertex order, so part vertex i is the i-th kept full vertex.
    lookup = {tuple(p): i for i, p in enumerate(full.vertices)}
    return np.array([lookup[tuple(p)] for p in part.vertices])


def test_self_match_is_identity(bumpy):
    res = match_partial(bumpy, bumpy, MatchOptions(**FAST))
    assert np.mean(res.map == np.arange(bumpy.n_vertices)) > 0.9
    assert _mean_euclidean_error(bumpy, res.map, np.arange(bumpy.n_vertices)) < 0.01


def test_partial_match_is_accurate(bumpy, bumpy_part):
    res = match_partial(bumpy_part, bumpy, MatchOptions(**FAST))
    assert res.map.shape == (bumpy_part.n_vertices,)
    assert res.rank < res.k
    assert _mean_euclidean_error(bumpy, res.map, _part_truth(bumpy, bumpy_part)) < 0.05
    # FAST: 2 seeds at k = 30 and no coarse basis, so two candidates; the least distorted map wins
    # (ties: the lower objective).
    assert res.candidates.shape == (2, res.k, res.rank)
    best = int(np.lexsort((res.candidate_objectives, res.candidate_distortions))[0])
    assert res.chosen == best
    assert res.objective == res.candidate_objectives[best]
    np.testing.assert_array_equal(res.Q, res.candidates[best])
    # Reports and benchmarks read the stages from a plain dict of seconds.
    assert type(res.timings) is dict and all(type(v) is float and v > 0 for v in res.timings.values())
    assert set(res.timings) == {"laplacian", "eigen", "descriptors", "prepare", "orientation", "solver", "refine",
                                "map", "zoom", "confidence", "total"}
    assert res.assessment is not None and res.report()["confidence"]["flagged"] == res.assessment.flagged
    assert res.report()["details"]["zoom_k"] > res.k  # the winner's map was refined by ZoomOut


def test_map_invariant_to_rigid_motion_and_common_scale(bumpy, bumpy_part):
    base = match_partial(bumpy_part, bumpy, MatchOptions(**FAST)).map
    R, t = random_rigid_motion(7, translation_scale=10.0)
    moved = Mesh(bumpy_part.vertices @ R.T + t, bumpy_part.faces)
    assert np.mean(match_partial(moved, bumpy, MatchOptions(**FAST)).map == base) > 0.98
    # Millimetres instead of metres, both shapes together.
    scaled = match_partial(Mesh(bumpy_part.vertices * 1000, bumpy_part.faces),
                           Mesh(bumpy.vertices * 1000, bumpy.faces), MatchOptions(**FAST)).map
    assert np.mean(scaled == base) > 0.98


@pytest.mark.parametrize("problem", ["nan", "empty", "zero_area", "disconnected", "index_base", "units"])
def test_bad_meshes_are_rejected_not_matched(bumpy, problem):
    v, f = bumpy.vertices.copy(), bumpy.faces.copy()
    if problem == "nan":
        v[5] = np.nan
    elif problem == "empty":
        v, f = np.zeros((0, 3)), np.zeros((0, 3), dtype=int)
    elif problem == "zero_area":
        v[:, 2] = 0.0
        v[:, 1] = 0.0
    elif problem == "disconnected":
        v = np.vstack([v, v + 10.0])
        f = np.vstack([f, f + len(bumpy.vertices)])
    elif problem == "index_base":
        f = f + 1
    elif problem == "units":
        v = v * 1000.0
    with pytest.raises(InputError, match="share units" if problem == "units" else None):
        match_partial(Mesh(v, f, name=problem), bumpy, MatchOptions(**FAST))


def test_real_shrec16_pair_rigidly_moved(shared_data):
    root = shared_data / "shrec16_partial"
    if not (root / "cuts" / "cuts_david_shape_15.off").exists():
        pytest.skip("SHREC'16 partial data not present")
    partial = io.read_mesh(root / "cuts" / "cuts_david_shape_15.off")
    full = io.read_mesh(root / "null" / "david.off")
    R, t = random_rigid_motion(1, translation_scale=100.0)
    partial.vertices = partial.vertices @ R.T + t
    res = match_partial(partial, full, MatchOptions(cache=False))
    gf, gb = io.read_baryc_gt(root / "cuts" / "cuts_david_shape_15.baryc_gt")
    sf, sb = io.read_baryc_gt(root / "cuts" / "cuts_david_shape_15.baryc_gt_sym")
    sources = np.unique(res.map)
    geo = ev.geodesic_from_sources(full.vertices, full.faces, sources)
    area = surface_area(full.vertices, full.faces)
    err, _ = ev.symmetric_best(ev.point_errors(geo, full.faces, res.map, gf, gb, area, geo_sources=sources),
                               ev.point_errors(geo, full.faces, res.map, sf, sb, area, geo_sources=sources))
    # Measured 0.019-0.023 across solver variants; a broken matcher scores > 0.2, a random map ~0.5.
    assert np.nanmean(err) < 0.06


def test_consensus_pick_takes_the_medoid_candidate(bumpy, bumpy_part):
    from scanmatch import correspondence as corr
    from scanmatch.matching import refinement_samples

    opts = MatchOptions(**{**FAST, "starts": 3, "pick": "consensus"})
    res = match_partial(bumpy_part, bumpy, opts)
    assert res.candidates.shape[0] == 3
    samples = refinement_samples(res.partial, opts)
    images = np.stack([res.full.positions[corr.spectral_map(res.partial.basis.evecs, res.full.basis.evecs, Q,
                                                            rows=samples)[0]] for Q in res.candidates])
    np.testing.assert_array_equal(res.Q, res.candidates[corr.medoid_candidate(images)])
    assert _mean_euclidean_error(bumpy, res.map, _part_truth(bumpy, bumpy_part)) < 0.05
    with pytest.raises(InputError, match="pick"):
        MatchOptions(pick="vote").validate()
    for sizes in ((20.0,), (1,), (True,)):
        with pytest.raises(InputError, match="coarse_ks"):
            MatchOptions(coarse_ks=sizes).validate()


def test_parallel_preparation_matches_serial(bumpy, bumpy_part):
    from scanmatch.matching import common_unit, descriptor_radius, prepare_shapes

    serial_opts, parallel_opts = MatchOptions(**FAST, workers=1), MatchOptions(**FAST, workers=2)
    unit, radius = common_unit(bumpy), descriptor_radius(bumpy, serial_opts)
    serial_t, parallel_t = {}, {}
    serial = prepare_shapes(bumpy_part, bumpy, serial_opts, unit, radius, serial_t)
    parallel = prepare_shapes(bumpy_part, bumpy, parallel_opts, unit, radius, parallel_t)
    for a, b in zip(serial, parallel):  # the part comes back from the child process bit for bit
        np.testing.assert_array_equal(a.basis.evecs, b.basis.evecs)
        np.testing.assert_array_equal(a.descriptors, b.descriptors)
        assert a.area == b.area
    assert set(parallel_t) == set(serial_t) and parallel_t["eigen"] > 0  # both shapes' stages counted
    np.testing.assert_array_equal(match_partial(bumpy_part, bumpy, parallel_opts).map,
                                  match_partial(bumpy_part, bumpy, serial_opts).map)
    for bad in (3, -1, 1.5, True):
        with pytest.raises(InputError, match="workers"):
            MatchOptions(workers=bad).validate()


@pytest.mark.parametrize("error", [InputError, ZeroDivisionError])
def test_parallel_preparation_reports_a_failure_in_the_child(bumpy, bumpy_part, monkeypatch, error):
    from scanmatch import matching

    real = matching._shape_basis

    def failing_for_the_part(points, faces, options, timings):  # the part's eigenbasis runs in the child
        if len(points) == bumpy_part.n_vertices:
            raise error("eigen-decomposition failed")
        return real(points, faces, options, timings)

    monkeypatch.setattr(matching, "_shape_basis", failing_for_the_part)
    opts = MatchOptions(**FAST, workers=2)
    with pytest.raises(InputError if error is InputError else RuntimeError, match="eigen-decomposition failed"):
        matching.prepare_shapes(bumpy_part, bumpy, opts, matching.common_unit(bumpy),
                                matching.descriptor_radius(bumpy, opts))


def test_third_start_only_when_the_first_two_disagree(bumpy, bumpy_part):
    from scanmatch.matching import _map_disagreement, refinement_samples

    three = {**FAST, "starts": 3, "further_distortion": 1e9}  # only the agreement decides here
    agreeing = match_partial(bumpy_part, bumpy, MatchOptions(**three, agreement=1e9))
    assert agreeing.candidates.shape[0] == 2  # any two maps "agree": no third solve
    gap = _map_disagreement(agreeing.partial.basis, agreeing.full.basis, agreeing.full.positions,
                            agreeing.candidates, refinement_samples(agreeing.partial, MatchOptions(**three)))
    strict = match_partial(bumpy_part, bumpy, MatchOptions(**three, agreement=gap / 2, workers=2))
    assert strict.candidates.shape[0] == 3  # the two differ by `gap` > the bound: the third is solved
    # With workers=2 the third start ran in a child while the first two were solved; the same bits here.
    serial = match_partial(bumpy_part, bumpy, MatchOptions(**three, agreement=gap / 2, workers=1))
    np.testing.assert_array_equal(strict.candidates, serial.candidates)
    np.testing.assert_array_equal(strict.map, serial.map)
    assert match_partial(bumpy_part, bumpy, MatchOptions(**three, agreement=0)).candidates.shape[0] == 3
    assert match_partial(bumpy_part, bumpy, MatchOptions(**three, pick="consensus")).candidates.shape[0] == 3
    assert _mean_euclidean_error(bumpy, agreeing.map, _part_truth(bumpy, bumpy_part)) < 0.05
    with pytest.raises(InputError, match="agreement"):
        MatchOptions(agreement=-0.1).validate()


def test_timings_add_up_per_stage():
    from scanmatch.matching import add_timings, timed

    timings = {"solver": 1.0}
    with timed(timings, "solver"):
        pass
    with timed(timings, "map"):
        pass
    assert list(timings) == ["solver", "map"] and timings["solver"] > 1.0 and timings["map"] > 0.0
    assert add_timings(timings, {"solver": 2.0, "refine": 0.5}) is timings
    assert timings["refine"] == 0.5 and timings["solver"] >= 3.0


def test_one_start_from_a_spectral_problem(bumpy, bumpy_part):
    import dataclasses

    from scanmatch.matching import (
        SpectralProblem,
        common_unit,
        descriptor_radius,
        prepare_shapes,
        refinement_samples,
        solve_and_refine,
        spectral_problem,
    )

    opts = MatchOptions(**FAST)
    part, full = prepare_shapes(bumpy_part, bumpy, opts, common_unit(bumpy), descriptor_radius(bumpy, opts))
    timings = {}
    problem = spectral_problem(part, full, opts, timings=timings)
    assert isinstance(problem, SpectralProblem) and set(timings) == {"orientation"}
    k, q = opts.k, part.descriptors.shape[1]
    assert problem.evals.shape == (k,) and problem.evals.max() == 1.0
    assert problem.A.shape == problem.B.shape == (k, q) and 2 <= problem.rank < k
    np.testing.assert_array_equal(problem.samples, refinement_samples(part, opts))
    assert problem.orientation.full.shape[1:] == (k, k)
    with pytest.raises(dataclasses.FrozenInstanceError):
        problem.rank = 3  # shared by every start (and a forked child): not to be changed on the way
    Q, iterations = solve_and_refine(part, full, opts, problem)
    assert Q.shape == (k, problem.rank) and iterations > 0
    np.testing.assert_allclose(Q.T @ Q, np.eye(problem.rank), atol=1e-10)
    # The caller's own refinement samples (the scaling benchmark reuses a coarse mesh's).
    fewer = spectral_problem(part, full, opts, samples=problem.samples[::2])
    np.testing.assert_array_equal(fewer.samples, problem.samples[::2])
    np.testing.assert_array_equal(fewer.A, problem.A)
    off = MatchOptions(**{**FAST, "orientation_weight": 0.0})
    unoriented = spectral_problem(part, full, off)
    assert unoriented.orientation is None and solve_and_refine(part, full, off, unoriented)[1] > 0


def test_distortion_pick_takes_the_least_distorted_map(bumpy, bumpy_part):
    from scanmatch.matching import MapJudge, final_map

    opts = MatchOptions(**{**FAST, "starts": 3, "agreement": 0, "zoom_k": 0})  # the winner's own map
    res = match_partial(bumpy_part, bumpy, opts)
    judge = MapJudge(res.partial.mesh, res.full.mesh)
    distortions = [judge.distortion(final_map(res.partial, res.full, Q)) for Q in res.candidates]
    np.testing.assert_allclose(res.candidate_distortions, distortions)
    assert res.chosen == int(np.argmin(distortions))
    np.testing.assert_array_equal(res.map, final_map(res.partial, res.full, res.Q))
    # The assessment judges the chosen map with the same distances: its distortion is the pick's.
    assert res.assessment.figures["distortion"] == pytest.approx(distortions[res.chosen], abs=1e-5)
    assert _mean_euclidean_error(bumpy, res.map, _part_truth(bumpy, bumpy_part)) < 0.05
    with pytest.raises(InputError, match="further_distortion"):
        MatchOptions(further_distortion=-1).validate()


def test_further_starts_when_both_first_maps_are_distorted(bumpy, bumpy_part):
    # The first two maps always "agree" here; whether the third start is solved is the distortion's call.
    three = {**FAST, "starts": 3, "agreement": 1e9, "distorted_starts": 0}
    relaxed = match_partial(bumpy_part, bumpy, MatchOptions(**three, further_distortion=1e9))
    assert relaxed.candidates.shape[0] == 2
    strict = match_partial(bumpy_part, bumpy, MatchOptions(**three, further_distortion=0, workers=2))
    assert strict.candidates.shape[0] == 3  # any real map has some distortion > 0
    serial = match_partial(bumpy_part, bumpy, MatchOptions(**three, further_distortion=0, workers=1))
    np.testing.assert_array_equal(strict.map, serial.map)
    np.testing.assert_array_equal(strict.candidates[:2], relaxed.candidates)


def test_more_starts_when_every_candidate_is_distorted(bumpy, bumpy_part):
    # Every real map has some distortion > 0, so further_distortion=0 asks for every tier of starts.
    three = {**FAST, "starts": 3, "agreement": 1e9, "further_distortion": 0}
    without = match_partial(bumpy_part, bumpy, MatchOptions(**three, distorted_starts=0))
    with_more = match_partial(bumpy_part, bumpy, MatchOptions(**three, distorted_starts=3, workers=2))
    assert with_more.candidates.shape[0] == 3 + 3
    np.testing.assert_array_equal(with_more.candidates[:3], without.candidates)
    # The same candidates with the second batch solved here instead of in a child.
    serial = match_partial(bumpy_part, bumpy, MatchOptions(**three, distorted_starts=3, workers=1))
    np.testing.assert_array_equal(with_more.candidates, serial.candidates)
    assert with_more.chosen == int(np.argmin(with_more.candidate_distortions))
    one = match_partial(bumpy_part, bumpy, MatchOptions(**three, distorted_starts=1))
    assert one.candidates.shape[0] == 4
    # A candidate below the bound settles it: no further tier.
    settled = match_partial(bumpy_part, bumpy, MatchOptions(**{**three, "further_distortion": 1e9}, distorted_starts=3))
    assert settled.candidates.shape[0] == 2
    with pytest.raises(InputError, match="distorted_starts"):
        MatchOptions(distorted_starts=-1).validate()


def test_slanted_zoomout_sharpens_a_blocky_map():
    """A map that snaps every part vertex to the nearest of 100 spread full vertices (as a coarse
    embedding does) comes out of ZoomOut along the slanted diagonal within an edge of the truth."""
    from scipy.spatial import cKDTree

    from data_tools.shapes import bumpy_sphere
    from scanmatch import correspondence as corr
    from scanmatch.laplacian import eigenbasis, laplacian
    from scanmatch.matching import ZOOM_ROWS_PER_FUNCTION, slanted_zoomout

    full = Mesh(*bumpy_sphere(4))  # no symmetries: its eigenfunctions are not degenerate
    part = submesh(full, full.vertices[:, 0] < -0.4)
    truth = _part_truth(full, part)
    k = 30
    phi = eigenbasis(*laplacian(part.vertices, part.faces), k)
    psi = eigenbasis(*laplacian(full.vertices, full.faces), 100)
    r = int(round(surface_area(part.vertices, part.faces) / surface_area(full.vertices, full.faces) * k))
    # As many fitting rows as the match gives it (``zoomed_map``): a few per full-shape function.
    samples = corr.farthest_point_sampling(part.vertices, min(part.n_vertices, ZOOM_ROWS_PER_FUNCTION * 100))
    centres = corr.farthest_point_sampling(full.vertices, 100)
    blocky = centres[cKDTree(full.vertices[centres]).query(full.vertices[truth])[1]]
    sharp = slanted_zoomout(phi.evecs, psi.evecs, blocky, samples, r / k, k, full.vertices)
    assert sharp.shape == (part.n_vertices,) and sharp.dtype == np.int64
    edge = np.linalg.norm(full.vertices[full.faces[:, 0]] - full.vertices[full.faces[:, 1]], axis=1).mean()
    edge /= np.sqrt(surface_area(full.vertices, full.faces))
    before, after = (_mean_euclidean_error(full, m, truth) for m in (blocky, sharp))
    assert before > edge and after < 0.3 * before and after < 0.5 * edge


def test_zoomout_of_half_a_symmetric_sphere_sharpens_the_winner_and_does_not_collapse():
    """Half a ridged sphere (305 vertices: fewer refinement samples than full-shape functions): the
    zoomed map is better than the winner's own and keeps most part vertices apart. Fitting the
    part-to-full map and transposing it shrank the full embedding by the part's share of the area
    and sent every vertex to six full ones."""
    v, f = ridged_sphere(3)
    full = Mesh(v, f, name="full")
    part = submesh(full, v[:, 0] < 0.0, name="half")
    truth = _part_truth(full, part)
    options = dict(k=30, starts=4, refine_rounds=2, agreement=0, seed=5, assess=False, cache=False,
                   pick="distortion")
    plain, zoomed = (match_partial(part, full, MatchOptions(**options, zoom_k=z)) for z in (0, 200))
    assert zoomed.details["zoom_k"] > 30 and plain.details["zoom_k"] == 0
    assert len(np.unique(zoomed.map)) > 0.8 * part.n_vertices
    assert _mean_euclidean_error(full, zoomed.map, truth) < 0.6 * _mean_euclidean_error(full, plain.map, truth)


def test_part_to_part_zoomout_sharpens_the_overlap_of_two_pieces_of_a_sphere():
    """Two overlapping pieces of one sphere, the first a little larger than the second (slope > 1):
    a map that snaps the overlap to the nearest of 60 spread vertices of the second piece, and sends
    the rest of the first anywhere, comes out of the part-to-part ZoomOut within a fraction of an
    edge on the overlap. Its fits need the first piece's larger basis: with its own k functions and
    a slope above 1 there would be no room to grow the second's."""
    from types import SimpleNamespace

    from scipy.spatial import cKDTree

    from data_tools.shapes import bumpy_sphere
    from scanmatch import correspondence as corr
    from scanmatch.matching import zoomed_map

    whole = Mesh(*bumpy_sphere(4))
    x = whole.vertices[:, 0] / np.abs(whole.vertices[:, 0]).max()
    first, second = submesh(whole, x < 0.45), submesh(whole, x > -0.25)
    lookup = {tuple(p): i for i, p in enumerate(second.vertices)}
    truth = np.array([lookup.get(tuple(p), -1) for p in first.vertices])
    overlap = truth >= 0
    ratio = surface_area(first.vertices, first.faces) / surface_area(second.vertices, second.faces)
    assert ratio > 1 and 0.3 < overlap.mean() < 0.7
    centres = corr.farthest_point_sampling(second.vertices, 60)
    blocky = np.random.default_rng(0).integers(0, second.n_vertices, first.n_vertices)
    blocky[overlap] = centres[cKDTree(second.vertices[centres]).query(second.vertices[truth[overlap]])[1]]
    shapes = [SimpleNamespace(mesh=m, positions=m.vertices, basis=SimpleNamespace(k=30), zoom_basis=None)
              for m in (first, second)]
    sharp = zoomed_map(*shapes, MatchOptions(k=30, zoom_k=120, cache=False), None, blocky, {},
                       ratio=ratio, overlap=overlap)
    assert sharp.shape == (first.n_vertices,) and shapes[0].zoom_basis.k == 120
    scale = np.sqrt(surface_area(whole.vertices, whole.faces))
    edge = np.linalg.norm(whole.vertices[whole.faces[:, 0]] - whole.vertices[whole.faces[:, 1]], axis=1).mean()
    before, after = (np.linalg.norm(second.vertices[m[overlap]] - second.vertices[truth[overlap]], axis=1).mean()
                     for m in (blocky, sharp))
    assert before > edge and after < 0.25 * edge, (before / scale, after / scale, edge / scale)


def test_zoom_basis_of_a_dense_mesh_comes_from_a_copy_and_spans_its_own_low_functions(bumpy, monkeypatch):
    """Beyond ZOOM_BASIS_VERTICES the larger basis is computed on a decimated copy and carried to
    the vertices: the mesh's own first 10 eigenfunctions lie in the span of the carried 40."""
    import scanmatch.matching as matching
    from scanmatch.laplacian import eigenbasis, laplacian
    from scanmatch.mesh import subdivide

    v, f = subdivide(bumpy.vertices, bumpy.faces, 1)
    monkeypatch.setattr(matching, "ZOOM_BASIS_VERTICES", len(v) // 4)
    carried = matching.zoom_basis(v, f, MatchOptions(k=30, zoom_k=40, cache=False), {})
    assert carried.evecs.shape == (len(v), 40)
    own = eigenbasis(*laplacian(v, f), 10).evecs
    fit = carried.evecs @ np.linalg.lstsq(carried.evecs, own, rcond=None)[0]
    residual = np.linalg.norm(fit - own, axis=0) / np.linalg.norm(own, axis=0)
    assert residual.max() < 0.05, residual


def test_zoom_size_follows_the_slanted_diagonal(bumpy, bumpy_part):
    from types import SimpleNamespace

    from scanmatch.matching import ZOOM_BASIS_VERTICES, ZOOM_ROWS_PER_FUNCTION, zoom_size

    part, full = SimpleNamespace(basis=SimpleNamespace(k=50), mesh=bumpy_part), SimpleNamespace(mesh=bumpy)
    opts = MatchOptions(k=50, zoom_k=200)
    for rank in (8, 25, 45):   # small to nearly whole parts: up to zoom_k (from a larger part basis past k)
        assert zoom_size(part, full, opts, rank / 50) == 200
    assert zoom_size(part, full, MatchOptions(k=50, zoom_k=0), 8 / 50) == 0
    small = SimpleNamespace(mesh=submesh(bumpy, bumpy.vertices[:, 0] < -0.9))
    assert zoom_size(part, small, opts, 8 / 50) == small.mesh.n_vertices - 2
    # A part of few vertices caps the full functions at what its own basis can follow.
    assert zoom_size(small, full, opts, 45 / 50) == round((small.mesh.n_vertices - 2) / 0.9)
    dense = SimpleNamespace(mesh=SimpleNamespace(n_vertices=10 * ZOOM_BASIS_VERTICES))
    assert zoom_size(part, dense, opts, 8 / 50) == 200       # its basis comes from a copy (zoom_basis)
    # Part to part: the first shape's own larger basis sets the limit (its zoom_k functions / ratio),
    # and its overlap must give ZOOM_ROWS_PER_FUNCTION rows per full function.
    part = SimpleNamespace(basis=SimpleNamespace(k=50), mesh=SimpleNamespace(n_vertices=3000))
    wide = np.ones(3000, dtype=bool)
    assert zoom_size(part, dense, opts, 1.25, overlap=wide) == 160
    assert zoom_size(part, dense, opts, 0.8, overlap=wide) == 200
    assert zoom_size(part, dense, opts, 0.8, overlap=wide[:ZOOM_ROWS_PER_FUNCTION * 70]) == 70
    # The scan pipeline zooms as match does; a sequence's frames zoom less far unless asked.
    from scanmatch.config import load_pipeline
    from scanmatch.options import SEQUENCE_MATCH_DEFAULTS
    from scanmatch.sequence import sequence_config

    assert load_pipeline("scan_to_template").match.zoom_k == MatchOptions().zoom_k
    sequence = sequence_config(load_pipeline("sequence_to_template"))
    assert sequence.match.zoom_k == SEQUENCE_MATCH_DEFAULTS["zoom_k"] < MatchOptions().zoom_k
    assert not sequence.export.contact_sheet  # one sheet for the sequence, not one per frame
    assert sequence_config(load_pipeline("sequence_to_template", ["match.zoom_k=120"])).match.zoom_k == 120


def test_a_pair_finer_than_the_shot_spacing_is_matched_on_working_copies(bumpy, bumpy_part):
    """A SHOT radius of 0.2 sqrt(area) puts the copies' spacing at about 400 vertices over the sphere:
    both shapes are matched on copies of that density, and the map and confidence come back per
    vertex of the meshes themselves."""
    options = {**FAST, "shot_radius": 0.2}
    res = match_partial(bumpy_part, bumpy, MatchOptions(**options))
    copies = res.report()["details"]["working_copies"]
    assert copies["full_vertices"] < bumpy.n_vertices / 2 and copies["partial_vertices"] < bumpy_part.n_vertices / 2
    assert res.map.shape == (bumpy_part.n_vertices,) and res.assessment.vertex_confidence.shape == res.map.shape
    assert _mean_euclidean_error(bumpy, res.map, _part_truth(bumpy, bumpy_part)) < 0.05
    # Each candidate's own map comes back per vertex of the meshes too (the benchmarks score them).
    from scanmatch.matching import candidate_map

    for index in range(len(res.candidates)):
        assert candidate_map(res, index, bumpy_part, bumpy).shape == (bumpy_part.n_vertices,)
    winner = candidate_map(res, res.chosen, bumpy_part, bumpy)
    assert _mean_euclidean_error(bumpy, winner, _part_truth(bumpy, bumpy_part)) < 0.1


def test_a_pair_matched_in_another_vertex_order_is_scored_in_the_given_one(bumpy, bumpy_part):
    """``bench scaling --orders``: the same mesh in another order, matched, and its map put back."""
    from scipy.spatial import cKDTree

    from scanmatch.comparison import _runtime_row
    from scanmatch.mesh import reordered

    v, f, order = reordered(bumpy.vertices, bumpy.faces, 3)
    assert not np.array_equal(order, np.arange(bumpy.n_vertices))
    assert np.array_equal(v, bumpy.vertices[order])
    assert {tuple(sorted(face)) for face in order[f]} == {tuple(sorted(face)) for face in bumpy.faces}

    truth, area = _part_truth(bumpy, bumpy_part), surface_area(bumpy.vertices, bumpy.faces)

    def score(on_original):
        errors = np.linalg.norm(bumpy.vertices[on_original] - bumpy.vertices[truth], axis=1) / np.sqrt(area)
        return errors, errors, None

    rows = [_runtime_row(bumpy_part, bumpy, MatchOptions(**FAST), seed, bumpy_part.n_vertices,
                         cKDTree(bumpy.vertices), score) for seed in (0, 1)]
    assert [row["order"] for row in rows] == [0, 1]
    assert all(row["error_direct_x100"] < 5 and row["total_s"] > 0 for row in rows)
