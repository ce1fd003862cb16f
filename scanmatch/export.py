"""Pipeline outputs: maps, meshes a person can open, and scan-level scoring.

Output contract (other tools read these exactly):
- ``mesh.ply``: the cleaned, reconstructed, remeshed scan mesh;
- ``mesh_to_template.map``: one line per vertex of ``mesh.ply``, the 0-based
  template vertex it matches;
- ``scan_to_template.map``: one line per point of the input scan, in input
  order, the 0-based template vertex it matches, -1 for a discarded point;
- ``template_colored.ply`` / ``mesh_colored.ply``: same colour = corresponding
  point (colours from the template's positions);
- ``mesh_to_template.confidence``: one line per vertex of ``mesh.ply``, how
  sure its match is, from 0 (its distances to the rest of the body disagree
  with the template's by a limb's width) to 1;
- optional ``mesh_to_template.corr`` (SHREC'16 format);
- optional ``contact_sheet.png``: scan and template, front and back, same
  colours as the coloured PLYs (:mod:`scanmatch.pictures`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from . import io
from .errors import InputError
from .mesh import Mesh, surface_area


def correspondence_colors(template_vertices: np.ndarray) -> np.ndarray:
    """(n, 3) float RGB in [0, 1]: the template's normalised coordinates.

    A smooth, injective-looking colouring: corresponding points share a colour.
    """
    lo, hi = template_vertices.min(axis=0), template_vertices.max(axis=0)
    return (template_vertices - lo) / np.maximum(hi - lo, 1e-12)


def scan_point_map(points: np.ndarray, kept_index: np.ndarray, merged_into: np.ndarray,
                   mesh_vertices: np.ndarray, mesh_map: np.ndarray) -> np.ndarray:
    """Template vertex for every input point, -1 where the point was discarded.

    Args:
        points: (p, 3) float input scan points.
        kept_index: (q,) int input indices that survived cleaning.
        merged_into: (p,) int for each input point the kept point (index into
            ``kept_index``) it was merged into by downsampling, or -1 when it
            was discarded as an outlier.
        mesh_vertices: (v, 3) float final mesh.
        mesh_map: (v,) int template vertex of each mesh vertex.

    Returns:
        (p,) int64.
    """
    from .reconstruction import point_to_vertex

    out = np.full(len(points), -1, dtype=np.int64)
    # Kept and merged points alike go to the mesh vertex nearest their own position.
    rows = np.union1d(np.flatnonzero(merged_into >= 0), kept_index)
    if len(rows):
        nearest, _ = point_to_vertex(points[rows], mesh_vertices)
        out[rows] = np.where(nearest >= 0, mesh_map[nearest], -1)
    return out


def export_results(out: Path, points: np.ndarray, kept_index: np.ndarray, merged_into: np.ndarray,
                   mesh: Mesh, mesh_map: np.ndarray, template: Mesh, params: dict,
                   confidence: np.ndarray | None = None, atlas=None, point_colors: np.ndarray | None = None) -> dict:
    """Write the output contract's files into ``out``; returns figures for the report.

    ``confidence``: optional (v,) float per mesh vertex, written as
    ``mesh_to_template.confidence``. ``atlas``: the template's
    :func:`template_atlas`, for the textured files (:func:`export_textured`);
    ``point_colors``: optional (p, 3) RGB in [0, 1] of the input points.
    """
    from .options import ExportOptions

    options = ExportOptions(**params)  # missing keys take the one definition of their defaults
    io.write_mesh(out / "mesh.ply", mesh)
    io.write_map(out / "mesh_to_template.map", mesh_map)
    if confidence is not None:
        io.write_values(out / "mesh_to_template.confidence", confidence)
    scan_map = scan_point_map(points, kept_index, merged_into, mesh.vertices, mesh_map)
    io.write_map(out / "scan_to_template.map", scan_map)
    figures = {"mesh_vertices": mesh.n_vertices, "scan_points": len(points),
               "scan_points_unmatched": int((scan_map < 0).sum()),
               "template_vertices_hit": int(len(np.unique(mesh_map)))}
    if options.colored_ply:
        colors = correspondence_colors(template.vertices)
        io.write_mesh(out / "template_colored.ply", Mesh(template.vertices, template.faces), colors=colors)
        io.write_mesh(out / "mesh_colored.ply", mesh, colors=colors[mesh_map])
    if options.corr:
        face, bary = io.vertex_map_to_corr(template.faces, mesh_map)
        io.write_corr(out / "mesh_to_template.corr", face, bary)
    bake_colors = point_colors is not None and options.scan_colors
    if atlas is not None and (options.textured or bake_colors):
        rows = kept_index if bake_colors else None
        figures["texture"] = export_textured(out, mesh, mesh_map, atlas, textured=options.textured,
                                             points=None if rows is None else points[rows],
                                             colors=None if rows is None else point_colors[rows])
    if options.contact_sheet:
        # Kept last: a template_on_scan.npz written before it gives the sheet the template's coverage (grey elsewhere).
        from .pictures import write_contact_sheet

        write_contact_sheet(out, mesh, mesh_map, template)
    return figures


def score_scan_map(map_path: Path, gt_path: str | Path, template: Mesh,
                   symmetry: np.ndarray | None) -> dict:
    """Mean geodesic error x100 of a scan-to-template map against ground truth.

    Ground truth: ``.gt.txt`` rows of (template face, 3 barycentric weights),
    -1 for outliers (which are not scored). Reports the direct score (a
    left/right flip counts as an error), the symmetric one (the better of
    direct and mirrored ground truth for the whole shape) and the point-wise
    best (the better of the two per point: hides partial limb swaps), and the
    mirror fraction: of the points scored against both, the fraction strictly
    closer to the mirrored ground truth than to the direct one (0 for a map
    with the right orientation everywhere, ~1 for a whole-body flip, between
    for limb swaps; None when no point is scored).
    """
    from . import evaluation as ev

    pred = io.read_map(map_path, n_target=template.n_vertices)
    face, bary = io.read_scan_gt(gt_path)
    if len(face) != len(pred):
        raise InputError(f"{gt_path}: {len(face)} ground-truth rows for {len(pred)} scan points")
    valid = (face >= 0) & (pred >= 0)
    area = surface_area(template.vertices, template.faces)
    sources = np.unique(pred[valid])
    geo = ev.geodesic_from_sources(template.vertices, template.faces, sources)
    direct = ev.point_errors(geo, template.faces, np.where(valid, pred, -1), face, bary, area, geo_sources=sources)
    result = {"points_scored": int(valid.sum()), "discarded_points": int((pred < 0).sum()),
              "error_direct_x100": round(100 * float(np.nanmean(direct)), 3)}
    if symmetry is not None:
        # Mirror the ground truth by mapping its nearest template vertex through the symmetry.
        tri = template.faces[np.maximum(face, 0)]
        gt_vertex = tri[np.arange(len(face)), np.argmax(np.nan_to_num(bary, nan=-1.0), axis=1)]
        mirrored = np.where(face >= 0, symmetry[gt_vertex], -1)
        sym = ev.vertex_gt_errors(geo, np.where(valid, pred, -1), mirrored, area, geo_sources=sources)
        result["error_symmetric_x100"] = round(100 * min(float(np.nanmean(direct)), float(np.nanmean(sym))), 3)
        result["error_pointwise_best_x100"] = round(100 * float(np.nanmean(np.fmin(direct, sym))), 3)
        result["flipped"] = bool(np.nanmean(sym) < np.nanmean(direct))
        # Ties (points on the symmetry plane, whose mirror is themselves) count as not mirrored.
        both = np.isfinite(direct) & np.isfinite(sym)
        result["mirror_fraction"] = round(float(np.mean(sym[both] < direct[both])), 4) if both.any() else None
    return result


#: The textured scan's files (in a sequence, the same names in every frame's folder).
TEXTURED_OBJ = "mesh_textured.obj"
TEXTURED_IMAGE = "mesh_textured.png"
TEXTURED_SEAM_IMAGE = "mesh_textured_seams.png"
SCAN_COLORS_IMAGE = "template_scan_colors.png"
SCAN_COLORS_MASK = "template_scan_colors_mask.png"


def template_atlas(template_path: str | Path, texture_size: int):
    """The template's :class:`~scanmatch.texture.TemplateAtlas`: its own texture, or a generated one
    (cached on disk; see :func:`scanmatch.texture.cached_default_texture`). Prepare once per template."""
    from . import texture as tx

    template, texture = io.read_textured_mesh(template_path)
    generated = texture is None or texture.image is None
    if generated:
        texture = tx.cached_default_texture(template.vertices, template.faces,
                                            None if texture is None else texture.face_uv, texture_size)
    atlas = tx.prepare_template_atlas(template.vertices, template.faces, texture)
    atlas.generated = generated
    return atlas


def export_textured(out: Path, mesh: Mesh, mesh_map: np.ndarray, atlas, *, points: np.ndarray | None = None,
                    colors: np.ndarray | None = None, textured: bool = True) -> dict:
    """Write the scan textured through its map (and the scanner's colours in the template's texture).

    Files, each written atomically; a previous OBJ is removed first and the
    new one written last, so that an OBJ on disk always finds its own MTL
    and images:

    - ``mesh_textured.png`` (the template's image), ``mesh_textured_seams.png``
      (the seam-straddling faces, baked; only when there are any),
      ``mesh_textured.mtl`` and ``mesh_textured.obj`` (``v`` lines = ``mesh.ply``'s
      vertices, faces in its order);
    - with ``points`` and ``colors`` (the scanner's (p, 3) points and RGB in
      [0, 1]): ``template_scan_colors.png`` (RGBA in the template's texture
      space, alpha 0 = unseen) and ``template_scan_colors_mask.png``.

    Args:
        atlas: :func:`template_atlas` of the template.

    Returns:
        Figures for the report.
    """
    import shutil

    from . import texture as tx

    scan_texture = tx.texture_scan(mesh.faces, mesh_map, atlas)
    figures = {"straddling_faces": scan_texture.straddling, "generated_template_texture": atlas.generated}
    if textured:
        # A previous run's OBJ goes first: interrupted from here on, the folder holds no OBJ rather
        # than an old one whose seam cells no longer match a new seam image.
        (out / TEXTURED_OBJ).unlink(missing_ok=True)
        source = Path(atlas.texture.image_path) if atlas.texture.image_path else None
        if source is not None and source.suffix.lower() == ".png":
            with open(source, "rb") as src, io.atomic_write(out / TEXTURED_IMAGE, "wb") as dst:
                shutil.copyfileobj(src, dst)  # the template's own file, not re-encoded
        else:
            with io.atomic_write(out / TEXTURED_IMAGE, "wb") as dst:
                dst.write(atlas.image_png)  # encoded once per template
        materials = [("template", TEXTURED_IMAGE)]
        if scan_texture.seam_image is not None:
            io.write_png(out / TEXTURED_SEAM_IMAGE, scan_texture.seam_image)
            materials.append(("seams", TEXTURED_SEAM_IMAGE))
        io.write_textured_obj(out / TEXTURED_OBJ, mesh, scan_texture.face_uv, scan_texture.face_material, materials)
        if scan_texture.seam_image is None:
            (out / TEXTURED_SEAM_IMAGE).unlink(missing_ok=True)  # a previous run's, no longer referenced
    if points is not None and colors is not None:
        h, w = atlas.texture.image.shape[:2]
        rgba, seen = tx.bake_scan_colors(mesh.vertices, mesh.faces, scan_texture.face_uv,
                                         scan_texture.face_material == 0, points, colors, h, w,
                                         mesh_map=mesh_map, atlas=atlas)
        io.write_png(out / SCAN_COLORS_IMAGE, rgba)
        io.write_png(out / SCAN_COLORS_MASK, seen)
        atlas_texels, _ = atlas.image_texels
        figures["scan_colors_seen_fraction"] = round(float(seen[atlas_texels >= 0].mean()), 4)
    return figures
