"""Every file format the project reads or writes, and nothing else does file I/O.

Meshes: OFF (incl. COFF/NOFF/STOFF variants), PLY (ascii, binary little and
big endian), OBJ and XYZ/PTS point clouds, read into :class:`~scanmatch.mesh.Mesh`
with the file's vertex order preserved exactly (correspondence files index
vertices by their position in the file, so no reader here drops, merges or
reorders vertices).

Textures (:func:`read_textured_mesh`): per-corner UVs (OBJ ``vt``, PLY
``texcoord`` lists), MTL ``map_Kd`` images and PLY ``TextureFile`` comments,
images through pillow; :func:`write_textured_obj` writes OBJ + MTL.

Correspondences and ground truth: SHREC'16 ``.baryc_gt`` / ``.corr``
(1-based triangle + barycentric weights), FAUST ``.vts`` (1-based vertex
indices), TOPKIDS ``kidXX_ref.txt`` (1-based vertex pairs) and plain 0-based
vertex maps. Everything returned by this module is 0-based; -1 means
"unmatched".

Writers are atomic: they write a temporary file in the destination directory
and ``os.replace`` it over the target, so a crash never leaves a half-written
file behind. :func:`atomic_write` is the one helper for that; other modules
import it.

All problems with user files raise :class:`~scanmatch.errors.InputError` with a
one-line message that names the file.
"""

from __future__ import annotations

import contextlib
import functools
import json
import math
import os
import re
import struct
import tempfile
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

import numpy as np

from .errors import InputError
from .mesh import Mesh
from .texture import MeshTexture

__all__ = [
    "atomic_write",
    "read_mesh",
    "read_textured_mesh",
    "read_image",
    "write_png",
    "write_textured_obj",
    "read_obj_materials",
    "write_mesh",
    "read_baryc_gt",
    "read_vts",
    "read_ref_pairs",
    "read_map",
    "write_map",
    "write_corr",
    "vertex_map_to_corr",
    "write_json",
    "MESH_EXTENSIONS",
]

PathLike = str | os.PathLike

#: Extensions understood by :func:`read_mesh` (lower case, with the dot).
MESH_EXTENSIONS = (".off", ".ply", ".obj", ".xyz", ".pts")


# --------------------------------------------------------------------------- #
# Atomic writes
# --------------------------------------------------------------------------- #

@functools.lru_cache(maxsize=1)
def _default_file_mode() -> int:
    # mkstemp creates 0600 files; give outputs the mode open() would. Reading
    # the umask means setting it, so do it once (it is process-wide state).
    umask = os.umask(0o022)
    os.umask(umask)
    return 0o666 & ~umask


@contextlib.contextmanager
def atomic_write(path: PathLike, mode: str = "w") -> Iterator[IO]:
    """Open a temporary file next to ``path``; on success rename it over ``path``.

    Args:
        path: destination file. Its directory must exist.
        mode: ``"w"`` (text, UTF-8, ``\\n`` newlines) or ``"wb"`` (binary).

    Yields:
        The open temporary file. If the ``with`` body raises, the temporary
        file is removed, ``path`` is left untouched and the exception
        propagates.

    Raises:
        InputError: the destination directory does not exist or is not writable.
    """
    if mode not in ("w", "wt", "wb"):
        raise ValueError(f"atomic_write mode must be 'w' or 'wb', got {mode!r}")
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise InputError(f"cannot write {path}: directory {parent} does not exist")
    try:
        fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=parent)
    except OSError as exc:
        raise InputError(f"cannot write {path}: {exc.strerror or exc}") from exc
    tmp = Path(tmp_name)
    try:
        if "b" in mode:
            f: IO = os.fdopen(fd, "wb")
        else:
            f = os.fdopen(fd, "w", encoding="utf-8", newline="\n")
        with f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, _default_file_mode())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


# --------------------------------------------------------------------------- #
# Small helpers
# --------------------------------------------------------------------------- #

def _require_file(path: PathLike) -> Path:
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file")
    if not path.is_file():
        raise InputError(f"{path}: not a regular file")
    return path


def _read_text(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror or exc})") from exc


def _strip_comments(text: str) -> list[str]:
    """Non-empty, stripped lines with ``#`` comments removed."""
    if "#" not in text:
        return [ln for ln in map(str.strip, text.splitlines()) if ln]
    out = []
    for line in text.splitlines():
        i = line.find("#")
        if i >= 0:
            line = line[:i]
        line = line.strip()
        if line:
            out.append(line)
    return out


def _fromstring(text: str, dtype: type) -> np.ndarray | None:
    """Whitespace-separated numbers parsed in C; None if any token is not a ``dtype``."""
    with warnings.catch_warnings():
        # numpy warns (and stops early) on unparseable text; treat that as failure.
        warnings.simplefilter("error", DeprecationWarning)
        try:
            return np.fromstring(text, dtype=dtype, sep=" ")
        except (ValueError, DeprecationWarning):
            return None


def _token_counts(text: str, n_lines: int) -> np.ndarray:
    """Number of whitespace-separated tokens on each ``\n``-separated line, (n_lines,) int."""
    b = np.frombuffer(text.encode("utf-8"), dtype=np.uint8)
    ws = (b == 32) | ((b >= 9) & (b <= 13))
    starts = np.flatnonzero(~ws & np.concatenate(([True], ws[:-1])))
    newlines = np.flatnonzero(b == 10)
    return np.bincount(np.searchsorted(newlines, starts), minlength=n_lines)


def _uniform_block(lines: list[str], dtype: type) -> np.ndarray | None:
    """Lines holding the same number k of numbers -> (len(lines), k) array.

    The fast path of every text reader: one C-level parse plus a vectorised
    check that each line has exactly k tokens. Returns None when the lines
    are ragged or hold anything that is not a ``dtype`` number; callers then
    fall back to a line-by-line parser that says what is wrong.
    """
    if not lines:
        return None
    k = len(lines[0].split())
    if k == 0:
        return None
    text = "\n".join(lines)
    vals = _fromstring(text, dtype)
    if vals is None or vals.size != k * len(lines):
        return None
    if not np.all(_token_counts(text, len(lines)) == k):
        return None
    return vals.reshape(len(lines), k)


def _floats(tokens: list[str], path: Path, what: str) -> np.ndarray:
    try:
        return np.array(tokens, dtype=np.float64)
    except ValueError as exc:
        raise InputError(f"{path}: non-numeric value in {what} ({exc})") from None


def _check_faces(faces: np.ndarray, n_vertices: int, path: Path, base_hint: bool = True) -> None:
    """Raise if triangle indices fall outside [0, n_vertices).

    ``base_hint``: the file stores 0-based indices, so max == n suggests a
    1-based file (OBJ indices are already converted and get no such hint).
    """
    if faces.size == 0:
        return
    lo, hi = int(faces.min()), int(faces.max())
    if lo < 0 or hi >= n_vertices:
        hint = ""
        if base_hint and hi == n_vertices and lo >= 1:
            hint = " (wrong index base? indices look 1-based)"
        raise InputError(
            f"{path}: face indices span [{lo}, {hi}] but there are {n_vertices} vertices{hint}")


def _fan(polys: list[list[int]]) -> np.ndarray:
    """Fan-triangulate polygons (each a list of >= 3 vertex indices), (m, 3) int64."""
    tris: list[tuple[int, int, int]] = []
    for p in polys:
        a = p[0]
        for j in range(1, len(p) - 1):
            tris.append((a, p[j], p[j + 1]))
    if not tris:
        return np.zeros((0, 3), dtype=np.int64)
    return np.array(tris, dtype=np.int64)


def _fmt_rows(arr: np.ndarray) -> list[str]:
    """Rows of floats as shortest round-trip strings (``repr``), exact for float64."""
    return [" ".join(map(repr, row)) for row in np.asarray(arr, dtype=np.float64).tolist()]


