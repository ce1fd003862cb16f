"""Reading and writing textured meshes: seamed per-corner UVs, MTL images, PLY texcoord lists."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from scanmatch import io
from scanmatch.errors import InputError


def seamed_cylinder(n_around: int = 12, n_up: int = 4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An open cylinder unrolled along one seam: (vertices (n, 3), faces (m, 3), face_uv (m, 3, 2)).

    One vertex per position; the seam's vertices have u = 0 on one side and u = 1 on the other.
    """
    angle = np.arange(n_around) * 2 * np.pi / n_around
    height = np.linspace(0.0, 1.0, n_up + 1)
    vertices = np.array([(np.cos(a), np.sin(a), h) for h in height for a in angle])
    faces, face_uv = [], []
    for row in range(n_up):
        for col in range(n_around):
            a, b = row * n_around + col, row * n_around + (col + 1) % n_around
            c, d = a + n_around, b + n_around
            u0, u1 = col / n_around, (col + 1) / n_around  # u1 = 1 at the seam, not 0
            v0, v1 = height[row], height[row + 1]
            faces += [(a, b, d), (a, d, c)]
            face_uv += [((u0, v0), (u1, v0), (u1, v1)), ((u0, v0), (u1, v1), (u0, v1))]
    return vertices, np.array(faces), np.array(face_uv, dtype=np.float64)


