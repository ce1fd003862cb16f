"""The pipeline finds the template's left/right map itself when none is given."""

import numpy as np

from data_tools.humanoid import rest_body, symmetry_map
from scanmatch.config import PipelineConfig
from scanmatch.pipeline import MIN_SYMMETRY_QUALITY, _detected_symmetry


def test_detected_symmetry_is_used_on_the_generated_body_and_cached(tmp_path, monkeypatch):
    monkeypatch.setenv("SCANMATCH_CACHE", str(tmp_path))
    body, _ = rest_body(target_vertices=3000)
    found, figures = _detected_symmetry(PipelineConfig(), body)
    assert figures["source"] == "detected" and figures["quality"] >= MIN_SYMMETRY_QUALITY
    assert np.mean(found == symmetry_map(body)) > 0.95
    assert list(tmp_path.glob("symmetry-*.npz"))  # the second scan of a batch reads it back
    again, _ = _detected_symmetry(PipelineConfig(), body)
    assert np.array_equal(found, again)


def test_detection_can_be_turned_off():
    body, _ = rest_body(target_vertices=3000)
    off = PipelineConfig.model_validate({"inputs": {"detect_symmetry": False}})
    assert _detected_symmetry(off, body) == (None, {"source": "none"})
