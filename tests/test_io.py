"""File formats: exact round trips, hand-written edge cases, errors, atomicity."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from scanmatch import io
from scanmatch.errors import InputError
from scanmatch.mesh import Mesh


def _mesh(n: int = 30, seed: int = 0, **extras) -> Mesh:
    """Random vertices (full float64 precision) and a strip of triangles."""
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n, 3)) * 10.0 ** rng.integers(-3, 4, size=(n, 1))
    f = np.array([[i, i + 1, i + 2] for i in range(n - 2)], dtype=np.int64)
    return Mesh(vertices=v, faces=f, name="test", extras=dict(extras))


def _no_temp_files(d: Path) -> bool:
    return not [p for p in d.iterdir() if p.name.endswith(".tmp")]


# --------------------------------------------------------------------------- #
# Mesh round trips
# --------------------------------------------------------------------------- #

@pytest.mark.parametrize("ext,kw", [("off", {}), ("obj", {}), ("ply", {"binary": True}),
                                    ("ply", {"binary": False})])
def test_round_trip_exact(tmp_path, ext, kw):
    m = _mesh()
    p = tmp_path / f"m.{ext}"
    io.write_mesh(p, m, **kw)
    r = io.read_mesh(p)
    assert r.vertices.dtype == np.float64 and r.faces.dtype == np.int64
    np.testing.assert_array_equal(r.vertices, m.vertices)  # bit-exact, same order
    np.testing.assert_array_equal(r.faces, m.faces)
    assert r.name == p.name
    assert _no_temp_files(tmp_path)


@pytest.mark.parametrize("binary", [True, False])
def test_ply_extras_round_trip(tmp_path, binary):
    n = 12
    rng = np.random.default_rng(1)
    colors = rng.integers(0, 256, size=(n, 3)) / 255.0
    m = _mesh(n, normals=rng.normal(size=(n, 3)), colors=colors, uv=rng.random((n, 2)))
    p = tmp_path / "m.ply"
    io.write_mesh(p, m, binary=binary)
    r = io.read_mesh(p)
    for key in ("normals", "uv", "colors"):
        np.testing.assert_allclose(r.extras[key], m.extras[key], rtol=0, atol=1e-15)


def test_ply_float32_and_color_override(tmp_path):
    m = _mesh(10)
    override = np.tile(np.array([[255, 0, 128]], dtype=np.uint8), (10, 1))
    p = tmp_path / "m.ply"
    io.write_mesh(p, m, colors=override, ply_float="float")
    r = io.read_mesh(p)
    np.testing.assert_array_equal(r.vertices, m.vertices.astype(np.float32).astype(np.float64))
    np.testing.assert_allclose(r.extras["colors"], override / 255.0)


def test_ply_point_cloud(tmp_path):
    m = Mesh(vertices=np.arange(12.0).reshape(4, 3), faces=np.zeros((0, 3)))
    for binary in (True, False):
        p = tmp_path / f"pc{int(binary)}.ply"
        io.write_mesh(p, m, binary=binary)
        r = io.read_mesh(p)
        assert r.faces.shape == (0, 3)
        np.testing.assert_array_equal(r.vertices, m.vertices)


def _ply_bytes(order: str, faces: list[list[int]], extra_face_prop: bool = False) -> bytes:
    """Hand-made binary PLY with float vertices, uchar colours and polygon faces."""
    fmt = "binary_little_endian" if order == "<" else "binary_big_endian"
    head = ["ply", f"format {fmt} 1.0", "comment hand made", "element vertex 5",
            "property float x", "property float y", "property float z",
            "property uchar red", "property uchar green", "property uchar blue",
            f"element face {len(faces)}", "property list uchar int vertex_index"]
    if extra_face_prop:
        head.append("property uchar flags")
    head.append("end_header")
    out = ("\n".join(head) + "\n").encode()
    for i in range(5):
        out += struct.pack(order + "fffBBB", i, 2.0 * i, -1.5 * i, 255, 0, 51)
    for f in faces:
        out += struct.pack(f"{order}B{len(f)}i", len(f), *f)
        if extra_face_prop:
            out += struct.pack("B", 7)
    return out


@pytest.mark.parametrize("order", ["<", ">"])
def test_ply_binary_endianness_and_polygons(tmp_path, order):
    p = tmp_path / "h.ply"
    p.write_bytes(_ply_bytes(order, [[0, 1, 2], [1, 2, 3, 4]], extra_face_prop=True))
    r = io.read_mesh(p)
    np.testing.assert_array_equal(r.vertices[:, 1], 2.0 * np.arange(5))
    np.testing.assert_array_equal(r.faces, [[0, 1, 2], [1, 2, 3], [1, 3, 4]])  # quad fanned
    np.testing.assert_allclose(r.extras["colors"][0], [1.0, 0.0, 0.2])


def test_ply_binary_fixed_triangles_fast_path(tmp_path):
    p = tmp_path / "t.ply"
    p.write_bytes(_ply_bytes("<", [[0, 1, 2], [2, 3, 4]]))
    np.testing.assert_array_equal(io.read_mesh(p).faces, [[0, 1, 2], [2, 3, 4]])


def test_ply_ascii_polygons_and_uv_names(tmp_path):
    p = tmp_path / "a.ply"
    p.write_text("ply\nformat ascii 1.0\nelement vertex 4\nproperty double x\nproperty double y\n"
                 "property double z\nproperty float texture_u\nproperty float texture_v\n"
                 "element face 2\nproperty list uchar int vertex_indices\nend_header\n"
                 "0 0 0 0 0\n1 0 0 1 0\n1 1 0 1 1\n0 1 0 0 1\n4 0 1 2 3\n3 0 2 3\n")
    r = io.read_mesh(p)
    np.testing.assert_array_equal(r.faces, [[0, 1, 2], [0, 2, 3], [0, 2, 3]])
    np.testing.assert_array_equal(r.extras["uv"][2], [1.0, 1.0])


def test_off_variants_comments_and_polygons(tmp_path):
    p = tmp_path / "c.off"
    p.write_text("COFF\n# a comment\n4 2 0\n0 0 0 255 0 0 255\n1 0 0 0 255 0 255\n"
                 "1 1 0 0 0 255 255  # trailing comment\n0 1 0 255 255 255 255\n\n"
                 "4 0 1 2 3 0.5 0.5 0.5\n3 0 2 3\n")
    r = io.read_mesh(p)
    np.testing.assert_array_equal(r.faces, [[0, 1, 2], [0, 2, 3], [0, 2, 3]])
    np.testing.assert_array_equal(r.extras["colors"][1], [0.0, 1.0, 0.0])
    q = tmp_path / "n.off"
    q.write_text("NOFF 3 1 0\n0 0 0 0 0 1\n1 0 0 0 0 1\n0 1 0 0 0 1\n3 0 1 2\n")
    r = io.read_mesh(q)
    np.testing.assert_array_equal(r.extras["normals"], np.tile([0.0, 0.0, 1.0], (3, 1)))


def test_off_colors_round_trip(tmp_path):
    n = 8
    colors = np.random.default_rng(3).integers(0, 256, (n, 3)) / 255.0
    m = _mesh(n, colors=colors)
    p = tmp_path / "c.off"
    io.write_mesh(p, m)
    r = io.read_mesh(p)
    np.testing.assert_array_equal(r.vertices, m.vertices)
    np.testing.assert_allclose(r.extras["colors"], colors, atol=1e-15)


def test_obj_keeps_unreferenced_vertices_and_order(tmp_path):
    p = tmp_path / "u.obj"
    # Vertex 0 and the last vertex are referenced by no face; negative indices.
    p.write_text("# header\nv 9 9 9\nv 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 0 1\n"
                 "f 2//1 3//1 4//1\nf -3//-1 -1//-1 -2//-1\nv 5 5 5\n")
    r = io.read_mesh(p)
    np.testing.assert_array_equal(r.vertices[:, 0], [9, 0, 1, 0, 5])
    np.testing.assert_array_equal(r.faces, [[1, 2, 3], [1, 3, 2]])
    assert r.extras["normals"].shape == (5, 3)
    np.testing.assert_array_equal(r.extras["normals"][1], [0, 0, 1])
    assert np.isnan(r.extras["normals"][0]).all()  # unreferenced: no normal


def test_obj_uv_round_trip_and_quads(tmp_path):
    rng = np.random.default_rng(2)
    m = _mesh(10, uv=rng.random((10, 2)), normals=rng.normal(size=(10, 3)))
    p = tmp_path / "t.obj"
    io.write_mesh(p, m)
    r = io.read_mesh(p)
    np.testing.assert_array_equal(r.vertices, m.vertices)
    np.testing.assert_array_equal(r.extras["uv"], m.extras["uv"])
    np.testing.assert_array_equal(r.extras["normals"], m.extras["normals"])
    q = tmp_path / "q.obj"
    q.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n"
                 "f 1/1 2/2 3/3 4/4\n")
    r = io.read_mesh(q)
    np.testing.assert_array_equal(r.faces, [[0, 1, 2], [0, 2, 3]])
    np.testing.assert_array_equal(r.extras["uv"], [[0, 0], [1, 0], [1, 1], [0, 1]])


def test_obj_fast_and_general_parsers_agree(tmp_path):
    rng = np.random.default_rng(5)
    m = _mesh(40, uv=rng.random((40, 2)), normals=rng.normal(size=(40, 3)))
    fast = tmp_path / "fast.obj"
    io.write_mesh(fast, m)
    assert io._obj_fast(fast.read_text()) is not None
    general = tmp_path / "general.obj"
    general.write_text(fast.read_text().replace("f ", "f\t"))  # tabs force the general parser
    assert io._obj_fast(general.read_text()) is None
    a, b = io.read_mesh(fast), io.read_mesh(general)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.faces, b.faces)
    for key in ("uv", "normals"):
        np.testing.assert_array_equal(a.extras[key], b.extras[key])


def test_obj_index_zero_is_an_error(tmp_path):
    p = tmp_path / "z.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n")
    with pytest.raises(InputError, match=r"z\.obj:4: OBJ index 0"):
        io.read_mesh(p)


def test_obj_uv_seam_is_not_per_vertex(tmp_path):
    p = tmp_path / "s.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nvt 0.5 0.5\n"
                 "f 1/1 2/2 3/3\nf 2/4 4/2 3/3\n")
    assert "uv" not in io.read_mesh(p).extras


def test_xyz_and_pts(tmp_path):
    p = tmp_path / "p.xyz"
    p.write_text("0 0 0 0 0 1\n1 2 3 0 1 0\n")
    r = io.read_mesh(p)
    assert r.faces.shape == (0, 3)
    np.testing.assert_array_equal(r.vertices[1], [1, 2, 3])
    np.testing.assert_array_equal(r.extras["normals"][1], [0, 1, 0])
    q = tmp_path / "p.pts"
    q.write_text("2\n0 0 0 10 255 0 0\n1 1 1 10 0 0 255\n")
    r = io.read_mesh(q)
    np.testing.assert_array_equal(r.extras["colors"][1], [0, 0, 1])
    t = tmp_path / "t.pts"
    t.write_text("3\n0 0 0\n1 1 1\n")
    with pytest.raises(InputError, match="truncated"):
        io.read_mesh(t)


def test_nan_coordinates_are_read_as_is(tmp_path):
    p = tmp_path / "nan.off"
    p.write_text("OFF\n3 1 0\nnan 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    assert np.isnan(io.read_mesh(p).vertices[0, 0])


# --------------------------------------------------------------------------- #
# Mesh errors
# --------------------------------------------------------------------------- #

def test_missing_file_and_unknown_extension(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        io.read_mesh(tmp_path / "absent.off")
    p = tmp_path / "m.stl"
    p.write_text("solid")
    with pytest.raises(InputError, match="unknown mesh extension"):
        io.read_mesh(p)
    with pytest.raises(InputError, match="cannot write extension"):
        io.write_mesh(tmp_path / "m.stl", _mesh())


def test_one_based_faces_are_detected(tmp_path):
    p = tmp_path / "b.off"
    p.write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 1 2 3\n")
    with pytest.raises(InputError, match=r"b\.off.*wrong index base"):
        io.read_mesh(p)


@pytest.mark.parametrize("ext", ["off", "ply", "obj"])
def test_truncated_files(tmp_path, ext):
    m = _mesh(20)
    p = tmp_path / f"m.{ext}"
    io.write_mesh(p, m)
    data = p.read_bytes()
    if ext == "obj":
        # An OBJ has no counts; a truncated one loses vertices its faces use.
        lines = data.decode().splitlines()
        data = ("\n".join(lines[:5] + [ln for ln in lines if ln.startswith("f")]) + "\n").encode()
    else:
        data = data[: len(data) * 2 // 3]
    p.write_bytes(data)
    with pytest.raises(InputError, match=rf"m\.{ext}"):
        io.read_mesh(p)


def test_malformed_headers(tmp_path):
    p = tmp_path / "h.off"
    p.write_text("OFF\nthree 1 0\n")
    with pytest.raises(InputError, match="counts"):
        io.read_mesh(p)
    q = tmp_path / "h.ply"
    q.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n")
    with pytest.raises(InputError, match="end_header"):
        io.read_mesh(q)
    q.write_bytes(b"ply\nformat ascii 1.0\nelement vertex x\nend_header\n")
    with pytest.raises(InputError, match="element"):
        io.read_mesh(q)


# --------------------------------------------------------------------------- #
# Atomic writes
# --------------------------------------------------------------------------- #

def test_atomic_write_failure_leaves_nothing(tmp_path):
    target = tmp_path / "out.txt"
    with pytest.raises(RuntimeError):
        with io.atomic_write(target, "w") as f:
            f.write("partial")
            raise RuntimeError("boom")
    assert not target.exists()
    assert list(tmp_path.iterdir()) == []
    # An existing file survives a failed rewrite untouched.
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with io.atomic_write(target, "wb") as f:
            f.write(b"new")
            raise RuntimeError("boom")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["out.txt"]


def test_failed_mesh_write_leaves_no_temp(tmp_path):
    m = _mesh(5, colors=np.zeros((4, 3)))  # wrong colour shape
    with pytest.raises(InputError):
        io.write_mesh(tmp_path / "bad.ply", m)
    assert list(tmp_path.iterdir()) == []


def test_atomic_write_missing_directory(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        with io.atomic_write(tmp_path / "nope" / "x.txt"):
            pass


# --------------------------------------------------------------------------- #
# Maps, ground truth, correspondence files
# --------------------------------------------------------------------------- #

def test_map_round_trip_and_validation(tmp_path):
    idx = np.array([0, 5, -1, 9, 3])
    p = tmp_path / "m.txt"
    io.write_map(p, idx)
    np.testing.assert_array_equal(io.read_map(p, n_expected=5, n_target=10), idx)
    with pytest.raises(InputError, match="expected 4"):
        io.read_map(p, n_expected=4)
    with pytest.raises(InputError, match=r"outside \[-1, 9\)"):
        io.read_map(p, n_target=9)
    io.write_map(p, np.array([1, 2, 10]))
    with pytest.raises(InputError, match="look 1-based"):
        io.read_map(p, n_target=10)
    q = tmp_path / "s.map"
    q.write_text("1.0000000e+00\n4.0000000e+00\n")
    np.testing.assert_array_equal(io.read_map(q), [1, 4])


def test_corr_and_baryc_round_trip(tmp_path):
    rng = np.random.default_rng(4)
    face = np.array([0, 7, -1, 3])
    bary = rng.dirichlet(np.ones(3), size=4)
    p = tmp_path / "x.corr"
    io.write_corr(p, face, bary)
    lines = p.read_text().splitlines()
    assert lines[0].split()[0] == "1" and lines[2] == "-1 -1 -1 -1"  # 1-based on disk
    f2, b2 = io.read_baryc_gt(p)
    np.testing.assert_array_equal(f2, face)
    np.testing.assert_array_equal(b2[face >= 0], bary[face >= 0])
    assert np.isnan(b2[2]).all()


def test_baryc_rejects_zero_index(tmp_path):
    p = tmp_path / "z.baryc_gt"
    p.write_text("0 0.2 0.3 0.5\n")
    with pytest.raises(InputError, match="1-based"):
        io.read_baryc_gt(p)
    p.write_text("1 0.2 0.3 0.5\n2 0.1\n")
    with pytest.raises(InputError, match="columns"):
        io.read_baryc_gt(p)


def test_vts_and_ref_pairs(tmp_path):
    p = tmp_path / "a.vts"
    p.write_text("1\n5\n3\n")
    np.testing.assert_array_equal(io.read_vts(p), [0, 4, 2])
    with pytest.raises(InputError, match="exceeds"):
        io.read_vts(p, n_target=4)
    p.write_text("0\n5\n")
    with pytest.raises(InputError, match="0-based"):
        io.read_vts(p)
    q = tmp_path / "kid01_ref.txt"
    q.write_text("     1      3 \n     2      2 \n")
    np.testing.assert_array_equal(io.read_ref_pairs(q), [[0, 2], [1, 1]])


def test_vertex_map_to_corr():
    faces = np.array([[0, 1, 2], [2, 1, 3], [3, 4, 2]])
    vm = np.array([3, -1, 2, 0, 4])
    fi, b = io.vertex_map_to_corr(faces, vm)
    np.testing.assert_array_equal(fi, [1, -1, 0, 0, 2])
    for k in np.nonzero(vm >= 0)[0]:
        assert faces[fi[k]] @ b[k] == vm[k]   # weight 1 on the mapped vertex
        assert b[k].sum() == 1.0
    with pytest.raises(InputError, match="referenced by no face"):
        io.vertex_map_to_corr(faces, np.array([5]))


def test_write_json(tmp_path):
    p = tmp_path / "r.json"
    io.write_json(p, {"a": np.float32(0.5), "b": np.arange(3), "c": float("nan"), "d": tmp_path})
    import json
    data = json.loads(p.read_text())
    assert data == {"a": 0.5, "b": [0, 1, 2], "c": None, "d": str(tmp_path)}


# --------------------------------------------------------------------------- #
# Real data
# --------------------------------------------------------------------------- #

def test_real_shrec16_files(shared_data):
    root = shared_data / "shrec16_partial"
    null = root / "null" / "cat.off"
    gt = root / "cuts" / "cuts_cat_shape_1.baryc_gt"
    part = root / "cuts" / "cuts_cat_shape_1.off"
    if not (null.is_file() and gt.is_file() and part.is_file()):
        pytest.skip(f"SHREC'16 cat files not found under {root}")
    full = io.read_mesh(null)
    assert full.vertices.shape == (10000, 3) and full.faces.shape == (19940, 3)
    np.testing.assert_array_equal(full.vertices[0], [4.763676, 42.701355, 50.935158])
    np.testing.assert_array_equal(full.faces[0], [12, 7392, 7393])
    face, bary = io.read_baryc_gt(gt)
    partial = io.read_mesh(part)
    assert len(face) == partial.n_vertices
    assert face.min() >= 0 and face.max() < full.n_faces
    np.testing.assert_allclose(bary.sum(axis=1), 1.0, atol=1e-5)
