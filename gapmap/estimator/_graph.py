"""The topology of the survey: a graph of links between frames, real (matched) and virtual kept apart.

Real links are never removed, so connectivity through real links is kept incrementally by a union-find
(path halving + union by size). Virtual links (identity observations added after a failed consecutive
match) are stored separately: they count for nothing in `is_connected` / `components` / `spanning_tree`,
and are dropped all at once by `remove_virtual_links` after a trajectory correction (paper Sec. 3).
Frames are ``0 .. n-1``; the graph grows to any frame index it sees.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from .._errors import GapmapError


class LinkGraph:
    """Links between frames. ``add_link(i, j, virtual=False)``; queries take the number of frames ``n``."""

    def __init__(self) -> None:
        self._parent: list[int] = []
        self._size: list[int] = []
        self._real: list[tuple[int, int]] = []
        self._real_set: set[tuple[int, int]] = set()
        self._virtual: list[tuple[int, int]] = []
        self._adjacency: dict[int, list[int]] = {}

    # --- union-find over real links -------------------------------------------------------------------
    def _grow(self, n: int) -> None:
        while len(self._parent) < n:
            self._parent.append(len(self._parent))
            self._size.append(1)

    def _find(self, a: int) -> int:
        parent = self._parent
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    def _union(self, a: int, b: int) -> None:
        ra, rb = self._find(a), self._find(b)
        if ra == rb:
            return
        if self._size[ra] < self._size[rb]:
            ra, rb = rb, ra
        self._parent[rb] = ra
        self._size[ra] += self._size[rb]

    # --- building --------------------------------------------------------------------------------------
    def add_link(self, i: int, j: int, virtual: bool = False) -> None:
        """Add the link ``(i, j)``; a repeated real link is stored once. Self-links are refused."""
        i, j = int(i), int(j)
        if i < 0 or j < 0 or i == j:
            raise GapmapError(f"a link needs two different non-negative frames, got ({i}, {j})")
        self._grow(max(i, j) + 1)
        if virtual:
            self._virtual.append((i, j))
            return
        key = (min(i, j), max(i, j))
        if key in self._real_set:
            return
        self._real_set.add(key)
        self._real.append((i, j))
        self._adjacency.setdefault(i, []).append(j)
        self._adjacency.setdefault(j, []).append(i)
        self._union(i, j)

    def copy(self) -> "LinkGraph":
        """An independent copy (a checkpoint's snapshot): the lists copied, their tuples shared (immutable); ~10x
        faster than ``copy.deepcopy`` (which walks every tuple), a pause the loop takes at every checkpoint."""
        g = LinkGraph.__new__(LinkGraph)
        g._parent, g._size, g._real, g._virtual = self._parent[:], self._size[:], self._real[:], self._virtual[:]
        g._real_set = set(self._real_set)
        g._adjacency = {k: v[:] for k, v in self._adjacency.items()}
        return g

    def remove_virtual_links(self) -> int:
        """Drop every virtual link; returns how many were dropped."""
        n = len(self._virtual)
        self._virtual = []
        return n

    # --- queries ---------------------------------------------------------------------------------------
    @property
    def real_links(self) -> list[tuple[int, int]]:
        return list(self._real)

    @property
    def virtual_links(self) -> list[tuple[int, int]]:
        return list(self._virtual)

    @property
    def n_virtual(self) -> int:
        """The paper's Flag: the number of open virtual links."""
        return len(self._virtual)

    def connected(self, a: int, b: int) -> bool:
        """Whether frames ``a`` and ``b`` are joined through real links (a frame no link names yet: only to itself)."""
        a, b = int(a), int(b)
        if a == b:
            return True
        if max(a, b) >= len(self._parent):
            return False
        return self._find(a) == self._find(b)

    def is_connected(self, n: int) -> bool:
        """Whether every frame ``0 .. n-1`` is reachable from frame 0 through real links alone."""
        if n <= 1:
            return True
        if len(self._parent) < n:
            return False  # some frame has no link at all
        root = self._find(0)
        return all(self._find(a) == root for a in range(1, n))

    def components(self, n: int) -> np.ndarray:
        """``(n,)`` int component id of every frame through real links; ids are ``0, 1, ...`` in order of each
        component's first (lowest) frame, so frame 0's component is 0."""
        self._grow(n)
        ids = np.empty(n, np.int64)
        label: dict[int, int] = {}
        for a in range(n):
            ids[a] = label.setdefault(self._find(a), len(label))
        return ids

    def spanning_tree(self, n: int) -> list[tuple[int, int]]:
        """Breadth-first spanning forest of the real links among frames ``0 .. n-1``: one ``(parent, child)``
        edge per frame that is not the lowest frame of its component (``n - components`` edges)."""
        seen = np.zeros(n, bool)
        edges: list[tuple[int, int]] = []
        for start in range(n):
            if seen[start]:
                continue
            seen[start] = True
            queue = deque([start])
            while queue:
                a = queue.popleft()
                for b in self._adjacency.get(a, ()):
                    if b < n and not seen[b]:
                        seen[b] = True
                        edges.append((a, b))
                        queue.append(b)
        return edges


def components_of(n: int, edges) -> np.ndarray:
    """``(n,)`` connected-component id of every frame ``0 .. n-1`` in the graph of ``edges (M, 2)`` (ids ``0, 1,
    ...`` in order of each component's lowest frame; self-links and repeats are ignored): `LinkGraph.components`
    for a list of links, the one union-find of the package."""
    edges = np.asarray(edges, np.int64).reshape(-1, 2)
    graph = LinkGraph()
    graph._grow(max(int(n), int(edges.max()) + 1 if len(edges) else 0))
    for i, j in edges.tolist():  # the union-find alone: no link list or adjacency to keep
        graph._union(i, j)
    return graph.components(n)
