"""Princeton-protocol evaluation: geodesics, per-point errors, curves, plots."""

from __future__ import annotations

import numpy as np
import pytest

from scanmatch import evaluation as ev
from scanmatch import io
from scanmatch.errors import InputError
from scanmatch.mesh import surface_area


def icosphere(level: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit icosphere: (n, 3) vertices on the sphere and (m, 3) outward faces."""
    t = (1.0 + 5.0 ** 0.5) / 2.0
    v = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
                  [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], float)
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9],
                  [5, 11, 4], [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2],
                  [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10],
                  [8, 6, 7], [9, 8, 1]])
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    for _ in range(level):
        e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        uniq, inv = np.unique(e, axis=0, return_inverse=True)
        mid = v[uniq[:, 0]] + v[uniq[:, 1]]
        mid /= np.linalg.norm(mid, axis=1, keepdims=True)
        ab, bc, ca = (len(v) + inv.reshape(3, len(f))).astype(np.int64)
        a, b, c = f.T
        f = np.concatenate([np.stack(x, 1) for x in
                            ((a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca))])
        v = np.vstack([v, mid])
    return v, f


@pytest.fixture(scope="module")
def sphere():
    v, f = icosphere(3)  # 642 vertices: all pairs in ~0.2 s
    return v, f, ev.geodesic_matrix(v, f)


# --------------------------------------------------------------------------- #
# Geodesics
# --------------------------------------------------------------------------- #

def test_heat_geodesics_match_great_circles(sphere):
    v, f, d = sphere
    exact = np.arccos(np.clip(v @ v.T, -1.0, 1.0))
    far = exact > 0.1  # relative error is meaningless right at the source
    rel = np.abs(d[far] - exact[far]) / exact[far]
    assert rel.mean() < 0.05
    assert np.abs(d - exact).max() < 0.25  # radians, on a unit sphere


def test_geodesic_matrix_properties(sphere):
    v, f, d = sphere
    assert d.dtype == np.float32 and d.shape == (len(v), len(v))
    np.testing.assert_array_equal(d, d.T)
    np.testing.assert_array_equal(np.diag(d), 0.0)
    assert (d >= 0).all()
    rows = ev.geodesic_from_sources(v, f, np.array([5, 100]))
    assert rows.shape == (2, len(v)) and rows.dtype == np.float32
    assert rows[0, 5] == 0.0
    np.testing.assert_allclose(rows, d[[5, 100]], atol=0.02)  # only the symmetrisation differs


def test_geodesic_input_errors(sphere):
    v, f, _ = sphere
    with pytest.raises(InputError):
        ev.geodesic_from_sources(v, f, np.array([len(v)]))
    with pytest.raises(InputError):
        ev.geodesic_from_sources(v, f + 1, np.array([0]))
    with pytest.raises(InputError, match="referenced by no face"):
        ev.geodesic_from_sources(np.vstack([v, [[5.0, 5.0, 5.0]]]), f, np.array([0]))


def test_disconnected_mesh():
    v, f = icosphere(1)
    v2, f2 = np.vstack([v, v + 3.0]), np.vstack([f, f + len(v)])
    with pytest.raises(InputError, match="2 components"):
        ev.geodesic_from_sources(v2, f2, np.array([0]))
    d = ev.geodesic_matrix(v2, f2, allow_disconnected=True)
    n = len(v)
    assert np.isinf(d[:n, n:]).all() and np.isinf(d[n:, :n]).all()
    np.testing.assert_allclose(d[:n, :n], d[n:, n:], atol=1e-5)  # same shape, same distances


def test_cached_geodesic_matrix(tmp_path, monkeypatch):
    v, f = icosphere(1)
    calls = []
    real = ev.geodesic_matrix
    monkeypatch.setattr(ev, "geodesic_matrix", lambda *a, **k: calls.append(1) or real(*a, **k))
    d1 = ev.cached_geodesic_matrix(v, f, tmp_path / "cache")
    d2 = ev.cached_geodesic_matrix(v, f, tmp_path / "cache")
    assert len(calls) == 1
    np.testing.assert_array_equal(d1, d2)
    files = list((tmp_path / "cache").iterdir())
    assert len(files) == 1 and files[0].suffix == ".npy"
    # A different mesh gets a different key; an unreadable file is recomputed.
    ev.cached_geodesic_matrix(v * 2.0, f, tmp_path / "cache")
    assert len(calls) == 2
    files[0].write_bytes(b"garbage")
    np.testing.assert_array_equal(ev.cached_geodesic_matrix(v, f, tmp_path / "cache"), d1)
    assert len(calls) == 3
    monkeypatch.setenv("SCANMATCH_CACHE", str(tmp_path / "env"))
    assert ev.default_cache_dir() == tmp_path / "env"


# --------------------------------------------------------------------------- #
# Errors, curves, summaries
# --------------------------------------------------------------------------- #

def test_point_errors_perfect_and_missing(sphere):
    v, f, d = sphere
    area = surface_area(v, f)
    gt_face = np.array([0, 10, 20, -1, 30])
    corner = np.array([0, 1, 2, 0, 1])
    bary = np.zeros((5, 3))
    bary[np.arange(5), corner] = 1.0
    pred = f[np.maximum(gt_face, 0), corner]
    err = ev.point_errors(d, f, pred, gt_face, bary, area)
    np.testing.assert_array_equal(err[[0, 1, 2, 4]], 0.0)
    assert np.isnan(err[3])
    pred_unmatched = pred.copy()
    pred_unmatched[1] = -1
    err = ev.point_errors(d, f, pred_unmatched, gt_face, bary, area)
    assert np.isnan(err[1]) and np.isnan(err[3])
    # Same numbers from only the needed rows.
    src = np.unique(pred)
    rows = d[src]
    np.testing.assert_array_equal(
        ev.point_errors(rows, f, pred, gt_face, bary, area, geo_sources=src),
        ev.point_errors(d, f, pred, gt_face, bary, area))
    with pytest.raises(InputError, match="geo_sources"):
        ev.point_errors(rows[:1], f, pred, gt_face, bary, area, geo_sources=src[:1])


def test_point_errors_value(sphere):
    v, f, d = sphere
    area = surface_area(v, f)
    bary = np.array([[0.2, 0.3, 0.5]])
    err = ev.point_errors(d, f, np.array([7]), np.array([4]), bary, area)
    expected = (bary[0] @ d[7, f[4]]) / np.sqrt(area)
    np.testing.assert_allclose(err, [expected], rtol=1e-6)


def test_vertex_gt_errors(sphere):
    v, f, d = sphere
    area = surface_area(v, f)
    gt = np.array([0, 1, 2, 3, -1])
    pred = np.array([0, 1, 50, -1, 4])
    err = ev.vertex_gt_errors(d, pred, gt, area)
    np.testing.assert_array_equal(err[:2], 0.0)
    np.testing.assert_allclose(err[2], d[50, 2] / np.sqrt(area), rtol=1e-6)
    assert np.isnan(err[3:]).all()


def test_symmetric_best():
    a = np.array([0.1, 0.2, np.nan])   # mean 0.15 (NaN excluded)
    b = np.array([0.05, 0.05, 0.4])    # mean 0.1667
    errors, used = ev.symmetric_best(a, b)
    assert not used
    np.testing.assert_array_equal(errors, a)
    errors, used = ev.symmetric_best(b, a)
    assert used
    np.testing.assert_array_equal(errors, a)
    assert ev.symmetric_best(a, None)[1] is False
    assert ev.symmetric_best(a, a.copy())[1] is False  # tie keeps direct


def test_cumulative_curve_and_summary():
    rng = np.random.default_rng(0)
    e = rng.random(500) * 0.24
    curve = ev.cumulative_curve(e)
    assert curve.shape == ev.DEFAULT_THRESHOLDS.shape
    assert np.all(np.diff(curve) >= 0)
    assert curve[-1] == 1.0
    e2 = np.array([0.0, 0.05, 0.1, 0.3, np.nan])
    np.testing.assert_allclose(ev.cumulative_curve(e2, np.array([0.0, 0.05, 0.2])),
                               [0.25, 0.5, 0.75])
    np.testing.assert_allclose(ev.cumulative_curve(e2, np.array([0.2]), nan_as_failure=True), [0.6])
    assert np.isnan(ev.cumulative_curve(np.array([np.nan]))).all()
    s = ev.summarize(e2)
    assert s["n"] == 5 and s["n_scored"] == 4
    assert s["mean"] == pytest.approx(0.1125) and s["mean_x100"] == pytest.approx(11.25)
    assert s["frac_le_0.05"] == 0.5 and s["frac_le_0.10"] == 0.75
    assert s["median"] == pytest.approx(0.075)


def test_plot_cumulative_curves(tmp_path):
    th = ev.DEFAULT_THRESHOLDS
    curves = {"method A": (th, ev.cumulative_curve(np.linspace(0, 0.1, 50))),
              "method B": (th, ev.cumulative_curve(np.linspace(0, 0.3, 50)))}
    out = tmp_path / "curves.png"
    ev.plot_cumulative_curves(curves, out, "SHREC'16 cuts", means={"method A": 0.05})
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [p.name for p in tmp_path.iterdir()] == ["curves.png"]


# --------------------------------------------------------------------------- #
# Real data: the protocol on a SHREC'16 cuts shape
# --------------------------------------------------------------------------- #

def test_shrec16_ground_truth_scores_zero_and_random_scores_high(shared_data):
    root = shared_data / "shrec16_partial"
    null = root / "null" / "cat.off"
    gt_path = root / "cuts" / "cuts_cat_shape_1.baryc_gt"
    sym_path = root / "cuts" / "cuts_cat_shape_1.baryc_gt_sym"
    if not all(p.is_file() for p in (null, gt_path, sym_path)):
        pytest.skip(f"SHREC'16 cat files not found under {root}")
    full = io.read_mesh(null)
    area = surface_area(full.vertices, full.faces)
    gt_face, gt_bary = io.read_baryc_gt(gt_path)
    sym_face, sym_bary = io.read_baryc_gt(sym_path)
    rng = np.random.default_rng(0)
    rows = rng.choice(len(gt_face), 200, replace=False)  # a subsample keeps this ~2 s
    gt_face, gt_bary, sym_face, sym_bary = gt_face[rows], gt_bary[rows], sym_face[rows], sym_bary[rows]

    # "Prediction" = the ground-truth triangle's heaviest corner.
    pred = full.faces[gt_face, np.argmax(gt_bary, axis=1)]
    rand = rng.integers(0, full.n_vertices, len(rows))
    src = np.unique(np.concatenate([pred, rand]))
    geo = ev.geodesic_from_sources(full.vertices, full.faces, src)

    def score(p):
        direct = ev.point_errors(geo, full.faces, p, gt_face, gt_bary, area, geo_sources=src)
        sym = ev.point_errors(geo, full.faces, p, sym_face, sym_bary, area, geo_sources=src)
        return ev.symmetric_best(direct, sym)

    good, used_sym = score(pred)
    assert not used_sym
    assert ev.summarize(good)["mean"] < 0.01
    assert ev.cumulative_curve(good)[-1] == 1.0
    bad, _ = score(rand)
    assert ev.summarize(bad)["mean"] > 0.2
