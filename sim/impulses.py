"""Impulse solvers: collision impulses (paper §6, Eq. 9-10) and contact impulses (§7, Eq. 11).

Both solvers iterate over the contacts of each cluster in Gauss-Seidel order.  Three modes:

* ``"parallel"`` (default): the contact graph (contacts adjacent when they share a
  particle) is coloured, deterministically, by Jones-Plassmann with fixed priorities
  (a hash of each contact's key rank, ties broken by the rank).  Gauss-Seidel then runs
  colour by colour, one parallel loop per colour: contacts of one colour share no
  particle, so each particle is written at most once per colour, without atomics, and
  the result does not depend on the order inside a colour, the thread count or the push
  order of the narrow phase.  This is parallel inside one big cluster too.
* ``"cluster"``: the paper's parallel algorithm (clusters in parallel, each cluster's
  contacts one after another in key order; the CPU's default, ``app.builder``).  Alone it
  degrades to one thread when one cluster holds nearly every particle (piles, dam breaks):
  clusters of more than ``sim.slabs.BIG_CLUSTER`` contacts are swept in the slab order
  instead (``sim.slabs``: slabs of one parity in parallel, Gauss-Seidel in a fixed
  permutation).
* ``"sequential"``: the paper's sequential algorithm, the reference: one thread, clusters
  one after another, contacts in (cluster, key) order (``Clusters.contact_order``).

Collision impulses (Eq. 9-10), iterative form.  For a contact with normal n (b -> a) and
relative normal velocity ``v_ab . n = (v_a - v_b) . n``:

    J = -(1 + e) (v_ab . n) / (1/m_a + 1/m_b)          # Eq. 10, n . n = 1
    v_a += J/m_a n,   v_b -= J/m_b n                    # Eq. 9

applied to the *current* approach velocity, only while the pair approaches and the gap
closes within the step (``gap + h v_ab.n < 0``), sweep after sweep until no contact
approaches (or ``iterations`` sweeps).  Computing restitution once from the pre-solve
velocity would turn a touching Newton's cradle into a lump; the iterative form passes the
impulse down the chain.  Restitution ``e`` applies only where the approach speed exceeds
``threshold`` (else ``e = 0``), so resting piles do not jitter.  Particle-particle contacts
use ``restitution``; contacts with static collider c use ``collider_restitution[c]``.
Each particle's ``particle_impact_toi`` gets the smallest ``contact_toi`` of the contacts
that gave it a restitution impulse (e > 0 after the threshold; 0 where none), so the position update
``x + h (s v_impact + (1 - s) v)`` bounces it from where it hit.

Contact impulses (Eq. 11), departure from the paper.  The paper's ``J = m penetration/h``
pushes the whole penetration out as velocity every step, which adds energy to a settling
pile.  Here the contact impulse is a projected Gauss-Seidel on the velocity constraint

    v_ab . n >= -gap/h                         (gap >= 0: the gap may close, not more)
    v_ab . n >= min(-gap/h, max_push_speed)    (gap <  0: push out, capped)

with the accumulated normal impulse of each contact clamped to stay >= 0 (contacts push,
never pull).  With the cap, a penetration of depth d is removed in d / (h max_push_speed)
steps, and the push-out adds at most ``m max_push_speed**2 / 2`` of kinetic energy.

Layout.  One job per class, one Gauss-Seidel kernel family for all of them:

* ``ContactColouring``: the Jones-Plassmann colouring and the contacts grouped by colour;
* ``CollisionImpulses`` (Eq. 9-10), ``ContactImpulses`` (Eq. 11 + warm start) and
  ``PushOut`` (split-impulse push-out): each an *operation*, a ``@ti.func apply(...)`` on
  one contact plus its own fields and parameters;
* ``GaussSeidel``: one kernel per sweep order (``sweep_colours``: a sweep colour by colour;
  ``sweep_clusters``: every cluster's contacts in key order, clusters in parallel or one
  after another), which takes the operation as a compile-time argument (``ti.template()``);
* ``ImpulseSolver``: the facade the World calls (``solve_collisions``, ``solve_contacts``).

Host reads.  The step keeps its counters on the device: the collision sweeps in colour
order are all launched (at most ``iterations``), and a sweep after one that applied no
impulse does nothing (a device flag); the colouring launches its rounds in batches (as many
as the last colouring needed, then ``COLOUR_ROUND_BATCH``, doubling), a round after the last
one being a no-op.  A solve reads the sweep count once, and the colouring one status vector
per batch (usually one).
"""

import taichi as ti

from .hashing import hash_u32
from .scan import Counts, PrefixScan
from .runtime import current, data_oriented, serial_loops
from . import slabs as slabs_module
from .slabs import MAX_SLABS, SPREAD, SlabOrder

MAX_COLOURS = 64      # the colouring uses at most max contact degree + 1 colours
COLOUR_STEP = 8      # the fewest colours a sweep kernel is compiled for (then 16, 32, 64)
COLOUR_ROUND_BATCH = 4  # Jones-Plassmann rounds per host check of "all coloured" (then doubling)
MODES = ("parallel", "cluster", "sequential")
_NOT_HIT = 2.0        # impact toi sentinel while solving (> 1: no impact yet)


@ti.func
def closes_or_overlaps(state, contacts, k, h):
    """Contact k's gap closes within the step under the current velocities or it already
    overlaps: ``gap + h min(v_ab.n, 0) < 0`` (the liveness test of ``GaussSeidel.mark_live``
    and of the World's inert gate; ``h`` in the contacts' precision)."""
    a = contacts.contact_a[k]
    b = contacts.contact_b[k]
    vn = state.particle_v[a].dot(contacts.contact_normal[k])
    if b >= 0:
        vn -= state.particle_v[b].dot(contacts.contact_normal[k])
    return contacts.contact_gap[k] + h * ti.min(vn, 0.0) < 0


@ti.func
def _first_at_least(start, count, value):
    """The first c in [0, count] with start[c] >= value (start non-decreasing; count if none)."""
    lo = 0
    hi = count
    while lo < hi:
        mid = (lo + hi) // 2
        if start[mid] < value:
            lo = mid + 1
        else:
            hi = mid
    return lo


# ContactColouring.status entries (one vector: one host read per check)
_DONE, _ROUNDS, _OVERFLOW, _COLOURS = 0, 1, 2, 3


@ti.kernel
def _parameter_kernel(field: ti.template(), a: ti.f64, b: ti.f64, c: ti.f64, d: ti.f64):
    """``field`` (a real field of 2-4 values) <- (a, b, c, d)[:len]: one launch with scalar
    arguments, rounded to the field's precision as ``from_numpy`` of a float32 array rounds
    them (a ``from_numpy`` of a few values costs ~0.2 ms on the 2-core VM: numpy's copy and an
    external-array kernel; the collision solve set its parameters on every pass)."""
    n = ti.static(field.shape[0])
    field[0] = ti.cast(a, field.dtype)
    field[1] = ti.cast(b, field.dtype)
    if ti.static(n > 2):
        field[2] = ti.cast(c, field.dtype)
    if ti.static(n > 3):
        field[3] = ti.cast(d, field.dtype)


def gauss_seidel_tail(relaxation: float, tail: int, iterations: int) -> int:
    """How many of ``iterations`` Eq. 11 sweeps, the last ones, run at omega 1: ``tail``, at
    most all of them, and none when ``relaxation`` is 1 (every sweep is Gauss-Seidel then)."""
    return min(int(tail), int(iterations)) if relaxation != 1.0 else 0


def _set_parameters(field, values, held):
    """Write ``values`` into ``field`` unless they are the ``held`` ones (the host's copy of what
    the field holds: nothing else writes these fields); returns the new held values."""
    values = tuple(float(v) for v in values)
    if values != held:
        _parameter_kernel(field, *values, *(0.0,) * (4 - len(values)))
    return values


