"""Per-step and per-frame records kept compact: typed numpy columns, grown by doubling.

A run keeps one cluster-event row per step and one health row per frame for run.json.  As
Python lists of Python numbers a row costs a 24-byte object per number plus the list or
dict around it (~280 bytes a step of cluster events, ~2 KB a frame of health); here a number
is its 4 or 8 bytes in a preallocated array, copied into one twice as large when full (an
amortised O(1) append).  The JSON form (``tolist``, ``rows``) is what the lists held.
"""
from __future__ import annotations

import numpy as np


class Column:
    """A growable numpy array of rows of one dtype and shape (``width`` numbers a row, or one)."""

    def __init__(self, dtype, width: int | None = None, values=None):
        self.dtype, self.width = np.dtype(dtype), width
        self._data = np.empty((16,) if width is None else (16, width), self.dtype)
        self.n = 0
        if values is not None:
            self.extend(values)

    def __len__(self) -> int:
        return self.n

    def _reserve(self, n: int) -> None:
        if n > len(self._data):
            grown = np.empty((max(n, 2 * len(self._data)),) + self._data.shape[1:], self.dtype)
            grown[: self.n] = self._data[: self.n]
            self._data = grown

    def append(self, value) -> None:
        self._reserve(self.n + 1)
        self._data[self.n] = value
        self.n += 1

    def extend(self, values) -> None:
        values = np.asarray(values, self.dtype)
        if values.size == 0:
            return
        self._reserve(self.n + len(values))
        self._data[self.n: self.n + len(values)] = values
        self.n += len(values)

    def truncate(self, n: int) -> None:
        self.n = max(0, min(n, self.n))

    @property
    def values(self) -> np.ndarray:
        """The rows so far (a view: valid until the next append)."""
        return self._data[: self.n]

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
    def __init__(self, kind: str, width: int | None):
        self.kind, self.width = kind, width
        self.column = Column(_KINDS[kind], width)

    def fits(self, value) -> bool:
        return _kind(value) == (self.kind, self.width)

    def get(self, i: int):
        return self.column.values[i].tolist()      # numpy scalars -> Python bool / int / float (or a list)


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

    def __init__(self, rows=()):
        self._columns: dict = {}        # key -> _Typed | _Objects, one entry per row (filler where absent)
        self._shapes: list[tuple] = []  # the distinct key tuples, in order
        self._shape_of = Column(np.int32)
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
                col = _Typed(*kind) if kind else _Objects()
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
        return {k: self._columns[k].get(i) for k in self._shapes[int(self._shape_of.values[i])]}

    def rows(self) -> list[dict]:
        """Every row as a dict (one conversion per column, not per value)."""
        cols = {k: (c.column.tolist() if isinstance(c, _Typed) else c.column) for k, c in self._columns.items()}
        return [{k: cols[k][i] for k in self._shapes[s]} for i, s in enumerate(self._shape_of.tolist())]

    def tolist(self) -> list[dict]:
        return self.rows()
