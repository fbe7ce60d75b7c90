"""The link graph: real links vs virtual links, connectivity, components, spanning tree."""

from collections import deque

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gapmap import GapmapError
from gapmap.estimator import LinkGraph


def _bfs_components(n, edges):
    adj = {a: [] for a in range(n)}
    for a, b in edges:
        if a < n and b < n:
            adj[a].append(b)
            adj[b].append(a)
    comp = -np.ones(n, int)
    c = 0
    for s in range(n):
        if comp[s] >= 0:
            continue
        comp[s] = c
        q = deque([s])
        while q:
            a = q.popleft()
            for b in adj[a]:
                if comp[b] < 0:
                    comp[b] = c
                    q.append(b)
        c += 1
    return comp


def test_chain_with_a_gap_bridged_by_a_virtual_link():
    g = LinkGraph()
    for a in range(3):
        g.add_link(a, a + 1)
    g.add_link(3, 4, virtual=True)  # failed consecutive match
    g.add_link(4, 5)
    assert g.n_virtual == 1
    assert not g.is_connected(6)  # the virtual link does not count
    assert g.is_connected(4)
    np.testing.assert_array_equal(g.components(6), [0, 0, 0, 0, 1, 1])
    g.add_link(5, 1)  # a loop closure bridges the gap
    assert g.is_connected(6)
    np.testing.assert_array_equal(g.components(6), np.zeros(6))
    assert g.remove_virtual_links() == 1 and g.n_virtual == 0 and g.virtual_links == []
    assert g.is_connected(6)


def test_isolated_last_frame_and_trivial_graphs():
    g = LinkGraph()
    assert g.is_connected(0) and g.is_connected(1)
    assert not g.is_connected(2)  # frame 1 has no link at all
    g.add_link(0, 1)
    assert g.is_connected(2) and not g.is_connected(3)
    np.testing.assert_array_equal(g.components(3), [0, 0, 1])


def test_spanning_tree_and_duplicates():
    g = LinkGraph()
    for a, b in [(0, 1), (1, 2), (2, 0), (1, 0), (3, 4), (2, 5), (5, 3)]:
        g.add_link(a, b)
    assert len(g.real_links) == 6  # (1, 0) repeats (0, 1)
    tree = g.spanning_tree(6)
    assert len(tree) == 5
    sub = LinkGraph()
    for a, b in tree:
        sub.add_link(a, b)
    assert sub.is_connected(6)
    assert set(map(frozenset, tree)) <= set(map(frozenset, g.real_links))


def test_bad_links_are_refused():
    g = LinkGraph()
    with pytest.raises(GapmapError):
        g.add_link(2, 2)
    with pytest.raises(GapmapError):
        g.add_link(-1, 2)


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 14).flatmap(lambda n: st.tuples(
    st.just(n),
    st.lists(st.tuples(st.integers(0, n - 1), st.integers(0, n - 1), st.booleans()), max_size=20))))
def test_against_bfs(case):
    n, links = case
    g = LinkGraph()
    real = []
    for a, b, virtual in links:
        if a == b:
            continue
        g.add_link(a, b, virtual=virtual)
        if not virtual:
            real.append((a, b))
    ref = _bfs_components(n, real)
    np.testing.assert_array_equal(g.components(n), ref)
    assert g.is_connected(n) == bool(np.all(ref == 0))
    tree = g.spanning_tree(n)
    assert len(tree) == n - (ref.max() + 1)
    np.testing.assert_array_equal(_bfs_components(n, tree), ref)
    assert g.n_virtual == sum(1 for a, b, v in links if v and a != b)


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 14).flatmap(lambda n: st.tuples(
    st.just(n), st.lists(st.tuples(st.integers(0, n - 1), st.integers(0, n - 1)), max_size=20))))
def test_components_of_a_list_of_links(case):
    from gapmap.estimator import components_of

    n, links = case
    ref = _bfs_components(n, [(a, b) for a, b in links if a != b])
    np.testing.assert_array_equal(components_of(n, links), ref)  # self-links and repeats ignored
    np.testing.assert_array_equal(components_of(n, np.zeros((0, 2))), np.arange(n))
