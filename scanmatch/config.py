"""The pipeline file schema: every key a YAML pipeline may hold, validated.

The stage sections are derived from the options dataclasses of
:mod:`scanmatch.options` (the one home of every default); pydantic rejects
unknown keys and reports the key path of any mistake, and
:func:`load_pipeline` turns that into one readable line.
"""

from __future__ import annotations

import functools
import importlib.resources
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    create_model,
    field_validator,
    model_validator,
)

from .errors import InputError
from .options import (
    EXECUTORS,
    PIPELINE_MATCH_DEFAULTS,
    RUN_KEY_HELP,
    CleanOptions,
    ExportOptions,
    MatchOptions,
    NormalsOptions,
    OnScanOptions,
    ReconstructOptions,
    RemeshOptions,
    SequenceOptions,
    check_value,
    defaults,
    option_fields,
)


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid")


#: Length units a pipeline's inputs may declare, in metres.
UNITS = {"m": 1.0, "dm": 0.1, "cm": 0.01, "mm": 0.001, "in": 0.0254, "ft": 0.3048}


class InputsConfig(_Section):
    scan: str | list[str] | None = Field(
        None, description="raw scan file, a glob, a list of files, or @file listing one path per line")
    frames: str | list[str] | None = Field(
        None, description="a sequence's frames (sequence_to_template): a glob (natural sort order: frame2 before "
                          "frame10), a list of files, or @file listing one path per line, in order")
    template: str | None = Field(None, description="template mesh (full shape)")
    scan_ground_truth: str | None = Field(
        None, description="optional per-point ground truth of the scan (`.gt.txt`: template face + barycentric)")
    template_symmetry: str | None = Field(None, description="optional left/right symmetry map of the template")
    detect_symmetry: bool = Field(
        True, description="without template_symmetry, detect the template's left/right map (cached) and use it "
                          "when its quality is high enough")
    scan_faces: Literal["auto", "ignore"] = Field(
        "auto", description="auto: a scan that is already a good surface mesh is repaired and remeshed, not "
                            "rebuilt from its vertices; ignore: always rebuild the surface from the points")
    scan_units: Literal[tuple(UNITS)] | None = Field(  # type: ignore[valid-type]
        None, description="the scan's length unit, when it differs from the template's (with template_units)")
    template_units: Literal[tuple(UNITS)] | None = Field(  # type: ignore[valid-type]
        None, description="the template's length unit (with scan_units: the scan is converted to it)")

    @model_validator(mode="after")
    def _units_come_in_pairs(self) -> InputsConfig:
        if (self.scan_units is None) != (self.template_units is None):
            raise ValueError("inputs.scan_units and inputs.template_units are given together")
        return self

    def scan_scale(self) -> float:
        """The factor that converts scan coordinates to the template's unit (1 without declared units)."""
        if self.scan_units is None or self.template_units is None:
            return 1.0
        return UNITS[self.scan_units] / UNITS[self.template_units]


def _section(options_class: type, overrides: dict[str, Any] | None = None) -> type[BaseModel]:
    """A pipeline section whose keys, defaults and checks are those of an options dataclass.

    Types come from the dataclass' hints (pydantic coerces YAML's 3 to 3.0
    and lists to tuples); ranges and choices are checked by the same
    :func:`~scanmatch.options.check_value` the library and the CLI use, so
    the three accept exactly the same values.
    """
    values = defaults(options_class, overrides)
    fields: dict[str, Any] = {}
    for f, hint in option_fields(options_class):
        meta = f.metadata
        typed = Literal[meta["choices"]] if meta.get("choices") else hint  # choices shown in the schema
        check = AfterValidator(functools.partial(_checked, f.name, meta, hint))
        fields[f.name] = (Annotated[typed, check], Field(values[f.name], description=meta["help"]))
    name = options_class.__name__.replace("Options", "Config")
    return create_model(name, __base__=_Section, __doc__=f"The ``{name}`` section: see "
                        f":class:`scanmatch.options.{options_class.__name__}`.", **fields)


def _checked(name: str, meta: dict, hint: Any, value: Any) -> Any:
    try:
        check_value(name, value, meta, hint)
    except InputError as exc:
        raise ValueError(str(exc)) from None  # pydantic reports ValueErrors with the key path
    return value


CleanConfig = _section(CleanOptions)
NormalsConfig = _section(NormalsOptions)
ReconstructConfig = _section(ReconstructOptions)
RemeshConfig = _section(RemeshOptions)
OnScanConfig = _section(OnScanOptions)
SequenceConfig = _section(SequenceOptions)


#: The match section's keys that are the pipeline's own (mirror handling), not matcher options.
PIPELINE_MATCH_KEYS = ("orientation", "shared_frame", "limb_swaps")


