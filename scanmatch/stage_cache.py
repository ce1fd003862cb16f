"""The stage cache on disk: compact, lossless, measurable and prunable.

A scan's stage outputs (``OUT/.stages/<stage>-<key>.npz``) let a rerun
skip finished work. At the scale of a study they must be small, so:

- the ``load`` and ``normals`` stages are not stored: the scan file holds
  what ``load`` would store, and the normals are read by one stage only
  (``reconstruct``), cost a few seconds to recompute and would be most of
  a scan's cache (three float64 per point, which compress badly); the
  pipeline computes them only when a stage after them has to run;
- every other array is stored losslessly (a cache hit gives the bits a
  recomputation would): integer arrays as differences of neighbours
  (indices into point lists are nearly sorted), floats byte-shuffled (the
  exponent bytes of nearby values repeat), both zlib-compressed.

:func:`cache_usage` and :func:`prune` back the ``scanmatch cache`` commands.
"""

from __future__ import annotations

import json
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

#: Stages whose outputs are recomputed rather than stored (see the module's docstring).
UNSTORED_STAGES = frozenset({"load", "normals"})
#: The stages a finished scan's output files are written from (with them, a rerun recomputes nothing).
FINAL_STAGES = ("clean", "remesh", "match")
#: The files of a finished scan (what prune never touches).
STAGE_DIR = ".stages"
_ZLIB_LEVEL = 6


def _shuffled(a: np.ndarray) -> bytes:
    """The bytes of ``a`` grouped by significance (all first bytes, then all second bytes, ...)."""
    return np.ascontiguousarray(a.reshape(-1).view(np.uint8).reshape(-1, a.dtype.itemsize).T).tobytes()


def _unshuffled(data: bytes, dtype: np.dtype, count: int) -> np.ndarray:
    raw = np.frombuffer(data, dtype=np.uint8).reshape(dtype.itemsize, count).T
    return np.ascontiguousarray(raw).view(dtype).reshape(count)


def encode_arrays(arrays: dict[str, np.ndarray]) -> tuple[dict[str, np.ndarray], dict]:
    """Arrays as compressed byte arrays and the codec of each (lossless; see the module docstring).

    Returns:
        (name -> (b,) uint8 array, name -> [dtype, shape, codec]).
    """
    encoded, codecs = {}, {}
    for name, a in arrays.items():
        a = np.asarray(a)
        flat = np.ascontiguousarray(a).reshape(-1)
        codec = "zlib"
        if a.dtype.kind in "iu" and flat.size:
            steps = np.diff(flat.astype(np.int64), prepend=np.int64(0))
            if np.abs(steps).max() < 2**31:
                payload, codec = _shuffled(steps.astype(np.int32)), "delta32-shuffle-zlib"
            else:
                payload, codec = _shuffled(flat), "shuffle-zlib"
        elif a.dtype.kind == "f" and flat.size:
            payload, codec = _shuffled(flat), "shuffle-zlib"
        else:
            payload = flat.tobytes()
        encoded[name] = np.frombuffer(zlib.compress(payload, _ZLIB_LEVEL), dtype=np.uint8)
        codecs[name] = [a.dtype.str, list(a.shape), codec]
    return encoded, codecs


def decode_arrays(encoded: dict[str, np.ndarray], codecs: dict) -> dict[str, np.ndarray]:
    """The inverse of :func:`encode_arrays`: the original arrays, bit for bit."""
    arrays = {}
    for name, (dtype_str, shape, codec) in codecs.items():
        dtype, count = np.dtype(dtype_str), int(np.prod(shape))
        payload = zlib.decompress(encoded[name].tobytes())
        if codec == "delta32-shuffle-zlib":
            flat = np.cumsum(_unshuffled(payload, np.dtype(np.int32), count), dtype=np.int64).astype(dtype)
        elif codec == "shuffle-zlib":
            flat = _unshuffled(payload, dtype, count)
        else:
            flat = np.frombuffer(payload, dtype=dtype, count=count).copy()
        arrays[name] = flat.reshape(tuple(shape))
    return arrays


def read_entry(path: Path) -> tuple[dict, dict]:
    """(arrays, figures) of one stage file (compressed or, as older runs wrote, plain)."""
    with np.load(path, allow_pickle=False) as data:
        figures = json.loads(str(data["__figures__"]))
        if "__codecs__" in data.files:
            codecs = json.loads(str(data["__codecs__"]))
            return decode_arrays({name: data[name] for name in codecs}, codecs), figures
        return {k: data[k] for k in data.files if k != "__figures__"}, figures


