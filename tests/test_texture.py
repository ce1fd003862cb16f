"""Texturing scans through the map: seams, generated atlases, scanner colours, and the fidelity measure."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from scanmatch import evaluation as ev
from scanmatch import export, io
from scanmatch import texture as tx
from scanmatch.mesh import Mesh
from tests.test_texture_io import checker, seamed_cylinder


@pytest.fixture(scope="module")
def cylinder_atlas():
    vertices, faces, face_uv = seamed_cylinder(24, 6)
    return tx.prepare_template_atlas(vertices, faces, tx.MeshTexture(face_uv, checker(128)))


def rotated_coarse_cylinder(degrees: float = 10.0, n_around: int = 6):
    """A coarser cylinder turned so that some of its faces span the template's seam (at angle 0)."""
    vertices, faces, _ = seamed_cylinder(n_around, 3)
    a = np.radians(degrees)
    turn = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    return vertices @ turn.T, faces


def shown_colour(scan_texture: tx.ScanTexture, image: np.ndarray, face: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """What a viewer shows at points of the textured scan: each face's image at the interpolated UV."""
    uv = np.einsum("pi,pij->pj", bary, scan_texture.face_uv[face])
    colour = tx.sample_image(image, uv)
    seam = scan_texture.face_material[face] == 1
    if seam.any():
        colour[seam] = tx.sample_image(scan_texture.seam_image, uv[seam])
    return colour


def test_identity_map_reproduces_the_texture(cylinder_atlas):
    atlas = cylinder_atlas
    result = tx.texture_scan(atlas.faces, np.arange(len(atlas.vertices)), atlas)
    assert result.straddling == 0 and result.seam_image is None
    np.testing.assert_array_equal(result.face_uv, atlas.texture.face_uv)  # seam corners keep their side


def test_seam_crossing_faces_are_baked_not_smeared(cylinder_atlas):
    atlas = cylinder_atlas
    vertices, faces = rotated_coarse_cylinder()
    mesh_map = cKDTree(atlas.vertices).query(vertices)[1]
    result = tx.texture_scan(faces, mesh_map, atlas)
    # Two faces per row span angle 0, their corners on template vertices on either side of it.
    assert result.straddling == 6 and result.seam_image is not None
    assert not tx.straddling_faces(result, atlas).any()
    main = result.face_material == 0
    assert np.ptp(result.face_uv[main][..., 0], axis=1).max() < 0.5  # no template-UV face across the image
    # Shown colours match the template's at the true corresponding point (the red/green gradient of the
    # image tells the point; tolerance: the vertex map's own displacement).
    rng = np.random.default_rng(0)
    face = rng.integers(0, len(faces), 3000)
    bary = rng.dirichlet([1, 1, 1], 3000)
    shown = shown_colour(result, atlas.texture.image, face, bary)
    point = np.einsum("pi,pij->pj", bary, vertices[faces[face]])
    t_face, t_bary, _ = tx.closest_points_on_mesh(atlas.vertices, atlas.faces, point)
    truth = tx.sample_image(atlas.texture.image, np.einsum("pi,pij->pj", t_bary, atlas.texture.face_uv[t_face]))
    seam = result.face_material[face] == 1
    error = np.abs(shown - truth)[:, :2].max(axis=1)
    assert np.median(error[seam]) < 12 and np.median(error[~seam]) < 12
    # Drawn with the template's UVs instead, the same faces would show the far side of the image.
    assert np.median(np.abs(tx.sample_image(atlas.texture.image, np.einsum(
        "pi,pij->pj", bary[seam], cylinder_uvs_without_seam_handling(faces, mesh_map, atlas)[face[seam]]))
        - truth[seam])[:, 0]) > 60


def cylinder_uvs_without_seam_handling(faces, mesh_map, atlas):
    """Each corner's first UV, whatever its neighbours take: the naive export that smears."""
    return atlas.layout.wedge_uv[atlas.layout.vertex_wedges[mesh_map[faces], 0]]


def test_rasterize_inverts_and_repeats():
    # Face 1 lies outside [0, 1]: it repeats onto [0.6, 0.8] x [0.1, 0.3], clear of face 0.
    face_uv = np.array([[[0.0, 0.5], [0.5, 0.5], [0.0, 1.0]], [[1.6, 0.1], [1.8, 0.1], [1.6, 0.3]]])
    face, bary = tx.rasterize_uv(face_uv, 20, 20)
    assert (face == 0).sum() > 40 and (face[14:18, 12:16] == 1).any()  # rows from the top: v 0.1-0.3
    assert np.allclose(bary[face >= 0].sum(axis=1), 1)
    raster = tx.face_raster(face_uv, 64)
    f, b = tx.invert_atlas(face_uv, raster, np.array([[0.125, 0.625], [1.65, 0.15], [3.65, -1.85], [5.125, 0.625]]))
    np.testing.assert_array_equal(f, [0, 1, 1, 0])
    np.testing.assert_allclose(b[0], [0.5, 0.25, 0.25], atol=1e-9)
    np.testing.assert_allclose(b[3], b[0], atol=1e-9)
    np.testing.assert_allclose(b[2], b[1], atol=1e-9)


def test_atlas_keeps_its_per_template_constants(tmp_path):
    vertices, faces, face_uv = seamed_cylinder(24, 6)
    atlas = tx.prepare_template_atlas(vertices, faces, tx.MeshTexture(face_uv, checker(128)))
    face, bary = tx.rasterize_uv(face_uv, 128, 128)
    assert atlas.image_texels is atlas.image_texels  # computed once
    np.testing.assert_array_equal(atlas.image_texels[0], face)
    np.testing.assert_array_equal(atlas.image_texels[1], bary)
    islands = atlas.raster_islands
    assert islands.shape == atlas.raster.shape
    np.testing.assert_array_equal(islands[atlas.raster < 0], -1)
    on = atlas.raster >= 0
    np.testing.assert_array_equal(islands[on], atlas.layout.island[atlas.raster[on]])
    (tmp_path / "t.png").write_bytes(atlas.image_png)
    np.testing.assert_array_equal(io.read_image(tmp_path / "t.png"), checker(128))


def test_template_without_uvs_gets_a_cached_atlas(tmp_path):
    vertices, faces, _ = seamed_cylinder(16, 8)
    texture = tx.cached_default_texture(vertices, faces, None, 128, cache_dir=tmp_path)
    assert texture.face_uv.shape == (len(faces), 3, 2) and texture.image.shape == (128, 128, 3)
    assert len(list(tmp_path.glob("texture-*.npz"))) == 1
    again = tx.cached_default_texture(vertices, faces, None, 128, cache_dir=tmp_path)
    np.testing.assert_array_equal(again.face_uv, texture.face_uv)
    # The default image shows the correspondence colours: a texel's colour is its 3D point's.
    face, bary = tx.rasterize_uv(texture.face_uv, 128, 128)
    inside = face >= 0
    point = np.einsum("pi,pij->pj", bary[inside], vertices[faces[face[inside]]])
    expected = export.correspondence_colors(np.vstack([vertices, point]))[len(vertices):] * 255
    grid = texture.image[inside].max(axis=1) < 0.31 * expected.max(axis=1) + 2  # darkened grid lines
    assert np.abs(texture.image[inside][~grid] - expected[~grid]).max() <= 1
    assert 0.05 < grid.mean() < 0.6
    atlas = tx.prepare_template_atlas(vertices, faces, texture)
    assert tx.texture_scan(faces, np.arange(len(vertices)), atlas).straddling == 0


def test_scanner_colours_baked_into_template_space(cylinder_atlas):
    atlas = cylinder_atlas
    # The scan: the lower half of the template, with colours that tell the height and the angle.
    lower = np.all(atlas.vertices[atlas.faces][..., 2] <= 0.5 + 1e-9, axis=1)
    rng = np.random.default_rng(1)
    face = rng.integers(0, lower.sum(), 20000)
    points = np.einsum("pi,pij->pj", rng.dirichlet([1, 1, 1], 20000), atlas.vertices[atlas.faces[lower]][face])
    colours = np.stack([points[:, 2], (np.arctan2(points[:, 1], points[:, 0]) % (2 * np.pi)) / (2 * np.pi),
                        np.zeros(len(points))], axis=1)
    mesh_map = np.arange(len(atlas.vertices))
    result = tx.texture_scan(atlas.faces[lower], mesh_map, atlas)
    rgba, seen = tx.bake_scan_colors(atlas.vertices, atlas.faces[lower], result.face_uv, result.face_material == 0,
                                     points, colours, 64, 64)
    rows = np.arange(64)
    v = 1 - (rows + 0.5) / 64  # the texel rows' v = height on this cylinder
    assert seen[v < 0.45].all() and not seen[v > 0.55].any()
    assert (rgba[..., 3][~seen] == 0).all() and (rgba[..., 3][seen] == 255).all()
    # Red is the height (= v), green the angle (= u), within a point spacing.
    red = rgba[..., 0][seen] / 255
    u = (np.arange(64) + 0.5) / 64
    height = np.broadcast_to(v[:, None], (64, 64))[seen]
    angle = np.broadcast_to(u[None, :], (64, 64))[seen]
    assert np.median(np.abs(red - height)) < 0.03
    assert np.median(np.abs(rgba[..., 1][seen] / 255 - angle)) < 0.03


def test_texture_fidelity_of_an_exact_map(tmp_path):
    vertices, faces, _ = seamed_cylinder(16, 8)
    texture = tx.cached_default_texture(vertices, faces, None, 256, cache_dir=tmp_path)
    atlas = tx.prepare_template_atlas(vertices, faces, texture)
    result = tx.texture_scan(faces, np.arange(len(vertices)), atlas)
    rng = np.random.default_rng(2)
    gt_face = rng.integers(0, len(faces), 3000)
    gt_bary = rng.dirichlet([1, 1, 1], 3000)
    points = np.einsum("pi,pij->pj", gt_bary, vertices[faces[gt_face]])
    nearest = cKDTree(vertices).query(points)[1]  # the map: each point's nearest template vertex
    figures = ev.texture_fidelity(vertices, faces, vertices, faces, np.arange(len(vertices)), result, atlas,
                                  points, gt_face, gt_bary, nearest, samples=1000)
    assert figures["samples"] == 1000 and figures["straddling_faces"] == 0 and figures["off_atlas"] == 0
    # The texture shows the exact point; the vertex map is off by up to half an edge.
    assert figures["texture_error_x100"] <= 1.1 * figures["map_error_x100"]
    # A texture that shows the wrong points is caught: mirror the map through the cylinder's axis.
    mirrored = cKDTree(vertices).query(vertices * np.array([-1, -1, 1]))[1]
    wrong = tx.texture_scan(faces, mirrored, atlas)
    bad = ev.texture_fidelity(vertices, faces, vertices, faces, mirrored, wrong, atlas, points, gt_face, gt_bary,
                              nearest, samples=1000)
    assert bad["texture_error_x100"] > 5 * figures["map_error_x100"]


def test_export_textured_files_round_trip(tmp_path, cylinder_atlas):
    atlas = cylinder_atlas
    vertices, faces = rotated_coarse_cylinder()
    mesh = Mesh(vertices, faces)
    mesh_map = cKDTree(atlas.vertices).query(vertices)[1]
    angle, height = np.random.default_rng(0).uniform(0, 2 * np.pi, (2, 20000))
    points = np.stack([np.cos(angle), np.sin(angle), height / 2], axis=1)  # the scanner saw the lower half
    figures = export.export_textured(tmp_path, mesh, mesh_map, atlas, points=points,
                                     colors=np.full((len(points), 3), 0.5))
    assert figures["straddling_faces"] == 6 and 0 < figures["scan_colors_seen_fraction"] < 1
    names = {p.name for p in tmp_path.iterdir()}
    assert {"mesh_textured.obj", "mesh_textured.mtl", "mesh_textured.png", "mesh_textured_seams.png",
            "template_scan_colors.png", "template_scan_colors_mask.png"} <= names
    assert not [n for n in names if n.endswith(".tmp")]
    read, _ = io.read_mesh(tmp_path / "mesh_textured.obj"), None
    np.testing.assert_allclose(read.vertices, vertices)
    np.testing.assert_array_equal(read.faces, faces)  # face i of the textured OBJ is face i of mesh.ply
    mtl = (tmp_path / "mesh_textured.mtl").read_text()
    assert "map_Kd mesh_textured.png" in mtl and "map_Kd mesh_textured_seams.png" in mtl
    assert io.read_image(tmp_path / "template_scan_colors.png").shape == (128, 128, 4)
    pymeshlab = pytest.importorskip("pymeshlab")
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(tmp_path / "mesh_textured.obj"))
    assert ms.current_mesh().texture_number() == 2 and ms.current_mesh().has_wedge_tex_coord()
    # Without straddling faces (identity map) a rerun removes the seam image it no longer references.
    export.export_textured(tmp_path, Mesh(atlas.vertices, atlas.faces), np.arange(len(atlas.vertices)), atlas)
    assert not (tmp_path / "mesh_textured_seams.png").exists()


