"""Clusters: connected components of the particle-particle contact graph (paper §6, Fig. 1-2).

A *cluster* (an "island") is a connected component of the graph whose nodes are particles
and whose edges are particle-particle contacts.  Contacts with a static collider
(``contact_b < 0``) belong to the cluster of their particle but never join two clusters: a
collider has infinite mass, so nothing propagates through it.

Departure from the paper: the paper links each particle to one other ("singly-linked
collision chains"), which drops a particle that touches two others.  Here the components
are exact, found in parallel on every arch by hooking and pointer jumping:

* every particle starts as its own root, ``particle_cluster[i] = i``;
* *hook*: for every contact (a, b) whose labels differ, ``atomic_min(label[max], min)``
  (an i32 ``atomic_min``, which the SPIR-V backend supports);
* *jump*: every particle follows its parent chain to the root;
* repeat until a hook round changes nothing.

Labels only decrease and always name a particle of the same component, so at the fixed
point every component carries one label, and it is its smallest particle index (the
canonical, deterministic label).  Where the light loops run on one thread (the cpu arch at
most ``sim.runtime.SERIAL_PARTICLES``), a serial union-find gives the same labels in one pass
with no host read (``_union_find_serial``), and one counting sort by label, fused with the
ranking, replaces the radix sort below (``_rank_and_group_serial``).

Contacts are then ordered by key, deterministically, whatever order the narrow phase
pushed them in (atomic pushes): an incidence list per particle (CSR: counting sort by
particle), each list sorted by the contact key ``(a, b, gap, normal)``, which ranks every
contact; then a stable LSD radix sort by cluster label groups the ranked contacts by
cluster.  ``contact_order[j]`` is the buffer index of the ``j``-th contact in
(cluster, key) order; cluster ``c`` owns ``contact_order[cluster_start[c] :
cluster_start[c] + cluster_contact_count[c]]``.  Clusters are numbered by increasing label.

Every field is allocated once in the constructor, sized from the capacities.
"""

import numpy as np
import taichi as ti

from .records import Column
from .runtime import data_oriented, serial_loops
from .scan import Counts, PrefixScan

BLOCK = 256          # elements per block of the parallel scan and the radix sort
RADIX_BITS = 8       # digit width of the radix sort
RADIX = 1 << RADIX_BITS
HISTOGRAM_BINS = 32  # log2 size bins: bin i holds clusters of 2**i .. 2**(i+1) - 1 particles


def histogram_list(hist) -> list:
    """A log2 size histogram as a list of ints without its trailing empty bins (run.json)."""
    nz = np.nonzero(hist)[0]
    return [int(c) for c in hist[: int(nz[-1]) + 1]] if len(nz) else []


