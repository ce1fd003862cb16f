"""Point caches Blender plays without plugins: the ``.pc2`` format of its Mesh Cache modifier.

PC2 (the "Point Cache 2" format of 3ds Max, read by Blender's Mesh Cache
modifier) is a little-endian binary file:

- a 32-byte header: the 12 bytes ``b"POINTCACHE2\\0"``, int32 file version
  (1), int32 number of points, float32 start frame, float32 sample rate
  (frames per sample), int32 number of samples;
- then, sample after sample, every point's x, y, z as float32.

The points are the vertices of the mesh the modifier sits on, in its vertex
order. :class:`PointCacheWriter` writes frames as they come (a long
sequence is never held in memory) and fixes the sample count in the header
when it closes.
"""

from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np

from .errors import InputError

PC2_MAGIC = b"POINTCACHE2\0"
#: magic, version, points, start frame, sample rate, samples.
PC2_HEADER = struct.Struct("<12siiffi")


class PointCacheWriter:
    """Append frames of (n, 3) positions to a ``.pc2`` file (use as a context manager).

    The file is written under a temporary name and renamed when the writer
    closes without an error, so an interrupted run leaves no truncated cache.
    """

    def __init__(self, path: str | os.PathLike, n_points: int, start_frame: float = 0.0,
                 sample_rate: float = 1.0) -> None:
        self.path = Path(path)
        self.n_points = int(n_points)
        self.start_frame, self.sample_rate = float(start_frame), float(sample_rate)
        self.samples = 0
        self._tmp = self.path.with_name(f".{self.path.name}.tmp")
        self._fh = open(self._tmp, "wb")  # noqa: SIM115 - closed by close() / __exit__
        self._fh.write(self._header())

    def _header(self) -> bytes:
        return PC2_HEADER.pack(PC2_MAGIC, 1, self.n_points, self.start_frame, self.sample_rate, self.samples)

    def write(self, positions: np.ndarray) -> None:
        """Append one frame: (n, 3) positions."""
        positions = np.asarray(positions)
        if positions.shape != (self.n_points, 3):
            raise InputError(f"point cache frame of shape {positions.shape}, expected ({self.n_points}, 3)")
        self._fh.write(np.ascontiguousarray(positions, dtype="<f4").tobytes())
        self.samples += 1

    def rewrite(self, index: int, positions: np.ndarray) -> None:
        """Replace frame ``index`` (already written) by (n, 3) positions."""
        if not 0 <= index < self.samples:
            raise IndexError(f"point cache frame {index} not written yet ({self.samples} written)")
        self._fh.seek(PC2_HEADER.size + index * self.n_points * 12)
        self.write(positions)
        self.samples -= 1
        self._fh.seek(0, os.SEEK_END)

    def close(self) -> None:
        """Write the final header and move the file into place."""
        self._fh.seek(0)
        self._fh.write(self._header())
        self._fh.close()
        os.replace(self._tmp, self.path)

    def abort(self) -> None:
        """Drop the partial file."""
        self._fh.close()
        self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> PointCacheWriter:
        return self

    def __exit__(self, exc_type, *exc_info: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def read_pc2(path: str | os.PathLike) -> tuple[np.ndarray, float, float]:
    """A ``.pc2`` file: positions (samples, n, 3) float32, start frame, sample rate.

    Raises:
        InputError: not a PC2 file, or shorter than its header says.
    """
    data = Path(path).read_bytes()
    if len(data) < PC2_HEADER.size or data[:12] != PC2_MAGIC:
        raise InputError(f"{path}: not a PC2 point cache (no POINTCACHE2 header)")
    _, _version, n_points, start, rate, samples = PC2_HEADER.unpack_from(data)
    expected = PC2_HEADER.size + samples * n_points * 12
    if n_points < 0 or samples < 0 or len(data) != expected:
        raise InputError(f"{path}: {len(data)} bytes where the header ({samples} samples of {n_points} points) "
                         f"says {expected}")
    positions = np.frombuffer(data, dtype="<f4", offset=PC2_HEADER.size).reshape(samples, n_points, 3)
    return positions.astype(np.float32), float(start), float(rate)
