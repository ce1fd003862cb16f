"""Textures through the correspondence: UV charts, rasterising, baking, seam handling.

Pure numerics (arrays in, arrays out; files are read and written by
:mod:`scanmatch.io`). Conventions:

- UVs follow OBJ: ``u`` to the right, ``v`` up, ``(0, 0)`` the image's
  bottom-left corner; values outside [0, 1] repeat the image (as viewers do).
- Images are (H, W, C) uint8 arrays, row 0 at the top, C = 3 (RGB) or 4 (RGBA).
- Per-corner UVs are (m, 3, 2) float arrays: one UV per corner of every
  triangle, so seams (one vertex, several UVs) are kept exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class MeshTexture:
    """A mesh's texture: per-corner UVs and (optionally) the image they index.

    Attributes:
        face_uv: (m, 3, 2) float64 UV of each corner of each triangle, in the
            mesh's face order.
        image: (H, W, C) uint8, C in (3, 4), row 0 at the top; None when the
            file has UVs but no image.
        image_path: the file the image was read from ("" when none); the
            exporter copies a PNG's bytes instead of encoding it again.
    """

    face_uv: np.ndarray
    image: np.ndarray | None = None
    image_path: str = ""
