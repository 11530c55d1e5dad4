"""An array-based sum tree: the index behind proportional prioritized replay.

Layout: a complete binary tree in one flat array, root at index 1, the children of node ``k`` at
``2k`` and ``2k + 1``, the ``capacity`` leaves at ``[n_leaves, 2 n_leaves)`` where ``n_leaves`` is
``capacity`` rounded up to a power of two (the padding leaves stay at zero and are never sampled).
Every operation is vectorised over a batch and touches ``O(log n)`` nodes per element.
"""

from __future__ import annotations

import numpy as np


class SumTree:
    """Non-negative priorities over ``capacity`` slots, with prefix-sum search."""

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"capacity: must be >= 1, got {capacity}")
        self.capacity = int(capacity)
        self.n_leaves = 1 << max(0, (self.capacity - 1).bit_length())
        self.depth = self.n_leaves.bit_length() - 1
        # float64: the root is a sum of up to ~1e6 terms, float32 would drift visibly.
        self.nodes = np.zeros(2 * self.n_leaves, dtype=np.float64)

    @property
    def total(self) -> float:
        return float(self.nodes[1])

    def __getitem__(self, index: np.ndarray | int) -> np.ndarray:
        return self.nodes[np.asarray(index) + self.n_leaves]

    def update(self, index: np.ndarray | int, priority: np.ndarray | float) -> None:
        """Set slot(s) ``index`` to ``priority``; with repeated indices the last value wins."""
        idx = np.atleast_1d(np.asarray(index, dtype=np.int64))
        values = np.broadcast_to(np.asarray(priority, dtype=np.float64), idx.shape)
        if idx.size == 0:
            return
        if idx.min() < 0 or idx.max() >= self.capacity:
            raise IndexError(f"index: must be in [0, {self.capacity}), got {idx.min()}..{idx.max()}")
        if not np.all(np.isfinite(values)) or values.min() < 0.0:
            raise ValueError("priority: must be finite and >= 0")
        if idx.size == 1:
            self._update_one(int(idx[0]), float(values[0]))
            return
        nodes = idx + self.n_leaves
        self.nodes[nodes] = values
        # Recompute parents from their children (not by adding deltas): exact with duplicate
        # indices in one batch and free of accumulated rounding.
        for _ in range(self.depth):
            nodes = np.unique(nodes >> 1)
            self.nodes[nodes] = self.nodes[2 * nodes] + self.nodes[2 * nodes + 1]

    def _update_one(self, index: int, priority: float) -> None:
        # The per-step add path: plain ints avoid numpy's per-call overhead (~10x faster).
        node = index + self.n_leaves
        tree = self.nodes
        tree[node] = priority
        node >>= 1
        while node >= 1:
            tree[node] = tree[2 * node] + tree[2 * node + 1]
            node >>= 1

    def find(self, prefix_sum: np.ndarray | float) -> np.ndarray:
        """The slot i with cumsum[i-1] <= prefix_sum < cumsum[i], for each value, vectorised.

        Values at or beyond the total (rounding) land on the last slot of positive priority: a
        branch whose sum is zero is never entered, so a zero-priority slot is never returned while
        the total is positive.
        """
        u = np.atleast_1d(np.asarray(prefix_sum, dtype=np.float64)).copy()
        nodes = np.ones(u.shape, dtype=np.int64)
        for _ in range(self.depth):
            left = 2 * nodes
            left_sum = self.nodes[left]
            go_right = (u >= left_sum) & (self.nodes[left + 1] > 0.0)
            u = np.where(go_right, u - left_sum, u)
            nodes = np.where(go_right, left + 1, left)
        return nodes - self.n_leaves

    def sample_stratified(self, n: int, rng: np.random.Generator | None = None) -> np.ndarray:
        """``n`` slots, one drawn uniformly from each of ``n`` equal segments of [0, total).

        Stratification lowers the variance of a batch against i.i.d. draws while every slot is
        still drawn with probability proportional to its priority.
        """
        if n < 1:
            raise ValueError(f"n: must be >= 1, got {n}")
        total = self.total
        if total <= 0.0:
            raise ValueError("cannot sample from a sum tree whose total priority is 0")
        uniform = rng.random(n) if rng is not None else np.random.random(n)
        segment = total / n
        return self.find((np.arange(n) + uniform) * segment)