def test_faust_same_person_poses_textured_through_ground_truth(shared_data, tmp_path):
    """Real bodies: FAUST_r pose 1 textured from pose 0 through the ground-truth correspondence."""
    folder = shared_data / "faust_r"
    template = io.read_mesh(folder / "off" / "tr_reg_000.off")
    scan = io.read_mesh(folder / "off" / "tr_reg_001.off")
    rows_t = io.read_vts(folder / "corres" / "tr_reg_000.vts", n_target=template.n_vertices)
    rows_s = io.read_vts(folder / "corres" / "tr_reg_001.vts", n_target=scan.n_vertices)
    # Every scan vertex takes the template vertex of its nearest ground-truth row.
    mesh_map = rows_t[cKDTree(scan.vertices[rows_s]).query(scan.vertices)[1]]
    texture = tx.cached_default_texture(template.vertices, template.faces, None, 256, cache_dir=tmp_path)
    atlas = tx.prepare_template_atlas(template.vertices, template.faces, texture)
    result = tx.texture_scan(scan.faces, mesh_map, atlas)
    assert not tx.straddling_faces(result, atlas).any()
    assert result.straddling < 0.25 * len(scan.faces)
    face_of_vertex = np.zeros(template.n_vertices, dtype=np.int64)
    face_of_vertex[template.faces.ravel()] = np.repeat(np.arange(template.n_faces), 3)
    gt_face = face_of_vertex[rows_t]
    gt_bary = (template.faces[gt_face] == rows_t[:, None]).astype(float)
    figures = ev.texture_fidelity(template.vertices, template.faces, scan.vertices, scan.faces, mesh_map, result,
                                  atlas, scan.vertices[rows_s], gt_face, gt_bary, mesh_map[rows_s], samples=500)
    assert figures["straddling_faces"] == 0
    assert figures["texture_error_x100"] <= 1.1 * figures["map_error_x100"] + 0.5


