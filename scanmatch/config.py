"""The pipeline file schema: every key a YAML pipeline may hold, validated.

pydantic gives typed defaults, rejects unknown keys and reports the key path
of any mistake; :func:`load_pipeline` turns that into one readable line.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from .errors import InputError
from .matching import MatchOptions


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid")


class InputsConfig(_Section):
    scan: str | list[str] | None = Field(
        None, description="raw scan file, a glob, a list of files, or @file listing one path per line")
    template: str | None = Field(None, description="template mesh (full shape)")
    scan_ground_truth: str | None = Field(
        None, description="optional per-point ground truth of the scan (`.gt.txt`: template face + barycentric)")
    template_symmetry: str | None = Field(None, description="optional left/right symmetry map of the template")


class CleanConfig(_Section):
    nb_neighbors: int = Field(20, ge=3)
    std_ratio: float = Field(2.0, gt=0)
    radius_factor: float = Field(4.0, gt=0, description="radius outlier search radius in point spacings")
    voxel_factor: float = Field(0.0, ge=0, description="voxel size in point spacings (0 = no downsampling)")
    keep_largest: bool = True


class NormalsConfig(_Section):
    k: int = Field(30, ge=5)
    orient: Literal["outward", "keep"] = "outward"


class ReconstructConfig(_Section):
    method: Literal["poisson", "ball_pivoting"] = "poisson"
    depth: int = Field(8, ge=5, le=12)
    density_quantile: float = Field(0.02, ge=0, lt=1)


class RemeshConfig(_Section):
    target_vertices: int = Field(8000, ge=500)
    method: Literal["isotropic", "decimate"] = "isotropic"


class MatchConfig(_Section):
    """The matcher's options; defaults come from :class:`~scanmatch.matching.MatchOptions` (one home)."""

    k: int = Field(MatchOptions.k, ge=5, le=300)
    laplacian: Literal["cotangent", "robust"] = MatchOptions.laplacian
    rank_rule: Literal["area", "eigenvalues", "full"] = MatchOptions.rank_rule
    rank_cap: float = Field(MatchOptions.rank_cap, gt=0, le=1)
    shot_radius: float | None = Field(MatchOptions.shot_radius, gt=0)
    mu: float = Field(MatchOptions.mu, gt=0)
    max_iter: int = Field(MatchOptions.max_iter, ge=1)
    starts: int = Field(MatchOptions.starts, ge=1)
    coarse_ks: list[Annotated[int, Field(ge=2)]] = Field(list(MatchOptions.coarse_ks),
                                 description="also start every seed from these coarse basis sizes")
    pick: Literal["objective", "consensus"] = Field(
        MatchOptions.pick, description="the winning candidate: lowest eq. 14 objective, or the medoid map "
                                       "(3+ candidates; between 2 the objective decides)")
    agreement: float = Field(MatchOptions.agreement, ge=0,
                             description="objective pick: starts beyond two only if the first two maps differ "
                                         "by more (units of sqrt(full area); 0 = every start)")
    refine_rounds: int = Field(MatchOptions.refine_rounds, ge=0)
    refine_iter: int = Field(MatchOptions.refine_iter, ge=1)
    refine_orientation: bool = Field(MatchOptions.refine_orientation,
                                     description="the orientation term in the refinement rounds too")
    workers: int = Field(MatchOptions.workers, ge=0, le=2,
                         description="processes per match: 2 prepares the shapes and solves the third "
                                     "start on two cores (0 = 2 unless in a batch worker)")
    icp_rounds: int = Field(MatchOptions.icp_rounds, ge=0)
    seed: int = MatchOptions.seed
    orientation_weight: float = Field(MatchOptions.orientation_weight, ge=0,
                                      description="orientation-preserving solver term (0 = off)")
    orientation_functions: int = Field(MatchOptions.orientation_functions, ge=1)
    orientation: Literal["auto", "off"] = Field(
        "auto", description="resolve left/right flips with the template's symmetry map when available")

    @field_validator("orientation", mode="before")
    @classmethod
    def _yaml_off(cls, value: Any) -> Any:
        # YAML 1.1 reads a bare `off` as False.
        return "off" if value is False else value


class ExportConfig(_Section):
    colored_ply: bool = True
    corr: bool = False


class RunConfig(_Section):
    jobs: int = Field(0, ge=0, description="parallel scans in a batch (0 = number of cores)")
    out: str | None = None


class PipelineConfig(_Section):
    name: str = "pipeline"
    inputs: InputsConfig = InputsConfig()
    clean: CleanConfig = CleanConfig()
    normals: NormalsConfig = NormalsConfig()
    reconstruct: ReconstructConfig = ReconstructConfig()
    remesh: RemeshConfig = RemeshConfig()
    match: MatchConfig = MatchConfig()
    export: ExportConfig = ExportConfig()
    run: RunConfig = RunConfig()


def _parse_scalar(text: str) -> Any:
    """A ``--set`` value parsed as YAML (so 3, 0.5, true, [a, b] work)."""
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError:
        return text


def apply_overrides(data: dict, overrides: list[str]) -> dict:
    """Apply ``key.path=value`` overrides to a raw config dict (in place)."""
    for item in overrides:
        if "=" not in item:
            raise InputError(f"--set {item!r}: expected key.path=value")
        key, value = item.split("=", 1)
        parts = [p for p in key.strip().split(".") if p]
        if not parts:
            raise InputError(f"--set {item!r}: empty key")
        node = data
        for part in parts[:-1]:
            child = node.get(part)
            if child is None:
                child = node[part] = {}
            if not isinstance(child, dict):
                raise InputError(f"--set {key}: {part!r} is not a section")
            node = child
        node[parts[-1]] = _parse_scalar(value)
    return data


def _format_error(source: str, exc: ValidationError) -> str:
    err = exc.errors()[0]
    path = ".".join(str(p) for p in err["loc"]) or "(top level)"
    if err["type"] == "extra_forbidden":
        return f"{source}: unknown key '{path}'"
    more = f" (+{len(exc.errors()) - 1} more)" if len(exc.errors()) > 1 else ""
    return f"{source}: key '{path}': {err['msg']}{more}"


def load_pipeline(path: str | Path, overrides: list[str] | None = None) -> PipelineConfig:
    """Read, override and validate a pipeline file; relative input paths are
    resolved against the current directory (as a user typing them expects).

    Raises:
        InputError: missing file, bad YAML, unknown key or wrong value, with
            the file name and key path in one line.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such pipeline file")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" line {mark.line + 1}" if mark else ""
        raise InputError(f"{path}:{where} invalid YAML ({getattr(exc, 'problem', exc)})") from None
    if not isinstance(data, dict):
        raise InputError(f"{path}: a pipeline file must be a mapping of sections, got {type(data).__name__}")
    apply_overrides(data, overrides or [])
    try:
        return PipelineConfig.model_validate(data)
    except ValidationError as exc:
        raise InputError(_format_error(str(path), exc)) from None