class ClusterEvents:
    """The paper's cluster events, one row per step (run.json's ``cluster_events``), in typed
    columns (sim.records): step (i64), count and largest (i32), and the log2 size histogram
    (i32) cut to the bins a world of ``particles`` can fill (a cluster of ``s <= particles``
    lands in bin ``floor(log2 s) < particles.bit_length()``): 56 bytes a step for a thousand
    particles, where lists of Python ints took ~280, and on disk past the newest few thousand."""

    KEYS = ("step", "cluster_count", "cluster_largest", "cluster_size_histogram_log2")

    def __init__(self, particles: int):
        self.bins = min(HISTOGRAM_BINS, max(1, int(particles).bit_length()))
        self.step, self.cluster_count, self.cluster_largest = Column(np.int64), Column(np.int32), Column(np.int32)
        self.histogram = Column(np.int32, self.bins)

    def __len__(self) -> int:
        return len(self.step)

    def extend(self, steps, rows) -> None:
        """Rows of the device log: (count, largest, HISTOGRAM_BINS bins) per step in ``steps``."""
        rows = np.asarray(rows)
        if np.any(rows[:, 2 + self.bins:]):
            raise ValueError(f"a cluster larger than the world's capacity (bins beyond {self.bins})")
        self.step.extend(steps)
        self.cluster_count.extend(rows[:, 0])
        self.cluster_largest.extend(rows[:, 1])
        self.histogram.extend(rows[:, 2: 2 + self.bins])

    def keep_before(self, step: int) -> None:
        """Drop the rows of ``step`` and later (a replayed frame logs them again)."""
        keep = int(np.searchsorted(self.step.values, step))
        for column in (self.step, self.cluster_count, self.cluster_largest, self.histogram):
            column.truncate(keep)

    def histograms(self) -> list:
        """The histograms as run.json holds them: each without its trailing empty bins."""
        hist = self.histogram.values
        last = np.where(hist.any(axis=1), self.bins - np.argmax(hist[:, ::-1] != 0, axis=1), 0)
        return [row[:k] for row, k in zip(hist.tolist(), last.tolist())]

    def to_dict(self) -> dict:
        """run.json's ``cluster_events``: columns of equal length, as lists."""
        return {"step": self.step.tolist(), "cluster_count": self.cluster_count.tolist(),
                "cluster_largest": self.cluster_largest.tolist(), "cluster_size_histogram_log2": self.histograms()}

    @classmethod
    def from_dict(cls, particles: int, doc: dict) -> "ClusterEvents":
        """Back from ``to_dict`` (a checkpoint's record)."""
        ev = cls(particles)
        hist = np.zeros((len(doc["step"]), 2 + HISTOGRAM_BINS), np.int32)
        hist[:, 0], hist[:, 1] = doc["cluster_count"], doc["cluster_largest"]
        for i, h in enumerate(doc["cluster_size_histogram_log2"]):
            hist[i, 2: 2 + len(h)] = h
        ev.extend(np.asarray(doc["step"], np.int64), hist)
        return ev


