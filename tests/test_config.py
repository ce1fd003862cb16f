"""Pipeline files and options: one definition of every default, the same checks everywhere."""

import dataclasses
import math
from pathlib import Path

import pytest

from scanmatch import options as opt
from scanmatch.cli import build_parser, main
from scanmatch.config import PIPELINE_MATCH_KEYS, PipelineConfig, load_pipeline, shipped_pipelines, validate_config
from scanmatch.errors import InputError

REPO = Path(__file__).resolve().parents[1]
SECTIONS = {"clean": opt.CleanOptions, "normals": opt.NormalsOptions, "reconstruct": opt.ReconstructOptions,
            "remesh": opt.RemeshOptions, "match": opt.MatchOptions, "on_scan": opt.OnScanOptions,
            "sequence": opt.SequenceOptions}


def _pipeline_defaults(section: str) -> dict:
    return opt.defaults(SECTIONS[section], opt.PIPELINE_MATCH_DEFAULTS if section == "match" else None)


@pytest.mark.parametrize("section", SECTIONS)
def test_schema_defaults_are_the_options_defaults(section):
    schema = getattr(PipelineConfig(), section).model_dump()
    for key in PIPELINE_MATCH_KEYS:  # the pipeline's own mirror-handling keys
        schema.pop(key, None)
    assert schema == _pipeline_defaults(section)


def test_cli_flags_and_defaults_are_the_options_defaults():
    args = build_parser().parse_args(["match", "a.off", "b.off", "--out", "m.map"])
    from scanmatch.cli import _match_options

    assert _match_options(args) == opt.MatchOptions(**opt.defaults(opt.MatchOptions, opt.COMMAND_DEFAULTS))
    # The library itself stays in one process unless asked; the commands may fork.
    assert opt.MatchOptions().workers == 1 and _match_options(args).workers == 0


def test_shipped_pipeline_keeps_the_declared_defaults():
    """The shipped file may show keys, but must not quietly override a declared default."""
    assert set(shipped_pipelines()) == {"scan_to_template", "sequence_to_template"}
    for name in shipped_pipelines():
        cfg = load_pipeline(name)
        for section in SECTIONS:
            values = getattr(cfg, section).model_dump()
            for key in PIPELINE_MATCH_KEYS:
                values.pop(key, None)
            assert values == _pipeline_defaults(section), (name, section)


def _invalid_values(f: dataclasses.Field, hint) -> list:
    """Values just outside a field's range, and NaN for floats."""
    meta, bad = f.metadata, []
    step = 1 if f.type in ("int", "int | None", "tuple[int, ...]") else 1e-6
    for key, delta in (("ge", -step), ("gt", 0), ("le", step), ("lt", 0)):
        if meta.get(key) is not None:
            bad.append(meta[key] + delta)
    if meta.get("choices"):
        bad.append("no-such-choice")
    if "float" in str(f.type):
        bad.append(math.nan)
    return [(value,) if f.type.startswith("tuple") else value for value in bad]


INVALID = [(f.name, value) for f, hint in opt.option_fields(opt.MatchOptions) for value in _invalid_values(f, hint)]


@pytest.mark.parametrize("name, value", INVALID, ids=[f"{n}={v}" for n, v in INVALID])
def test_library_schema_and_cli_reject_the_same_values(name, value, capsys):
    with pytest.raises(InputError, match=name):
        opt.MatchOptions(**{name: value}).validate()
    with pytest.raises(InputError, match=f"match.{name}"):
        validate_config({"match": {name: list(value) if isinstance(value, tuple) else value}})
    field = next(f for f, _ in opt.option_fields(opt.MatchOptions) if f.name == name)
    flag = field.metadata.get("cli") or "--" + name.replace("_", "-")
    flags = [f"{flag}={v}" for v in (value if isinstance(value, tuple) else (value,))]
    # Options are checked before any file is read, so missing files do not mask the error.
    code = main(["match", "missing.off", "missing.off", "--out", "m.map", *flags])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and ("invalid choice" in err or name in err), err


def test_every_option_has_help_and_a_valid_default():
    for cls in SECTIONS.values():
        for f, _ in opt.option_fields(cls):
            assert f.metadata["help"], f"{cls.__name__}.{f.name} has no help text"
        opt.check_options(cls())


def test_set_overrides_any_key(tmp_path):
    cfg = load_pipeline(REPO / "pipelines" / "scan_to_template.yaml",
                        ["inputs.scan=a.ply", "match.k=30", "remesh.target_vertices=5000", "clean.keep_largest=false"])
    assert cfg.inputs.scan == "a.ply" and cfg.match.k == 30
    assert cfg.remesh.target_vertices == 5000 and cfg.clean.keep_largest is False


@pytest.mark.parametrize("text, overrides, message", [
    ("match:\n  kk: 3\n", [], "unknown key 'match.kk'"),
    ("match:\n  k: many\n", [], "key 'match.k'"),
    ("match: [1, 2\n", [], "invalid YAML"),
    ("- a\n- b\n", [], "must be a mapping"),
    ("{}\n", ["nosuch.key=1"], "unknown key 'nosuch'"),
    ("{}\n", ["match.k"], "expected key.path=value"),
    ("reconstruct:\n  method: marching\n", [], "key 'reconstruct.method'"),
    ("match:\n  coarse_ks: [1]\n", [], "key 'match.coarse_ks'"),
])
def test_bad_pipeline_files_name_file_and_key(tmp_path, text, overrides, message):
    path = tmp_path / "p.yaml"
    path.write_text(text)
    with pytest.raises(InputError) as exc:
        load_pipeline(path, overrides)
    assert message in str(exc.value)
    assert (str(path) in str(exc.value)) or "--set" in str(exc.value)
    assert "\n" not in str(exc.value)


def test_missing_pipeline_file():
    with pytest.raises(InputError, match="no such pipeline file"):
        load_pipeline("/nonexistent/p.yaml")


def test_coarse_basis_sizes_from_file_and_override():
    cfg = load_pipeline(REPO / "pipelines" / "scan_to_template.yaml")
    assert cfg.match.coarse_ks == (30,)
    assert load_pipeline("scan_to_template", ["match.coarse_ks=[]"]).match.coarse_ks == ()


def test_yaml_off_means_off(tmp_path):
    # YAML 1.1 reads a bare `off` as False; the schema takes it as the word.
    cfg = load_pipeline(REPO / "pipelines" / "scan_to_template.yaml", ["match.orientation=off"])
    assert cfg.match.orientation == "off"


def test_non_utf8_pipeline_file_is_a_one_line_error(tmp_path):
    path = tmp_path / "p.yaml"
    path.write_bytes(b"name: \xff\xfe\n")
    with pytest.raises(InputError, match="not a UTF-8 text file"):
        load_pipeline(path)
