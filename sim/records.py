"""Per-step and per-frame records kept compact: typed numpy columns, grown by doubling.

A run keeps one cluster-event row per step and one health row per frame for run.json.  As
Python lists of Python numbers a row costs a 24-byte object per number plus the list or
dict around it (~280 bytes a step of cluster events, ~2 KB a frame of health); here a number
is its 4 or 8 bytes in a numpy buffer (amortised O(1) appends), and all but the newest few
thousand rows of each column wait in a temporary file, so memory does not grow with the run.
The JSON form (``tolist``, ``rows``) is what the lists held.
"""
from __future__ import annotations

import tempfile

import numpy as np


SPILL_ROWS = 4096     # rows a column keeps in memory; the older ones go to an unlinked temporary file


class Column:
    """A growable column of rows of one dtype and shape (``width`` numbers a row, or one).

    The newest ``spill_rows`` rows are in a numpy buffer (grown by doubling up to that size);
    when it is full its bytes are appended to an unlinked temporary file (``tempfile``: TMPDIR,
    removed by the OS whatever ends the process), so a long run's records stay on disk and the
    process's memory stays flat.  ``values`` reads them back (a copy once anything was spilled)."""

    def __init__(self, dtype, width: int | None = None, values=None, spill_rows: int = SPILL_ROWS):
        self.dtype, self.width = np.dtype(dtype), width
        self._shape = () if width is None else (width,)
        self._row_bytes = self.dtype.itemsize * (width or 1)
        self._spill_rows = max(1, int(spill_rows))
        self._data = np.empty((min(16, self._spill_rows),) + self._shape, self.dtype)
        self.n = 0            # rows in all
        self._spilled = 0     # rows in the file
        self._file = None
        if values is not None:
            self.extend(values)

    def __len__(self) -> int:
        return self.n

    @property
    def _held(self) -> int:
        return self.n - self._spilled

    def _room(self) -> int:
        """Free rows in the buffer, growing it (doubling, up to spill_rows) or spilling it first."""
        if self._held == self._spill_rows:
            self._spill()
        if self._held == len(self._data):
            grown = np.empty((min(2 * len(self._data), self._spill_rows),) + self._shape, self.dtype)
            grown[: self._held] = self._data[: self._held]
            self._data = grown
        return len(self._data) - self._held

    def _spill(self) -> None:
        if self._file is None:
            self._file = tempfile.TemporaryFile(prefix="sandbox-records-")
        self._file.seek(self._spilled * self._row_bytes)
        self._file.write(self._data[: self._held].tobytes())
        self._spilled = self.n

    def append(self, value) -> None:
        self._room()
        self._data[self._held] = value
        self.n += 1

    def extend(self, values) -> None:
        values = np.asarray(values, self.dtype).reshape((-1,) + self._shape)
        done = 0
        while done < len(values):
            k = min(self._room(), len(values) - done)
            self._data[self._held: self._held + k] = values[done: done + k]
            self.n += k
            done += k

    def _read_spilled(self, first: int, count: int) -> np.ndarray:
        self._file.seek(first * self._row_bytes)
        raw = self._file.read(count * self._row_bytes)
        return np.frombuffer(raw, self.dtype).reshape((count,) + self._shape)

    def row(self, i: int):
        """Row ``i`` (0 <= i < len) as a numpy scalar or 1-D array."""
        if i >= self._spilled:
            return self._data[i - self._spilled]
        return self._read_spilled(i, 1)[0]

    def truncate(self, n: int) -> None:
        n = max(0, min(n, self.n))
        if n >= self._spilled:
            self.n = n
            return
        keep = self._read_spilled(0, n).copy()       # into the spilled part: rare (a replayed frame)
        self._file.truncate(0)
        self.n = self._spilled = 0
        self.extend(keep)

    @property
    def values(self) -> np.ndarray:
        """Every row: a view of the buffer while nothing was spilled (valid until the next
        append), else a copy read back from the file."""
        if not self._spilled:
            return self._data[: self.n]
        return np.concatenate([self._read_spilled(0, self._spilled), self._data[: self._held]])

    def tolist(self) -> list:
        return self.values.tolist()


