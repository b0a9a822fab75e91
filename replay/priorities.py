"""Prioritized sampling (Schaul et al. 2016, distributed as in Ape-X): a sum tree over replay slots.

What a priority means. Transition i is sampled with probability P(i) = p_i^α / Σ_j p_j^α,
where p_i is its priority: the size of its last TD error |δ| (plus a small floor, so nothing
is never sampled again), as an actor first computed it from its own Q-values, then as the
learner measured it each time it trained on it. α = 0 is uniform sampling; α = 1 is fully
proportional. Because high-error transitions are drawn more often than uniform replay would
draw them, the learner weighs each sampled transition's loss by the importance-sampling
weight w_i = (N · P(i))^-β, divided by the batch's largest weight so that weights only ever
scale updates down (β = 1 corrects the bias fully; Ape-X uses 0.4).

The tree. Leaf s holds slot s's p^α; each inner node the sum of its two children, so the
root is the total and a draw is one descent from the root (O(log capacity)). Draws are
stratified: the total is cut into ``batch_size`` equal segments and one value drawn in each,
which spreads a batch over the distribution. Every operation takes a whole batch of slots as
numpy arrays, one tree level at a time.

Why our own: the replay buffer keeps each frame once and rows of frame indices (replay/
buffer.py); prioritized tables of other libraries (cpprb, torchrl, Reverb) own their storage
and do not fit under it. This tree holds only numbers indexed by slot.
"""
from __future__ import annotations

import numpy as np

MIN_PRIORITY = 1e-3  # the floor under |δ|: a transition with zero error still gets drawn now and then


class SumTree:
    """Non-negative values per slot and their prefix sums; ``sample`` draws slots in proportion."""

    def __init__(self, capacity: int):
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        self.leaves = 1 << max(0, (capacity - 1).bit_length())  # a power of two >= capacity
        self.depth = self.leaves.bit_length() - 1
        self.tree = np.zeros(2 * self.leaves, np.float64)  # node 1 is the root; leaves at [leaves, 2 leaves)

    @property
    def total(self) -> float:
        return float(self.tree[1])

    def values(self, slots: np.ndarray) -> np.ndarray:
        return self.tree[self.leaves + np.asarray(slots, np.int64)]

    def set(self, slots: np.ndarray, values: np.ndarray) -> None:
        """Set the values of ``slots`` (a later duplicate wins) and update their ancestors."""
        slots = np.asarray(slots, np.int64)
        values = np.asarray(values, np.float64)
        if len(slots) == 0:
            return
        if slots.min() < 0 or slots.max() >= self.capacity:
            raise ValueError(f"slots outside 0..{self.capacity - 1}")
        if not (np.isfinite(values).all() and (values >= 0).all()):
            raise ValueError("sum tree values must be finite and >= 0")
        nodes = self.leaves + slots
        self.tree[nodes] = values
        for _ in range(self.depth):  # parents repeat when siblings change together: same sum, no harm
            nodes >>= 1
            self.tree[nodes] = self.tree[2 * nodes] + self.tree[2 * nodes + 1]

    def rebuild(self, values: np.ndarray) -> None:
        """Set every slot at once (a restored snapshot)."""
        values = np.asarray(values, np.float64)
        if values.shape != (self.capacity,):
            raise ValueError(f"expected {self.capacity} values, got {values.shape}")
        self.tree[:] = 0
        self.tree[self.leaves : self.leaves + self.capacity] = values
        for level in range(self.depth - 1, -1, -1):
            first = 1 << level
            nodes = np.arange(first, 2 * first)
            self.tree[nodes] = self.tree[2 * nodes] + self.tree[2 * nodes + 1]

    def find(self, targets: np.ndarray) -> np.ndarray:
        """For each target in [0, total), the slot whose prefix-sum interval holds it."""
        targets = np.array(targets, np.float64)
        nodes = np.ones(len(targets), np.int64)
        for _ in range(self.depth):
            left = 2 * nodes
            left_sum = self.tree[left]
            right = targets >= left_sum
            targets -= np.where(right, left_sum, 0.0)
            nodes = left + right
        return nodes - self.leaves

    def sample(self, batch_size: int, rng: np.random.Generator) -> np.ndarray:
        """``batch_size`` slots, stratified, each drawn with probability value / total.
        Raises ValueError when every value is zero."""
        total = self.total
        if not total > 0:
            raise ValueError("cannot sample: every priority is zero")
        targets = (np.arange(batch_size) + rng.random(batch_size)) * (total / batch_size)
        slots = self.find(np.minimum(targets, np.nextafter(total, 0)))
        # Rounding in the sums can, very rarely, end a descent on an empty leaf: draw again
        # for those from the whole range.
        for _ in range(8):
            empty = self.values(slots) <= 0
            if not empty.any():
                return slots
            slots[empty] = self.find(rng.random(int(empty.sum())) * total)
        slots[self.values(slots) <= 0] = int(np.argmax(self.tree[self.leaves : self.leaves + self.capacity]))
        return slots