def _colors_to_uint8(colors: np.ndarray, n: int, path: Path) -> np.ndarray:
    c = np.asarray(colors)
    if c.shape != (n, 3):
        raise InputError(f"{path}: colors must be ({n}, 3), got {c.shape}")
    if c.dtype == np.uint8:
        return c
    if np.issubdtype(c.dtype, np.integer):
        return np.clip(c, 0, 255).astype(np.uint8)
    return np.clip(np.rint(c.astype(np.float64) * 255.0), 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------- #
# Reading meshes
# --------------------------------------------------------------------------- #

def read_mesh(path: PathLike) -> Mesh:
    """Read a mesh or point cloud, keeping every vertex in file order.

    Formats by extension: ``.off``, ``.ply``, ``.obj`` (meshes; a PLY without
    faces is a point cloud) and ``.xyz`` / ``.pts`` (point clouds). Polygons with
    more than 3 vertices are fan-triangulated. Optional per-vertex data go to
    ``mesh.extras``: ``"normals"`` (n, 3) float, ``"colors"`` (n, 3) float in
    [0, 1], ``"uv"`` (n, 2) float.

    NaN coordinates are returned as read; use ``mesh.validate_mesh`` to reject them.

    Raises:
        InputError: missing file, unknown extension, malformed or truncated
            content, face indices out of range.
    """
    path = _require_file(path)
    ext = path.suffix.lower()
    if ext == ".off":
        mesh = _read_off(path)
    elif ext == ".ply":
        mesh = _read_ply(path)
    elif ext == ".obj":
        mesh = _read_obj(path)
    elif ext in (".xyz", ".pts"):
        mesh = _read_xyz(path)
    else:
        raise InputError(
            f"{path}: unknown mesh extension {ext!r} (expected one of {', '.join(MESH_EXTENSIONS)})")
    _check_faces(mesh.faces, mesh.n_vertices, path, base_hint=ext != ".obj")
    return mesh


# ---- OFF ------------------------------------------------------------------ #

def _read_off(path: Path) -> Mesh:
    lines = _strip_comments(_read_text(path))
    if not lines:
        raise InputError(f"{path}: empty file")
    first = lines[0].split()
    key = first[0]
    # Geomview header: [ST][C][N][4][n]OFF; we support the ST, C and N prefixes.
    if not key.endswith("OFF"):
        raise InputError(f"{path}: not an OFF file (header {key!r})")
    prefix = key[:-3]
    has_st = prefix.startswith("ST")
    rest = prefix[2:] if has_st else prefix
    has_c = rest.startswith("C")
    rest = rest[1:] if has_c else rest
    has_n = rest.startswith("N")
    rest = rest[1:] if has_n else rest
    if rest:
        raise InputError(f"{path}: unsupported OFF variant {key!r}")
    if len(first) > 1 and first[1].upper() == "BINARY":
        raise InputError(f"{path}: binary OFF is not supported")

    # Counts may sit on the header line itself ("OFF 8 12 0").
    if len(first) > 1:
        counts, body_start = first[1:], 1
    else:
        if len(lines) < 2:
            raise InputError(f"{path}: missing the 'n_vertices n_faces n_edges' counts line")
        counts, body_start = lines[1].split(), 2
    try:
        n, m = int(counts[0]), int(counts[1])
    except (ValueError, IndexError):
        raise InputError(f"{path}: malformed counts line {' '.join(counts)!r}") from None
    if n < 0 or m < 0:
        raise InputError(f"{path}: negative counts {n} {m}")
    body = lines[body_start:]
    if len(body) < n + m:
        raise InputError(
            f"{path}: truncated: header promises {n} vertices and {m} faces but only "
            f"{len(body)} data lines follow")

    vlines = body[:n]
    vdata = _uniform_block(vlines, np.float64)
    if vdata is None:
        vtok = [ln.split() for ln in vlines]
        w = min((len(t) for t in vtok), default=3)  # ragged: keep the common columns
        vdata = _floats([t for row in vtok for t in row[:w]], path, "vertices").reshape(n, w)
    if vdata.shape[1] < 3:
        raise InputError(f"{path}: a vertex line has fewer than 3 coordinates")
    vertices = vdata[:, :3] if n else np.zeros((0, 3))
    extras: dict[str, np.ndarray] = {}
    col = 3
    if has_n and vdata.shape[1] >= col + 3:
        extras["normals"] = vdata[:, col:col + 3].copy()
        col += 3
    if has_c and vdata.shape[1] >= col + 3:
        # RGB or RGBA, 0..255 integers or 0..1 floats; values above 1 mean 0..255.
        c = vdata[:, col:col + 3].copy()
        if c.size and c.max() > 1.0:
            c = c / 255.0
        extras["colors"] = c
        n_color = vdata.shape[1] - col - (2 if has_st else 0)
        col += 4 if n_color >= 4 else 3
    if has_st and vdata.shape[1] >= col + 2:
        extras["uv"] = vdata[:, col:col + 2].copy()

    faces = _parse_index_polygons(body[n:n + m], path)
    return Mesh(vertices=vertices, faces=faces, name=path.name, extras=extras)


def _parse_index_polygons(flines: list[str], path: Path) -> np.ndarray:
    """OFF face lines ``k i1 .. ik [colour]`` -> (m', 3) int64 triangles."""
    if not flines:
        return np.zeros((0, 3), dtype=np.int64)
    block = _uniform_block(flines, np.int64)
    if block is not None and block.shape[1] == 4 and np.all(block[:, 0] == 3):
        return block[:, 1:].copy()  # fast path: every line is exactly "3 a b c"
    ftok = [ln.split() for ln in flines]
    polys = []
    for i, t in enumerate(ftok):
        try:
            k = int(t[0])
            idx = [int(x) for x in t[1:k + 1]]
        except ValueError:
            raise InputError(f"{path}: malformed face line {i}: {' '.join(t)!r}") from None
        if k < 3:
            raise InputError(f"{path}: face {i} has {k} vertices (need at least 3)")
        if len(idx) < k:
            raise InputError(f"{path}: face {i} lists fewer than its {k} vertex indices "
                             "(truncated file?)")
        polys.append(idx)
    return _fan(polys)


# ---- PLY ------------------------------------------------------------------ #

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


class _PlyProp:
    __slots__ = ("name", "dtype", "count_dtype")

    def __init__(self, name: str, dtype: str, count_dtype: str | None = None):
        self.name, self.dtype, self.count_dtype = name, dtype, count_dtype

    @property
    def is_list(self) -> bool:
        return self.count_dtype is not None


class _PlyElement:
    __slots__ = ("name", "count", "props")

    def __init__(self, name: str, count: int):
        self.name, self.count, self.props = name, count, []


def _parse_ply_header(data: bytes, path: Path) -> tuple[str, list[_PlyElement], int]:
    """Return (format, elements, body offset)."""
    if not data.startswith(b"ply"):
        raise InputError(f"{path}: not a PLY file (missing 'ply' magic)")
    # The header ends at a line that is exactly "end_header" (\n or \r\n).
    match = re.search(rb"\nend_header(\r?\n|$)", data)
    end = match.start() + 1 if match else -1
    if end < 0:
        raise InputError(f"{path}: malformed PLY header (no 'end_header' line)")
    nl = data.find(b"\n", end)
    if nl < 0:
        raise InputError(f"{path}: truncated PLY (nothing after 'end_header')")
    header = data[:end].decode("latin-1").splitlines()
    fmt = None
    elements: list[_PlyElement] = []
    for raw in header[1:]:
        tok = raw.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        if tok[0] == "format":
            if len(tok) < 2 or tok[1] not in ("ascii", "binary_little_endian", "binary_big_endian"):
                raise InputError(f"{path}: unsupported PLY format line {raw.strip()!r}")
            fmt = tok[1]
        elif tok[0] == "element":
            try:
                elements.append(_PlyElement(tok[1], int(tok[2])))
            except (IndexError, ValueError):
                raise InputError(f"{path}: malformed PLY element line {raw.strip()!r}") from None
            if elements[-1].count < 0:
                raise InputError(f"{path}: negative PLY element count in {raw.strip()!r}")
        elif tok[0] == "property":
            if not elements:
                raise InputError(f"{path}: PLY property before any element")
            try:
                if tok[1] == "list":
                    prop = _PlyProp(tok[4], _PLY_TYPES[tok[3]], _PLY_TYPES[tok[2]])
                else:
                    prop = _PlyProp(tok[2], _PLY_TYPES[tok[1]])
            except (IndexError, KeyError):
                raise InputError(f"{path}: malformed PLY property line {raw.strip()!r}") from None
            elements[-1].props.append(prop)
        else:
            raise InputError(f"{path}: unexpected PLY header line {raw.strip()!r}")
    if fmt is None:
        raise InputError(f"{path}: PLY header has no 'format' line")
    return fmt, elements, nl + 1


def _read_ply(path: Path) -> Mesh:
    return _read_ply_parsed(path)[0]


def _read_ply_parsed(path: Path) -> tuple[Mesh, dict[str, dict], bytes]:
    """The mesh, every element's parsed columns and the raw header (its comments name texture files)."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror or exc})") from exc
    fmt, elements, offset = _parse_ply_header(data, path)
    if fmt == "ascii":
        parsed = _read_ply_ascii(data[offset:], elements, path)
    else:
        order = "<" if fmt == "binary_little_endian" else ">"
        parsed = _read_ply_binary(data, offset, elements, order, path)

    if "vertex" not in parsed:
        raise InputError(f"{path}: PLY has no 'vertex' element")
    vert = parsed["vertex"]
    for c in ("x", "y", "z"):
        if c not in vert:
            raise InputError(f"{path}: PLY vertex element lacks property {c!r}")
    vertices = np.stack([np.asarray(vert[c], dtype=np.float64) for c in ("x", "y", "z")], axis=1)
    extras: dict[str, np.ndarray] = {}
    if all(c in vert for c in ("nx", "ny", "nz")):
        extras["normals"] = np.stack([np.asarray(vert[c], np.float64) for c in ("nx", "ny", "nz")], 1)
    for names in (("red", "green", "blue"), ("diffuse_red", "diffuse_green", "diffuse_blue"),
                  ("r", "g", "b")):
        if all(c in vert for c in names):
            cols = [np.asarray(vert[c]) for c in names]
            dt = cols[0].dtype
            c = np.stack([x.astype(np.float64) for x in cols], 1)
            if np.issubdtype(dt, np.integer):
                c /= float(np.iinfo(dt).max)  # uchar -> /255, ushort -> /65535
            extras["colors"] = c
            break
    for names in (("u", "v"), ("s", "t"), ("texture_u", "texture_v")):
        if all(c in vert for c in names):
            extras["uv"] = np.stack([np.asarray(vert[c], np.float64) for c in names], 1)
            break

    faces = np.zeros((0, 3), dtype=np.int64)
    if "face" in parsed:
        face = parsed["face"]
        key = next((k for k in ("vertex_indices", "vertex_index") if k in face), None)
        if key is None:
            raise InputError(f"{path}: PLY face element has no 'vertex_indices' list")
        faces = face[key]
    return Mesh(vertices=vertices, faces=faces, name=path.name, extras=extras), parsed, data[:offset]


def _polys_to_tris(polys: Any, path: Path) -> np.ndarray:
    """A (m, k) array or a list of index lists -> (m', 3) int64 triangles."""
    if isinstance(polys, np.ndarray):
        if polys.shape[1] == 3:
            return polys.astype(np.int64)
        if polys.shape[1] < 3:
            raise InputError(f"{path}: faces have {polys.shape[1]} vertices (need at least 3)")
        polys = polys.tolist()
    for i, p in enumerate(polys):
        if len(p) < 3:
            raise InputError(f"{path}: face {i} has {len(p)} vertices (need at least 3)")
    return _fan(polys)


def _read_ply_ascii(body: bytes, elements: list[_PlyElement], path: Path) -> dict[str, dict]:
    tokens = body.decode("latin-1").split()
    pos = 0
    out: dict[str, dict] = {}
    for el in elements:
        if not el.props:
            continue
        if not any(p.is_list for p in el.props):
            k = len(el.props)
            need = el.count * k
            if pos + need > len(tokens):
                raise InputError(f"{path}: truncated PLY: element {el.name!r} needs {el.count} rows")
            block = _floats(tokens[pos:pos + need], path, el.name).reshape(el.count, k)
            pos += need
            out[el.name] = {p.name: _ascii_column(block[:, j], p.dtype) for j, p in enumerate(el.props)}
            continue
        res, pos = _ply_ascii_list_element(tokens, pos, el, path)
        out[el.name] = res
    return out


def _ascii_column(values: np.ndarray, dtype: str) -> np.ndarray:
    # Keep the decimal text's float64 value for float properties (no float32
    # round trip); integer properties keep their type (colour scaling needs it).
    return values if dtype.startswith("f") else values.astype(dtype)


def _empty_element(el: _PlyElement) -> dict[str, np.ndarray]:
    """Zero-row arrays for every property of an element with count 0."""
    return {p.name: np.zeros((0, 3), np.int64) if p.is_list else np.zeros(0, p.dtype) for p in el.props}


def _collected_columns(el: _PlyElement, lists: dict, path: Path, scalar_column) -> dict[str, Any]:
    """Row-by-row parsed values -> arrays: index lists become triangles, scalars a column."""
    res: dict[str, Any] = {}
    for p in el.props:
        if p.is_list:
            res[p.name] = (_polys_to_tris(lists[p.name], path) if p.name.startswith("vertex_ind")
                           else lists[p.name])
        else:
            res[p.name] = scalar_column(lists[p.name], p.dtype)
    return res


def _ply_ascii_list_element(tokens: list[str], pos: int, el: _PlyElement,
                            path: Path) -> tuple[dict, int]:
    """Parse an ascii element with list properties; try the fixed-length layout first."""
    if el.count == 0:
        return _empty_element(el), pos
    res: dict[str, Any] = {}
    # Fast path: assume every list has the length of the first row's lists.
    guess = []
    q = pos
    try:
        for p in el.props:
            if p.is_list:
                k = int(float(tokens[q]))
                guess.append(k)
                q += 1 + k
            else:
                guess.append(None)
                q += 1
    except (IndexError, ValueError):
        raise InputError(f"{path}: truncated or malformed PLY element {el.name!r}") from None
    row = q - pos
    need = row * el.count
    if pos + need <= len(tokens):
        block = _floats(tokens[pos:pos + need], path, el.name).reshape(el.count, row)
        ok, col, cols = True, 0, {}
        for p, k in zip(el.props, guess):
            if p.is_list:
                if not np.all(block[:, col] == k):
                    ok = False
                    break
                cols[p.name] = block[:, col + 1:col + 1 + k]
                col += 1 + k
            else:
                cols[p.name] = block[:, col]
                col += 1
        if ok:
            for p in el.props:
                a = cols[p.name]
                if p.is_list and p.dtype.startswith("f"):
                    res[p.name] = a  # a float list (per-corner texcoord) keeps its values
                elif p.is_list:
                    if a.size and not np.all(a == np.round(a)):
                        raise InputError(f"{path}: non-integer index in PLY {el.name!r}")
                    a = a.astype(np.int64)
                    res[p.name] = _polys_to_tris(a, path) if p.name.startswith("vertex_ind") else a
                else:
                    res[p.name] = _ascii_column(a, p.dtype)
            return res, pos + need
    # General path: variable-length lists, token by token.
    lists: dict[str, list] = {p.name: [] for p in el.props}
    try:
        for _ in range(el.count):
            for p in el.props:
                if p.is_list:
                    k = int(float(tokens[pos]))
                    cast = float if p.dtype.startswith("f") else lambda t: int(float(t))
                    lists[p.name].append([cast(t) for t in tokens[pos + 1:pos + 1 + k]])
                    if len(lists[p.name][-1]) != k:
                        raise IndexError
                    pos += 1 + k
                else:
                    lists[p.name].append(float(tokens[pos]))
                    pos += 1
    except (IndexError, ValueError):
        raise InputError(f"{path}: truncated or malformed PLY element {el.name!r}") from None
    res.update(_collected_columns(el, lists, path,
                                  lambda values, dtype: _ascii_column(np.array(values, dtype=np.float64), dtype)))
    return res, pos


def _read_ply_binary(data: bytes, offset: int, elements: list[_PlyElement], order: str,
                     path: Path) -> dict[str, dict]:
    out: dict[str, dict] = {}
    for el in elements:
        if not any(p.is_list for p in el.props):
            dt = np.dtype([(p.name, order + p.dtype) for p in el.props])
            need = dt.itemsize * el.count
            if offset + need > len(data):
                raise InputError(
                    f"{path}: truncated PLY: element {el.name!r} needs {need} bytes, "
                    f"{len(data) - offset} left")
            arr = np.frombuffer(data, dtype=dt, count=el.count, offset=offset)
            offset += need
            out[el.name] = {p.name: arr[p.name].astype(p.dtype) for p in el.props}
            continue
        res, offset = _ply_binary_list_element(data, offset, el, order, path)
        out[el.name] = res
    return out


def _ply_binary_list_element(data: bytes, offset: int, el: _PlyElement, order: str,
                             path: Path) -> tuple[dict, int]:
    """Binary element with list properties: fixed-length fast path, then a general loop."""
    if el.count == 0:
        return _empty_element(el), offset
    res: dict[str, Any] = {}
    # Fast path: read the first row's list lengths and assume every row shares them.
    fields, q = [], offset
    try:
        for p in el.props:
            if p.is_list:
                cdt = np.dtype(order + p.count_dtype)
                k = int(np.frombuffer(data, cdt, 1, q)[0])
                fields += [(p.name + "__n", cdt), (p.name, np.dtype(order + p.dtype), (k,))]
                q += cdt.itemsize + k * np.dtype(p.dtype).itemsize
            else:
                fields.append((p.name, np.dtype(order + p.dtype)))
                q += np.dtype(p.dtype).itemsize
    except ValueError:
        raise InputError(f"{path}: truncated PLY element {el.name!r}") from None
    dt = np.dtype(fields)
    need = dt.itemsize * el.count
    if offset + need <= len(data):
        arr = np.frombuffer(data, dtype=dt, count=el.count, offset=offset)
        ok = all(np.all(arr[p.name + "__n"] == arr.dtype[p.name].shape[0])
                 for p in el.props if p.is_list)
        if ok:
            for p in el.props:
                a = arr[p.name]
                if p.is_list:
                    a = a.astype(np.float64 if p.dtype.startswith("f") else np.int64).reshape(el.count, -1)
                    res[p.name] = _polys_to_tris(a, path) if p.name.startswith("vertex_ind") else a
                else:
                    res[p.name] = a.astype(p.dtype)
            return res, offset + need
    # General path: variable-length rows, parsed sequentially.
    lists: dict[str, list] = {p.name: [] for p in el.props}
    codes = {"i1": "b", "u1": "B", "i2": "h", "u2": "H", "i4": "i", "u4": "I", "f4": "f", "f8": "d"}
    try:
        for _ in range(el.count):
            for p in el.props:
                if p.is_list:
                    (k,) = struct.unpack_from(order + codes[p.count_dtype], data, offset)
                    offset += struct.calcsize(codes[p.count_dtype])
                    vals = struct.unpack_from(f"{order}{k}{codes[p.dtype]}", data, offset)
                    offset += k * struct.calcsize(codes[p.dtype])
                    lists[p.name].append(list(vals))
                else:
                    (val,) = struct.unpack_from(order + codes[p.dtype], data, offset)
                    offset += struct.calcsize(codes[p.dtype])
                    lists[p.name].append(val)
    except struct.error:
        raise InputError(f"{path}: truncated PLY element {el.name!r}") from None
    res.update(_collected_columns(el, lists, path, lambda values, dtype: np.array(values, dtype=dtype)))
    return res, offset


# ---- OBJ ------------------------------------------------------------------ #

_ObjParsed = tuple[list[str], list[str], list[str], np.ndarray, np.ndarray, np.ndarray]

def _read_obj(path: Path) -> Mesh:
    return _read_obj_parsed(path)[0]


def _read_obj_parsed(path: Path) -> tuple[Mesh, str, _ObjParsed]:
    """The mesh, the file's text and its parsed rows (per-corner ``vt`` indices for textures)."""
    text = _read_text(path)
    parsed = _obj_fast(text)
    if parsed is None:
        parsed = _obj_general(text, path)
    v_rows, vt_rows, vn_rows, faces, tri_vt, tri_vn = parsed

    n = len(v_rows)
    vertices = np.zeros((0, 3))
    extras: dict[str, np.ndarray] = {}
    if n:
        vdata = _uniform_block(v_rows, np.float64)
        if vdata is None:
            vtok = [r.split() for r in v_rows]
            w = min(len(t) for t in vtok)
            vdata = _floats([t for row in vtok for t in row[:w]], path, "vertices").reshape(n, w)
        if vdata.shape[1] < 3:
            raise InputError(f"{path}: a 'v' line has fewer than 3 coordinates")
        vertices = vdata[:, :3]
        if vdata.shape[1] >= 6:  # "v x y z r g b" is a common colour extension
            c = vdata[:, 3:6].copy()
            extras["colors"] = c / 255.0 if c.size and c.max() > 1.0 else c

    _check_faces(faces, n, path, base_hint=False)
    uv = _obj_per_vertex(vt_rows, 2, faces, tri_vt, n, path, "vt")
    if uv is not None:
        extras["uv"] = uv
    normals = _obj_per_vertex(vn_rows, 3, faces, tri_vn, n, path, "vn")
    if normals is not None:
        extras["normals"] = normals
    return Mesh(vertices=vertices, faces=faces, name=path.name, extras=extras), text, parsed


def _obj_fast(text: str) -> _ObjParsed | None:
    """Vectorised OBJ parse for the common layout, or None to use the general parser.

    Applies when there are no tabs, inline comments, line continuations,
    indented lines or negative indices, and every face is a triangle with
    the same corner format (``a``, ``a/b``, ``a//c`` or ``a/b/c``).
    """
    if "\t" in text or "\\" in text:
        return None
    lines = text.splitlines()
    if any(ln[:1].isspace() for ln in lines):
        return None
    v_rows = [ln[2:] for ln in lines if ln.startswith("v ")]
    vt_rows = [ln[3:] for ln in lines if ln.startswith("vt ")]
    vn_rows = [ln[3:] for ln in lines if ln.startswith("vn ")]
    f_rows = [ln[2:] for ln in lines if ln.startswith("f ")]
    n_geom = sum(1 for ln in lines if ln[:1] in ("v", "f"))
    if n_geom != len(v_rows) + len(vt_rows) + len(vn_rows) + len(f_rows):
        return None  # other 'v'/'f'-keyword lines (vp, fo, ...) or odd spacing
    if "#" in text and any("#" in ln for ln in lines if not ln.startswith("#")):
        return None  # inline comments
    m = len(f_rows)
    empty = np.full((m, 3), -1, dtype=np.int64)
    if m == 0:
        return v_rows, vt_rows, vn_rows, np.zeros((0, 3), np.int64), empty, empty
    ftext = "\n".join(f_rows)
    if "-" in ftext:
        return None
    corner = f_rows[0].split()[0]
    fields = corner.split("/")
    if len(fields) > 3:
        return None
    present = [bool(x) for x in fields]  # which of v / vt / vn each corner carries
    if not present[0]:
        return None
    n_slash, n_num = len(fields) - 1, sum(present)
    if ftext.count("/") != 3 * m * n_slash:
        return None
    if n_slash and n_num < len(fields) and ftext.count("//") != 3 * m:
        return None
    if not np.all(_token_counts(ftext, m) == 3):
        return None
    nums = _fromstring(ftext.replace("/", " "), np.int64)
    if nums is None or nums.size != 3 * m * n_num:
        return None
    if nums.min() < 1:
        return None  # index 0: let the general parser name the line
    nums = nums.reshape(m, 3, n_num) - 1
    cols = iter(range(n_num))
    attr = [nums[:, :, next(cols)] if p else empty for p in present] + [empty] * (3 - len(fields))
    return v_rows, vt_rows, vn_rows, attr[0], attr[1], attr[2]


def _obj_general(text: str, path: Path) -> _ObjParsed:
    """Line-by-line OBJ parse: any layout, negative (relative) indices, polygons."""
    v_rows: list[str] = []
    vt_rows: list[str] = []
    vn_rows: list[str] = []
    polys: list[list[int]] = []
    poly_vt: list[list[int]] = []
    poly_vn: list[list[int]] = []

    def resolve(tok: str, count: int, lineno: int) -> int:
        i = int(tok)
        if i > 0:
            return i - 1
        if i < 0:
            return count + i  # negative = relative to the elements read so far
        raise InputError(f"{path}:{lineno}: OBJ index 0 is invalid (OBJ indices are 1-based)")

    for lineno, raw in enumerate(text.replace("\\\n", " ").splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split(None, 1)
        key, rest = parts[0], parts[1] if len(parts) > 1 else ""
        if key == "v":
            v_rows.append(rest)
        elif key == "vt":
            vt_rows.append(rest)
        elif key == "vn":
            vn_rows.append(rest)
        elif key == "f":
            corners = rest.split()
            if len(corners) < 3:
                raise InputError(f"{path}:{lineno}: face with fewer than 3 vertices")
            pv, pt, pn = [], [], []
            try:
                for c in corners:
                    fields = c.split("/")
                    pv.append(resolve(fields[0], len(v_rows), lineno))
                    if len(fields) > 1 and fields[1]:
                        pt.append(resolve(fields[1], len(vt_rows), lineno))
                    if len(fields) > 2 and fields[2]:
                        pn.append(resolve(fields[2], len(vn_rows), lineno))
            except InputError:
                raise
            except ValueError:
                raise InputError(f"{path}:{lineno}: malformed face {line!r}") from None
            polys.append(pv)
            # A face whose corners do not all carry the attribute contributes none.
            poly_vt.append(pt if len(pt) == len(pv) else [-1] * len(pv))
            poly_vn.append(pn if len(pn) == len(pv) else [-1] * len(pv))
        # g, o, s, usemtl, mtllib, l, p, ...: not geometry we keep.
    faces = _fan(polys)
    return v_rows, vt_rows, vn_rows, faces, _fan(poly_vt).reshape(-1, 3), _fan(poly_vn).reshape(-1, 3)


def _obj_attribute_table(rows: list[str], width: int, path: Path, what: str) -> np.ndarray:
    """The first ``width`` values of each ``vt`` / ``vn`` row, (len(rows), width) float64."""
    table = _uniform_block(rows, np.float64)
    if table is None or table.shape[1] < width:
        try:
            table = np.array([r.split()[:width] for r in rows], dtype=np.float64)
        except ValueError:
            raise InputError(f"{path}: malformed '{what}' line") from None
        if table.ndim != 2 or table.shape[1] != width:
            raise InputError(f"{path}: a '{what}' line has fewer than {width} values")
    return table[:, :width]


def _obj_per_vertex(rows: list[str], width: int, faces: np.ndarray, tri_attr: np.ndarray,
                    n: int, path: Path, what: str) -> np.ndarray | None:
    """Per-vertex vt/vn from an OBJ, or None when it cannot be per-vertex.

    Args:
        rows: the ``vt`` / ``vn`` lines' values, in file order.
        faces, tri_attr: (T, 3) vertex and attribute index per triangle corner
            (-1 = the corner has no such attribute).

    Rules: without face references, take the rows in order when there is one
    per vertex; with references, a vertex takes the row its face corners use
    provided they all agree (vertices that no face references get NaN). Seams
    (one vertex, several different values) cannot be per-vertex -> None.
    """
    if not rows or n == 0:
        return None
    table = _obj_attribute_table(rows, width, path, what)
    has = tri_attr >= 0
    if not has.any():
        return table.copy() if len(table) == n else None
    vi, ai = faces[has], tri_attr[has]
    if ai.min() < 0 or ai.max() >= len(table):
        raise InputError(f"{path}: face '{what}' indices out of range (there are {len(table)})")
    assign = np.full(n, -1, dtype=np.int64)
    assign[vi] = ai
    if np.any(assign[vi] != ai):
        # Same vertex, different index: fine only if the values are equal.
        if not np.array_equal(table[assign[vi]], table[ai]):
            return None
    out = np.full((n, width), np.nan)
    ok = assign >= 0
    out[ok] = table[assign[ok]]
    return out


# ---- Textures (UVs, MTL, images) ------------------------------------------ #

#: map_Kd options and how many values each takes (the MTL spec's list); -s and -o change the UVs.
_MAP_OPTIONS = {"-blendu": 1, "-blendv": 1, "-bm": 1, "-boost": 1, "-cc": 1, "-clamp": 1, "-imfchan": 1,
                "-mm": 2, "-o": 3, "-s": 3, "-t": 3, "-texres": 1, "-type": 1}


def read_textured_mesh(path: PathLike) -> tuple[Mesh, MeshTexture | None]:
    """A mesh (exactly as :func:`read_mesh` reads it) and its texture, when the file has one.

    OBJ: per-corner ``vt`` indices (seams kept: one ``v`` per position, several
    UVs), ``mtllib`` / ``usemtl`` and the material's ``map_Kd`` image (its
    ``-s`` / ``-o`` options applied to the UVs). PLY: per-corner ``texcoord``
    face lists or per-vertex ``u v`` / ``s t``, and the ``comment TextureFile``
    image (MeshLab's convention). Other formats and files without UVs give
    ``None``. Image paths are relative to the file that names them.

    Raises:
        InputError: one line: a missing MTL or image file, a bad MTL or image,
            UV indices out of range, several texture images (one is supported:
            bake them into one atlas first).
    """
    path = _require_file(path)
    ext = path.suffix.lower()
    if ext == ".obj":
        mesh, text, parsed = _read_obj_parsed(path)
        _check_faces(mesh.faces, mesh.n_vertices, path, base_hint=False)
        return mesh, _obj_texture(path, text, parsed)
    if ext == ".ply":
        mesh, elements, header = _read_ply_parsed(path)
        _check_faces(mesh.faces, mesh.n_vertices, path)
        return mesh, _ply_texture(path, mesh, elements, header)
    return read_mesh(path), None


def _obj_texture(path: Path, text: str, parsed: _ObjParsed) -> MeshTexture | None:
    _, vt_rows, _, faces, tri_vt, _ = parsed
    if not vt_rows or not len(faces) or not (tri_vt >= 0).any():
        return None
    table = _obj_uv_table(path, vt_rows, tri_vt)
    missing = int((tri_vt < 0).any(axis=1).sum())
    if missing:
        warnings.warn(f"{path}: {missing} of {len(faces)} faces have no UVs (vt); the texture is ignored",
                      stacklevel=3)
        return None
    face_uv = table[tri_vt]
    used = _obj_face_materials(text, len(faces))
    images = _obj_material_images(path, text)
    if not used and len(images) == 1:  # no usemtl: viewers take the library's only textured material
        used = list(images)
    textured = sorted({images[m][0] for m in used if m in images})
    if not textured:
        return MeshTexture(face_uv=face_uv)
    if len(textured) > 1:
        raise InputError(f"{path}: its materials use {len(textured)} texture images "
                         f"({', '.join(p.name for p in textured)}); one is supported: bake them into one atlas")
    name = next(m for m in used if m in images and images[m][0] == textured[0])
    image_path, scale, offset = images[name]
    return MeshTexture(face_uv=face_uv * scale + offset, image=read_image(image_path), image_path=str(image_path))


def read_obj_materials(path: PathLike) -> tuple[Mesh, np.ndarray, np.ndarray, list[tuple[str, Path | None]]]:
    """An OBJ with several textured materials, as :func:`write_textured_obj` writes it.

    Returns:
        The mesh, its (m, 3, 2) per-corner UVs, the (m,) index of each face's
        material (-1 before any ``usemtl``) and the materials' (name, image
        path or None) in order of first use.

    Raises:
        InputError: as :func:`read_textured_mesh`, or faces without UVs.
    """
    path = _require_file(path)
    mesh, text, parsed = _read_obj_parsed(path)
    _, vt_rows, _, faces, tri_vt, _ = parsed
    if not vt_rows or (tri_vt < 0).any():
        raise InputError(f"{path}: some faces have no UVs (vt)")
    table = _obj_uv_table(path, vt_rows, tri_vt)
    images = _obj_material_images(path, text)
    names: list[str] = []
    material = []
    current = -1
    for line in text.splitlines():
        tokens = line.split()
        if not tokens:
            continue
        if tokens[0] == "usemtl" and len(tokens) > 1:
            name = line.split(None, 1)[1].strip()
            if name not in names:
                names.append(name)
            current = names.index(name)
        elif tokens[0] == "f":
            material.extend([current] * max(len(tokens) - 3, 0))  # a polygon fans into corners - 2 triangles
    if len(material) != mesh.n_faces:
        raise InputError(f"{path}: {len(material)} face materials for {mesh.n_faces} triangles")
    return (mesh, table[tri_vt], np.asarray(material, dtype=np.int64),
            [(n, images[n][0] if n in images else None) for n in names])


def _obj_uv_table(path: Path, vt_rows: list[str], tri_vt: np.ndarray) -> np.ndarray:
    """The ``vt`` rows as (k, 2), checked against the corners' UV indices."""
    table = _obj_attribute_table(vt_rows, 2, path, "vt")
    if tri_vt.max() >= len(table):
        raise InputError(f"{path}: a face uses UV (vt) {int(tri_vt.max()) + 1} but there are {len(table)}")
    return table


def _obj_material_images(path: Path, text: str) -> dict[str, tuple[Path, np.ndarray, np.ndarray]]:
    """Every ``mtllib``'s textured materials (the first library naming a material wins)."""
    images: dict[str, tuple[Path, np.ndarray, np.ndarray]] = {}
    for lib in re.findall(r"^[ \t]*mtllib[ \t]+(.+?)[ \t]*$", text, flags=re.M):
        for name, entry in _read_mtl(path.parent / lib, path).items():
            images.setdefault(name, entry)
    return images


def _obj_face_materials(text: str, n_triangles: int) -> list[str]:
    """The ``usemtl`` names the file's faces use (in order of first use)."""
    names = re.findall(r"^[ \t]*usemtl[ \t]+(.+?)[ \t]*$", text, flags=re.M)
    return list(dict.fromkeys(names)) if n_triangles else []


def _read_mtl(mtl_path: Path, obj_path: Path) -> dict[str, tuple[Path, np.ndarray, np.ndarray]]:
    """Material name -> (diffuse image path, UV scale (2,), UV offset (2,)) for the materials with a map_Kd."""
    if not mtl_path.is_file():
        raise InputError(f"{obj_path}: its material library {mtl_path} does not exist")
    out: dict[str, tuple[Path, np.ndarray, np.ndarray]] = {}
    current = None
    for lineno, raw in enumerate(_read_text(mtl_path).splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        key, _, rest = line.partition(" ")
        key, rest = key.lower(), rest.strip()
        if key == "newmtl":
            if not rest:
                raise InputError(f"{mtl_path}:{lineno}: 'newmtl' without a name")
            current = rest
        elif key == "map_kd":
            if current is None:
                raise InputError(f"{mtl_path}:{lineno}: 'map_Kd' before any 'newmtl'")
            out[current] = _map_kd(rest, mtl_path, lineno)
    return out


def _map_kd(rest: str, mtl_path: Path, lineno: int) -> tuple[Path, np.ndarray, np.ndarray]:
    tokens = rest.split()
    scale, offset = np.ones(2), np.zeros(2)
    i = 0
    while i < len(tokens) and tokens[i].lower() in _MAP_OPTIONS:
        option = tokens[i].lower()
        values = []
        i += 1
        while len(values) < _MAP_OPTIONS[option] and i < len(tokens) and _is_float(tokens[i]):
            values.append(float(tokens[i]))
            i += 1
        if option in ("-blendu", "-blendv", "-cc", "-clamp", "-imfchan", "-type"):
            i += 0 if values else 1  # a word argument (on/off, r/g/b, sphere...)
        if option in ("-s", "-o") and values:
            (scale if option == "-s" else offset)[:len(values[:2])] = values[:2]
    name = " ".join(tokens[i:])
    if not name:
        raise InputError(f"{mtl_path}:{lineno}: 'map_Kd' without an image file name")
    image = mtl_path.parent / name.replace("\\", "/")
    if not image.is_file():
        raise InputError(f"{mtl_path}:{lineno}: texture image {image} does not exist")
    return image, scale, offset


def _is_float(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _ply_texture(path: Path, mesh: Mesh, elements: dict[str, dict], header: bytes) -> MeshTexture | None:
    face = elements.get("face", {})
    corner = next((face[k] for k in ("texcoord", "texcoords", "tex_coords") if k in face), None)
    if corner is not None and mesh.n_faces:
        face_uv = _fan_corner_uvs(corner, path)
        if len(face_uv) != mesh.n_faces:
            raise InputError(f"{path}: {len(face_uv)} per-corner texcoord triangles for {mesh.n_faces} faces")
    elif "uv" in mesh.extras and mesh.n_faces:
        face_uv = np.asarray(mesh.extras["uv"], dtype=np.float64)[mesh.faces]
    else:
        return None
    if not np.isfinite(face_uv).all():
        raise InputError(f"{path}: texture coordinates hold NaN or infinite values")
    names = re.findall(rb"^comment[ \t]+TextureFile[ \t]+(.+?)[ \t]*\r?$", header, flags=re.M)
    if not names:
        return MeshTexture(face_uv=face_uv)
    if len(set(names)) > 1:
        raise InputError(f"{path}: it names {len(set(names))} texture files; one is supported: bake them into one")
    image = path.parent / names[0].decode("utf-8", "replace")
    if not image.is_file():
        raise InputError(f"{path}: texture image {image} does not exist")
    return MeshTexture(face_uv=face_uv, image=read_image(image), image_path=str(image))


def _fan_corner_uvs(rows: Any, path: Path) -> np.ndarray:
    """Per-polygon (u, v) lists fan-triangulated like the faces -> (m, 3, 2)."""
    if isinstance(rows, np.ndarray) and rows.ndim == 2 and rows.shape[1] == 6:
        return rows.astype(np.float64).reshape(-1, 3, 2)
    tris = []
    for i, row in enumerate(rows.tolist() if isinstance(rows, np.ndarray) else rows):
        if len(row) < 6 or len(row) % 2:
            raise InputError(f"{path}: face {i} has {len(row)} texcoord values (need 2 per corner)")
        uv = np.asarray(row, dtype=np.float64).reshape(-1, 2)
        tris.extend((uv[0], uv[j], uv[j + 1]) for j in range(1, len(uv) - 1))
    return np.asarray(tris, dtype=np.float64).reshape(-1, 3, 2)


def read_image(path: PathLike) -> np.ndarray:
    """An image file as (H, W, C) uint8, C = 3 (RGB) or 4 (RGBA), row 0 at the top (pillow).

    Raises:
        InputError: missing or unreadable file.
    """
    from PIL import Image, UnidentifiedImageError

    path = _require_file(path)
    try:
        with Image.open(path) as img:
            img.load()
            mode = "RGBA" if ("A" in img.getbands() or "transparency" in img.info) else "RGB"
            return np.asarray(img.convert(mode), dtype=np.uint8).copy()
    except (UnidentifiedImageError, OSError, ValueError) as exc:
        raise InputError(f"{path}: not a readable image ({exc})") from None


def write_png(path: PathLike, image: np.ndarray) -> None:
    """Write an (H, W, 3 or 4) uint8 image (or (H, W) grey / bool mask) as PNG, atomically (pillow)."""
    data = png_bytes(image)
    with atomic_write(path, "wb") as fh:
        fh.write(data)


def png_bytes(image: np.ndarray) -> bytes:
    """An (H, W, 3 or 4) uint8 image (or (H, W) grey / bool mask) encoded as PNG (pillow)."""
    import io as _io

    from PIL import Image

    arr = np.asarray(image)
    if arr.dtype == bool:
        arr = arr.astype(np.uint8) * 255
    if arr.dtype != np.uint8 or arr.ndim not in (2, 3) or (arr.ndim == 3 and arr.shape[2] not in (3, 4)):
        raise ValueError(f"write_png needs (H, W), (H, W, 3) or (H, W, 4) uint8, got {arr.dtype} {arr.shape}")
    buffer = _io.BytesIO()
    Image.fromarray(arr).save(buffer, format="PNG")
    return buffer.getvalue()


def write_textured_obj(path: PathLike, mesh: Mesh, face_uv: np.ndarray, face_material: np.ndarray,
                       materials: list[tuple[str, str]]) -> None:
    """An OBJ with per-corner UVs and its MTL (``path`` with ``.mtl``), both atomically, MTL first.

    Args:
        path: the ``.obj`` file.
        mesh: the vertices and faces, written in their order (``v`` line i = vertex i).
        face_uv: (m, 3, 2) float UV of each corner.
        face_material: (m,) int index into ``materials`` of each face.
        materials: (material name, image file name relative to the OBJ) pairs.
            The images themselves are written by the caller, before this.
    """
    path = Path(path)
    face_uv = np.asarray(face_uv, dtype=np.float64)
    if face_uv.shape != (mesh.n_faces, 3, 2):
        raise ValueError(f"face_uv must be ({mesh.n_faces}, 3, 2), got {face_uv.shape}")
    mtl = path.with_suffix(".mtl")
    with atomic_write(mtl, "w") as f:
        f.write("# written by scanmatch\n")
        for name, image in materials:
            f.write(f"newmtl {name}\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nillum 1\nmap_Kd {image}\n\n")
    corners = np.arange(3 * mesh.n_faces).reshape(-1, 3) + 1
    with atomic_write(path, "w") as f:
        f.write(f"# written by scanmatch\nmtllib {mtl.name}\n")
        f.write("".join(f"v {r}\n" for r in _fmt_rows(mesh.vertices)))
        f.write("".join(f"vt {u:.7f} {v:.7f}\n" for u, v in face_uv.reshape(-1, 2).tolist()))
        # Faces keep the mesh's order (face i of mesh.ply is face i here); a material line
        # starts every run of faces with the same material.
        face_material = np.asarray(face_material, dtype=np.int64)
        starts = np.flatnonzero(np.diff(face_material, prepend=-1) != 0).tolist() + [mesh.n_faces]
        for begin, end in zip(starts[:-1], starts[1:]):
            f.write(f"usemtl {materials[int(face_material[begin])][0]}\n")
            f.write("".join(f"f {a}/{d} {b}/{e} {c}/{g}\n" for (a, b, c), (d, e, g)
                            in zip((mesh.faces[begin:end] + 1).tolist(), corners[begin:end].tolist())))


# ---- XYZ / PTS ------------------------------------------------------------ #

def _read_xyz(path: Path) -> Mesh:
    """Whitespace columns ``x y z [nx ny nz]``; PTS may start with a count line.

    Column layouts: 3 = xyz, 4 = xyz + intensity (ignored), 6 = xyz + normals,
    7 (PTS convention) = xyz + intensity + rgb 0..255; other widths keep xyz.
    """
    lines = _strip_comments(_read_text(path))
    expected = None
    if lines and len(lines[0].split()) == 1:
        try:
            expected = int(lines[0])
        except ValueError:
            raise InputError(f"{path}: malformed point count line {lines[0]!r}") from None
        lines = lines[1:]
        if len(lines) < expected:
            raise InputError(f"{path}: truncated: count line says {expected} points, "
                             f"found {len(lines)}")
        lines = lines[:expected]
    if not lines:
        return Mesh(vertices=np.zeros((0, 3)), faces=np.zeros((0, 3)), name=path.name)
    data = _uniform_block(lines, np.float64)
    if data is None:
        tok = [ln.split() for ln in lines]
        widths = {len(t) for t in tok}
        if len(widths) != 1:
            raise InputError(f"{path}: rows have different column counts {sorted(widths)}")
        data = _floats([t for row in tok for t in row], path, "points").reshape(len(tok), -1)
    w = data.shape[1]
    if w < 3:
        raise InputError(f"{path}: rows have {w} columns, need at least x y z")
    extras: dict[str, np.ndarray] = {}
    if w == 6:
        extras["normals"] = data[:, 3:6].copy()
    elif w == 7:
        extras["colors"] = data[:, 4:7] / 255.0
    return Mesh(vertices=data[:, :3], faces=np.zeros((0, 3)), name=path.name, extras=extras)


# --------------------------------------------------------------------------- #
# Writing meshes
# --------------------------------------------------------------------------- #

def write_mesh(path: PathLike, mesh: Mesh, colors: np.ndarray | None = None, *,
               binary: bool = True, ply_float: str = "double") -> None:
    """Write ``mesh`` atomically; the format follows the extension.

    Args:
        path: ``.off``, ``.ply``, ``.obj`` or ``.xyz``.
        mesh: the mesh; ``extras`` normals / colors / uv are written where the
            format has a place for them (PLY: all three; OBJ: all three, colours
            as the common ``v x y z r g b`` extension; OFF: colours as COFF;
            XYZ: normals).
        colors: optional (n, 3) override for per-vertex colours, float in
            [0, 1] or uint8.
        binary: PLY only: binary little endian (default) or ascii.
        ply_float: PLY only: ``"double"`` (default, exact) or ``"float"``.

    Raises:
        InputError: unknown extension, bad colour shape, missing directory.
    """
    path = Path(path)
    ext = path.suffix.lower()
    n = mesh.n_vertices
    extras = dict(mesh.extras)
    if colors is not None:
        extras["colors"] = colors
    if "colors" in extras:
        extras["colors"] = _colors_to_uint8(extras["colors"], n, path)
    for key, width in (("normals", 3), ("uv", 2)):
        if key in extras and np.shape(extras[key]) != (n, width):
            raise InputError(f"{path}: mesh.extras[{key!r}] must be ({n}, {width}), "
                             f"got {np.shape(extras[key])}")
    if ext == ".off":
        _write_off(path, mesh, extras)
    elif ext == ".ply":
        if ply_float not in ("double", "float"):
            raise ValueError(f"ply_float must be 'double' or 'float', got {ply_float!r}")
        _write_ply(path, mesh, extras, binary, ply_float)
    elif ext == ".obj":
        _write_obj(path, mesh, extras)
    elif ext == ".xyz":
        _write_xyz(path, mesh, extras)
    else:
        raise InputError(f"{path}: cannot write extension {ext!r} (use .off, .ply, .obj or .xyz)")


def _write_off(path: Path, mesh: Mesh, extras: dict) -> None:
    rows = _fmt_rows(mesh.vertices)
    header = "OFF"
    if "colors" in extras:
        header = "COFF"
        rows = [f"{r} {c[0]} {c[1]} {c[2]} 255" for r, c in zip(rows, extras["colors"].tolist())]
    with atomic_write(path, "w") as f:
        f.write(f"{header}\n{mesh.n_vertices} {mesh.n_faces} 0\n")
        if rows:
            f.write("\n".join(rows) + "\n")
        if mesh.n_faces:
            f.write("\n".join(f"3 {a} {b} {c}" for a, b, c in mesh.faces.tolist()) + "\n")


def _write_ply(path: Path, mesh: Mesh, extras: dict, binary: bool, ply_float: str) -> None:
    ftype = "f8" if ply_float == "double" else "f4"
    cols: list[tuple[str, str, np.ndarray]] = []
    for j, c in enumerate("xyz"):
        cols.append((c, ftype, mesh.vertices[:, j]))
    if "normals" in extras:
        nrm = np.asarray(extras["normals"], dtype=np.float64)
        for j, c in enumerate(("nx", "ny", "nz")):
            cols.append((c, ftype, nrm[:, j]))
    if "colors" in extras:
        for j, c in enumerate(("red", "green", "blue")):
            cols.append((c, "u1", extras["colors"][:, j]))
    if "uv" in extras:
        uv = np.asarray(extras["uv"], dtype=np.float64)
        for j, c in enumerate(("s", "t")):
            cols.append((c, ftype, uv[:, j]))
    names = {"f8": "double", "f4": "float", "u1": "uchar"}
    lines = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0",
             "comment written by scanmatch", f"element vertex {mesh.n_vertices}"]
    lines += [f"property {names[t]} {c}" for c, t, _ in cols]
    if mesh.n_faces:
        lines += [f"element face {mesh.n_faces}", "property list uchar int vertex_indices"]
    header = ("\n".join(lines) + "\nend_header\n").encode("ascii")

    with atomic_write(path, "wb") as f:
        f.write(header)
        if binary:
            vdt = np.dtype([(c, "<" + t) for c, t, _ in cols])
            varr = np.empty(mesh.n_vertices, dtype=vdt)
            for c, _, a in cols:
                varr[c] = a
            f.write(varr.tobytes())
            if mesh.n_faces:
                fdt = np.dtype([("n", "u1"), ("i", "<i4", (3,))])
                farr = np.empty(mesh.n_faces, dtype=fdt)
                farr["n"] = 3
                farr["i"] = mesh.faces
                f.write(farr.tobytes())
        else:
            per_col = []
            for _, t, a in cols:
                if t == "u1":
                    per_col.append([str(int(x)) for x in a.tolist()])
                elif t == "f4":
                    per_col.append([repr(float(x)) for x in a.astype(np.float32).tolist()])
                else:
                    per_col.append([repr(x) for x in np.asarray(a, np.float64).tolist()])
            body = "\n".join(" ".join(r) for r in zip(*per_col))
            if body:
                f.write((body + "\n").encode("ascii"))
            if mesh.n_faces:
                f.write(("\n".join(f"3 {a} {b} {c}" for a, b, c in mesh.faces.tolist())
                         + "\n").encode("ascii"))


def _write_obj(path: Path, mesh: Mesh, extras: dict) -> None:
    rows = _fmt_rows(mesh.vertices)
    if "colors" in extras:
        rows = [f"{r} {' '.join(map(repr, c))}"
                for r, c in zip(rows, (extras["colors"] / 255.0).tolist())]
    has_uv, has_n = "uv" in extras, "normals" in extras
    with atomic_write(path, "w") as f:
        f.write("# written by scanmatch\n")
        if rows:
            f.write("".join(f"v {r}\n" for r in rows))
        if has_uv:
            f.write("".join(f"vt {r}\n" for r in _fmt_rows(extras["uv"])))
        if has_n:
            f.write("".join(f"vn {r}\n" for r in _fmt_rows(extras["normals"])))
        # Attribute index = vertex index, so per-vertex data survive exactly.
        if has_uv and has_n:
            corner = "{0}/{0}/{0}"
        elif has_uv:
            corner = "{0}/{0}"
        elif has_n:
            corner = "{0}//{0}"
        else:
            corner = "{0}"
        tpl = f"f {corner} {corner.replace('0', '1')} {corner.replace('0', '2')}\n"
        f.write("".join(tpl.format(a, b, c) for a, b, c in (mesh.faces + 1).tolist()))


def _write_xyz(path: Path, mesh: Mesh, extras: dict) -> None:
    data = mesh.vertices
    if "normals" in extras:
        data = np.hstack([data, np.asarray(extras["normals"], np.float64)])
    with atomic_write(path, "w") as f:
        rows = _fmt_rows(data)
        if rows:
            f.write("\n".join(rows) + "\n")


# --------------------------------------------------------------------------- #
# Ground truth and correspondence files
# --------------------------------------------------------------------------- #

def _read_table(path: PathLike, ncols: int | tuple[int, ...], what: str) -> tuple[Path, np.ndarray]:
    """Whitespace table of numbers -> (rows, k) float64; k must be in ``ncols``."""
    path = _require_file(path)
    allowed = (ncols,) if isinstance(ncols, int) else ncols
    lines = _strip_comments(_read_text(path))
    if not lines:
        return path, np.zeros((0, allowed[0]))
    block = _uniform_block(lines, np.float64)
    if block is not None and block.shape[1] in allowed:
        return path, block
    tok = [ln.split() for ln in lines]
    widths = {len(t) for t in tok}
    if len(widths) != 1 or next(iter(widths)) not in allowed:
        bad = next(i for i, t in enumerate(tok) if len(t) not in allowed or len(t) != len(tok[0]))
        raise InputError(
            f"{path}: {what} rows need {' or '.join(map(str, allowed))} columns; "
            f"row {bad + 1} has {len(tok[bad])}" + (" (truncated file?)" if bad == len(tok) - 1 else ""))
    k = len(tok[0])
    return path, _floats([t for row in tok for t in row], path, what).reshape(len(tok), k)


def _as_index(col: np.ndarray, path: Path, what: str) -> np.ndarray:
    if not np.all(np.isfinite(col)) or not np.all(col == np.round(col)):
        raise InputError(f"{path}: {what} must be integers")
    return col.astype(np.int64)


def read_baryc_gt(path: PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a SHREC'16 ``.baryc_gt`` / ``.baryc_gt_sym`` / ``.corr`` file.

    Each row: 1-based triangle index into the full shape's faces, then 3
    barycentric weights. Rows whose triangle is -1 are unmatched.

    Returns:
        face_index: (p,) int64, 0-based; -1 for unmatched rows.
        bary: (p, 3) float64 weights; NaN on unmatched rows.
    """
    path, t = _read_table(path, 4, "barycentric ground truth")
    face = _as_index(t[:, 0], path, "triangle indices")
    unmatched = face < 0
    if np.any(face[unmatched] != -1) or np.any(face == 0):
        bad = int(face[(face == 0) | (face < -1)][0])
        raise InputError(f"{path}: triangle index {bad} is invalid (1-based, -1 = unmatched)")
    bary = t[:, 1:4].copy()
    bary[unmatched] = np.nan
    return np.where(unmatched, -1, face - 1), bary


_SCAN_GT_HEADER = "# virtual scan ground truth: face (0-based, -1 = outlier) b0 b1 b2\n"


def write_scan_gt(path: PathLike, face: np.ndarray, bary: np.ndarray) -> None:
    """Write a scan's per-point ground truth as ``.gt.txt``, atomically.

    A ``#`` header line, then one row per scan point, in point order: the
    0-based template (or source) face and its 3 barycentric weights;
    outliers are written ``-1 -1 -1 -1``.

    Args:
        face: (p,) int, -1 for outliers.
        bary: (p, 3) float weights (ignored on outlier rows).
    """
    face = np.asarray(face, dtype=np.int64)
    bary = np.where(face[:, None] < 0, -1.0, np.asarray(bary, dtype=np.float64))
    with atomic_write(path, "w") as fh:
        fh.write(_SCAN_GT_HEADER)
        if len(face):
            np.savetxt(fh, np.column_stack([face, bary]), fmt=["%d", "%.17g", "%.17g", "%.17g"])


def read_scan_gt(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a scan ground-truth ``.gt.txt`` file (see :func:`write_scan_gt`).

    Returns:
        face: (p,) int64 0-based source triangles, -1 for outliers.
        bary: (p, 3) float64 barycentric weights; NaN rows for outliers.

    Raises:
        InputError: missing file, wrong column count, non-integer faces.
    """
    path = _require_file(path)
    try:
        rows = [ln.split("#", 1)[0] for ln in path.read_text(encoding="utf-8").splitlines()]
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read ({exc})") from exc
    rows = [r for r in rows if r.strip()]
    if not rows:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 3))
    try:
        table = np.array(" ".join(rows).split(), dtype=np.float64)
    except ValueError:
        raise InputError(f"{path}: ground truth contains non-numeric values") from None
    if table.size != 4 * len(rows):
        widths = [len(r.split()) for r in rows]
        bad = next(i for i, k in enumerate(widths) if k != 4)
        raise InputError(f"{path}: ground-truth rows need 4 columns; data row {bad + 1} has "
                         f"{widths[bad]}")
    table = table.reshape(-1, 4)
    face_f = table[:, 0]
    if not np.all(face_f == np.round(face_f)) or np.any(face_f < -1):
        raise InputError(f"{path}: the first column must hold face indices >= -1")
    face = face_f.astype(np.int64)
    bary = table[:, 1:].copy()
    bary[face < 0] = np.nan
    if not np.all(np.isfinite(bary[face >= 0])):
        raise InputError(f"{path}: barycentric weights of matched points must be finite")
    return face, bary


def read_vts(path: PathLike, n_target: int | None = None) -> np.ndarray:
    """Read a FAUST ``.vts`` file (1-based vertex indices, one per line).

    Args:
        n_target: optional vertex count of the shape the indices point into;
            indices beyond it raise.

    Returns:
        (p,) int64 0-based vertex indices.
    """
    path, t = _read_table(path, 1, "vertex indices")
    idx = _as_index(t[:, 0], path, "vertex indices")
    if idx.size and idx.min() < 1:
        raise InputError(f"{path}: index {int(idx.min())} in a 1-based .vts file "
                         "(wrong index base? the file looks 0-based)")
    if n_target is not None and idx.size and idx.max() > n_target:
        raise InputError(f"{path}: index {int(idx.max())} exceeds the {n_target} target vertices")
    return idx - 1


def read_ref_pairs(path: PathLike) -> np.ndarray:
    """Read a TOPKIDS ``kidXX_ref.txt`` / ``kidXX_sym.txt`` file.

    Rows ``i j``: vertex i of the noisy shape corresponds to vertex j of the
    reference shape, both 1-based. A -1 (or 0-free negative) entry is unmatched.

    Returns:
        (p, 2) int64 0-based pairs; -1 entries stay -1.
    """
    path, t = _read_table(path, 2, "vertex pairs")
    idx = _as_index(t, path, "vertex indices")
    if np.any(idx == 0) or np.any(idx < -1):
        raise InputError(f"{path}: index 0 or below -1 in a 1-based pairs file "
                         "(wrong index base?)")
    return np.where(idx > 0, idx - 1, -1)


def read_map(path: PathLike, n_expected: int | None = None,
             n_target: int | None = None) -> np.ndarray:
    """Read a vertex map: one 0-based target index per line, -1 = unmatched.

    Also reads SHREC-style ``.map`` files of the same layout (integral floats
    such as ``1.2e+01`` are accepted).

    Args:
        n_expected: required number of rows (source vertex count), if known.
        n_target: target vertex count; values must lie in [-1, n_target).

    Returns:
        (p,) int64.
    """
    path, t = _read_table(path, 1, "map")
    idx = _as_index(t[:, 0], path, "map entries")
    if n_expected is not None and len(idx) != n_expected:
        raise InputError(f"{path}: map has {len(idx)} rows, expected {n_expected} "
                         "(one per source vertex)")
    if idx.size:
        lo, hi = int(idx.min()), int(idx.max())
        if lo < -1 or (n_target is not None and hi >= n_target):
            hint = ""
            if n_target is not None and hi == n_target and lo >= 1:
                hint = " (indices look 1-based; this format is 0-based)"
            bound = f"[-1, {n_target})" if n_target is not None else "[-1, inf)"
            raise InputError(f"{path}: map values span [{lo}, {hi}], outside {bound}{hint}")
    return idx


def write_map(path: PathLike, indices: np.ndarray) -> None:
    """Write a vertex map atomically: one 0-based int per line (-1 = unmatched)."""
    idx = np.asarray(indices)
    if idx.ndim != 1 or not np.issubdtype(idx.dtype, np.integer):
        raise InputError(f"{path}: a map must be a (p,) integer array, got {idx.dtype} {idx.shape}")
    with atomic_write(path, "w") as f:
        if idx.size:
            f.write("\n".join(map(str, idx.tolist())) + "\n")


def write_values(path: PathLike, values: np.ndarray, digits: int = 4) -> None:
    """Write a (p,) float array atomically, one value per line, rounded to ``digits`` decimals."""
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim != 1:
        raise InputError(f"{path}: values must be a (p,) array, got shape {arr.shape}")
    with atomic_write(path, "w") as f:
        if arr.size:
            np.savetxt(f, arr, fmt=f"%.{digits}f")


def read_values(path: PathLike, n_expected: int | None = None) -> np.ndarray:
    """Read a file of one float per line (see :func:`write_values`): (p,) float64."""
    path, table = _read_table(path, 1, "values")
    if n_expected is not None and len(table) != n_expected:
        raise InputError(f"{path}: {len(table)} values, expected {n_expected}")
    return table[:, 0]


def write_corr(path: PathLike, face_index: np.ndarray, bary: np.ndarray) -> None:
    """Write a SHREC'16 ``.corr`` file atomically.

    Args:
        face_index: (p,) int 0-based triangle on the full shape; < 0 = unmatched.
        bary: (p, 3) float barycentric weights.

    Rows are ``tri w1 w2 w3`` with a 1-based triangle; unmatched rows are
    ``-1 -1 -1 -1``.
    """
    fi = np.asarray(face_index)
    b = np.asarray(bary, dtype=np.float64)
    if fi.ndim != 1 or b.shape != (len(fi), 3):
        raise InputError(f"{path}: need face_index (p,) and bary (p, 3), got {fi.shape} and {b.shape}")
    lines = []
    for f_, w in zip(fi.tolist(), b.tolist()):
        if f_ < 0:
            lines.append("-1 -1 -1 -1")
        else:
            lines.append(f"{f_ + 1} {w[0]!r} {w[1]!r} {w[2]!r}")
    with atomic_write(path, "w") as f:
        if lines:
            f.write("\n".join(lines) + "\n")


def vertex_map_to_corr(target_faces: np.ndarray,
                       vertex_map: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Express matched target vertices as barycentric points of the target mesh.

    Args:
        target_faces: (m, 3) int target triangles.
        vertex_map: (p,) int target vertex per source vertex; < 0 = unmatched.

    Returns:
        face_index: (p,) int64, the lowest-numbered face incident to the vertex
            (-1 for unmatched).
        bary: (p, 3) float64 with weight 1 on that vertex's corner (zeros for
            unmatched).

    Raises:
        InputError: a mapped vertex is referenced by no face.
    """
    faces = np.asarray(target_faces, dtype=np.int64)
    vm = np.asarray(vertex_map, dtype=np.int64)
    flat = faces.ravel()
    n = int(max(flat.max() + 1 if flat.size else 0, vm.max() + 1 if vm.size else 0))
    first = np.full(n, -1, dtype=np.int64)
    uniq, pos = np.unique(flat, return_index=True)  # first occurrence = lowest face
    first[uniq] = pos
    matched = vm >= 0
    fpos = np.full(len(vm), -1, dtype=np.int64)
    fpos[matched] = first[vm[matched]]
    orphan = matched & (fpos < 0)
    if np.any(orphan):
        raise InputError(f"target vertex {int(vm[orphan][0])} is referenced by no face; "
                         "it cannot be written as a barycentric point")
    face_index = np.where(matched, fpos // 3, -1)
    bary = np.zeros((len(vm), 3))
    rows = np.nonzero(matched)[0]
    bary[rows, fpos[rows] % 3] = 1.0
    return face_index, bary


# --------------------------------------------------------------------------- #
# JSON
# --------------------------------------------------------------------------- #

def _jsonable(obj: Any) -> Any:
    """numpy scalars/arrays and paths -> plain JSON types; NaN/inf -> null."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        x = float(obj)
        return x if math.isfinite(x) else None
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    return obj


def write_json(path: PathLike, obj: Any) -> None:
    """Write ``obj`` as indented JSON, atomically.

    numpy arrays and scalars become lists and numbers; NaN and infinities
    become ``null`` so the file is strict JSON.
    """
    text = json.dumps(_jsonable(obj), indent=2, allow_nan=False)
    with atomic_write(path, "w") as f:
        f.write(text + "\n")


def write_npz(path: PathLike, arrays: dict[str, np.ndarray]) -> None:
    """Write named arrays as an uncompressed ``.npz``, atomically (readable with ``np.load``).

    Arrays may be memory maps: they are written in chunks, not loaded whole.
    """
    with atomic_write(path, "wb") as fh:
        np.savez(fh, **arrays)