# --------------------------------------------------------------------------- rows of dicts

_KINDS = {"bool": np.bool_, "int": np.int64, "float": np.float64}


def _kind(value):
    """(kind, width) of a value a typed column can hold exactly, else None."""
    if isinstance(value, (bool, np.bool_)):
        return "bool", None
    if isinstance(value, (int, np.integer)):
        return ("int", None) if -2 ** 63 <= int(value) < 2 ** 63 else None
    if isinstance(value, (float, np.floating)):
        return "float", None
    if isinstance(value, list) and value and all(_kind(v) == ("float", None) for v in value):
        return "float", len(value)
    if isinstance(value, list) and value and all(_kind(v) == ("int", None) for v in value):
        return "int", len(value)
    return None


class _Typed:
    def __init__(self, kind: str, width: int | None, spill_rows: int):
        self.kind, self.width = kind, width
        self.column = Column(_KINDS[kind], width, spill_rows=spill_rows)

    def fits(self, value) -> bool:
        return _kind(value) == (self.kind, self.width)

    def get(self, i: int):
        return self.column.row(i).tolist()         # numpy scalars -> Python bool / int / float (or a list)


class _Objects:
    """A key whose values are not numbers of one shape (None, text, lists of changing length)."""

    def __init__(self, values=()):
        self.column = list(values)

    def fits(self, value) -> bool:
        return True

    def get(self, i: int):
        return self.column[i]


class Rows:
    """A list of dicts (one per frame) stored key by key in typed columns.  ``rows()`` gives back
    equal dicts, keys in their order, Python types as appended: a value that a key's column
    cannot hold exactly (an int where floats were, a longer list) turns that key into a column
    of Python objects rather than being converted."""

    def __init__(self, rows=(), spill_rows: int = SPILL_ROWS):
        self._spill_rows = spill_rows
        self._columns: dict = {}        # key -> _Typed | _Objects, one entry per row (filler where absent)
        self._shapes: list[tuple] = []  # the distinct key tuples, in order
        self._shape_of = Column(np.int32, spill_rows=spill_rows)
        for row in rows:
            self.append(row)

    def __len__(self) -> int:
        return len(self._shape_of)

    def append(self, row: dict) -> None:
        keys = tuple(row)
        try:
            shape = self._shapes.index(keys)
        except ValueError:
            shape = len(self._shapes)
            self._shapes.append(keys)
        n = len(self)
        for key, value in row.items():
            col = self._columns.get(key)
            if col is None:
                kind = _kind(value)
                col = _Typed(*kind, self._spill_rows) if kind else _Objects()
                self._fill(col, n)
                self._columns[key] = col
            elif not col.fits(value):
                col = self._columns[key] = _Objects(col.get(i) for i in range(n))
            col.column.append(value)
        for key, col in self._columns.items():        # keys this row lacks: a filler keeps columns aligned
            if key not in row:
                col.column.append(self._filler(col))
        self._shape_of.append(shape)

    @staticmethod
    def _filler(col):
        if isinstance(col, _Objects):
            return None
        zero = {"bool": False, "int": 0, "float": 0.0}[col.kind]
        return zero if col.width is None else [zero] * col.width

    def _fill(self, col, n: int) -> None:
        for _ in range(n):
            col.column.append(self._filler(col))

    def __getitem__(self, i: int) -> dict:
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(i)
        return {k: self._columns[k].get(i) for k in self._shapes[int(self._shape_of.row(i))]}

    def rows(self) -> list[dict]:
        """Every row as a dict (one conversion per column, not per value)."""
        cols = {k: (c.column.tolist() if isinstance(c, _Typed) else c.column) for k, c in self._columns.items()}
        return [{k: cols[k][i] for k in self._shapes[s]} for i, s in enumerate(self._shape_of.tolist())]

    def tolist(self) -> list[dict]:
        return self.rows()
