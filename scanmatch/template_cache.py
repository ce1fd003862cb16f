"""A template prepared once for every scan matched to it: the one home of that concept.

Matching a scan to a template needs, on the template's side, its eigenbasis,
its SHOT field, the orientation term's operators and (for the mirror test)
its left/right map. None of them depends on the scan, so
:func:`prepare_template` computes them once, keeps them on disk under the
template's content hash and the options they depend on (next to the
eigenbasis cache), and keeps the last few in memory: the workers of a batch,
or the frames of a sequence, each load it once and share the file.
A match given the prepared template (``match_partial(..., prepared_full=)``)
gives the same bits as one that prepares it itself.
"""

from __future__ import annotations

import functools
import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .laplacian import Eigenbasis, default_cache_dir, mesh_hash
from .matching import (
    PreparedShape,
    common_unit,
    descriptor_radius,
    full_orientation_operators,
    normalised_coefficients,
    prepare_shape,
)
from .mesh import Mesh
from .options import MatchOptions

#: The modules whose code the prepared arrays come from: an edit to any of them makes a new entry.
_SOURCES = ("matching.py", "descriptors.py", "laplacian.py", "orientation.py", "mesh.py", "template_cache.py")
#: Prepared templates kept in memory per process (a batch uses one; a study may alternate a few).
_MEMORY_SLOTS = 4
_memory: dict[str, PreparedTemplate] = {}


@dataclass
class PreparedTemplate:
    """A template ready to be matched to any number of scans.

    Attributes:
        shape: the template as the full shape of a match (eigenbasis, SHOT
            field, canonical positions, orientation operators).
        unit: the common length unit (sqrt of the template's area).
        radius: the SHOT radius in that unit.
        key: the content hash it is stored under.
        seconds: what preparing it cost when it was computed (not loaded).
        loaded: whether it came from the disk cache.
    """

    shape: PreparedShape
    unit: float
    radius: float
    key: str
    seconds: float
    loaded: bool
    figures: dict = field(default_factory=dict)


@functools.cache
def _code_hash() -> str:
    package = Path(__file__).resolve().parent
    h = hashlib.sha1()
    for name in _SOURCES:
        h.update((package / name).read_bytes())
    return h.hexdigest()[:12]


def template_key(mesh: Mesh, options: MatchOptions) -> str:
    """The content hash of a template prepared with ``options`` (only the options it depends on count)."""
    count = min(options.orientation_functions, options.k)
    return mesh_hash(mesh.vertices, mesh.faces, options.k, options.laplacian, options.shot_radius,
                     options.allow_disconnected, count if options.orientation_weight > 0 else 0, _code_hash())


def prepare_template(mesh: Mesh, options: MatchOptions, *,
                     cache_dir: Path | None | bool = None) -> PreparedTemplate:
    """The template's side of every match, computed once and cached by content.

    Args:
        mesh: the template (full shape).
        options: the matcher's options (k, Laplacian, SHOT radius and the
            orientation term's size select the entry).
        cache_dir: the cache folder (default: that of the options'
            eigenbasis cache, ``match.cache_dir``, ``$SCANMATCH_CACHE`` or
            ``~/.cache/scanmatch``; none with ``cache`` off); False: compute,
            store nothing.

    Returns:
        :class:`PreparedTemplate`; pass ``.shape`` as ``prepared_full`` to
        :func:`scanmatch.matching.match_partial`.

    Raises:
        InputError: a template the matcher cannot use (as ``match_partial`` would).
    """
    if cache_dir is None and not options.cache:  # the options' cache setting, as for the eigenbases
        cache_dir = False
    elif cache_dir is None and options.cache_dir:
        cache_dir = Path(options.cache_dir)
    key = template_key(mesh, options)
    prepared = _memory.get(key)
    if prepared is None:
        path = None if cache_dir is False else Path(cache_dir or default_cache_dir()) / "templates" / f"{key}.npz"
        prepared = _load(path, mesh, key) if path is not None else None
        if prepared is None:
            prepared = _compute(mesh, options, key)
            if path is not None:
                _save(path, prepared)
        _memory[key] = prepared
        while len(_memory) > _MEMORY_SLOTS:
            _memory.pop(next(iter(_memory)))
    return prepared


def _compute(mesh: Mesh, options: MatchOptions, key: str) -> PreparedTemplate:
    from threadpoolctl import threadpool_limits

    t0 = time.perf_counter()
    unit = common_unit(mesh)
    radius = descriptor_radius(mesh, options, unit)
    timings: dict[str, float] = {}
    shape = prepare_shape(mesh, options, unit, radius, timings)
    if options.orientation_weight > 0:
        # On one BLAS thread, as in the match: threads would sum in another order (other round-off).
        with threadpool_limits(limits=1, user_api="blas"):
            B, _ = normalised_coefficients(shape)
            full_orientation_operators(shape, B, min(options.orientation_functions, B.shape[1], B.shape[0]))
    return PreparedTemplate(shape, unit, radius, key, time.perf_counter() - t0, loaded=False,
                            figures={key: round(v, 4) for key, v in timings.items()})


def _save(path: Path, prepared: PreparedTemplate) -> None:
    from .io import atomic_write

    shape = prepared.shape
    arrays = {"evals": shape.basis.evals, "evecs": shape.basis.evecs, "mass": shape.basis.mass,
              "descriptors": shape.descriptors, "points": shape.positions}
    for count, (directions, operators) in shape.orientation_operators.items():
        arrays[f"directions_{count}"], arrays[f"operators_{count}"] = directions, operators
    meta = {"unit": prepared.unit, "radius": prepared.radius, "area": shape.area, "seconds": prepared.seconds,
            "figures": prepared.figures}
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_write(path, "wb") as fh:
            np.savez(fh, meta=np.array(json.dumps(meta)), **arrays)
    except OSError:  # a read-only cache folder costs a preparation per process, nothing more
        pass


def _load(path: Path, mesh: Mesh, key: str) -> PreparedTemplate | None:
    t0 = time.perf_counter()
    try:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
            basis = Eigenbasis(data["evals"], data["evecs"], data["mass"])
            operators = {int(name.split("_")[1]): (data[name.replace("operators", "directions")], data[name])
                         for name in data.files if name.startswith("operators_")}
            shape = PreparedShape(mesh, basis, meta["area"], data["descriptors"], points=data["points"],
                                  orientation_operators=operators)
    except (OSError, KeyError, ValueError, TypeError):  # absent or unreadable: prepare again
        return None
    if shape.descriptors.shape[0] != mesh.n_vertices:
        return None
    return PreparedTemplate(shape, meta["unit"], meta["radius"], key, meta["seconds"], loaded=True,
                            figures={**meta["figures"], "load_seconds": round(time.perf_counter() - t0, 4)})