def _blocks(n: int) -> int:
    return max(1, (n + BLOCK - 1) // BLOCK)


@data_oriented
class Clusters:
    """Connected components of the contact graph, contacts grouped by cluster, statistics.

    ``build(contacts, particle_count)`` fills, for the live particles ``[0, n)`` and the
    stored contacts ``[0, m)``:

    * ``particle_cluster[i]``: cluster label, the smallest particle index of i's component;
    * ``particle_contact_start[i] .. [i + 1]``: i's incident contacts in
      ``particle_contact_list`` (both sides of a pair; sorted by contact key when
      ``deterministic``), the adjacency the colouring reads;
    * ``contact_key_rank[k]``: rank of contact k in key order (a, b, gap, normal);
    * ``contact_order[j]``: contacts in (cluster label, key) order;
    * ``cluster_count[None]`` clusters (components with >= 1 contact, wall-only ones
      included), and for ``c < cluster_count``: ``cluster_root[c]`` (its label),
      ``cluster_start[c]``, ``cluster_contact_count[c]``, ``cluster_size[c]`` (particles);
    * ``cluster_size_histogram[i]``: clusters of ``2**i <= size < 2**(i+1)`` particles;
      ``cluster_largest[None]``: particles in the largest cluster;
      ``cluster_most_contacts[None]``: contacts of the cluster with the most.

    ``deterministic=False`` skips the per-particle key sort: cheaper, but the key ranks,
    the order inside a cluster and the colouring then follow the push order.
    """

    def __init__(self, particle_capacity: int, contact_capacity: int, deterministic: bool = True):
        P = self.particle_capacity = int(particle_capacity)
        C = self.contact_capacity = int(contact_capacity)
        self.deterministic = bool(deterministic)
        self.serial = serial_loops(P)            # light loops on one thread (sim.runtime)
        self.particle_cluster = ti.field(ti.i32, P)            # label, (P,)
        self.particle_contact_start = ti.field(ti.i32, P + 1)  # CSR offsets into the list, (P+1,)
        self.particle_contact_fill = ti.field(ti.i32, P)       # write cursor while filling, (P,)
        self.particle_contact_list = ti.field(ti.i32, 2 * C)   # incident contact indices, (2C,)
        self.particle_key_start = ti.field(ti.i32, P + 1)      # first key rank of contacts with a=i
        self.particle_label_size = ti.field(ti.i32, P)         # particles per label (scratch), (P,)
        self.contact_key_rank = ti.field(ti.i32, C)            # rank in key order, (C,)
        self.contact_order = ti.field(ti.i32, C)               # buffer index, (cluster, key) order
        self.contact_label = ti.field(ti.i32, C)               # label of contact_order[j], (C,)
        self.sort_key = ti.field(ti.i32, C)                    # radix ping-pong scratch
        self.label_cursor = ti.field(ti.i32, P if self.serial else 1)   # next slot per label (serial order)
        self.sort_value = ti.field(ti.i32, C)
        self.radix_histogram = ti.field(ti.i32, RADIX * _blocks(C) + 1)  # (digit, block) counts
        self.cluster_mark = ti.field(ti.i32, C + 1)            # scan of "starts a cluster" flags
        self.cluster_root = ti.field(ti.i32, C)                # label of cluster c, (C,)
        self.cluster_start = ti.field(ti.i32, C + 1)           # first position in contact_order
        self.cluster_contact_count = ti.field(ti.i32, C)       # contacts of cluster c
        self.cluster_size = ti.field(ti.i32, C)                # particles of cluster c
        self.cluster_count = ti.field(ti.i32, ())
        self.cluster_largest = ti.field(ti.i32, ())
        self.cluster_most_contacts = ti.field(ti.i32, ())
        self.cluster_size_histogram = ti.field(ti.i32, HISTOGRAM_BINS)
        self.changed = ti.field(ti.i32, ())
        self.scan = PrefixScan(max(P + 1, C + 1, RADIX * _blocks(C) + 1), block=BLOCK, serial=self.serial)
        # the scans' sequences (_group_kernel)
        self._contact_starts, self._key_starts = Counts(self.particle_contact_start), Counts(self.particle_key_start)
        self._radix_counts, self._cluster_marks = Counts(self.radix_histogram), Counts(self.cluster_mark)
        self.radix_passes = max(1, ((max(P - 1, 1)).bit_length() + RADIX_BITS - 1) // RADIX_BITS)
        self.hook_rounds = 0        # rounds the last build needed (for tests and statistics; 0: union-find)
        self.contact_stored = 0     # m of the last build
        self.build_serial = 0       # increments every build (solvers re-colour when it changes)

    # ---------------------------------------------------------------- components
    @ti.kernel
    def _reset(self, n: ti.i32):
        self._reset_loop(n, 1)

    @ti.func
    def _reset_loop(self, n, on):
        # where ``on`` (a runtime flag): every particle its own root, no incident contacts
        ti.loop_config(serialize=self.serial)
        for i in range(n * on):
            self.particle_cluster[i] = i
            self.particle_contact_start[i] = 0
            self.particle_key_start[i] = 0
            self.particle_label_size[i] = 0
        if on != 0:
            self.particle_contact_start[n] = 0
            self.particle_key_start[n] = 0

    @ti.func
    def _hook_loop(self, contacts: ti.template(), m, round_):
        ti.loop_config(serialize=self.serial)
        for k in range(m):
            b = contacts.contact_b[k]
            if b >= 0:  # static-collider contacts never merge clusters
                la = self.particle_cluster[contacts.contact_a[k]]
                lb = self.particle_cluster[b]
                if la != lb:
                    ti.atomic_min(self.particle_cluster[ti.max(la, lb)], ti.min(la, lb))
                    self.changed[None] = round_ + 1      # every writer stores the same value

    @ti.kernel
    def _hook_and_jump(self, contacts: ti.template(), m: ti.i32, n: ti.i32, round_: ti.i32, reset: ti.i32,
                       rounds: ti.template()):
        # ``rounds`` hook + jump rounds from round ``round_`` (after the reset, where ``reset``)
        if reset != 0:
            self.changed[None] = 0
        self._reset_loop(n, reset)
        for r in ti.static(range(rounds)):
            self._hook_loop(contacts, m, round_ + r)
            self._jump_loop(n)

    @ti.func
    def _jump_loop(self, n):
        ti.loop_config(serialize=self.serial)
        for i in range(n):
            root = self.particle_cluster[i]
            while True:
                parent = self.particle_cluster[root]
                if parent == root:
                    break
                root = parent
            self.particle_cluster[i] = root

    @ti.func
    def _find(self, x):
        """Root of x, halving its path (every parent is smaller than its child: below)."""
        while self.particle_cluster[x] != x:
            up = self.particle_cluster[self.particle_cluster[x]]
            self.particle_cluster[x] = up
            x = up
        return x

    @ti.func
    def _union_find_serial(self, contacts: ti.template(), m, n):
        """The components on one thread (light loops, ``sim.runtime.serial_loops``), after the
        reset: one pass of union-find over the contacts, each union hanging the larger root
        under the smaller, so a root is its set's smallest particle and every parent is
        smaller than its child; then, in index order, each particle takes its parent's label,
        final already.  The same labels as hooking and jumping (the smallest index of each
        component), in m finds and n copies where the rounds take (rounds + 1) (m + n) and a
        host read."""
        ti.loop_config(serialize=True)
        for _ in range(1):
            for k in range(m):
                b = contacts.contact_b[k]
                if b >= 0:  # static-collider contacts never merge clusters
                    ra = self._find(contacts.contact_a[k])
                    rb = self._find(b)
                    if ra != rb:
                        self.particle_cluster[ti.max(ra, rb)] = ti.min(ra, rb)
            for i in range(n):
                self.particle_cluster[i] = self.particle_cluster[self.particle_cluster[i]]

    # ---------------------------------------------------------------- key order
    @ti.func
    def _count_incidence(self, contacts: ti.template(), m: ti.i32):
        ti.loop_config(serialize=self.serial)
        for k in range(m):
            a = contacts.contact_a[k]
            b = contacts.contact_b[k]
            ti.atomic_add(self.particle_contact_start[a], 1)
            ti.atomic_add(self.particle_key_start[a], 1)
            if b >= 0:
                ti.atomic_add(self.particle_contact_start[b], 1)

    @ti.func
    def _fill_incidence(self, contacts: ti.template(), m: ti.i32):
        ti.loop_config(serialize=self.serial)
        for k in range(m):
            a = contacts.contact_a[k]
            b = contacts.contact_b[k]
            slot = ti.atomic_add(self.particle_contact_fill[a], 1)
            self.particle_contact_list[slot] = k
            if b >= 0:
                slot = ti.atomic_add(self.particle_contact_fill[b], 1)
                self.particle_contact_list[slot] = k

    @ti.func
    def _copy_start_to_fill(self, n: ti.i32):
        ti.loop_config(serialize=self.serial)
        for i in range(n):
            self.particle_contact_fill[i] = self.particle_contact_start[i]

    @ti.func
    def _key_less(self, contacts: ti.template(), k1, k2):
        """Contact key order: (a, b, gap, normal); equal keys mean identical contacts."""
        less = False
        decided = False
        a1, a2 = contacts.contact_a[k1], contacts.contact_a[k2]
        b1, b2 = contacts.contact_b[k1], contacts.contact_b[k2]
        if a1 != a2:
            less = a1 < a2
            decided = True
        elif b1 != b2:
            less = b1 < b2
            decided = True
        if not decided:
            g1, g2 = contacts.contact_gap[k1], contacts.contact_gap[k2]
            if g1 != g2:
                less = g1 < g2
                decided = True
        if not decided:
            n1, n2 = contacts.contact_normal[k1], contacts.contact_normal[k2]
            for d in ti.static(range(3)):
                if not decided and n1[d] != n2[d]:
                    less = n1[d] < n2[d]
                    decided = True
        return less

    @ti.func
    def _sort_incidence(self, contacts: ti.template(), n: ti.i32):
        ti.loop_config(serialize=self.serial)
        for i in range(n):  # insertion sort of each (short) incidence list by key
            lo = self.particle_contact_start[i]
            hi = self.particle_contact_start[i + 1]
            for j in range(lo + 1, hi):
                k = self.particle_contact_list[j]
                p = j - 1
                while p >= lo and self._key_less(contacts, k, self.particle_contact_list[p]):
                    self.particle_contact_list[p + 1] = self.particle_contact_list[p]
                    p -= 1
                self.particle_contact_list[p + 1] = k

    @ti.func
    def _rank_keys(self, contacts: ti.template(), n: ti.i32):
        ti.loop_config(serialize=self.serial)
        for i in range(n):
            self._rank_own(contacts, i, self.sort_value, self.sort_key, self.particle_key_start[i])

    @ti.func
    def _rank_own(self, contacts: ti.template(), i, value: ti.template(), key: ti.template(), pos):
        """Particle i's own contacts (a == i: contiguous in i's sorted list, in key order) get
        their key ranks from ``particle_key_start[i]`` on, and (``value``, ``key``) = (the
        contact, i's label) from ``pos`` on; returns the position after them."""
        r = self.particle_key_start[i]
        label = self.particle_cluster[i]
        for j in range(self.particle_contact_start[i], self.particle_contact_start[i + 1]):
            k = self.particle_contact_list[j]
            if contacts.contact_a[k] == i:
                self.contact_key_rank[k] = r
                value[pos] = k
                key[pos] = label
                r += 1
                pos += 1
        return pos

    @ti.func
    def _rank_and_group_serial(self, contacts: ti.template(), n: ti.i32):
        """``_rank_keys`` and the radix sort by label in one serial pass (light loops on one
        thread, ``sim.runtime.serial_loops``): the contacts each label holds, their offsets,
        then every particle i in index order sends its own contacts (a == i, in key order) to
        its label's next slots.  Key order sorts by a first, so each label's contacts arrive in
        key order: the radix sort's (label, key) order, in n + n + m steps where its passes
        take 4 m + 2 RADIX m / BLOCK each.  The labels holding contacts, in label order, are
        the clusters: their ranges come with the offsets (no marks and scan over m)."""
        ti.loop_config(serialize=True)
        for _ in range(1):
            for i in range(n):
                self.label_cursor[i] = 0
            for i in range(n):
                self.label_cursor[self.particle_cluster[i]] += self.particle_key_start[i + 1] - \
                    self.particle_key_start[i]
            total = 0
            clusters = 0
            for label in range(n):
                count = self.label_cursor[label]
                self.label_cursor[label] = total
                if count > 0:           # a cluster: its label's contacts, from ``total`` on
                    self.cluster_root[clusters] = label
                    self.cluster_start[clusters] = total
                    clusters += 1
                total += count
            self.cluster_count[None] = clusters
            self.cluster_start[clusters] = total
            for i in range(n):
                label = self.particle_cluster[i]
                self.label_cursor[label] = self._rank_own(contacts, i, self.contact_order, self.contact_label,
                                                          self.label_cursor[label])

    # ---------------------------------------------------------------- radix sort by label
    @ti.func
    def _radix_count(self, key: ti.template(), m: ti.i32, shift: ti.i32, nb: ti.i32):
        ti.loop_config(serialize=self.serial)
        for e in range(RADIX * nb):
            self.radix_histogram[e] = 0
        ti.loop_config(serialize=self.serial)
        for i in range(m):  # i32 atomics: the counts do not depend on the commit order
            d = (key[i] >> shift) & (RADIX - 1)
            ti.atomic_add(self.radix_histogram[d * nb + i // BLOCK], 1)

    @ti.func
    def _radix_scatter(self, key_in: ti.template(), value_in: ti.template(), key_out: ti.template(),
                       value_out: ti.template(), m: ti.i32, shift: ti.i32, nb: ti.i32):
        ti.loop_config(serialize=self.serial)
        for blk in range(nb):  # each block scatters its own slice in order: a stable sort
            for i in range(blk * BLOCK, ti.min(m, (blk + 1) * BLOCK)):
                key = key_in[i]
                slot = (key >> shift) & (RADIX - 1)
                pos = self.radix_histogram[slot * nb + blk]
                self.radix_histogram[slot * nb + blk] = pos + 1
                key_out[pos] = key
                value_out[pos] = value_in[i]

    # ---------------------------------------------------------------- cluster ranges
    @ti.func
    def _mark_cluster_starts(self, key: ti.template(), m: ti.i32):
        ti.loop_config(serialize=self.serial)
        for j in range(m):
            self.cluster_mark[j] = 1 if (j == 0 or key[j] != key[j - 1]) else 0
        self.cluster_mark[m] = 0

    @ti.func
    def _cluster_ranges(self, key: ti.template(), value: ti.template(), m: ti.i32):
        ti.loop_config(serialize=self.serial)
        for j in range(m):
            self.contact_order[j] = value[j]
            self.contact_label[j] = key[j]
            c = self.cluster_mark[j]  # clusters starting before j
            if j == 0 or key[j] != key[j - 1]:
                self.cluster_start[c] = j
                self.cluster_root[c] = key[j]
        self.cluster_count[None] = self.scan.total[0]
        self.cluster_start[self.scan.total[0]] = m

    @ti.func
    def _cluster_statistics(self, n: ti.i32):
        ti.loop_config(serialize=self.serial)
        for i in range(n):
            if self.particle_contact_start[i + 1] > self.particle_contact_start[i]:
                ti.atomic_add(self.particle_label_size[self.particle_cluster[i]], 1)
        ti.loop_config(serialize=True)          # 32 bins: no dispatch to the thread pool
        for b in range(HISTOGRAM_BINS):
            self.cluster_size_histogram[b] = 0
        self.cluster_largest[None] = 0
        self.cluster_most_contacts[None] = 0
        ti.loop_config(serialize=self.serial)
        for c in range(self.cluster_count[None]):
            count = self.cluster_start[c + 1] - self.cluster_start[c]
            self.cluster_contact_count[c] = count
            ti.atomic_max(self.cluster_most_contacts[None], count)
            size = self.particle_label_size[self.cluster_root[c]]
            self.cluster_size[c] = size
            bin_ = 0
            s = size
            while s > 1:
                s >>= 1
                bin_ += 1
            ti.atomic_add(self.cluster_size_histogram[ti.min(bin_, HISTOGRAM_BINS - 1)], 1)
            ti.atomic_max(self.cluster_largest[None], size)

    # ---------------------------------------------------------------- launcher
    def build(self, contacts, particle_count: int, stored: int | None = None) -> None:
        """Components, key order and cluster grouping of ``contacts`` over ``[0, particle_count)``.

        ``stored``: the caller's count of stored contacts when it has read it already (the
        World, after its overflow check), which saves two host reads."""
        n = int(particle_count)
        if stored is None:
            m = contacts.count()
            if contacts.overflowed():
                raise RuntimeError(f"contact buffer overflowed ({contacts.pushed()} > {contacts.capacity}); "
                                   "grow it and redo the step")
        else:
            m = int(stored)
        assert n <= self.particle_capacity and m <= self.contact_capacity
        self.contact_stored = m
        self.build_serial += 1
        # Components: hook and jump until a hook round changes nothing.  Rounds are launched
        # in batches as long as the last build needed (the contact graph changes little from
        # step to step), and the flag is read once per batch: a round after the fixed point
        # changes nothing, so the extra rounds of a batch only cost their launch and pass.
        # ``changed`` holds 1 + the last round that hooked anything.  The first round's
        # launch starts with the reset (every particle its own root, ``changed`` 0).
        if self.serial:     # components by a serial union-find, in the grouping's launch
            self.hook_rounds = 0
            self._group_kernel(contacts, m, n)
            return
        rounds = 0
        batch = max(1, self.hook_rounds)
        while True:
            left = batch
            while left > 0:         # two rounds a launch where two are due
                pair = 2 if left >= 2 else 1
                self._hook_and_jump(contacts, m, n, rounds, int(rounds == 0), pair)
                rounds += pair
                left -= pair
            last = int(self.changed[None])   # one host read per batch
            if last < rounds:                # round ``rounds - 1`` hooked nothing: fixed point
                break
            batch = 1
        self.hook_rounds = last + 1          # rounds needed: the hooking ones and one to confirm
        self._group_kernel(contacts, m, n)

    @ti.kernel
    def _group_kernel(self, contacts: ti.template(), m: ti.i32, n: ti.i32):
        # Everything after the components in one launch (its top-level loops run in this
        # order, each after the one before it, as 17 launches did: a launch costs ~25 us of
        # Taichi's front end, and the World builds clusters once per collision pass).
        if ti.static(self.serial):
            self._reset_loop(n, 1)
            self._union_find_serial(contacts, m, n)
        # Incidence lists (counting sort by particle) and the key order.
        self._count_incidence(contacts, m)
        self.scan.exclusive_in_kernel(self._contact_starts, 0, n + 1, 0)
        self.scan.exclusive_in_kernel(self._key_starts, 0, n + 1, 0)
        self._copy_start_to_fill(n)
        self._fill_incidence(contacts, m)
        if ti.static(self.deterministic):
            self._sort_incidence(contacts, n)
        pair = ti.static(((self.sort_key, self.sort_value), (self.contact_label, self.contact_order)))
        # where the (label, key) order lands (chosen here: a Taichi branch scopes its assignments)
        out = ti.static(pair[1] if self.serial else pair[self.radix_passes % 2])
        if ti.static(self.serial):
            # One thread: a counting sort by label in one pass, fused with the ranking.
            self._rank_and_group_serial(contacts, n)
        else:
            self._rank_keys(contacts, n)
            # Stable LSD radix sort of the key-ordered contacts by cluster label.
            nb = ti.max(1, (m + BLOCK - 1) // BLOCK)           # _blocks(m)
            for p in ti.static(range(self.radix_passes)):       # ping-pong between the two pairs
                src, dst = ti.static(pair[p % 2], pair[(p + 1) % 2])
                self._radix_count(src[0], m, p * RADIX_BITS, nb)
                self.scan.exclusive_in_kernel(self._radix_counts, 0, RADIX * nb, 0)
                self._radix_scatter(src[0], src[1], dst[0], dst[1], m, p * RADIX_BITS, nb)
        # Cluster ranges: a cluster starts where the label changes (serial: found with the
        # labels' offsets, in label order).
        if ti.static(not self.serial):
            self._mark_cluster_starts(out[0], m)
            self.scan.exclusive_in_kernel(self._cluster_marks, 0, m + 1, 0)
            self._cluster_ranges(out[0], out[1], m)
        self._cluster_statistics(n)

    @ti.kernel
    def _clear_statistics(self):
        self.cluster_count[None] = 0
        self.cluster_largest[None] = 0
        self.cluster_most_contacts[None] = 0
        self.cluster_start[0] = 0
        ti.loop_config(serialize=True)          # 32 bins: no dispatch to the thread pool
        for b in range(HISTOGRAM_BINS):
            self.cluster_size_histogram[b] = 0

    def clear(self, particle_count: int) -> None:
        """No clusters: every particle its own label, no incident contacts, statistics zero
        (the World's inert step, where nothing touches or approaches: ``sim.world``)."""
        n = int(particle_count)
        self.contact_stored = 0
        self.build_serial += 1
        self._reset(n)
        self._clear_statistics()

    # ---------------------------------------------------------------- host views
    def statistics(self) -> dict:
        """The paper's "cluster events" for ``run.json``: count, largest, log2 size histogram."""
        hist = histogram_list(self.cluster_size_histogram.to_numpy())
        return {"cluster_count": int(self.cluster_count[None]),
                "cluster_largest": int(self.cluster_largest[None]),
                "cluster_size_histogram_log2": hist,
                "hook_rounds": int(self.hook_rounds)}