def read_figures(path: Path) -> dict | None:
    """The figures of one stage file without decoding its arrays (None when unreadable)."""
    try:
        with np.load(path, allow_pickle=False) as data:
            return json.loads(str(data["__figures__"]))
    except Exception:  # noqa: BLE001 - unreadable: the caller recomputes
        return None


def write_entry(fh, arrays: dict, figures_json: str) -> None:
    """One stage file into the open binary file ``fh``."""
    encoded, codecs = encode_arrays(arrays)
    np.savez(fh, __figures__=np.array(figures_json), __codecs__=np.array(json.dumps(codecs)), **encoded)


def stage_bytes(out: Path) -> int:
    """Bytes of the stage cache of one scan's output folder."""
    folder = out / STAGE_DIR
    return sum(p.stat().st_size for p in folder.iterdir() if p.is_file()) if folder.is_dir() else 0


@dataclass
class ScanCache:
    """The stage cache of one scan's output folder."""

    out: Path
    files: list[Path]
    bytes: int
    finished: bool  # report.json present


def scan_caches(root: Path) -> Iterator[ScanCache]:
    """Every scan output folder under ``root`` (itself included) that has a stage cache, sorted."""
    for folder in sorted({p.parent for p in root.rglob(STAGE_DIR) if p.is_dir()}):
        files = sorted(p for p in (folder / STAGE_DIR).iterdir() if p.is_file())
        yield ScanCache(folder, files, sum(p.stat().st_size for p in files), (folder / "report.json").is_file())


def cache_usage(root: Path) -> dict:
    """What the stage caches under ``root`` hold: per scan folder and in total, bytes by stage."""
    scans, by_stage = [], {}
    for cache in scan_caches(root):
        stages: dict[str, int] = {}
        for f in cache.files:
            name = f.name.split("-", 1)[0].lstrip(".")
            stages[name] = stages.get(name, 0) + f.stat().st_size
            by_stage[name] = by_stage.get(name, 0) + f.stat().st_size
        scans.append({"out": str(cache.out), "files": len(cache.files), "bytes": cache.bytes,
                      "finished": cache.finished, "stages": stages})
    total = sum(s["bytes"] for s in scans)
    return {"root": str(root), "scans": scans, "total_bytes": total, "by_stage": by_stage,
            "bytes_per_scan": round(total / len(scans)) if scans else 0}


def _final_entries(out: Path) -> set[str]:
    """The stage files a finished scan's outputs come from (named by its report's stage keys)."""
    try:
        report = json.loads((out / "report.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return set()
    stages = report.get("stages", {}) if isinstance(report, dict) else {}
    return {f"{name}-{stages[name]['key']}.npz" for name in FINAL_STAGES
            if isinstance(stages.get(name), dict) and stages[name].get("key")}


def prune(root: Path, keep_final: bool = False, older_than: float | None = None, dry_run: bool = False) -> dict:
    """Delete stage-cache files under ``root``; final outputs (maps, meshes, reports) are never touched.

    Args:
        root: an output folder (a batch's or one scan's).
        keep_final: keep, for each finished scan, the entries its outputs come
            from (:data:`FINAL_STAGES` under its report's keys: a rerun then
            recomputes nothing); delete the rest (intermediate stages,
            entries of earlier options or code, leftovers of killed runs).
        older_than: only files last written before this time (seconds since the epoch).
        dry_run: count, delete nothing.

    Returns:
        {"files": deleted count, "bytes": deleted bytes, "kept_files": count}.
    """
    deleted = kept = freed = 0
    for cache in scan_caches(root):
        keep = _final_entries(cache.out) if keep_final else set()
        for f in cache.files:
            stat = f.stat()
            if f.name in keep or (older_than is not None and stat.st_mtime >= older_than):
                kept += 1
                continue
            if not dry_run:
                f.unlink(missing_ok=True)
            deleted += 1
            freed += stat.st_size
    return {"files": deleted, "bytes": freed, "kept_files": kept}


def parse_date(text: str) -> float:
    """``YYYY-MM-DD`` or an ISO date-time (local time unless it says otherwise) as seconds since the epoch."""
    from datetime import datetime

    from .errors import InputError

    try:
        return datetime.fromisoformat(text).timestamp()
    except ValueError:
        raise InputError(f"--older-than {text!r}: expected a date such as 2026-12-01 or 2026-12-01T18:00") \
            from None
