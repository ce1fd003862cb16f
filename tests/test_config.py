"""Pipeline files: validation before anything runs, overrides, clear errors."""

from pathlib import Path

import pytest

from scanmatch.config import load_pipeline
from scanmatch.errors import InputError

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("path", sorted((REPO / "pipelines").glob("*.yaml")))
def test_shipped_pipelines_are_valid(path):
    cfg = load_pipeline(path)
    assert cfg.match.k >= 5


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
    ("match:\n  coarse_ks: [1]\n", [], "key 'match.coarse_ks.0'"),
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
    assert cfg.match.coarse_ks == [30]
    assert load_pipeline(REPO / "pipelines" / "scan_to_template.yaml", ["match.coarse_ks=[]"]).match.coarse_ks == []


def test_yaml_off_means_off(tmp_path):
    # YAML 1.1 reads a bare `off` as False; the schema takes it as the word.
    cfg = load_pipeline(REPO / "pipelines" / "scan_to_template.yaml", ["match.orientation=off"])
    assert cfg.match.orientation == "off"
