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
  contacts one after another in key order).  It degrades to one thread when one cluster
  holds nearly every particle (piles, dam breaks), which is why it is not the default;
  kept as the benchmark's baseline.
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
"""

import numpy as np
import taichi as ti

MAX_COLOURS = 64      # the colouring uses at most max contact degree + 1 colours
COLOUR_STEP = 8      # the fewest colours a sweep kernel is compiled for (then 16, 32, 64)
MODES = ("parallel", "cluster", "sequential")
_NOT_HIT = 2.0        # impact toi sentinel while solving (> 1: no impact yet)


@ti.func
def _hash_u32(x):
    """lowbias32 integer hash: fixed, arch-independent priorities for the colouring."""
    h = ti.cast(x, ti.u32)
    h ^= h >> ti.u32(16)
    h *= ti.u32(0x7FEB352D)
    h ^= h >> ti.u32(15)
    h *= ti.u32(0x846CA68B)
    h ^= h >> ti.u32(16)
    return h


@ti.data_oriented
class ImpulseSolver:
    """Collision (Eq. 9-10) and contact (Eq. 11) impulses; colouring; sequential reference.

    All fields are allocated here, sized from the capacities.  Call, once per substep after
    ``Clusters.build``: ``solve_collisions(...)`` then ``solve_contacts(...)``.
    """

    def __init__(self, particle_capacity: int, contact_capacity: int, real):
        self.particle_capacity = int(particle_capacity)
        C = self.contact_capacity = int(contact_capacity)
        self.real = real
        self.contact_colour = ti.field(ti.i32, C)             # colour of contact k, (C,)
        self.contact_colour_next = ti.field(ti.i32, C)        # colour after this JP round, (C,)
        self.contact_priority = ti.field(ti.u32, C)           # JP priority: hash of the key rank
        self.contact_impulse = ti.field(real, C)              # [N s] accumulated Eq. 11 impulse >= 0
        self.colour_size = ti.field(ti.i32, MAX_COLOURS)      # contacts per colour
        self.colour_start = ti.field(ti.i32, MAX_COLOURS + 1)  # offsets into colour_contact
        self.colour_fill = ti.field(ti.i32, MAX_COLOURS)       # write cursor
        self.colour_contact = ti.field(ti.i32, C)             # contacts grouped by colour, (C,)
        self.colour_count = ti.field(ti.i32, ())
        self.uncoloured = ti.field(ti.i32, ())
        self.colour_overflow = ti.field(ti.i32, ())
        self.hits = ti.field(ti.i32, ())                      # collision impulses in a sweep
        self.sweeps_max = ti.field(ti.i32, ())                # most sweeps any cluster needed
        # Warm start: last step's accumulated contact impulses by key rank, matched by key.
        P = self.particle_capacity
        self.previous_key_start = ti.field(ti.i32, P + 1)      # last step's particle_key_start
        self.previous_b = ti.field(ti.i32, C)                  # contact_b by last key rank
        self.previous_normal = ti.Vector.field(3, real, C)     # contact_normal by last key rank
        self.previous_impulse = ti.field(real, C)              # [N s] by last key rank
        self.previous_count = 0                                # particles of the last step (0: none)
        self.particle_push = ti.Vector.field(3, real, P)       # [m] push-out displacement, (P, 3)
        self.contact_push = ti.field(real, C)                  # [kg m] accumulated push-out >= 0
        # [h, restitution, threshold, max_push_speed, warm_start, slop]; a field: kernels compile once.
        self.parameter = ti.field(real, 6)
        self.no_collider_restitution = ti.field(real, 1)      # e = 0 when the caller gives none
        self._np_real = np.float64 if real == ti.f64 else np.float32
        self._coloured_build = None
        self.colouring_ok = True
        self.colour_fallbacks = 0   # steps solved in cluster order because colours overflowed
        self.colours = 0
        self.colour_rounds = 0
        self.last_sweeps = 0

    # ================================================================ colouring
    @ti.func
    def _higher(self, clusters: ti.template(), q, k):
        """Jones-Plassmann priority order: hash of the key rank, ties by the rank."""
        hq = self.contact_priority[q]
        hk = self.contact_priority[k]
        return (hq > hk) or (hq == hk and clusters.contact_key_rank[q] > clusters.contact_key_rank[k])

    @ti.kernel
    def _colour_reset(self, clusters: ti.template(), m: ti.i32):
        for k in range(m):
            self.contact_colour[k] = -1
            self.contact_colour_next[k] = -1
            self.contact_priority[k] = _hash_u32(clusters.contact_key_rank[k])

    @ti.kernel
    def _colour_round(self, contacts: ti.template(), clusters: ti.template(), m: ti.i32):
        for k in range(m):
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
                        self.colour_overflow[None] = 1
                        colour = MAX_COLOURS - 1
                    self.contact_colour_next[k] = colour
                else:
                    self.uncoloured[None] = 1
        for k in range(m):  # commit the round (a second parallel loop: after the first)
            self.contact_colour[k] = self.contact_colour_next[k]

    @ti.kernel
    def _colour_group(self, clusters: ti.template(), m: ti.i32):
        for c in range(MAX_COLOURS):
            self.colour_size[c] = 0
        for k in range(m):
            ti.atomic_add(self.colour_size[self.contact_colour[k]], 1)
        ti.loop_config(serialize=True)
        for _ in range(1):
            run = 0
            used = 0
            for c in range(MAX_COLOURS):
                self.colour_start[c] = run
                self.colour_fill[c] = run
                run += self.colour_size[c]
                if self.colour_size[c] > 0:
                    used = c + 1
            self.colour_start[MAX_COLOURS] = run
            self.colour_count[None] = used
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
        """Colour the contact graph of the last ``clusters.build``; returns the colour count."""
        m = clusters.contact_stored
        self._colour_reset(clusters, m)
        self.colour_overflow[None] = 0
        rounds = 0
        while True:
            self.uncoloured[None] = 0
            self._colour_round(contacts, clusters, m)
            rounds += 1
            if self.uncoloured[None] == 0:
                break
        self._coloured_build = (id(clusters), clusters.build_serial)
        if self.colour_overflow[None]:
            # a particle with more than MAX_COLOURS - 1 contacts (e.g. every pair of a gas moving
            # many box widths per step is speculative): this step falls back to the cluster order
            self.colouring_ok = False
            self.colour_fallbacks += 1
            self.colour_rounds = rounds
            return -1
        self.colouring_ok = True
        self._colour_group(clusters, m)
        self.colours = int(self.colour_count[None])
        self.colour_rounds = rounds
        self._coloured_build = (id(clusters), clusters.build_serial)
        return self.colours

    def _sweep_colours(self) -> int:
        """Colour count the sweep kernels unroll (one compiled variant per value; empty
        colours are empty loops): the next power of two >= max(COLOUR_STEP, colours), so a
        run compiles at most four variants (8, 16, 32, 64) however its colour count moves."""
        c = max(COLOUR_STEP, self.colours)
        return min(MAX_COLOURS, 1 << (c - 1).bit_length())

    def _ensure_coloured(self, contacts, clusters) -> bool:
        """Colour if this cluster build is not coloured yet; False when the colours overflowed
        (the caller then solves in the "cluster" order, which needs no colours)."""
        if self._coloured_build != (id(clusters), clusters.build_serial):
            self.colour(contacts, clusters)
        return self.colouring_ok

    # ================================================================ collision impulses
    @ti.func
    def _collide(self, state: ti.template(), model: ti.template(), contacts: ti.template(),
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
            if toi < 1.0:
                state.particle_impact_toi[a] = ti.min(state.particle_impact_toi[a], toi)
                if b >= 0:
                    state.particle_impact_toi[b] = ti.min(state.particle_impact_toi[b], toi)
            hit = 1
        return hit

    @ti.kernel
    def _impact_reset(self, state: ti.template()):
        for i in range(state.particle_count[None]):
            state.particle_impact_toi[i] = _NOT_HIT

    @ti.kernel
    def _impact_finish(self, state: ti.template()):
        for i in range(state.particle_count[None]):
            if state.particle_impact_toi[i] > 1.0:
                state.particle_impact_toi[i] = 0.0

    @ti.kernel
    def _collide_sweep(self, colours: ti.template(), state: ti.template(), model: ti.template(), contacts: ti.template(),
                       collider_restitution: ti.template()):
        # One Gauss-Seidel sweep: one parallel loop per colour (unrolled), in colour order.
        for c in ti.static(range(colours)):
            for j in range(self.colour_start[c], self.colour_start[c + 1]):
                if self._collide(state, model, contacts, collider_restitution, self.colour_contact[j]):
                    self.hits[None] = 1

    @ti.func
    def _collide_cluster(self, state: ti.template(), model: ti.template(), contacts: ti.template(),
                         clusters: ti.template(), collider_restitution: ti.template(), c, iterations):
        lo = clusters.cluster_start[c]
        hi = lo + clusters.cluster_contact_count[c]
        sweeps = 0
        for _ in range(iterations):
            hits = 0
            for j in range(lo, hi):
                hits += self._collide(state, model, contacts, collider_restitution,
                                      clusters.contact_order[j])
            sweeps += 1
            if hits == 0:
                break
        ti.atomic_max(self.sweeps_max[None], sweeps)

    @ti.kernel
    def _collide_sequential(self, state: ti.template(), model: ti.template(), contacts: ti.template(),
                            clusters: ti.template(), collider_restitution: ti.template(),
                            iterations: ti.i32):
        ti.loop_config(serialize=True)
        for c in range(clusters.cluster_count[None]):
            self._collide_cluster(state, model, contacts, clusters, collider_restitution, c, iterations)

    @ti.kernel
    def _collide_clusters(self, state: ti.template(), model: ti.template(), contacts: ti.template(),
                          clusters: ti.template(), collider_restitution: ti.template(),
                          iterations: ti.i32):
        for c in range(clusters.cluster_count[None]):
            self._collide_cluster(state, model, contacts, clusters, collider_restitution, c, iterations)

    def _set_parameters(self, h, restitution=0.0, threshold=0.0, max_push_speed=0.0, warm_start=0.0,
                        slop=0.0):
        self.parameter.from_numpy(np.array([h, restitution, threshold, max_push_speed, warm_start, slop],
                                           self._np_real))

    def solve_collisions(self, state, model, contacts, clusters, collider_restitution=None, *,
                         h: float, iterations: int = 8, restitution: float = 0.0,
                         threshold: float = 0.0, mode: str = "parallel") -> int:
        """Collision impulses (Eq. 9-10) on the contacts of the last ``clusters.build``.

        Sweeps until no contact approaches, at most ``iterations``; returns the sweeps used
        (the most any cluster needed in the cluster modes).  Writes ``particle_v`` and
        ``particle_impact_toi``.  ``collider_restitution``: a real field, e per collider.
        """
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES} (got {mode!r})")
        rest = self.no_collider_restitution if collider_restitution is None else collider_restitution
        self._set_parameters(h, restitution, threshold)
        self._impact_reset(state)
        sweeps = 0
        if mode == "parallel" and not self._ensure_coloured(contacts, clusters):
            mode = "cluster"
        if mode == "parallel":
            for _ in range(int(iterations)):
                self.hits[None] = 0
                self._collide_sweep(self._sweep_colours(), state, model, contacts, rest)
                sweeps += 1
                if self.hits[None] == 0:
                    break
        else:
            self.sweeps_max[None] = 0
            launch = self._collide_sequential if mode == "sequential" else self._collide_clusters
            launch(state, model, contacts, clusters, rest, int(iterations))
            sweeps = int(self.sweeps_max[None])
        self._impact_finish(state)
        self.last_sweeps = sweeps
        return sweeps

    # ================================================================ contact impulses
    @ti.func
    def _contact(self, state: ti.template(), model: ti.template(), contacts: ti.template(), k):
        """One projected Gauss-Seidel update of contact k's accumulated impulse (Eq. 11)."""
        h = self.parameter[0]
        a = contacts.contact_a[k]
        b = contacts.contact_b[k]
        n = contacts.contact_normal[k]
        gap = contacts.contact_gap[k]
        wa = model.particle_inv_mass[a]
        va = state.particle_v[a]
        wb = ti.cast(0.0, self.real)
        vb = ti.Vector.zero(self.real, 3)
        if b >= 0:
            wb = model.particle_inv_mass[b]
            vb = state.particle_v[b]
        if wa + wb > 0:
            # v_ab.n >= -gap/h: a gap may close by the step's end, no more; a penetration
            # may not deepen (target 0).  Push-out is done on positions (``_push``), so it
            # adds no kinetic energy and does not feed back through the warm start.
            target = -ti.max(gap, 0.0) / h
            vn = (va - vb).dot(n)
            old = self.contact_impulse[k]
            new = ti.max(old + (target - vn) / (wa + wb), 0.0)  # accumulated impulse >= 0
            dj = new - old
            self.contact_impulse[k] = new
            state.particle_v[a] = va + (dj * wa) * n
            if b >= 0:
                state.particle_v[b] = vb - (dj * wb) * n

    @ti.func
    def _push(self, state: ti.template(), model: ti.template(), contacts: ti.template(), k):
        """Split-impulse push-out: one PGS update on displacements (positions only).

        With the end-of-step gap the velocities predict, ``p = gap + h v_ab.n``:
        ``(dx_a - dx_b).n >= min(-(p + slop), h max_push_speed)``, accumulated >= 0.  A
        penetration deeper than ``slop`` shrinks by at most ``h max_push_speed`` per step,
        and a push never drives a particle into a neighbour (contacts with p > 0 bound it
        too).  Resting contacts keep a penetration of about ``slop``: their gap is < 0, so
        the velocity solve allows no approach, and the pile does not turn sub-slop gaps
        into velocity ``gap / h`` every step (jitter).
        """
        h = self.parameter[0]
        a = contacts.contact_a[k]
        b = contacts.contact_b[k]
        n = contacts.contact_normal[k]
        wa = model.particle_inv_mass[a]
        da = self.particle_push[a]
        va = state.particle_v[a]
        wb = ti.cast(0.0, self.real)
        db = ti.Vector.zero(self.real, 3)
        vb = ti.Vector.zero(self.real, 3)
        if b >= 0:
            wb = model.particle_inv_mass[b]
            db = self.particle_push[b]
            vb = state.particle_v[b]
        if wa + wb > 0:
            predicted = contacts.contact_gap[k] + h * (va - vb).dot(n)
            target = ti.min(-(predicted + self.parameter[5]), h * self.parameter[3])
            old = self.contact_push[k]
            new = ti.max(old + (target - (da - db).dot(n)) / (wa + wb), 0.0)
            dj = new - old
            if dj != 0.0:
                self.contact_push[k] = new
                self.particle_push[a] = da + (dj * wa) * n
                if b >= 0:
                    self.particle_push[b] = db - (dj * wb) * n

    @ti.kernel
    def _push_reset(self, state: ti.template(), m: ti.i32):
        for i in range(state.particle_count[None]):
            self.particle_push[i] = ti.Vector.zero(self.real, 3)
        for k in range(m):
            self.contact_push[k] = 0.0

    @ti.kernel
    def _push_sweep(self, colours: ti.template(), state: ti.template(), model: ti.template(), contacts: ti.template()):
        for c in ti.static(range(colours)):
            for j in range(self.colour_start[c], self.colour_start[c + 1]):
                self._push(state, model, contacts, self.colour_contact[j])

    @ti.func
    def _push_cluster(self, state: ti.template(), model: ti.template(), contacts: ti.template(), clusters: ti.template(), c,
                      iterations):
        lo = clusters.cluster_start[c]
        hi = lo + clusters.cluster_contact_count[c]
        for _ in range(iterations):
            for j in range(lo, hi):
                self._push(state, model, contacts, clusters.contact_order[j])

    @ti.kernel
    def _push_sequential(self, state: ti.template(), model: ti.template(), contacts: ti.template(), clusters: ti.template(),
                         iterations: ti.i32):
        ti.loop_config(serialize=True)
        for c in range(clusters.cluster_count[None]):
            self._push_cluster(state, model, contacts, clusters, c, iterations)

    @ti.kernel
    def _push_clusters(self, state: ti.template(), model: ti.template(), contacts: ti.template(), clusters: ti.template(),
                       iterations: ti.i32):
        for c in range(clusters.cluster_count[None]):
            self._push_cluster(state, model, contacts, clusters, c, iterations)

    @ti.kernel
    def _push_apply(self, state: ti.template()):
        for i in range(state.particle_count[None]):
            state.particle_x[i] += self.particle_push[i]

    @ti.kernel
    def _contact_reset(self, m: ti.i32):
        for k in range(m):
            self.contact_impulse[k] = 0.0

    @ti.kernel
    def _warm_start_match(self, contacts: ti.template(), previous_particles: ti.i32, m: ti.i32):
        for k in range(m):
            # The same contact last step: same (a, b) and, for a collider, a normal within
            # ~18 degrees (a particle can touch collider 0 on several walls).  First match in
            # last step's key order: deterministic.
            a = contacts.contact_a[k]
            b = contacts.contact_b[k]
            n = contacts.contact_normal[k]
            found = ti.cast(0.0, self.real)
            if a < previous_particles:
                for r in range(self.previous_key_start[a], self.previous_key_start[a + 1]):
                    if found == 0.0 and self.previous_b[r] == b and self.previous_normal[r].dot(n) > 0.95:
                        found = self.previous_impulse[r]
            self.contact_impulse[k] = self.parameter[4] * found

    @ti.kernel
    def _warm_start_apply(self, state: ti.template(), model: ti.template(), contacts: ti.template(),
                          clusters: ti.template()):
        for i in range(state.particle_count[None]):
            # Gather over i's incident contacts in key order: a fixed float summation order.
            dv = ti.Vector.zero(self.real, 3)
            for j in range(clusters.particle_contact_start[i], clusters.particle_contact_start[i + 1]):
                k = clusters.particle_contact_list[j]
                side = 1.0 if contacts.contact_a[k] == i else -1.0
                dv += side * self.contact_impulse[k] * contacts.contact_normal[k]
            state.particle_v[i] += model.particle_inv_mass[i] * dv

    @ti.kernel
    def _warm_start_store(self, contacts: ti.template(), clusters: ti.template(), n: ti.i32, m: ti.i32):
        for k in range(m):
            r = clusters.contact_key_rank[k]
            self.previous_b[r] = contacts.contact_b[k]
            self.previous_normal[r] = contacts.contact_normal[k]
            self.previous_impulse[r] = self.contact_impulse[k]
        for i in range(n + 1):
            self.previous_key_start[i] = clusters.particle_key_start[i]

    @ti.kernel
    def _contact_sweep(self, colours: ti.template(), state: ti.template(), model: ti.template(), contacts: ti.template()):
        for c in ti.static(range(colours)):
            for j in range(self.colour_start[c], self.colour_start[c + 1]):
                self._contact(state, model, contacts, self.colour_contact[j])

    @ti.func
    def _contact_cluster(self, state: ti.template(), model: ti.template(), contacts: ti.template(),
                         clusters: ti.template(), c, iterations):
        lo = clusters.cluster_start[c]
        hi = lo + clusters.cluster_contact_count[c]
        for _ in range(iterations):
            for j in range(lo, hi):
                self._contact(state, model, contacts, clusters.contact_order[j])

    @ti.kernel
    def _contact_sequential(self, state: ti.template(), model: ti.template(), contacts: ti.template(),
                            clusters: ti.template(), iterations: ti.i32):
        ti.loop_config(serialize=True)
        for c in range(clusters.cluster_count[None]):
            self._contact_cluster(state, model, contacts, clusters, c, iterations)

    @ti.kernel
    def _contact_clusters(self, state: ti.template(), model: ti.template(), contacts: ti.template(),
                          clusters: ti.template(), iterations: ti.i32):
        for c in range(clusters.cluster_count[None]):
            self._contact_cluster(state, model, contacts, clusters, c, iterations)

    def solve_contacts(self, state, model, contacts, clusters, *, h: float, iterations: int = 8,
                       max_push_speed: float = 0.05, slop: float = 0.0, warm_start: float = 1.0,
                       push_iterations=None, mode: str = "parallel", shock=None) -> None:
        """Contact impulses (Eq. 11 as a clamped projected Gauss-Seidel), ``iterations`` sweeps,
        then the push-out of penetrations on positions (``push_iterations`` sweeps, default
        ``iterations``; ``max_push_speed`` [m/s] caps it; penetrations up to ``slop`` [m] stay).  Writes ``particle_v`` and, where
        contacts penetrate, ``particle_x``.

        ``warm_start``: fraction of last step's accumulated impulse each matching contact
        starts from (0 = cold start).  Call ``forget()`` when the particles are reloaded.

        ``shock``: ``shock(state, model, contacts, clusters)``, run after the velocity sweeps
        (after the impulses are kept for the warm start), before the push-out; the World
        passes ``sim.shock.ShockPass.velocities`` with this step's h, up and band width
        (under gravity).
        """
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES} (got {mode!r})")
        m = clusters.contact_stored
        n = state.count()
        self._set_parameters(h, max_push_speed=max_push_speed, warm_start=warm_start, slop=slop)
        if warm_start > 0 and self.previous_count > 0:
            self._warm_start_match(contacts, self.previous_count, m)
            self._warm_start_apply(state, model, contacts, clusters)
        else:
            self._contact_reset(m)
        if mode == "parallel" and not self._ensure_coloured(contacts, clusters):
            mode = "cluster"
        if mode == "parallel":
            for _ in range(int(iterations)):
                self._contact_sweep(self._sweep_colours(), state, model, contacts)
        else:
            launch = self._contact_sequential if mode == "sequential" else self._contact_clusters
            launch(state, model, contacts, clusters, int(iterations))
        self._warm_start_store(contacts, clusters, n, m)
        self.shock_changed = shock(state, model, contacts, clusters) if shock is not None else 0
        push_iterations = int(iterations if push_iterations is None else push_iterations)
        if max_push_speed > 0 and push_iterations > 0:
            self._push_reset(state, m)
            if mode == "parallel":
                for _ in range(push_iterations):
                    self._push_sweep(self._sweep_colours(), state, model, contacts)
            else:
                launch = self._push_sequential if mode == "sequential" else self._push_clusters
                launch(state, model, contacts, clusters, push_iterations)
            self._push_apply(state)
        self.previous_count = n

    def forget(self) -> None:
        """Drop the warm-start impulses (new scene, reloaded or reordered particles)."""
        self.previous_count = 0
