"""The incremental recheck (``NarrowPhase.detect(incremental=True)``, ``WorldConfig.incremental_recheck``).

Reference: a full detection from the same state.  A pair test reads only its own two
particles (x, v, ``particle_start``, radius, the collider approach S from its own x and v) and
the step's scalars, so a contact of two particles unchanged since the last detection is the
same contact, bit for bit; a pair with a changed particle is tested again.  The incremental
set must therefore *equal* the full detection's as a set of (a, b, normal, gap, toi), exactly
(no tolerance: the same operations on the same operands), in whatever order.  Checked at every
recheck of a World that users run, against a full detection into a second buffer.
"""
from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import runtime_for
from tests.test_world_physics import elastic_gas


def _rows(contacts) -> np.ndarray:
    m = min(int(contacts.contact_count[None]), contacts.capacity)
    cols = [contacts.contact_a.to_numpy()[:m], contacts.contact_b.to_numpy()[:m]]
    cols += list(contacts.contact_normal.to_numpy()[:m].T)
    cols += [contacts.contact_gap.to_numpy()[:m], contacts.contact_toi.to_numpy()[:m]]
    rows = np.stack([np.asarray(c, np.float64) for c in cols], axis=1)
    return rows[np.lexsort(rows.T[::-1])]


def _checked(w) -> dict:
    """Wrap the World's detection: after each incremental one, a full detection of the same
    state into a second buffer, compared as sets."""
    from sim.contacts import Contacts
    seen = {"rechecks": 0, "partial": 0, "contacts": 0}
    refs = {}
    detect = w._detect

    def checked(incremental: bool = False):
        detect(incremental)
        if not incremental or w.contacts.pushed() > w.contacts.capacity:
            return                                   # the World grows the buffer and detects in full
        n = w.state.count()
        changed = int(w.narrow.particle_changed.to_numpy()[:n].sum())
        ref = refs.get(w.contacts.capacity)
        if ref is None:
            ref = refs[w.contacts.capacity] = Contacts(w.contacts.capacity, w.runtime.real)
        last = w.narrow._last
        w.narrow.detect(w.state, w.model, w.grid, w.colliders, ref, w.h, w.cfg.ccd, w.margin,
                        reach=w.cfg.speculative_reach, shell=w.cfg.speculative_shell)
        w.narrow._last = last       # what the detector saw is the same state: the next may be incremental
        assert ref.pushed() == w.contacts.pushed(), (w.step_index, ref.pushed(), w.contacts.pushed())
        got, want = _rows(w.contacts), _rows(ref)
        assert np.array_equal(got, want), f"step {w.step_index}: the incremental set differs"
        seen["rechecks"] += 1
        seen["partial"] += int(0 < changed < n)
        seen["contacts"] += len(want)

    w._detect = checked
    return seen


def _gas(incremental: bool = True):
    """The elastic gas of tests/test_world_physics.py (no gravity: up to 8 passes a step,
    walls e = 1: collider contacts too), on the runtime started last."""
    return elastic_gas(incremental_recheck=incremental)[0]


@pytest.mark.parametrize("precision", ["f32", pytest.param("f64", marks=pytest.mark.slow)])
def test_incremental_recheck_finds_the_full_detections_contacts(precision):
    runtime_for("cpu", precision)
    w = _gas()
    seen = _checked(w)
    for _ in range(40):
        w.step()
    print(f"gas {precision}: {seen}")
    assert seen["rechecks"] > 40            # rechecks ran (more than one a step) ...
    assert seen["partial"] > 20             # ... on a strict subset of changed particles
    assert seen["contacts"] > 1000


def _blocks(incremental: bool):
    """Two 216-particle blocks meeting at 6 m/s relative above a floor, falling at 1.5 m/s,
    gravity on (the contact stage and the shock pass run), 8 collision passes a step as the
    fountain asks."""
    from sim.world import World, WorldConfig
    r = 0.01
    s = 2.06 * r
    idx = np.stack(np.meshgrid(*[np.arange(6)] * 3, indexing="ij"), -1).reshape(-1, 3)
    xa = 0.1 + s * idx
    xb = xa + np.array([6 * s + 0.2 * r, 0.5 * s, 0.5 * s])
    x = np.concatenate([xa, xb])
    v = np.zeros_like(x)
    v[: len(xa), 0], v[len(xa):, 0] = 3.0, -3.0
    v[:, 1] = -1.5
    cfg = WorldConfig(dt=1 / 240, gravity=(0.0, -9.81, 0.0), restitution=0.5, collision_passes=8,
                      domain_min=(0.0, 0.0, 0.0), domain_max=(0.6, 0.6, 0.6), incremental_recheck=incremental)
    n = len(x)
    return World(cfg, x, v, np.full(n, r), np.full(n, 1e-3))


def test_incremental_recheck_under_gravity_with_walls_gives_the_same_bits():
    # The set at every recheck equals the full detection's (the reference, as above).  And
    # since the clusters order the contacts by key (a, b, gap, normal) whatever order the
    # buffer holds them in (sim.clusters, deterministic mode: the cpu default), every later
    # stage sees the same sequence: the
    # World with incremental rechecks must end bit for bit where the full rechecks end.
    runtime_for("cpu", "f32")
    worlds = [_blocks(False), _blocks(True)]
    seen = _checked(worlds[1])
    for _ in range(24):
        for w in worlds:
            w.step()
    print(f"blocks: {seen}")
    assert seen["rechecks"] > 10 and seen["partial"] > 5
    a, b = (w.arrays() for w in worlds)
    assert np.array_equal(a["x"], b["x"]) and np.array_equal(a["v"], b["v"])
    assert worlds[0].contact_report() == worlds[1].contact_report()


def test_incremental_recheck_on_arch(arch):
    # the grid's owner and cell filters and the compaction on every arch (Vulkan: lavapipe)
    runtime_for(arch, "f32")
    w = _gas()
    seen = _checked(w)
    for _ in range(10):
        w.step()
    assert seen["rechecks"] > 10 and seen["partial"] > 5


@pytest.mark.slow
def test_gas_with_incremental_rechecks_gives_the_same_bits():
    # f64, 60 steps of the elastic gas (up to 8 passes a step, walls e = 1): the same bits
    # with and without the incremental recheck (why: the test above)
    runtime_for("cpu", "f64")
    worlds = [_gas(False), _gas(True)]
    for _ in range(60):
        for w in worlds:
            w.step()
    a, b = (w.arrays() for w in worlds)
    assert worlds[1].contact_report()["collision_passes"] > 120
    assert np.array_equal(a["x"], b["x"]) and np.array_equal(a["v"], b["v"])