def test_interrupted_export_leaves_no_stale_obj(tmp_path, cylinder_atlas, monkeypatch):
    atlas = cylinder_atlas
    vertices, faces = rotated_coarse_cylinder()
    mesh_map = cKDTree(atlas.vertices).query(vertices)[1]
    export.export_textured(tmp_path, Mesh(vertices, faces), mesh_map, atlas)
    assert (tmp_path / "mesh_textured.obj").is_file()

    def killed(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(io, "write_textured_obj", killed)
    with pytest.raises(KeyboardInterrupt):
        export.export_textured(tmp_path, Mesh(atlas.vertices, atlas.faces), np.arange(len(atlas.vertices)), atlas)
    # No OBJ whose seam cells could point into a newer seam image, and no temporary files.
    assert not (tmp_path / "mesh_textured.obj").exists()
    assert not list(tmp_path.glob(".*.tmp"))


def test_scanner_colours_fill_the_seam_bands(cylinder_atlas):
    """Under seam-straddling faces (no template UVs) the scanner's colours still reach the template."""
    atlas = cylinder_atlas
    vertices, faces = rotated_coarse_cylinder(n_around=12)
    mesh_map = cKDTree(atlas.vertices).query(vertices)[1]
    result = tx.texture_scan(faces, mesh_map, atlas)
    assert result.straddling > 0
    rng = np.random.default_rng(0)
    angle, height = rng.uniform(0, 2 * np.pi, 40000), rng.uniform(0, 1, 40000)
    points = np.stack([np.cos(angle), np.sin(angle), height], axis=1)
    colours = np.stack([height, angle / (2 * np.pi), 0 * height], axis=1)
    use = result.face_material == 0
    _, seen_without = tx.bake_scan_colors(vertices, faces, result.face_uv, use, points, colours, 64, 64)
    rgba, seen = tx.bake_scan_colors(vertices, faces, result.face_uv, use, points, colours, 64, 64,
                                     mesh_map=mesh_map, atlas=atlas)
    near_seam = np.zeros((64, 64), dtype=bool)
    near_seam[:, :5] = near_seam[:, -5:] = True  # u within 0.08 of the seam
    assert seen_without[near_seam].mean() < 0.6 and seen.all()
    u = np.broadcast_to((np.arange(64) + 0.5) / 64, (64, 64))
    error = np.abs(rgba[..., 1] / 255 - u)
    assert np.percentile(np.minimum(error, 1 - error)[near_seam], 95) < 0.03  # green = angle = u


BLENDER_CHECK = """
import bpy, sys
path = sys.argv[sys.argv.index("--") + 1]
bpy.ops.wm.obj_import(filepath=path)
obj = [o for o in bpy.data.objects if o.type == "MESH"][-1]
images = sorted(n.image.name for slot in obj.material_slots for n in slot.material.node_tree.nodes
                if n.type == "TEX_IMAGE" and n.image and n.image.size[0] > 0)
print("CHECK", len(obj.data.vertices), len(obj.data.polygons), len(obj.data.uv_layers), ",".join(images))
"""


def test_textured_obj_opens_in_blender(tmp_path, cylinder_atlas):
    """Blender's own OBJ importer (headless) finds the UVs and loads both images; skipped without Blender."""
    import shutil
    import subprocess

    blender = shutil.which("blender")
    if blender is None:
        pytest.skip("blender is not installed")
    vertices, faces = rotated_coarse_cylinder()
    export.export_textured(tmp_path, Mesh(vertices, faces), cKDTree(cylinder_atlas.vertices).query(vertices)[1],
                           cylinder_atlas)
    (tmp_path / "check.py").write_text(BLENDER_CHECK)
    done = subprocess.run([blender, "-b", "--factory-startup", "--python", str(tmp_path / "check.py"), "--",
                           str(tmp_path / "mesh_textured.obj")], capture_output=True, text=True, timeout=300)
    line = next(ln for ln in done.stdout.splitlines() if ln.startswith("CHECK"))
    assert line == f"CHECK {len(vertices)} {len(faces)} 1 mesh_textured.png,mesh_textured_seams.png"
