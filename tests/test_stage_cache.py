"""The compressed stage cache: lossless, small, and prunable without touching final outputs."""

import io as pyio

import numpy as np
import pytest

from scanmatch.errors import InputError
from scanmatch.stage_cache import decode_arrays, encode_arrays, parse_date, read_entry, write_entry


def test_every_array_comes_back_bit_for_bit():
    rng = np.random.default_rng(0)
    kept = np.sort(rng.choice(100_000, 90_000, replace=False))
    arrays = {
        "kept_index": kept,                                           # nearly consecutive indices
        "merged_into": np.where(rng.random(100_000) < 0.1, -1, np.arange(100_000)),
        "faces": rng.integers(0, 50_000, (20_000, 3)),
        "huge": np.array([0, 2**62, -(2**62), 5], dtype=np.int64),    # steps beyond int32
        "vertices": rng.normal(size=(5000, 3)),
        "nan_inf": np.array([np.nan, np.inf, -np.inf, -0.0, 1e-310]),
        "float32": rng.normal(size=100).astype(np.float32),
        "mask": rng.random(77) < 0.5,
        "empty": np.zeros((0, 3), dtype=np.int64),
        "scalar": np.array(3.5),
    }
    encoded, codecs = encode_arrays(arrays)
    back = decode_arrays(encoded, codecs)
    for name, a in arrays.items():
        assert back[name].dtype == a.dtype and back[name].shape == a.shape, name
        assert back[name].tobytes() == a.tobytes(), name
    # Index arrays shrink to almost nothing; random floats at least do not grow.
    assert encoded["kept_index"].nbytes < kept.nbytes / 50
    assert encoded["vertices"].nbytes <= arrays["vertices"].nbytes * 1.01
    fh = pyio.BytesIO()
    write_entry(fh, arrays, '{"points": 3}')
    fh.seek(0)
    entry, figures = read_entry(fh)
    assert figures == {"points": 3} and entry["faces"].tobytes() == arrays["faces"].tobytes()


def test_dates_are_read_or_refused_in_one_line():
    assert parse_date("2026-12-01") < parse_date("2026-12-01T18:00")
    with pytest.raises(InputError, match="--older-than 'yesterday'"):
        parse_date("yesterday")