class MatchConfig(_section(MatchOptions, PIPELINE_MATCH_DEFAULTS)):
    """The matcher's options (with the pipeline's own defaults) and the pipeline's mirror handling."""

    orientation: Literal["auto", "off"] = Field(
        "auto", description="resolve left/right flips with the template's symmetry map when available")
    shared_frame: bool = Field(
        False, description="scan and template captured in one frame (same up axis, the subject facing the same "
                           "way): a whole-body turn (front on back) is then undone by the normals; off by default, "
                           "because a hand-held or turntable scan would be judged against the wrong directions")
    limb_swaps: bool = Field(
        True, description="with a template symmetry: also test whether a limb pair (both arms, both legs) lies "
                          "swapped as a whole, each hypothesis refined and judged by geodesic distortion (about two "
                          "more refinements per limb pair the map reaches); off saves that time")

    @field_validator("orientation", mode="before")
    @classmethod
    def _yaml_off(cls, value: Any) -> Any:
        # YAML 1.1 reads a bare `off` as False.
        return "off" if value is False else value

    def matcher_options(self) -> MatchOptions:
        """The :class:`MatchOptions` of this section (without the pipeline's own mirror handling)."""
        return MatchOptions(**self.model_dump(exclude=set(PIPELINE_MATCH_KEYS)))


ExportConfig = _section(ExportOptions)


class RunConfig(_Section):
    jobs: int = Field(0, ge=0, description="parallel scans in a batch (0 = number of cores)")
    out: str | None = None
    executor: Literal[EXECUTORS] = Field("local", description=RUN_KEY_HELP["executor"])  # type: ignore[valid-type]
    scheduler: str | None = Field(None, description=RUN_KEY_HELP["scheduler"])
    cluster: str | None = Field(
        None, description="dask: a cluster class started for the batch and scaled to `jobs` workers, e.g. "
                          "dask_jobqueue.SLURMCluster")
    cluster_options: dict[str, Any] = Field(
        default_factory=dict, description="dask: keyword arguments of run.cluster (or of the LocalCluster)")
    worker_scans: int = Field(20, ge=0, description=RUN_KEY_HELP["worker_scans"])


class PipelineConfig(_Section):
    name: str = "pipeline"
    inputs: InputsConfig = InputsConfig()
    clean: CleanConfig = CleanConfig()
    normals: NormalsConfig = NormalsConfig()
    reconstruct: ReconstructConfig = ReconstructConfig()
    remesh: RemeshConfig = RemeshConfig()
    match: MatchConfig = MatchConfig()
    export: ExportConfig = ExportConfig()
    on_scan: OnScanConfig = OnScanConfig()
    sequence: SequenceConfig = SequenceConfig()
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
    message = err["msg"].removeprefix("Value error, ")
    return f"{source}: key '{path}': {message}{more}"


def shipped_pipelines() -> dict[str, Path]:
    """The pipelines installed with the package, by name (``scan_to_template``: its file)."""
    folder = importlib.resources.files("scanmatch") / "pipelines"
    return {Path(entry.name).stem: Path(str(entry)) for entry in folder.iterdir() if entry.name.endswith(".yaml")}


def resolve_pipeline(spec: str | Path) -> Path:
    """A pipeline file: ``spec`` itself when it is a file, else the shipped pipeline of that name.

    Raises:
        InputError: neither a file nor a shipped pipeline's name.
    """
    path = Path(spec)
    if path.is_file():
        return path
    shipped = shipped_pipelines()
    if str(spec) in shipped:
        return shipped[str(spec)]
    if path.exists():
        raise InputError(f"{path}: not a pipeline file (a directory?)")
    raise InputError(f"{path}: no such pipeline file, nor a shipped pipeline (shipped: {', '.join(sorted(shipped))})")


def load_pipeline(path: str | Path, overrides: list[str] | None = None) -> PipelineConfig:
    """Read, override and validate a pipeline file (or a shipped pipeline, by name); relative
    input paths are resolved against the current directory (as a user typing them expects).

    Raises:
        InputError: missing file, bad YAML, unknown key or wrong value, with
            the file name and key path in one line.
    """
    path = resolve_pipeline(path)
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: not a UTF-8 text file ({exc.reason} at byte {exc.start})") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" line {mark.line + 1}" if mark else ""
        raise InputError(f"{path}:{where} invalid YAML ({getattr(exc, 'problem', exc)})") from None
    if not isinstance(data, dict):
        raise InputError(f"{path}: a pipeline file must be a mapping of sections, got {type(data).__name__}")
    return validate_config(apply_overrides(data, overrides or []), str(path))


def validate_config(data: dict, source: str = "pipeline") -> PipelineConfig:
    """A raw configuration dict validated (``source`` names it in errors).

    Raises:
        InputError: unknown key or wrong value, with the key path, in one line.
    """
    try:
        return PipelineConfig.model_validate(data)
    except ValidationError as exc:
        raise InputError(_format_error(source, exc)) from None
