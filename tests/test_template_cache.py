"""The template prepared once: cached by content, shared through the disk, the same maps bit for bit."""

import dataclasses

import numpy as np
import pytest

from data_tools.shapes import ridged_sphere
from scanmatch import template_cache
from scanmatch.errors import InputError
from scanmatch.matching import MatchOptions, match_partial
from scanmatch.mesh import Mesh, submesh
from scanmatch.template_cache import prepare_template

OPTIONS = MatchOptions(k=30, cache=False, refine_rounds=2, starts=2, coarse_ks=(15,))


@pytest.fixture(scope="module")
def pair():
    v, f = ridged_sphere(3)
    full = Mesh(v, f, name="full")
    return submesh(full, full.vertices[:, 0] < 0.5), full


def test_a_prepared_template_gives_the_same_match_bit_for_bit(pair, tmp_path, monkeypatch):
    part, full = pair
    fresh = match_partial(part, full, OPTIONS)
    monkeypatch.setattr(template_cache, "_memory", {})
    computed = prepare_template(full, OPTIONS, cache_dir=tmp_path)
    assert not computed.loaded and computed.seconds > 0 and len(list((tmp_path / "templates").iterdir())) == 1
    monkeypatch.setattr(template_cache, "_memory", {})  # another process: reads the file
    loaded = prepare_template(full, OPTIONS, cache_dir=tmp_path)
    assert loaded.loaded and loaded.key == computed.key
    for prepared in (computed, loaded):
        again = match_partial(part, full, OPTIONS, prepared_full=prepared.shape)
        assert np.array_equal(again.map, fresh.map) and np.array_equal(again.Q, fresh.Q)
        assert again.objective == fresh.objective
    assert prepare_template(full, OPTIONS, cache_dir=tmp_path) is loaded  # kept in memory


def test_the_entry_follows_the_template_and_the_options_it_depends_on(pair, tmp_path):
    part, full = pair
    key = template_cache.template_key(full, OPTIONS)
    assert template_cache.template_key(full, dataclasses.replace(OPTIONS, max_iter=7)) == key  # a solver knob
    assert template_cache.template_key(full, dataclasses.replace(OPTIONS, k=20)) != key
    moved = Mesh(full.vertices + 1e-9, full.faces)
    assert template_cache.template_key(moved, OPTIONS) != key
    with pytest.raises(InputError, match="another mesh or k"):
        match_partial(part, full, dataclasses.replace(OPTIONS, k=20),
                      prepared_full=prepare_template(full, OPTIONS, cache_dir=False).shape)
    (tmp_path / "templates").mkdir()
    (tmp_path / "templates" / f"{key}.npz").write_bytes(b"not an npz")  # a broken entry is prepared again
    template_cache._memory.clear()
    assert not prepare_template(full, OPTIONS, cache_dir=tmp_path).loaded
