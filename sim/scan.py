"""Prefix scans and counting sorts: the one copy every stage uses.

An *exclusive prefix scan* turns counts into starts, ``start[i] = base + sum(count[:i])``;
with the counts of keys (cells, bins, colours, owners) it is the middle step of a counting
sort: count per key, scan, then scatter each element to ``start[key]`` (plus a cursor).

The scan is blocked so that it is parallel on every arch, in three top-level loops:

1. per-block sums, parallel over blocks of ``block`` counts;
2. one thread: exclusive scan of the block sums, the grand total, and the highest key in
   use (``used``: 1 + the last nonzero count, 0 when every count is 0);
3. per-block scan from the block's offset, parallel over blocks.

Integer sums, so the result does not depend on the block size or the thread count.  No
atomics (they are miscompiled inside nested loops on Vulkan/lavapipe, docs/detection.md).

Where the counts live, and where the starts go, is a *sequence* object (``ti.template()``,
as the grid's visitors): ``count(row, i)`` reads count i, ``store(row, i, start)`` writes
its start (``count`` of i is read before ``store`` of i, so a scan may be in place).
``Counts`` is the usual one: counts in one field, starts in the same or another field,
optionally copied into a cursor field for the scatter.  ``row`` indexes independent scans
that share one ``PrefixScan`` (the grid's two levels); it is ignored by 1-D fields.

The ``@ti.func`` stages are meant to be called at the top level of the caller's kernel, so a
stage's scan, with what precedes and follows it, is one launch.
"""

import taichi as ti

from .runtime import data_oriented

BLOCK = 256   # counts per block (the grid uses 1024: longer rows of small cells)


def block_count(n: int, block: int = BLOCK) -> int:
    """Blocks of ``block`` counts that hold ``n`` counts (at least 1)."""
    return max(1, (int(n) + block - 1) // block)


@data_oriented
class Counts:
    """A sequence for ``PrefixScan``: counts in ``count``, starts into ``start`` (default: in
    place) and, where given, into ``cursor`` too (a counting sort's scatter cursor).  Fields
    are 1-D, or 2-D ``(rows, n)`` with the row first."""

    def __init__(self, count, start=None, cursor=None):
        self.counts = count
        self.starts = count if start is None else start
        self.cursor = cursor
        self.has_cursor = cursor is not None
        self.two_d = len(count.shape) == 2

    @ti.func
    def count(self, row, i):
        c = 0
        if ti.static(self.two_d):
            c = self.counts[row, i]
        else:
            c = self.counts[i]
        return c

    @ti.func
    def store(self, row, i, start):
        if ti.static(self.two_d):
            self.starts[row, i] = start
            if ti.static(self.has_cursor):
                self.cursor[row, i] = start
        else:
            self.starts[i] = start
            if ti.static(self.has_cursor):
                self.cursor[i] = start


@data_oriented
class PrefixScan:
    """Blocked exclusive prefix scan of up to ``capacity`` i32 counts, ``rows`` independent
    scans.  After a scan of row r: ``total[r]`` = base + the sum, ``used[r]`` = 1 + the
    index of the last nonzero count (0 if none)."""

    def __init__(self, capacity: int, rows: int = 1, block: int = BLOCK, serial: bool = False):
        self.capacity = int(capacity)
        self.serial = bool(serial)        # stages 1 and 3 on one thread (sim.runtime.serial_loops)
        self.rows = int(rows)
        self.block = int(block)
        self.block_sum = ti.field(ti.i32, (self.rows, block_count(self.capacity, self.block) + 1))
        self.total = ti.field(ti.i32, self.rows)   # base + sum of the last scan, per row
        self.used = ti.field(ti.i32, self.rows)    # 1 + last nonzero index, per row
        self._views = {}                           # field -> Counts (kept: a new one recompiles)

    # ---------------------------------------------------------------- stages (top-level funcs)
    @ti.func
    def sum_blocks(self, seq: ti.template(), row, n):
        """Stage 1 (parallel over blocks): block_sum[row, b] = sum of block b's counts."""
        B = ti.static(self.block)
        ti.loop_config(serialize=self.serial)
        for blk in range((n + B - 1) // B):
            s = 0
            for i in range(blk * B, ti.min(n, (blk + 1) * B)):
                s += seq.count(row, i)
            self.block_sum[row, blk] = s

    @ti.func
    def scan_sums(self, seq: ti.template(), row, n, base):
        """Stage 2 (one thread): exclusive scan of the block sums from ``base``; total, used."""
        B = ti.static(self.block)
        ti.loop_config(serialize=True)       # one iteration: no dispatch to the thread pool
        for _ in range(1):
            run = base
            last = -1
            for blk in range((n + B - 1) // B):
                s = self.block_sum[row, blk]
                self.block_sum[row, blk] = run
                run += s
                if s != 0:
                    last = blk
            self.total[row] = run
            used = 0
            if last >= 0:
                for i in range(last * B, ti.min(n, (last + 1) * B)):
                    if seq.count(row, i) != 0:
                        used = i + 1
            self.used[row] = used

    @ti.func
    def add_offsets(self, seq: ti.template(), row, n):
        """Stage 3 (parallel over blocks): each block's own scan from its offset."""
        B = ti.static(self.block)
        ti.loop_config(serialize=self.serial)
        for blk in range((n + B - 1) // B):
            run = self.block_sum[row, blk]
            for i in range(blk * B, ti.min(n, (blk + 1) * B)):
                c = seq.count(row, i)
                seq.store(row, i, run)
                run += c

    @ti.func
    def exclusive_in_kernel(self, seq: ti.template(), row, n, base):
        """The three stages, for the top level of a caller's kernel (three top-level loops)."""
        self.sum_blocks(seq, row, n)
        self.scan_sums(seq, row, n, base)
        self.add_offsets(seq, row, n)

    # ---------------------------------------------------------------- launcher
    @ti.kernel
    def _exclusive(self, seq: ti.template(), n: ti.i32, base: ti.i32):
        self.exclusive_in_kernel(seq, 0, n, base)

    def exclusive(self, data, n: int, base: int = 0) -> None:
        """data[i] <- base + sum(data[:i]) for i < n (row 0); ``data`` is a 1-D i32 field or
        a sequence (``Counts``).  total[0] <- base + sum(data[:n])."""
        assert n <= self.capacity
        seq = data
        if not isinstance(data, Counts):
            seq = self._views.get(id(data))
            if seq is None:
                seq = self._views[id(data)] = Counts(data)
        self._exclusive(seq, int(n), int(base))


__all__ = ["BLOCK", "Counts", "PrefixScan", "block_count"]