# ==================================================================== colouring
@data_oriented
class ContactColouring:
    """Deterministic Jones-Plassmann colouring of the contact graph (contacts adjacent when
    they share a particle), and the contacts grouped by colour for the sweeps:
    colour c owns ``colour_contact[colour_start[c] : colour_start[c + 1]]``."""

    def __init__(self, contact_capacity: int):
        C = int(contact_capacity)
        self.contact_colour = ti.field(ti.i32, C)             # colour of contact k, (C,)
        self.contact_colour_next = ti.field(ti.i32, C)        # colour after this JP round, (C,)
        self.contact_priority = ti.field(ti.u32, C)           # JP priority: hash of the key rank
        self.colour_size = ti.field(ti.i32, MAX_COLOURS)      # contacts per colour
        self.colour_start = ti.field(ti.i32, MAX_COLOURS + 1)  # offsets into colour_contact
        self.colour_fill = ti.field(ti.i32, MAX_COLOURS)       # write cursor
        self.colour_contact = ti.field(ti.i32, C)             # contacts grouped by colour, (C,)
        self.uncoloured = ti.field(ti.i32, ())                # 1: a contact is left after this round
        self.status = ti.field(ti.i32, 4)                     # done, rounds, overflow, colours used
        self.scan = PrefixScan(MAX_COLOURS)
        self._colour_counts = Counts(self.colour_size, self.colour_start, self.colour_fill)
        self._coloured_build = None
        self.colouring_ok = True
        self.colour_fallbacks = 0   # steps solved in cluster order because colours overflowed
        self.colours = 0
        self.colour_rounds = 0

    @ti.func
    def _higher(self, clusters: ti.template(), q, k):
        """Jones-Plassmann priority order: hash of the key rank, ties by the rank."""
        hq = self.contact_priority[q]
        hk = self.contact_priority[k]
        return (hq > hk) or (hq == hk and clusters.contact_key_rank[q] > clusters.contact_key_rank[k])

    @ti.kernel
    def _colour_reset(self, clusters: ti.template(), m: ti.i32):
        for s in range(4):
            self.status[s] = 0
        for k in range(m):
            self.contact_colour[k] = -1
            self.contact_colour_next[k] = -1
            self.contact_priority[k] = hash_u32(clusters.contact_key_rank[k])

    @ti.kernel
    def _colour_round(self, contacts: ti.template(), clusters: ti.template(), m: ti.i32):
        # One round; a no-op once a round has coloured the last contacts (status done).
        end = 0
        if self.status[_DONE] == 0:
            end = m
            self.uncoloured[None] = 0
        for k in range(end):
            if self.contact_colour[k] < 0:
                is_max = 1
                used_low = ti.u32(0)
                used_high = ti.u32(0)
                for side in ti.static(range(2)):
                    p = contacts.contact_a[k] if side == 0 else contacts.contact_b[k]
                    if p >= 0:
                        for j in range(clusters.particle_contact_start[p],
                                       clusters.particle_contact_start[p + 1]):
                            q = clusters.particle_contact_list[j]
                            if q != k:
                                cq = self.contact_colour[q]   # colours of the previous rounds
                                if cq < 0:
                                    if self._higher(clusters, q, k):
                                        is_max = 0
                                elif cq < 32:
                                    used_low |= ti.u32(1) << ti.cast(cq, ti.u32)
                                else:
                                    used_high |= ti.u32(1) << ti.cast(cq - 32, ti.u32)
                if is_max == 1:
                    colour = -1
                    for c in range(MAX_COLOURS):
                        if colour < 0:
                            used = ti.u32(0)
                            if c < 32:
                                used = (used_low >> ti.cast(c, ti.u32)) & ti.u32(1)
                            else:
                                used = (used_high >> ti.cast(c - 32, ti.u32)) & ti.u32(1)
                            if used == 0:
                                colour = c
                    if colour < 0:
                        self.status[_OVERFLOW] = 1
                        colour = MAX_COLOURS - 1
                    self.contact_colour_next[k] = colour
                else:
                    self.uncoloured[None] = 1
        for k in range(end):  # commit the round (a second parallel loop: after the first)
            c = self.contact_colour_next[k]
            if self.contact_colour[k] < 0 and c >= 0:   # newly coloured: colours in use
                ti.atomic_max(self.status[_COLOURS], c + 1)
            self.contact_colour[k] = c
        if self.status[_DONE] == 0:
            self.status[_ROUNDS] += 1
            if self.uncoloured[None] == 0:
                self.status[_DONE] = 1

    @ti.kernel
    def _colour_group(self, clusters: ti.template(), m: ti.i32):
        # Counting sort of the contacts by colour: count, scan (sim.scan), scatter.
        for c in range(MAX_COLOURS):
            self.colour_size[c] = 0
        for k in range(m):
            ti.atomic_add(self.colour_size[self.contact_colour[k]], 1)
        self.scan.exclusive_in_kernel(self._colour_counts, 0, MAX_COLOURS, 0)
        self.colour_start[MAX_COLOURS] = self.scan.total[0]
        # Results do not depend on the order inside a colour (its contacts share no
        # particle); (cluster, key) order keeps particle reads close in memory.  One serial
        # pass: O(m), small next to the colouring rounds.
        ti.loop_config(serialize=True)
        for j in range(m):
            k = clusters.contact_order[j]
            c = self.contact_colour[k]
            self.colour_contact[self.colour_fill[c]] = k
            self.colour_fill[c] += 1

    def colour(self, contacts, clusters) -> int:
        """Colour the contact graph of the last ``clusters.build``; returns the colour count
        (-1 when the colours overflowed: the caller then solves in cluster order)."""
        m = clusters.contact_stored
        self._colour_reset(clusters, m)
        # Rounds are launched in batches, one host read of the status per batch.  The first
        # batch is as long as the last colouring (the contact set changes little from step to
        # step: usually one read), then COLOUR_ROUND_BATCH, doubling (reads ~ log rounds).
        batch = max(COLOUR_ROUND_BATCH, self.colour_rounds)
        following = COLOUR_ROUND_BATCH
        while True:
            for _ in range(batch):
                self._colour_round(contacts, clusters, m)
            done, rounds, overflow, used = (int(s) for s in self.status.to_numpy())   # host read
            if done:
                break
            batch, following = following, 2 * following
        self._coloured_build = (id(clusters), clusters.build_serial)
        self.colour_rounds = rounds
        if overflow:
            # a particle with more than MAX_COLOURS - 1 contacts (e.g. every pair of a gas moving
            # many box widths per step is speculative): this step falls back to the cluster order
            self.colouring_ok = False
            self.colour_fallbacks += 1
            return -1
        self.colouring_ok = True
        self._colour_group(clusters, m)
        self.colours = used
        return self.colours

    def sweep_colours(self) -> int:
        """Colour count the sweep kernels unroll (one compiled variant per value; empty
        colours are empty loops): the next power of two >= max(COLOUR_STEP, colours), so a
        run compiles at most four variants (8, 16, 32, 64) however its colour count moves."""
        c = max(COLOUR_STEP, self.colours)
        return min(MAX_COLOURS, 1 << (c - 1).bit_length())

    def ensure(self, contacts, clusters) -> bool:
        """Colour if this cluster build is not coloured yet; False when the colours overflowed
        (the caller then solves in the "cluster" order, which needs no colours)."""
        if self._coloured_build != (id(clusters), clusters.build_serial):
            self.colour(contacts, clusters)
        return self.colouring_ok


# ==================================================================== gathered big clusters
def _packs(op) -> bool:
    """Whether ``op`` has a sweep from gathered fields (``apply_packed``)."""
    return bool(getattr(op, "packs", False))


STREAMS = 4         # interleaved runs of a big cluster's key order (bench/bench_sweep_order.py)
RUN = 0             # >0: interleave within blocks of STREAMS * RUN key-order contacts; 0: whole cluster
PACKED_MIN = 256    # contacts from which a cluster's sweeps read gathered fields


