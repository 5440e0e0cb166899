"""An append-only table of float rows that is cheap to extend immutably (pure numpy).

``log.appended(row)`` returns a new log and leaves ``log`` as it was: full chunks of
``CHUNK_ROWS`` rows are read-only arrays shared between versions, the rows since the last
full chunk are a short tuple. Appending costs O(CHUNK_ROWS), reading ``array()`` O(rows).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

CHUNK_ROWS = 256


@dataclass(frozen=True)
class AppendLog:
    """Rows of ``width`` floats."""

    width: int
    chunks: tuple[np.ndarray, ...] = ()
    tail: tuple[tuple[float, ...], ...] = ()

    def __len__(self) -> int:
        return CHUNK_ROWS * len(self.chunks) + len(self.tail)

    def appended(self, row) -> AppendLog:
        row = tuple(float(v) for v in row)
        if len(row) != self.width:
            raise ValueError(f"AppendLog: a row must have {self.width} values, got {len(row)}")
        tail = self.tail + (row,)
        if len(tail) < CHUNK_ROWS:
            return AppendLog(self.width, self.chunks, tail)
        chunk = np.array(tail, float)
        chunk.setflags(write=False)
        return AppendLog(self.width, self.chunks + (chunk,), ())

    def array(self) -> np.ndarray:
        """All rows, [len, width] (a new array)."""
        parts = list(self.chunks) + ([np.array(self.tail, float)] if self.tail else [])
        return np.concatenate(parts) if parts else np.zeros((0, self.width))
