"""Clusters vs the oracle ``scipy.sparse.csgraph.connected_components``.

Reference: the components of the undirected graph with one edge per particle-particle
contact (static-collider contacts add no edge); the canonical label of a component is its
smallest particle index; a cluster is a component with at least one contact.  All checks
are exact (integers).
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from tests.conftest import runtime_for
from tests.contact_harness import load_contacts


def reference_clusters(n, a, b):
    """Oracle: labels = smallest index of each scipy component; clusters in label order."""
    pp = b >= 0
    g = coo_matrix((np.ones(pp.sum()), (a[pp], b[pp])), shape=(n, n))
    _, comp = connected_components(g, directed=False)
    smallest = np.full(comp.max() + 1, n)
    np.minimum.at(smallest, comp, np.arange(n))
    label = smallest[comp]
    touched = np.zeros(n, bool)
    touched[a] = True
    touched[b[pp]] = True
    roots = np.unique(label[a])
    sizes = np.array([np.count_nonzero(touched & (label == r)) for r in roots], int)
    return label, roots, sizes


def random_graph(rng, n, m, wall_fraction=0.2):
    a = rng.integers(0, n, m)
    b = rng.integers(0, n, m)
    b = np.where(b == a, (a + 1) % n, b)
    walls = rng.random(m) < wall_fraction
    b = np.where(walls, -1 - rng.integers(0, 3, m), b)
    return a.astype(np.int32), b.astype(np.int32)


def check_against_reference(n, a, b, deterministic=True):
    from sim.clusters import Clusters
    from sim.contacts import Contacts
    from sim.runtime import current
    m = len(a)
    contacts = Contacts(max(m, 1), current().real)
    rng = np.random.default_rng(0)
    normal = rng.normal(size=(m, 3))
    load_contacts(contacts, a, b, normal, rng.normal(size=m) * 1e-3, np.zeros(m))
    clusters = Clusters(n, max(m, 1), deterministic=deterministic)
    clusters.build(contacts, n)
    label, roots, sizes = reference_clusters(n, a, b)
    np.testing.assert_array_equal(clusters.particle_cluster.to_numpy()[:n], label)
    count = int(clusters.cluster_count[None])
    assert count == len(roots)
    np.testing.assert_array_equal(clusters.cluster_root.to_numpy()[:count], roots)
    np.testing.assert_array_equal(clusters.cluster_size.to_numpy()[:count], sizes)
    assert int(clusters.cluster_largest[None]) == (sizes.max() if count else 0)
    hist = np.bincount(np.floor(np.log2(sizes)).astype(int), minlength=32) if count else np.zeros(32)
    np.testing.assert_array_equal(clusters.cluster_size_histogram.to_numpy(), hist[:32])
    # Contacts grouped by cluster: every contact once, each inside its cluster's range.
    order = clusters.contact_order.to_numpy()[:m]
    np.testing.assert_array_equal(np.sort(order), np.arange(m))
    start = clusters.cluster_start.to_numpy()[:count + 1]
    ccount = clusters.cluster_contact_count.to_numpy()[:count]
    np.testing.assert_array_equal(np.diff(start), ccount)
    assert start[0] == 0 and start[-1] == m
    owner = np.repeat(roots, ccount)
    np.testing.assert_array_equal(label[a[order]], owner)
    # Inside a cluster, contacts are in key order (a, b, ...): lexicographic non-decreasing.
    if deterministic:
        key = a[order].astype(np.int64) * (4 * n + 8) + (b[order].astype(np.int64) + 4)
        same = owner[1:] == owner[:-1]
        assert np.all(key[1:][same] >= key[:-1][same])
        rank = clusters.contact_key_rank.to_numpy()[:m]
        np.testing.assert_array_equal(np.sort(rank), np.arange(m))
    return clusters


@pytest.mark.parametrize("seed", range(4))
def test_random_graphs_match_scipy(seed):
    runtime_for("cpu", "f32")
    rng = np.random.default_rng(seed)
    n = int(rng.integers(50, 3000))
    m = int(rng.integers(1, 2 * n))
    a, b = random_graph(rng, n, m)
    check_against_reference(n, a, b)


def test_push_order_does_not_matter():
    # Same contact set pushed in two orders: identical labels, ranks by key and order by key.
    runtime_for("cpu", "f32")
    rng = np.random.default_rng(7)
    n, m = 800, 1200
    a, b = random_graph(rng, n, m)
    c1 = check_against_reference(n, a, b)
    keys1 = np.stack([a, b], 1)[c1.contact_order.to_numpy()[:m]]
    perm = rng.permutation(m)
    c2 = check_against_reference(n, a[perm], b[perm])
    keys2 = np.stack([a[perm], b[perm]], 1)[c2.contact_order.to_numpy()[:m]]
    np.testing.assert_array_equal(keys1, keys2)


def test_long_chain_shuffled():
    # A path 0-1-...-(n-1) pushed in random order: one component, label 0, n particles.
    runtime_for("cpu", "f32")
    rng = np.random.default_rng(1)
    n = 5000
    perm = rng.permutation(n - 1)
    a = np.arange(n - 1, dtype=np.int32)[perm]
    b = (a + 1).astype(np.int32)
    flip = rng.random(n - 1) < 0.5
    a, b = np.where(flip, b, a), np.where(flip, a, b)
    clusters = check_against_reference(n, a, b)
    assert int(clusters.cluster_count[None]) == 1 and int(clusters.cluster_largest[None]) == n


def test_one_giant_component_and_isolated_particles():
    # A random spanning tree plus extra edges over 90% of the particles; the rest untouched.
    runtime_for("cpu", "f32")
    rng = np.random.default_rng(2)
    n = 4000
    members = rng.permutation(n)[: int(0.9 * n)]
    parent = members[rng.integers(0, np.arange(1, len(members)))]
    a = np.concatenate([members[1:], members[rng.integers(0, len(members), 2000)]]).astype(np.int32)
    b = np.concatenate([parent, members[rng.integers(0, len(members), 2000)]]).astype(np.int32)
    keep = a != b
    clusters = check_against_reference(n, a[keep], b[keep])
    assert int(clusters.cluster_largest[None]) == len(members)


def test_wall_contacts_do_not_merge():
    # Particles 0 and 1 both touch collider 0 only: two clusters of one particle each.
    runtime_for("cpu", "f32")
    a = np.array([0, 1, 2], np.int32)
    b = np.array([-1, -1, 3], np.int32)
    clusters = check_against_reference(5, a, b)
    assert int(clusters.cluster_count[None]) == 3


def test_arch_matrix(arch):
    runtime_for(arch, "f32")
    rng = np.random.default_rng(3)
    n, m = 300, 400
    a, b = random_graph(rng, n, m)
    check_against_reference(n, a, b)
    chain = np.arange(199, dtype=np.int32)
    check_against_reference(200, chain[::-1].copy(), chain[::-1] + 1)


def test_serial_grouping_orders_as_the_radix_sort():
    # Reference: the parallel path (per-particle ranks, then the stable LSD radix sort by label),
    # which a world above SERIAL_PARTICLES runs; a smaller world groups on one thread by a
    # counting sort fused with the ranking.  Both must give every field the solvers read, exactly.
    runtime_for("cpu", "f32")
    from sim.clusters import Clusters
    from sim.contacts import Contacts
    from sim.runtime import SERIAL_PARTICLES, current
    rng = np.random.default_rng(11)
    n, m = 3000, 5000
    a, b = random_graph(rng, n, m)
    a, b = np.concatenate([a, a[:50]]), np.concatenate([b, b[:50]])      # duplicate pairs: equal (a, b)
    m = a.size
    contacts = Contacts(m, current().real)
    load_contacts(contacts, a, b, rng.normal(size=(m, 3)), rng.normal(size=m) * 1e-3, np.zeros(m))
    built = []
    for capacity in (n, SERIAL_PARTICLES + 1):
        clusters = Clusters(capacity, m)
        assert clusters.serial == (capacity == n)
        clusters.build(contacts, n)
        built.append(clusters)
    count = int(built[0].cluster_count[None])
    assert count == int(built[1].cluster_count[None]) and count > 50
    for name, size in (("contact_order", m), ("contact_label", m), ("contact_key_rank", m),
                       ("cluster_start", count + 1), ("cluster_root", count), ("cluster_contact_count", count),
                       ("cluster_size", count), ("particle_cluster", n), ("particle_contact_list", 2 * m)):
        np.testing.assert_array_equal(getattr(built[0], name).to_numpy()[:size],
                                      getattr(built[1], name).to_numpy()[:size], err_msg=name)