@data_oriented
class PackedClusters:
    """The cluster order's big clusters (at least ``min_contacts`` contacts, not swept in
    slabs) gathered for their sweeps: cluster c's contacts at positions ``cluster_start[c]``
    on, in its *visit order*, ``STREAMS`` interleaved runs of its key order (visit u = t S +
    s is key-order position s q + t, q = ceil(L / S); the last run is the short one).  A
    serial sweep in key order waits at every contact for the last one's store of the shared
    particle's velocity; in the visit order consecutive updates rarely share a particle, so
    the CPU overlaps them, and the fields read are consecutive (measured 1.7x a sweep at the
    same residual: docs/benchmarks.md, "What bounds the giant cluster's sweeps").  The visit
    order is another Gauss-Seidel order of the same contacts (``tests/test_impulses.py``
    sweeps it in numpy)."""

    def __init__(self, contact_capacity: int, real, min_contacts: int = PACKED_MIN):
        C = int(contact_capacity)
        self.streams, self.run = STREAMS, RUN     # the visit order (read when the World is built)
        self.min_contacts = max(int(min_contacts), self.streams * self.streams)   # (S - 1) q < L: one short run
        self.k = ti.field(ti.i32, C)              # the buffer index of gathered position j
        self.a = ti.field(ti.i32, C)
        self.b = ti.field(ti.i32, C)
        self.normal = ti.Vector.field(3, real, C)
        self.gap = ti.field(real, C)
        self.w = ti.Vector.field(2, real, C)      # inverse masses of a and b (0: a collider)
        self.acc = ti.field(real, C)              # the operation's accumulator at position j

    @ti.func
    def visit(self, pos, L):
        """Position in the visit order of key-order position ``pos`` of a cluster of L contacts
        (the S - 1 full runs have q contacts, the last r = L - (S - 1) q; visits of the last
        run past r are holes, and the t - r of them before visit u = t S + s are skipped).
        With ``run`` > 0 (a benchmark variant, bench/ab_visit_order.py) the same inside every
        block of S run key-order contacts, a last block of fewer than S S in key order."""
        S = ti.static(self.streams)
        base = 0
        n = L
        if ti.static(self.run > 0):
            base = (pos // (S * self.run)) * (S * self.run)
            n = ti.min(S * self.run, L - base)
        v = pos - base
        if n >= S * S:
            q = (n + S - 1) // S
            s = v // q
            t = v - s * q
            v = t * S + s - ti.max(0, t - (n - (S - 1) * q))
        return base + v

    @ti.func
    def gathers(self, gs: ti.template(), c, L):
        """1 where cluster c (L contacts) is swept from the gathered fields."""
        on = 0
        if L >= self.min_contacts:
            on = 1
            if ti.static(gs.has_slabs):
                if gs.slabs_on[None] == 1 and L > gs.slabs.big_cluster:
                    on = 0
        return on

    @ti.kernel
    def gather(self, gs: ti.template(), op: ti.template(), model: ti.template(), contacts: ti.template(),
               clusters: ti.template(), geometry: ti.i32):
        # ``geometry`` 0: the contacts, masses and clusters are those of the last gather (a
        # later operation of the same solve), so only the accumulator is gathered
        for c in range(clusters.cluster_count[None]):
            lo = clusters.cluster_start[c]
            L = clusters.cluster_contact_count[c]
            if self.gathers(gs, c, L) == 1:
                if geometry == 0:
                    for j in range(lo, lo + L):
                        self.acc[j] = op.accumulator[self.k[j]]
                else:
                    for pos in range(L):
                        k = clusters.contact_order[lo + pos]
                        j = lo + self.visit(pos, L)
                        a = contacts.contact_a[k]
                        b = contacts.contact_b[k]
                        self.k[j] = k
                        self.a[j] = a
                        self.b[j] = b
                        self.normal[j] = contacts.contact_normal[k]
                        self.gap[j] = contacts.contact_gap[k]
                        wb = ti.cast(0.0, self.gap.dtype)
                        if b >= 0:
                            wb = model.particle_inv_mass[b]
                        self.w[j] = ti.Vector([model.particle_inv_mass[a], wb])
                        self.acc[j] = op.accumulator[k]

    @ti.kernel
    def scatter(self, gs: ti.template(), op: ti.template(), clusters: ti.template()):
        for c in range(clusters.cluster_count[None]):
            lo = clusters.cluster_start[c]
            L = clusters.cluster_contact_count[c]
            if self.gathers(gs, c, L) == 1:
                for j in range(lo, lo + L):
                    op.accumulator[self.k[j]] = self.acc[j]


# ==================================================================== Gauss-Seidel sweeps
@data_oriented
class GaussSeidel:
    """The sweep kernels, one per order, each taking the operation as a template.

    An operation ``op`` provides ``@ti.func apply(state, model, contacts, extra, k)`` (one
    update of contact k; returns 1 when it changed something that counts as a hit, else 0)
    and ``until_settled`` (a Python bool): True stops a cluster's sweeps after a sweep with
    no hit, and, in colour order, makes every sweep after such a sweep a no-op (device flags
    ``op.settled``, ``op.hits``, ``op.sweep_count``; ``op.sweeps_max`` in cluster order).
    ``extra``: a field the operation reads (the collider restitution), or any field.
    """

    def __init__(self, colouring: ContactColouring, particle_capacity: int, slabs=None, workers: int = 0,
                 packed=None):
        self.colouring = colouring
        # the cluster order's big clusters swept from gathered fields (``PackedClusters``;
        # None: every cluster through ``contact_order``)
        self.packed = packed
        self.has_packed = packed is not None
        self.serial = serial_loops(particle_capacity)   # light loops on one thread (sim.runtime)
        # CPU threads the cluster order balances its clusters over (0: one loop iteration
        # per cluster, as on a GPU): Taichi's CPU backend runs a loop of up to 512 clusters on
        # one thread and splits a longer one into equal index ranges, whatever the clusters hold
        self.workers = int(workers)
        # the cluster order's giant clusters, swept in slabs on several threads (sim.slabs);
        # None: one thread per cluster whatever its size (Vulkan, or asked for)
        self.slabs = slabs
        self.has_slabs = slabs is not None
        self.lanes = slabs_module.LANES         # slabs a worker sweeps at once (same bits for any)
        # host: sweep big clusters in slabs this solve (``note_most_contacts`` turns it off
        # while the last frame had no cluster of more than the threshold: no slab launches);
        # device: the same for the kernels (a big cluster is swept by one or the other)
        self.use_slabs = self.has_slabs
        self.slabs_on = ti.field(ti.i32, ())
        self._slabs_on_host = 0
        # 1: cluster label l has a contact some operation could change (``mark_live``, which
        # writes every cluster's label, the only labels the sweeps read); the sweeps skip the
        # contacts of the other clusters (exact: see ``mark_live``)
        self.label_live = ti.field(ti.i32, int(particle_capacity))

    @ti.kernel
    def mark_live(self, state: ti.template(), model: ti.template(), contacts: ti.template(),
                  clusters: ti.template(), impulse: ti.template(), h: ti.f64):
        """Which clusters a solve must visit.  A contact is *live* when its gap closes within
        the step under the current velocities or already overlaps, ``gap + h min(v_ab.n, 0) <
        0``, or it carries a warm-start impulse (``impulse[k] > 0``).  Every operation is a
        no-op on a contact that is not live: a collision needs ``gap + h v_ab.n < 0`` with
        ``v_ab.n < 0``; Eq. 11 changes the impulse only where ``v_ab.n < -max(gap, 0)/h``
        or the accumulated impulse is > 0; the push-out only where ``gap + h v_ab.n < -slop``.
        Velocities change only through such a change, so in a cluster with no live contact
        nothing changes in any sweep: skipping it gives the same bits.  A block in free fall
        (first-shell contacts, none closing) then costs no sweep at all.  Each cluster's
        contacts are tested until its first live one (a landed block or a dam is one cluster,
        and its first contacts are live: one test, not one per contact); every label the
        sweeps read is a cluster's."""
        hh = ti.cast(h, contacts.contact_gap.dtype)
        ti.loop_config(serialize=self.serial)
        for c in range(clusters.cluster_count[None]):
            live = 0
            for j in range(clusters.cluster_start[c], clusters.cluster_start[c + 1]):
                k = clusters.contact_order[j]
                if closes_or_overlaps(state, contacts, k, hh) or impulse[k] > 0:
                    live = 1
                    break
            self.label_live[clusters.cluster_root[c]] = live

    @ti.kernel
    def sweep_colours(self, op: ti.template(), colours: ti.template(), state: ti.template(),
                      model: ti.template(), contacts: ti.template(), clusters: ti.template(),
                      extra: ti.template()):
        # One Gauss-Seidel sweep: one parallel loop per colour (unrolled), in colour order.
        active = 1
        if ti.static(op.until_settled):
            active = 1 - op.settled[None]
            if active == 1:
                op.hits[None] = 0
        for c in ti.static(range(colours)):
            lo = self.colouring.colour_start[c]
            hi = self.colouring.colour_start[c + 1]
            if active == 0:
                hi = lo
            for j in range(lo, hi):
                k = self.colouring.colour_contact[j]
                if self.label_live[clusters.particle_cluster[contacts.contact_a[k]]] == 1:
                    hit = op.apply(state, model, contacts, extra, k)
                    if ti.static(op.until_settled):
                        if hit:
                            op.hits[None] = 1
        if ti.static(op.until_settled):
            if active == 1:
                op.sweep_count[None] += 1
                if op.hits[None] == 0:
                    op.settled[None] = 1

    @ti.func
    def _cluster(self, op: ti.template(), state: ti.template(), model: ti.template(),
                 contacts: ti.template(), clusters: ti.template(), extra: ti.template(), c, iterations,
                 skip_dead: ti.template()):
        """``iterations`` sweeps over cluster c's contacts in key order (fewer if settled);
        none where the cluster is not live (``mark_live``; not in the sequential reference,
        ``skip_dead`` False)."""
        lo = clusters.cluster_start[c]
        hi = lo + clusters.cluster_contact_count[c]
        sweeps = 0
        rounds = iterations
        if ti.static(skip_dead):
            if self.label_live[clusters.cluster_root[c]] == 0:
                rounds = 0
            if ti.static(self.has_slabs):
                if self.slabs_on[None] == 1 and hi - lo > self.slabs.big_cluster:
                    rounds = 0                   # swept in slabs (``sweep_slabs``)
        gathered = 0
        if ti.static(skip_dead and self.has_packed and _packs(op)):
            gathered = self.packed.gathers(self, c, hi - lo)
        for _ in range(rounds):
            hits = 0
            first = lo                           # of the key-order loop
            if ti.static(skip_dead and self.has_packed and _packs(op)):
                if gathered == 1:                # (PackedClusters: gathered in the visit order)
                    for j in range(lo, hi):
                        hits += op.apply_packed(state, self.packed, j)
                    first = hi
            for j in range(first, hi):
                hits += op.apply(state, model, contacts, extra, clusters.contact_order[j])
            sweeps += 1
            if ti.static(op.until_settled):
                if hits == 0:
                    break
        if ti.static(op.until_settled):
            ti.atomic_max(op.sweeps_max[None], sweeps)

    @ti.kernel
    def sweep_clusters(self, op: ti.template(), serial: ti.template(), state: ti.template(),
                       model: ti.template(), contacts: ti.template(), clusters: ti.template(),
                       extra: ti.template(), iterations: ti.i32):
        # serial: the paper's sequential reference (clusters one after another, one thread);
        # else the paper's parallel algorithm (clusters in parallel): on the CPU, worker w of
        # ``workers`` (one per thread, SPREAD iterations each) takes the clusters whose
        # contacts start in the w-th equal share of the contact order.  Clusters share no
        # particle, so the bits do not depend on who sweeps which.
        if ti.static(serial or self.workers == 0):
            ti.loop_config(serialize=serial)
            for c in range(clusters.cluster_count[None]):
                self._cluster(op, state, model, contacts, clusters, extra, c, iterations, ti.static(not serial))
        else:
            W = ti.static(self.workers)
            count = clusters.cluster_count[None]
            total = clusters.cluster_start[count]
            for u in range(W * SPREAD):
                if u % SPREAD == 0:
                    w = u // SPREAD
                    c0 = _first_at_least(clusters.cluster_start, count, (w * total) // W)
                    c1 = count
                    if w < W - 1:
                        c1 = _first_at_least(clusters.cluster_start, count, ((w + 1) * total) // W)
                    for c in range(c0, c1):
                        self._cluster(op, state, model, contacts, clusters, extra, c, iterations, True)

    def note_most_contacts(self, contacts: int) -> None:
        """The slab hint, from the host's last copy of the cluster events (once a frame): the
        slab sweeps (and their order's build) run while the last frame had a cluster of more
        than their threshold of contacts, else their launches are skipped (a fountain's pool
        of 41k contacts paid ~10 ms a step for slab launches with nothing in them).  A cluster
        that grows past the threshold within a frame is swept in the cluster order until the
        next copy, which is correct, only slower.  0 (no cluster: free fall, no solve at all)
        keeps the last choice, so a falling block sweeps in slabs from its first contact."""
        if self.has_slabs and contacts > 0:
            self.use_slabs = contacts > self.slabs.big_cluster

    @ti.kernel
    def sweep_slabs(self, op: ti.template(), state: ti.template(), model: ti.template(),
                    contacts: ti.template(), clusters: ti.template(), extra: ti.template(),
                    lanes: ti.template()):
        """One sweep over the big clusters' contacts in slab order (sim.slabs): even slabs in
        parallel, odd slabs in parallel, the remainder on one thread.  An until-settled
        operation's sweep after one with no hit is a no-op (``op.settled``), and its sweeps
        count into ``op.sweeps_max`` as a cluster's do (a sweep counts where it met a live
        contact).  ``lanes``: slabs a worker sweeps at once (sim.slabs.LANES; 1: one after
        another), the same bits either way."""
        slabs = self.slabs
        active = 1
        if ti.static(op.until_settled):
            active = 1 - op.settled[None]
        if active == 1:
            slabs.live[None] = 0
            if ti.static(op.until_settled):
                op.hits[None] = 0
        # one worker per SPREAD iterations: Taichi's CPU backend runs a loop of up to 512
        # iterations on one thread and splits longer ones into one contiguous range per
        # thread, so each thread gets one worker (sim.slabs.SlabOrder.workers)
        W = ti.static(slabs.workers)
        for p in ti.static(range(2)):
            for u in range(W * SPREAD * active):
                if u % SPREAD == 0:
                    w = u // SPREAD
                    q0 = slabs.worker_first[p, w]
                    q1 = slabs.worker_first[p, w + 1]
                    for g in range((q1 - q0 + lanes - 1) // lanes):
                        slabs.sweep_tasks(self, op, state, model, contacts, clusters, extra, p,
                                          q0 + g * lanes, q1, lanes)
        ti.loop_config(serialize=True)
        for _ in range(active):
            slabs.sweep_task(self, op, state, model, contacts, clusters, extra, MAX_SLABS)
        if ti.static(op.until_settled):
            if active == 1 and slabs.live[None] == 1:
                op.sweep_count[None] += 1
                op.sweeps_max[None] = ti.max(op.sweeps_max[None], op.sweep_count[None])
                if op.hits[None] == 0:
                    op.settled[None] = 1

    def sweep(self, op, mode: str, iterations: int, state, model, contacts, clusters, extra,
              gathered: bool = False) -> None:
        """``iterations`` sweeps of ``op`` in the order of ``mode`` (colours: coloured first).
        Parallel and cluster orders visit the live clusters only (``mark_live`` first); the
        cluster order sweeps its big clusters in slabs (``sweep_slabs``, after the others).
        ``gathered``: the last sweep call packed these same contacts, masses and clusters
        (an earlier operation of the same solve), so its gathered geometry is reused."""
        if mode == "parallel":
            colours = self.colouring.sweep_colours()
            for _ in range(int(iterations)):
                self.sweep_colours(op, colours, state, model, contacts, clusters, extra)
        else:
            slabs = mode == "cluster" and self.has_slabs and self.use_slabs
            if self.has_slabs and int(slabs) != self._slabs_on_host:
                self.slabs_on[None] = int(slabs)       # a host write, no read
                self._slabs_on_host = int(slabs)
            packed = mode == "cluster" and self.has_packed and _packs(op)
            if packed:
                self.packed.gather(self, op, model, contacts, clusters, int(not gathered))
            self.sweep_clusters(op, mode == "sequential", state, model, contacts, clusters, extra,
                                int(iterations))
            if packed:
                self.packed.scatter(self, op, clusters)
            if slabs:
                # an until-settled operation's flags and counts start at 0 (its ``begin``)
                self.slabs.ensure(state, model, contacts, clusters)
                for _ in range(int(iterations)):
                    self.sweep_slabs(op, state, model, contacts, clusters, extra, self.lanes)


# ==================================================================== collision impulses
@data_oriented
class CollisionImpulses:
    """Eq. 9-10 restitution impulses, swept until no contact approaches; impact times."""

    until_settled = True

    def __init__(self, real, particle_capacity: int):
        self.real = real
        self.serial = serial_loops(particle_capacity)   # light loops on one thread (sim.runtime)
        self.label_toi = ti.field(real, int(particle_capacity))   # earliest impact of each cluster label
        self.x_saved = ti.Vector.field(3, real, int(particle_capacity))  # step-start positions during a recheck
        self.parameter = ti.field(real, 4)        # h, restitution, threshold, record toi (a field: compiled once)
        self._held = None                         # the values ``parameter`` holds (host copy)
        self.hits = ti.field(ti.i32, ())          # 1: the current colour-order sweep applied an impulse
        self.settled = ti.field(ti.i32, ())       # 1: a colour-order sweep applied none (the rest skip)
        self.sweep_count = ti.field(ti.i32, ())   # colour-order sweeps run
        self.sweeps_max = ti.field(ti.i32, ())    # most sweeps any cluster needed (cluster order)

    def set_parameters(self, h, restitution, threshold, record_toi=1.0) -> None:
        self._held = _set_parameters(self.parameter, (h, restitution, threshold, record_toi), self._held)

    @ti.func
    def apply(self, state: ti.template(), model: ti.template(), contacts: ti.template(),
              collider_restitution: ti.template(), k):
        """One Eq. 9-10 impulse on contact k if it approaches and closes within the step."""
        h = self.parameter[0]
        threshold = self.parameter[2]
        a = contacts.contact_a[k]
        b = contacts.contact_b[k]
        n = contacts.contact_normal[k]
        wa = model.particle_inv_mass[a]
        va = state.particle_v[a]
        wb = ti.cast(0.0, self.real)
        vb = ti.Vector.zero(self.real, 3)
        e = self.parameter[1]
        if b >= 0:
            wb = model.particle_inv_mass[b]
            vb = state.particle_v[b]
        else:
            e = collider_restitution[-b - 1]
        vn = (va - vb).dot(n)
        hit = 0
        # A collision: approaching faster than the threshold, and closing within the step.
        # Slower approaches are resting contact, left to the contact solver (Eq. 11).
        if -vn > threshold and vn < 0 and contacts.contact_gap[k] + h * vn < 0 and wa + wb > 0:
            j = -(1.0 + e) * vn / (wa + wb)            # Eq. 10
            state.particle_v[a] = va + (j * wa) * n    # Eq. 9
            if b >= 0:
                state.particle_v[b] = vb - (j * wb) * n
            # The particle bounces from the impact point, not from where it would have gone.
            # Only for a contact whose gap closes under the step-start velocities (toi < 1).
            # A speculative contact (toi 1) closes only because the solve changed the
            # velocities (the ball below stopped): the particle then moves with its solved
            # velocity, which the contact solver keeps clear of its neighbours (recording
            # toi 1 moved it the whole step at its pre-impulse velocity: measured 15 % r
            # overlaps in a falling column, tests/test_shock.py).
            toi = contacts.contact_toi[k]
            if toi < 1.0 and self.parameter[3] > 0:
                state.particle_impact_toi[a] = ti.min(state.particle_impact_toi[a], toi)
                if b >= 0:
                    state.particle_impact_toi[b] = ti.min(state.particle_impact_toi[b], toi)
            hit = 1
        return hit

    @ti.func
    def _cluster_earliest(self, state: ti.template(), clusters: ti.template(), n):
        """label_toi[c] = the earliest impact time recorded in cluster c (the sentinel where
        none); two top-level loops of the calling kernel.  Float atomic_min is exact in any
        order: deterministic."""
        ti.loop_config(serialize=self.serial)
        for i in range(n):
            self.label_toi[i] = _NOT_HIT
        ti.loop_config(serialize=self.serial)
        for i in range(n):
            s = state.particle_impact_toi[i]
            if s <= 1.0:
                ti.atomic_min(self.label_toi[clusters.particle_cluster[i]], s)

    @ti.kernel
    def shift_to_effective(self, state: ti.template(), clusters: ti.template(), start: ti.template(), h: ti.f64):
        """Positions to the *effective start* of the step's second leg, for a recheck's
        detection: ``x' = x + s h (v_impact - v)``, with s the impact time the position update
        would use if the step ended now (the cluster's earliest, as ``finish``).  Then
        ``x' + t h v`` is the particle's true path for t >= s and ends where the step ends it,
        so a recheck finds the contacts that the solved velocities close after the impacts
        (from the step-start positions with the solved velocities it would see a path the
        particle never takes: it flies at v_impact until s).  Before s the effective path is
        fictitious (two particles that bounced off each other pass through each other on
        it), so ``start`` (the narrow phase's ``particle_start``) gets s: the narrow phase
        tests a pair of one cluster and a particle-collider pair from s on
        (``_PairVisitor.test``).  ``restore`` puts x back, bit for bit; ``finish_recheck``
        start to 0."""
        n = state.particle_count[None]
        self._cluster_earliest(state, clusters, n)
        ti.loop_config(serialize=self.serial)
        for i in range(n):
            x = state.particle_x[i]
            self.x_saved[i] = x
            start[i] = 0.0
            if state.particle_impact_toi[i] <= 1.0:
                s = self.label_toi[clusters.particle_cluster[i]]
                start[i] = s
                state.particle_x[i] = x + (s * ti.cast(h, self.real)) * (state.particle_v_impact[i] - state.particle_v[i])

    @ti.kernel
    def restore(self, state: ti.template()):
        """x back from the effective starts, bit for bit (``start`` stays until
        ``finish_recheck``)."""
        ti.loop_config(serialize=self.serial)
        for i in range(state.particle_count[None]):
            state.particle_x[i] = self.x_saved[i]

    @ti.kernel
    def no_impact(self, state: ti.template()):
        """Impact times of a step without collisions (the World's inert step): 0, no split."""
        ti.loop_config(serialize=self.serial)
        for i in range(state.particle_count[None]):
            state.particle_impact_toi[i] = 0.0

    @ti.kernel
    def begin(self, state: ti.template(), first: ti.template()):
        """Sweep counters and flags to zero; in a step's first pass the impact times to the
        sentinel."""
        self.settled[None] = 0
        self.sweep_count[None] = 0
        self.sweeps_max[None] = 0
        if ti.static(first):
            for i in range(state.particle_count[None]):
                state.particle_impact_toi[i] = _NOT_HIT

    @ti.kernel
    def finish(self, state: ti.template(), clusters: ti.template()):
        """Impact times for the position update: every particle a restitution impulse hit
        takes the earliest impact of its cluster; the others 0 (no split of the step).

        Why the cluster's earliest: the split ``x + h (s v_impact + (1 - s) v)`` lets a
        particle fly on at its pre-impulse velocity until s.  In a cluster the impulses travel
        through touching particles, so a particle whose own closing contact lies at s = 0.88
        (two blocks meeting: the second layer of one block and the first of the other) was
        flown into its own front layer, stopped at s = 0.04 (measured 1.3 r overlaps).  With
        one s per cluster the cluster moves rigidly (its pre-impulse motion) until its first
        impact, then with the solved velocities, which the solver keeps apart.  An isolated
        pair is its own cluster: its binary time of impact is kept exactly."""
        n = state.particle_count[None]
        self._cluster_earliest(state, clusters, n)
        ti.loop_config(serialize=self.serial)
        for i in range(n):
            state.particle_impact_toi[i] = self._cluster_rule(state, clusters, i)

    @ti.func
    def _cluster_rule(self, state: ti.template(), clusters: ti.template(), i):
        """``finish``'s impact time of particle i (after ``_cluster_earliest``)."""
        s = state.particle_impact_toi[i] * 0.0
        if state.particle_impact_toi[i] <= 1.0:
            s = self.label_toi[clusters.particle_cluster[i]]
        return s

    @ti.kernel
    def finish_recheck(self, state: ti.template(), clusters: ti.template(), start: ti.template(),
                       as_detected: ti.i32):
        """``finish`` after a recheck, and ``start`` back to 0.  ``as_detected`` (the last pass
        applied no impulse, so the velocities are those of its detection): every particle
        keeps the impact time that detection tested its path with, ``start``.  The cluster
        rule of ``finish`` would take the earliest of the last pass's clusters, which can
        differ where that pass's contacts split or joined clusters (measured: a particle tested
        with s = 0.007 and moved with s = 0.45, into a neighbour by 0.12 r)."""
        n = state.particle_count[None]
        self._cluster_earliest(state, clusters, n)
        ti.loop_config(serialize=self.serial)
        for i in range(n):
            s = start[i]
            if not as_detected:
                s = self._cluster_rule(state, clusters, i)
            state.particle_impact_toi[i] = s
            start[i] = 0.0


# ==================================================================== contact impulses
class _AccumulatedUpdates:
    """``apply`` and ``apply_packed`` of an operation with one accumulated value per contact
    (``accumulator``) and ``_update(state, a, b, n, gap, w_a, w_b, old) -> new``: on contact k
    of the detection's buffer, or on position j of the gathered clusters (``PackedClusters``)."""

    packs = True          # big clusters sweep gathered fields

    @ti.func
    def apply(self, state: ti.template(), model: ti.template(), contacts: ti.template(),
              extra: ti.template(), k):
        a = contacts.contact_a[k]
        b = contacts.contact_b[k]
        wb = ti.cast(0.0, self.real)
        if b >= 0:
            wb = model.particle_inv_mass[b]
        self.accumulator[k] = self._update(state, a, b, contacts.contact_normal[k], contacts.contact_gap[k],
                                           model.particle_inv_mass[a], wb, self.accumulator[k])
        return 0

    @ti.func
    def apply_packed(self, state: ti.template(), packed: ti.template(), j):
        w = packed.w[j]
        packed.acc[j] = self._update(state, packed.a[j], packed.b[j], packed.normal[j], packed.gap[j],
                                     w[0], w[1], packed.acc[j])
        return 0


@data_oriented
class ContactImpulses(_AccumulatedUpdates):
    """Eq. 11 as a clamped projected Gauss-Seidel, warm-started from last step's impulses, over-
    relaxed by ``relaxation`` (omega: projected SOR, which converges to the same impulses for
    0 < omega < 2; 1 is plain Gauss-Seidel)."""

    until_settled = False

    def __init__(self, particle_capacity: int, contact_capacity: int, real):
        P, C = int(particle_capacity), int(contact_capacity)
        self.real = real
        self.serial = serial_loops(P)   # light loops on one thread (sim.runtime)
        self.parameter = ti.field(real, 3)                     # h, warm_start, relaxation
        self._held = None                                      # the values ``parameter`` holds (host copy)
        self.contact_impulse = ti.field(real, C)               # [N s] accumulated Eq. 11 impulse >= 0
        # Warm start: last step's accumulated contact impulses by key rank, matched by key.
        self.previous_key_start = ti.field(ti.i32, P + 1)      # last step's particle_key_start
        self.previous_b = ti.field(ti.i32, C)                  # contact_b by last key rank
        self.previous_normal = ti.Vector.field(3, real, C)     # contact_normal by last key rank
        self.previous_impulse = ti.field(real, C)              # [N s] by last key rank
        self.previous_particles = ti.field(ti.i32, ())         # particles of the last stored step
        self.held = ti.field(ti.i32, ())                       # 1: a stored impulse is > 0 (World's inert gate)
        self.has_previous = False                              # host: a step was stored since forget()
        self.accumulator = self.contact_impulse                # what ``PackedClusters`` gathers

    def set_parameters(self, h, warm_start, relaxation=1.0) -> None:
        self._held = _set_parameters(self.parameter, (h, warm_start, relaxation), self._held)

    @ti.func
    def _update(self, state: ti.template(), a, b, n, gap, wa, wb, old):
        """One projected Gauss-Seidel update of a contact's accumulated impulse ``old``
        (Eq. 11), its step scaled by the relaxation omega; writes v_a, v_b and returns the new
        impulse."""
        h = self.parameter[0]
        new = old
        va = state.particle_v[a]
        vb = ti.Vector.zero(self.real, 3)
        if b >= 0:
            vb = state.particle_v[b]
        if wa + wb > 0:
            # v_ab.n >= -gap/h: a gap may close by the step's end, no more; a penetration
            # may not deepen (target 0).  Push-out is done on positions (``PushOut``), so it
            # adds no kinetic energy and does not feed back through the warm start.
            target = -ti.max(gap, 0.0) / h
            vn = (va - vb).dot(n)
            new = ti.max(old + self.parameter[2] * (target - vn) / (wa + wb), 0.0)  # accumulated >= 0
            dj = new - old
            state.particle_v[a] = va + (dj * wa) * n
            if b >= 0:
                state.particle_v[b] = vb - (dj * wb) * n
        return new

    @ti.kernel
    def cold_start(self, m: ti.i32):
        ti.loop_config(serialize=self.serial)
        for k in range(m):
            self.contact_impulse[k] = 0.0

    @ti.kernel
    def warm_start_match(self, contacts: ti.template(), m: ti.i32):
        previous_particles = self.previous_particles[None]
        ti.loop_config(serialize=self.serial)
        for k in range(m):
            # The same contact last step: same (a, b) and, for a collider, a normal within
            # ~18 degrees (a particle can touch collider 0 on several walls).  First match in
            # last step's key order: deterministic.  (No particles last step: a cold start.)
            a = contacts.contact_a[k]
            b = contacts.contact_b[k]
            n = contacts.contact_normal[k]
            found = ti.cast(0.0, self.real)
            if a < previous_particles:
                for r in range(self.previous_key_start[a], self.previous_key_start[a + 1]):
                    if found == 0.0 and self.previous_b[r] == b and self.previous_normal[r].dot(n) > 0.95:
                        found = self.previous_impulse[r]
            self.contact_impulse[k] = self.parameter[1] * found

    @ti.kernel
    def warm_start_apply(self, state: ti.template(), model: ti.template(), contacts: ti.template(),
                         clusters: ti.template()):
        end = 0
        if self.previous_particles[None] > 0:   # none last step: cold start, nothing to apply
            end = state.particle_count[None]
        ti.loop_config(serialize=self.serial)
        for i in range(end):
            # Gather over i's incident contacts in key order: a fixed float summation order.
            dv = ti.Vector.zero(self.real, 3)
            for j in range(clusters.particle_contact_start[i], clusters.particle_contact_start[i + 1]):
                k = clusters.particle_contact_list[j]
                side = 1.0 if contacts.contact_a[k] == i else -1.0
                dv += side * self.contact_impulse[k] * contacts.contact_normal[k]
            state.particle_v[i] += model.particle_inv_mass[i] * dv

    @ti.kernel
    def _copy_previous(self, other: ti.template(), m: ti.i32, n: ti.i32):
        self.previous_particles[None] = other.previous_particles[None]
        self.held[None] = other.held[None]
        ti.loop_config(serialize=self.serial)
        for r in range(m):
            self.previous_b[r] = other.previous_b[r]
            self.previous_normal[r] = other.previous_normal[r]
            self.previous_impulse[r] = other.previous_impulse[r]
        ti.loop_config(serialize=self.serial)
        for i in range(n):
            self.previous_key_start[i] = other.previous_key_start[i]

    def take_previous(self, other: "ContactImpulses") -> None:
        """Last step's impulses from ``other`` (a smaller buffer this one replaces: the World
        grows its contact buffer), so the warm start survives the growth."""
        self._copy_previous(other, min(other.previous_b.shape[0], self.previous_b.shape[0]),
                            min(other.previous_key_start.shape[0], self.previous_key_start.shape[0]))
        self.has_previous = other.has_previous

    @ti.kernel
    def warm_start_store(self, state: ti.template(), contacts: ti.template(), clusters: ti.template(),
                         m: ti.i32):
        n = state.particle_count[None]
        self.previous_particles[None] = n
        self.held[None] = 0
        ti.loop_config(serialize=self.serial)
        for k in range(m):
            r = clusters.contact_key_rank[k]
            self.previous_b[r] = contacts.contact_b[k]
            self.previous_normal[r] = contacts.contact_normal[k]
            self.previous_impulse[r] = self.contact_impulse[k]
            if self.contact_impulse[k] > 0:
                self.held[None] = 1                 # every writer stores 1
        ti.loop_config(serialize=self.serial)
        for i in range(n + 1):
            self.previous_key_start[i] = clusters.particle_key_start[i]


# ==================================================================== push-out
@data_oriented
class PushOut(_AccumulatedUpdates):
    """Split-impulse push-out of penetrations on positions (velocities untouched).

    One PGS update on displacements (``_update``).  With the end-of-step gap the velocities
    predict, ``p = gap + h v_ab.n``: ``(dx_a - dx_b).n >= min(-(p + slop), h max_push_speed)``,
    accumulated >= 0.  A penetration deeper than ``slop`` shrinks by at most ``h
    max_push_speed`` per step, and a push never drives a particle into a neighbour
    (contacts with p > 0 bound it too).  Resting contacts keep a penetration of about
    ``slop``: their gap is < 0, so the velocity solve allows no approach, and the pile does
    not turn sub-slop gaps into velocity ``gap / h`` every step (jitter).
    """

    until_settled = False

    def __init__(self, particle_capacity: int, contact_capacity: int, real):
        P, C = int(particle_capacity), int(contact_capacity)
        self.real = real
        self.serial = serial_loops(P)   # light loops on one thread (sim.runtime)
        self.parameter = ti.field(real, 3)                     # h, max_push_speed, slop
        self._held = None                                      # the values ``parameter`` holds (host copy)
        self.particle_push = ti.Vector.field(3, real, P)       # [m] push-out displacement, (P, 3)
        self.contact_push = ti.field(real, C)                  # [kg m] accumulated push-out >= 0
        self.accumulator = self.contact_push                   # what ``PackedClusters`` gathers

    def set_parameters(self, h, max_push_speed, slop) -> None:
        self._held = _set_parameters(self.parameter, (h, max_push_speed, slop), self._held)

    @ti.func
    def _update(self, state: ti.template(), a, b, n, gap, wa, wb, old):
        """One update of a contact's accumulated push ``old``; writes the pushes of a and b
        (at every update, also where dj = 0, which leaves them as they were: a chain of
        stores the visit order overlaps) and returns the new push."""
        h = self.parameter[0]
        new = old
        da = self.particle_push[a]
        va = state.particle_v[a]
        db = ti.Vector.zero(self.real, 3)
        vb = ti.Vector.zero(self.real, 3)
        if b >= 0:
            db = self.particle_push[b]
            vb = state.particle_v[b]
        if wa + wb > 0:
            predicted = gap + h * (va - vb).dot(n)
            target = ti.min(-(predicted + self.parameter[2]), h * self.parameter[1])
            new = ti.max(old + (target - (da - db).dot(n)) / (wa + wb), 0.0)
            dj = new - old
            self.particle_push[a] = da + (dj * wa) * n
            if b >= 0:
                self.particle_push[b] = db - (dj * wb) * n
        return new

    @ti.kernel
    def begin(self, state: ti.template(), m: ti.i32):
        ti.loop_config(serialize=self.serial)
        for i in range(state.particle_count[None]):
            self.particle_push[i] = ti.Vector.zero(self.real, 3)
        ti.loop_config(serialize=self.serial)
        for k in range(m):
            self.contact_push[k] = 0.0

    @ti.kernel
    def finish(self, state: ti.template()):
        ti.loop_config(serialize=self.serial)
        for i in range(state.particle_count[None]):
            state.particle_x[i] += self.particle_push[i]


# ==================================================================== facade
@data_oriented
class ImpulseSolver:
    """Collision (Eq. 9-10) and contact (Eq. 11) impulses; colouring; sequential reference.

    All fields are allocated here (in the job classes), sized from the capacities.  Call,
    once per substep after ``Clusters.build``: ``solve_collisions(...)`` then
    ``solve_contacts(...)``.
    """

    def __init__(self, particle_capacity: int, contact_capacity: int, real, big_cluster: int | None = None,
                 packed_min: int | None = None):
        self.particle_capacity = int(particle_capacity)
        self.contact_capacity = int(contact_capacity)
        self.real = real
        self.colouring = ContactColouring(self.contact_capacity)
        # The cluster order's big clusters (more than ``big_cluster`` contacts; default
        # sim.slabs.BIG_CLUSTER, read here; 0: none) are swept in slabs on several threads.
        # Not on Vulkan: the slab sort's cursors are read-modify-writes in nested loops,
        # which lavapipe miscompiles.
        big_cluster = slabs_module.BIG_CLUSTER if big_cluster is None else int(big_cluster)
        rt = current()
        workers = rt.threads if rt.arch == "cpu" else 0      # 0: one loop iteration per cluster (GPU)
        slabs = None
        if rt.arch != "vulkan" and big_cluster > 0:
            slabs = SlabOrder(self.particle_capacity, self.contact_capacity, real, big_cluster,
                              workers=workers or 64)
        # The cluster order's clusters of at least ``packed_min`` contacts (default PACKED_MIN;
        # 0: none) sweep their contact and push-out updates from gathered fields.
        packed_min = PACKED_MIN if packed_min is None else int(packed_min)
        packed = PackedClusters(self.contact_capacity, real, packed_min) if packed_min > 0 else None
        self.gauss_seidel = GaussSeidel(self.colouring, self.particle_capacity, slabs, workers=workers,
                                        packed=packed)
        self.collision_impulses = CollisionImpulses(real, self.particle_capacity)
        self.contact_impulses = ContactImpulses(self.particle_capacity, self.contact_capacity, real)
        self.push_out = PushOut(self.particle_capacity, self.contact_capacity, real)
        self.no_collider_restitution = ti.field(real, 1)      # e = 0 when the caller gives none
        self._no_impulse = ti.field(real, self.contact_capacity)   # zeros: mark_live without warm start
        self.contact_impulse = self.contact_impulses.contact_impulse  # [N s] accumulated Eq. 11 impulse
        self._sweep_counter = None          # the field holding the last collision solve's sweeps
        self.shock_changed = 0

    # ---------------------------------------------------------------- colouring (delegated)
    def colour(self, contacts, clusters) -> int:
        """Colour the contact graph of the last ``clusters.build``; returns the colour count."""
        return self.colouring.colour(contacts, clusters)

    colouring_ok = property(lambda self: self.colouring.colouring_ok)
    colour_fallbacks = property(lambda self: self.colouring.colour_fallbacks)
    colours = property(lambda self: self.colouring.colours)
    colour_rounds = property(lambda self: self.colouring.colour_rounds)

    @property
    def previous_count(self) -> int:
        """Particles of the last stored step (0: none; reads the device, not for a hot path)."""
        return int(self.contact_impulses.previous_particles[None]) if self.contact_impulses.has_previous else 0

    def _order(self, mode, contacts, clusters) -> str:
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES} (got {mode!r})")
        if mode == "parallel" and not self.colouring.ensure(contacts, clusters):
            mode = "cluster"
        return mode

    # ---------------------------------------------------------------- solves
    def solve_collisions(self, state, model, contacts, clusters, collider_restitution=None, *,
                         h: float, iterations: int = 8, restitution: float = 0.0,
                         threshold: float = 0.0, mode: str = "parallel", first: bool = True,
                         last: bool = True, read: bool = True) -> int | None:
        """Collision impulses (Eq. 9-10) on the contacts of the last ``clusters.build``.

        Sweeps until no contact approaches, at most ``iterations``; returns the sweeps used
        (the most any cluster needed in the cluster modes), or with ``read`` False None: the
        count then stays on the device (``sweeps_used()`` reads it later), since a caller with
        no use for it (a step of one collision pass) should not wait for the device.  Writes ``particle_v`` and
        ``particle_impact_toi``.  ``collider_restitution``: a real field, e per collider.

        A step may solve in passes over contact sets detected again from the solved
        velocities (``sim.world``): ``first`` starts the impact times, ``last`` turns them into
        the clusters' earliest (``CollisionImpulses.finish``, with the last build's clusters).
        A later pass records no impact time: its contacts close only because the solve
        changed the velocities (as a speculative contact in the first pass).
        """
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES} (got {mode!r})")
        rest = self.no_collider_restitution if collider_restitution is None else collider_restitution
        op = self.collision_impulses
        op.set_parameters(h, restitution, threshold, 1.0 if first else 0.0)
        op.begin(state, first)
        mode = self._order(mode, contacts, clusters)
        # no warm start here: the contact impulses of the last step stand in as "none"
        self.gauss_seidel.mark_live(state, model, contacts, clusters, self._no_impulse, float(h))
        self.gauss_seidel.sweep(op, mode, iterations, state, model, contacts, clusters, rest)
        counter = op.sweep_count if mode == "parallel" else op.sweeps_max
        self._sweep_counter = counter
        sweeps = int(counter[None]) if read else None                 # host read: the return value
        if last:
            op.finish(state, clusters)
        return sweeps

    def sweeps_used(self) -> int:
        """The sweeps the last collision solve used (one host read; 0 before any solve)."""
        return 0 if self._sweep_counter is None else int(self._sweep_counter[None])

    def solve_contacts(self, state, model, contacts, clusters, *, h: float, iterations: int = 8,
                       max_push_speed: float = 0.05, slop: float = 0.0, warm_start: float = 1.0,
                       push_iterations=None, mode: str = "parallel", shock=None,
                       velocities: bool = True, relaxation: float = 1.0, tail: int = 0) -> None:
        """Contact impulses (Eq. 11 as a clamped projected Gauss-Seidel), ``iterations`` sweeps,
        then the push-out of penetrations on positions (``push_iterations`` sweeps, default
        ``iterations``; ``max_push_speed`` [m/s] caps it; penetrations up to ``slop`` [m] stay).  Writes ``particle_v`` and, where
        contacts penetrate, ``particle_x``.

        ``warm_start``: fraction of last step's accumulated impulse each matching contact
        starts from (0 = cold start).  Call ``forget()`` when the particles are reloaded.

        ``relaxation``: omega of the Eq. 11 sweeps (projected SOR; 1: Gauss-Seidel; the World
        passes ``WorldConfig.contact_relaxation``).  The push-out is not over-relaxed.
        ``tail``: the last ``tail`` of the ``iterations`` sweeps run at omega 1, plain
        Gauss-Seidel (``WorldConfig.contact_relaxation_tail``): the over-relaxed sweeps carry
        an impulse through a deep cluster in fewer sweeps, the plain ones damp the overshoot
        they leave on a cluster at rest (docs/benchmarks.md, "SOR with a Gauss-Seidel tail").

        ``shock``: ``shock(state, model, contacts, clusters)``, run after the velocity sweeps
        (after the impulses are kept for the warm start), before the push-out; the World
        passes ``sim.shock.ShockPass.velocities`` with this step's h, up and band width
        (under gravity).

        ``velocities=False``: the push-out alone (no Eq. 11, no warm start, no shock pass):
        positions only, so the kinetic energy and the momentum are untouched (the World's
        default without gravity).
        """
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES} (got {mode!r})")
        m = clusters.contact_stored
        if not velocities:
            mode = self._order(mode, contacts, clusters)
            self.gauss_seidel.mark_live(state, model, contacts, clusters, self._no_impulse, float(h))
            self._push(state, model, contacts, clusters, h, max_push_speed, slop,
                       int(iterations if push_iterations is None else push_iterations), mode, m)
            return
        op = self.contact_impulses
        op.set_parameters(h, warm_start, relaxation)
        if warm_start > 0 and op.has_previous:
            op.warm_start_match(contacts, m)
            op.warm_start_apply(state, model, contacts, clusters)
        else:
            op.cold_start(m)
        mode = self._order(mode, contacts, clusters)
        dummy = self.no_collider_restitution
        self.gauss_seidel.mark_live(state, model, contacts, clusters, op.contact_impulse, float(h))
        tail = gauss_seidel_tail(relaxation, tail, iterations)
        if iterations > tail:
            self.gauss_seidel.sweep(op, mode, iterations - tail, state, model, contacts, clusters, dummy)
        if tail > 0:
            op.set_parameters(h, warm_start, 1.0)
            self.gauss_seidel.sweep(op, mode, tail, state, model, contacts, clusters, dummy,
                                    gathered=iterations > tail)
        op.warm_start_store(state, contacts, clusters, m)
        op.has_previous = True
        self.shock_changed = shock(state, model, contacts, clusters) if shock is not None else 0
        self._push(state, model, contacts, clusters, h, max_push_speed, slop,
                   int(iterations if push_iterations is None else push_iterations), mode, m, gathered=True)

    def _push(self, state, model, contacts, clusters, h, max_push_speed, slop, push_iterations, mode, m,
              gathered: bool = False) -> None:
        """The push-out sweeps on positions (``PushOut``), after the clusters were marked live;
        ``gathered``: the Eq. 11 sweeps of this solve packed its big clusters (the push-out
        gathers its accumulator only: the contacts, masses and clusters are the same)."""
        if max_push_speed > 0 and push_iterations > 0:
            self.push_out.set_parameters(h, max_push_speed, slop)
            self.push_out.begin(state, m)
            self.gauss_seidel.sweep(self.push_out, mode, push_iterations, state, model, contacts, clusters,
                                    self.no_collider_restitution, gathered=gathered)
            self.push_out.finish(state)

    def forget(self) -> None:
        """Drop the warm-start impulses (new scene, reloaded or reordered particles)."""
        self.contact_impulses.has_previous = False
        self.contact_impulses.held[None] = 0