def checker(size: int = 64, cells: int = 8) -> np.ndarray:
    """(size, size, 3) uint8 checker board with a colour gradient (every cell tells where it is)."""
    y, x = np.mgrid[0:size, 0:size]
    on = ((x * cells // size) + (y * cells // size)) % 2
    image = np.stack([x * 255 // size, y * 255 // size, on * 255], axis=2)
    return image.astype(np.uint8)


def write_obj_by_hand(folder: Path, vertices, faces, face_uv, image=None, mtl_extra="") -> Path:
    """An OBJ as other tools write it: shared vt rows where corners agree, a MTL and a PNG."""
    uv_rows, uv_index = np.unique(face_uv.reshape(-1, 2), axis=0, return_inverse=True)
    lines = ["mtllib skin.mtl"] if image is not None else []
    lines += [f"v {x} {y} {z}" for x, y, z in vertices]
    lines += [f"vt {u} {v}" for u, v in uv_rows]
    lines += ["usemtl skin"] if image is not None else []
    corners = uv_index.reshape(-1, 3) + 1
    lines += [f"f {a}/{d} {b}/{e} {c}/{g}" for (a, b, c), (d, e, g) in zip((faces + 1).tolist(), corners.tolist())]
    (folder / "shape.obj").write_text("\n".join(lines) + "\n")
    if image is not None:
        io.write_png(folder / "skin.png", image)
        (folder / "skin.mtl").write_text(f"newmtl skin\nKd 1 1 1\nmap_Kd {mtl_extra}skin.png\n")
    return folder / "shape.obj"


def write_ply_texcoord(path: Path, vertices, faces, face_uv, binary: bool, texture: str = "skin.png") -> Path:
    header = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0", f"comment TextureFile {texture}",
              f"element vertex {len(vertices)}", "property float x", "property float y", "property float z",
              f"element face {len(faces)}", "property list uchar int vertex_indices",
              "property list uchar float texcoord", "end_header"]
    head = ("\n".join(header) + "\n").encode()
    if binary:
        body = vertices.astype("<f4").tobytes()
        row = np.dtype([("n", "u1"), ("i", "<i4", 3), ("k", "u1"), ("t", "<f4", 6)])
        arr = np.zeros(len(faces), row)
        arr["n"], arr["i"], arr["k"], arr["t"] = 3, faces, 6, face_uv.reshape(-1, 6)
        body += arr.tobytes()
    else:
        body = "".join(f"{x} {y} {z}\n" for x, y, z in vertices.astype(np.float32).tolist())
        body += "".join(f"3 {a} {b} {c} 6 " + " ".join(map(str, t)) + "\n"
                        for (a, b, c), t in zip(faces.tolist(), face_uv.reshape(-1, 6).astype(np.float32).tolist()))
        body = body.encode()
    path.write_bytes(head + body)
    return path


def test_obj_seamed_uvs_keep_one_vertex_per_position(tmp_path):
    vertices, faces, face_uv = seamed_cylinder()
    image = checker()
    mesh, texture = io.read_textured_mesh(write_obj_by_hand(tmp_path, vertices, faces, face_uv, image))
    assert mesh.n_vertices == len(vertices) and np.array_equal(mesh.faces, faces)
    np.testing.assert_allclose(mesh.vertices, vertices)
    np.testing.assert_allclose(texture.face_uv, face_uv)
    assert np.array_equal(texture.image, image) and texture.image_path.endswith("skin.png")
    # The plain reader (the matcher's) still gets the geometry only: seams have no per-vertex UV.
    assert "uv" not in io.read_mesh(tmp_path / "shape.obj").extras


def test_obj_uvs_outside_unit_square_and_map_options(tmp_path):
    vertices, faces, face_uv = seamed_cylinder()
    shifted = face_uv + np.array([2.0, -1.0])  # repeats of the image: kept as written
    path = write_obj_by_hand(tmp_path, vertices, faces, shifted, checker(), mtl_extra="-clamp off -s 2 2 1 -o 0.5 0 ")
    _, texture = io.read_textured_mesh(path)
    np.testing.assert_allclose(texture.face_uv, shifted * 2 + np.array([0.5, 0.0]))


@pytest.mark.parametrize("binary", [False, True])
def test_ply_per_corner_texcoord(tmp_path, binary):
    vertices, faces, face_uv = seamed_cylinder()
    io.write_png(tmp_path / "skin.png", checker())
    mesh, texture = io.read_textured_mesh(write_ply_texcoord(tmp_path / "shape.ply", vertices, faces, face_uv, binary))
    assert mesh.n_vertices == len(vertices) and np.array_equal(mesh.faces, faces)
    np.testing.assert_allclose(texture.face_uv, face_uv, atol=1e-6)
    assert texture.image.shape == (64, 64, 3)


def test_ply_without_texcoord_has_no_texture(tmp_path):
    vertices, faces, _ = seamed_cylinder()
    io.write_mesh(tmp_path / "plain.ply", io.Mesh(vertices, faces))
    assert io.read_textured_mesh(tmp_path / "plain.ply")[1] is None


@pytest.mark.parametrize("break_it, message", [
    (lambda d: (d / "skin.png").unlink(), "texture image .*skin.png does not exist"),
    (lambda d: (d / "skin.mtl").unlink(), "material library .*skin.mtl does not exist"),
    (lambda d: (d / "skin.mtl").write_text("newmtl skin\nmap_Kd\n"), "'map_Kd' without an image file name"),
    (lambda d: (d / "skin.mtl").write_text("map_Kd skin.png\n"), "'map_Kd' before any 'newmtl'"),
    (lambda d: (d / "skin.png").write_bytes(b"not a png"), "skin.png: not a readable image"),
    (lambda d: (d / "shape.obj").write_text((d / "shape.obj").read_text().replace("f 1/", "f 1/999", 1)),
     "face .vt. indices out of range"),
])
def test_bad_texture_files_fail_in_one_line(tmp_path, break_it, message):
    vertices, faces, face_uv = seamed_cylinder()
    write_obj_by_hand(tmp_path, vertices, faces, face_uv, checker())
    break_it(tmp_path)
    with pytest.raises(InputError, match=message) as err:
        io.read_textured_mesh(tmp_path / "shape.obj")
    assert "\n" not in str(err.value)


def test_textured_obj_round_trip(tmp_path):
    vertices, faces, face_uv = seamed_cylinder()
    io.write_png(tmp_path / "a.png", checker())
    io.write_png(tmp_path / "b.png", checker()[::-1])
    material = (np.arange(len(faces)) % 5 == 0).astype(int)
    io.write_textured_obj(tmp_path / "out.obj", io.Mesh(vertices, faces), face_uv, material,
                          [("template", "a.png"), ("seams", "b.png")])
    assert not list(tmp_path.glob(".*.tmp"))
    with pytest.raises(InputError, match="2 texture images"):  # two images: this reader supports one
        io.read_textured_mesh(tmp_path / "out.obj")
    io.write_textured_obj(tmp_path / "one.obj", io.Mesh(vertices, faces), face_uv, np.zeros(len(faces), int),
                          [("template", "a.png")])
    mesh, texture = io.read_textured_mesh(tmp_path / "one.obj")
    np.testing.assert_allclose(mesh.vertices, vertices)
    assert np.array_equal(mesh.faces, faces)
    np.testing.assert_allclose(texture.face_uv, face_uv, atol=1e-7)


def test_textured_obj_opens_in_meshlab(tmp_path):
    """MeshLab's own reader (pymeshlab) sees per-corner UVs and the texture file."""
    pymeshlab = pytest.importorskip("pymeshlab")
    vertices, faces, face_uv = seamed_cylinder()
    io.write_png(tmp_path / "a.png", checker())
    io.write_textured_obj(tmp_path / "out.obj", io.Mesh(vertices, faces), face_uv, np.zeros(len(faces), int),
                          [("template", "a.png")])
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(tmp_path / "out.obj"))
    m = ms.current_mesh()
    assert m.has_wedge_tex_coord() and m.texture_number() == 1
    wedge = m.wedge_tex_coord_matrix().reshape(-1, 3, 2)
    assert m.face_number() == len(faces)
    np.testing.assert_allclose(np.sort(wedge.reshape(-1, 6), axis=0), np.sort(face_uv.reshape(-1, 6), axis=0),
                               atol=1e-6)
