"""scanmatch: dense partial correspondence of 3D scans to a template.

Fully Spectral Partial Shape Matching (Litany et al. 2017) with the mesh
processing around it. The front door, for notebooks and scripts::

    import scanmatch
    template = scanmatch.read_mesh("template.ply")
    scan = scanmatch.read_mesh("scan.ply")            # a point cloud or a mesh
    result = scanmatch.match_scan(scan.vertices, template)
    result.scan_map                                   # template vertex per scan point

Modules, one concept each:

- ``options``: every option and its default (one home), with valid ranges
- ``mesh``: the ``Mesh`` container, validation, areas, normals, topology
- ``io``: every file format (meshes, textures, maps, ground truth), atomic writes
- ``reconstruction``: cleaning, normals, surface reconstruction, remeshing
- ``laplacian``: cotangent / robust Laplacian, eigenbasis, cache
- ``descriptors``: SHOT
- ``solver``: the FSPM MADMM solver on the Stiefel manifold
- ``correspondence``: point-wise map recovery, refinement, mirror handling
- ``evaluation``: geodesic errors (Princeton protocol), texture fidelity
- ``texture``: UV atlases, textures through the map (seams baked), scanner colours on the template
- ``matching``: the end-to-end matcher gluing the above
- ``mirrors``: the match's last steps: mirror handling, then the assessment
- ``parallel``: side jobs in a forked child (the commands' second core)
- ``config`` / ``pipeline`` / ``export``: the YAML pipeline, its stages, its files
- ``template_cache``: a template prepared once for every scan matched to it
- ``batch`` / ``executors``: batches of scans on local processes or Dask, ``batch.csv``
- ``stage_cache``: the compressed stage cache, its usage and pruning
- ``bench``: the benchmarks; ``cli``: the ``scanmatch`` command
- ``render`` / ``view`` / ``pictures``: contact sheets and tracking videos as image arrays, the HTML viewer
  page, and the readers and writers of both

Names are imported on first use, so ``import scanmatch`` (and
``scanmatch --version``) does not load numpy, scipy or Open3D.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

#: Public name -> the module that defines it.
_EXPORTS = {
    "Mesh": "mesh",
    "read_mesh": "io",
    "write_mesh": "io",
    "read_map": "io",
    "write_map": "io",
    "MatchOptions": "options",
    "match_partial": "matching",
    "MatchResult": "matching",
    "match_scan": "pipeline",
    "ScanMatch": "pipeline",
    "run_pipeline": "pipeline",
    "load_pipeline": "config",
    "PipelineConfig": "config",
    "ScanmatchError": "errors",
    "prepare_template": "template_cache",
    "PreparedTemplate": "template_cache",
    "InputError": "errors",
}

__all__ = ["InputError", "MatchOptions", "MatchResult", "Mesh", "PipelineConfig", "ScanMatch", "ScanmatchError",
           "__version__", "load_pipeline", "match_partial", "match_scan", "read_map", "read_mesh", "run_pipeline",
           "write_map", "write_mesh", "prepare_template", "PreparedTemplate"]

if TYPE_CHECKING:  # for type checkers and IDEs; at run time the names load lazily
    from .config import PipelineConfig, load_pipeline
    from .errors import InputError, ScanmatchError
    from .io import read_map, read_mesh, write_map, write_mesh
    from .matching import MatchResult, match_partial
    from .mesh import Mesh
    from .options import MatchOptions
    from .pipeline import ScanMatch, match_scan, run_pipeline
    from .template_cache import PreparedTemplate, prepare_template


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'scanmatch' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
