"""Experience replay of n-step transitions, with each frame stored once; uniform or prioritized.

What is stored. Actors send their episodes in chunks (see ``common.wire``, kind
``transitions``). Every observation ("frame") and the episode's goal image goes once into a
ring of frames; a transition is a row of indices into it (obs, next obs, goal) plus action,
n-step reward and discount. A k-step episode thus costs k + 2 frames, not 3k images.

Capacity. At most ``capacity`` transitions are kept; inserting more evicts the oldest (a
FIFO ring). The frame ring holds ``frame_capacity`` frames (default 1.5 x capacity); a
transition whose frames have been overwritten is evicted too, so with very short episodes
(more than one frame in three being a goal or first frame) fewer than ``capacity``
transitions stay. Memory is bounded by ``frame_capacity`` images plus the index rows.
Eviction stays first in, first out: when a frame that a stored transition needs is
overwritten, that transition goes together with every one inserted before it. Transitions
of interleaved episodes are not stored in the order of their oldest frames (an episode's
later chunks still need its goal, written at its start), so each chunk's oldest frame is
kept in a heap beside the ring; in a run sized as usual these transitions have long gone by
capacity before their frames are overwritten, and only a stalled actor's episode, or a
buffer far smaller than the episodes, takes others with it.

Sampling is with replacement, uniform over the stored transitions, or, with
``prioritized``, in proportion to priority^α with importance-sampling weights
(``replay.priorities`` says what both mean). Every stored transition has a priority: the
one its actor sent (``priorities`` of the chunk, its |TD error| under the actor's own
Q-values; -1 where the actor could not compute one, which gets the largest priority seen so
far, as Schaul et al. give new transitions), later replaced by the learner's
(``update_priorities``). A batch carries each distinct goal once plus an index per
transition ("goals by reference"), each transition's global id (what priority updates refer
to) and its importance weight (1 when sampling is uniform).

Malformed input (a frame gap, indices out of range, mismatched lengths or image sizes)
raises ``ValueError``; a chunk that continues an episode whose start this buffer never saw
(its actor's earlier chunks were lost, or came before a restart) raises ``OrphanChunk``.
Nothing is inserted from either. The values themselves (finite rewards, discounts, action
ids, frame shapes) are the data contract's to check, before ``insert_chunk``
(``common.contract``).

Per-sender state. The buffer remembers the open episode of each actor (its goal and frame
ids) until the episode's last chunk. At most ``max_open_episodes`` are kept; beyond that the
least recently extended one is forgotten, so senders that vanish mid-episode (a killed actor,
a stream of made-up actor names) cannot grow it. A restarted actor's first chunk replaces
its predecessor's open episode; the transitions already inserted from it stay, since each
is a complete n-step transition.

Ids. Transition ids are global: the i-th transition ever inserted has id i, and is stored
while ``tail <= i < head``. A priority update for an id no longer stored (evicted while the
learner trained on it) is ignored and counted as stale. A restored snapshot moves every id
on by a multiple of the capacity (the slots stay), so that updates for ids handed out before
the restart, some of them transitions lost with it, are stale too instead of landing on
whatever is inserted under those ids next.

Clock. ``env_steps`` counts the environment steps behind the stored data: each step makes
exactly one transition for its episode's own goal (``goal_ref`` -1; the n-step adder emits the
last n at the episode's end), so those are counted, never frames, which a sender could inflate.
Relabelled transitions add inserts but no steps.
"""
from __future__ import annotations

import heapq

import numpy as np

from replay.priorities import MIN_PRIORITY, SumTree


ID_JUMP_ON_RESTORE = 2**32  # more transitions than a run inserts between two snapshots


class OrphanChunk(ValueError):
    """A chunk of an episode whose first chunk was not seen."""


class ReplayBuffer:
    # Arrays and counters that make up the buffer's state (``state()`` / ``restore()``).
    ROWS = ("_obs", "_next", "_goal", "_oldest", "_action", "_reward", "_discount", "_priority")
    COUNTERS = ("frames_written", "head", "tail", "episodes_completed", "env_steps")

    def __init__(self, capacity: int, frame_capacity: int | None = None, max_open_episodes: int = 1024,
                 prioritized: bool = False, priority_exponent: float = 0.6, importance_exponent: float = 0.4,
                 priority_limit: float = float("inf")):
        self.priority_limit = priority_limit  # larger priorities are clamped (and counted)
        self.clamped_priorities = 0
        if capacity < 1:
            raise ValueError(f"replay capacity must be >= 1, got {capacity}")
        if priority_exponent < 0 or importance_exponent < 0:
            raise ValueError(f"priority and importance exponents must be >= 0, got {priority_exponent}, "
                             f"{importance_exponent}")
        self.capacity = capacity
        self.frame_capacity = frame_capacity or capacity + capacity // 2 + 1024
        if self.frame_capacity < 4:
            raise ValueError(f"frame_capacity must be >= 4, got {self.frame_capacity}")
        self.frames: np.ndarray | None = None  # allocated on the first frame (its shape)
        self.frames_written = 0  # global frame id of the next frame
        c = capacity
        self._obs = np.zeros(c, np.int64)
        self._next = np.zeros(c, np.int64)
        self._goal = np.zeros(c, np.int64)
        self._oldest = np.zeros(c, np.int64)  # the oldest frame a row needs
        # (oldest frame some rows need, the last global id among them): a heap, for eviction
        self._needs: list[tuple[int, int]] = []
        self._action = np.zeros(c, np.uint8)
        self._reward = np.zeros(c, np.float32)
        self._discount = np.zeros(c, np.float32)
        self._priority = np.zeros(c, np.float32)  # p: |TD error| + floor (before the exponent)
        self.max_priority = 1.0
        self.tree = SumTree(c) if prioritized else None  # p^α per slot
        self.priority_exponent, self.importance_exponent = priority_exponent, importance_exponent
        self.priority_updates = 0  # priorities the learner set ...
        self.stale_priority_updates = 0  # ... and ones for transitions no longer stored
        self.head = 0  # transitions ever inserted (global id of the next one)
        self.tail = 0  # global id of the oldest stored transition
        self._episodes: dict[str, tuple[int, list[int]]] = {}  # actor -> (episode, frame ids)
        self.max_open_episodes = max_open_episodes
        self.episodes_completed = 0
        self.env_steps = 0

    def __len__(self) -> int:
        return self.head - self.tail

    @property
    def nbytes(self) -> int:
        rows = sum(getattr(self, name).nbytes for name in self.ROWS) + (self.tree.tree.nbytes if self.tree else 0)
        return rows + (self.frames.nbytes if self.frames is not None else 0)

    def _add_frames(self, images: np.ndarray) -> range:
        """Write images into the frame ring in one copy; return their global ids."""
        if self.frames is None:
            self.frames = np.empty((self.frame_capacity,) + images.shape[1:], np.uint8)
        elif images.shape[1:] != self.frames.shape[1:]:
            raise ValueError(f"image shape {images.shape[1:]} differs from the buffer's {self.frames.shape[1:]}")
        start, k = self.frames_written, len(images)
        first = start % self.frame_capacity
        if first + k <= self.frame_capacity:
            self.frames[first : first + k] = images
        else:
            self.frames[(start + np.arange(k)) % self.frame_capacity] = images
        self.frames_written += k
        return range(start, start + k)

    def insert_chunk(self, chunk: dict) -> int:
        """Insert one decoded ``transitions`` message; return how many transitions went in."""
        actor, episode = chunk["source"], chunk["episode"]
        n = len(chunk["actions"])
        for name in ("obs_index", "next_index", "rewards", "discounts", "goal_ref", "priorities"):
            if len(chunk[name]) != n:
                raise ValueError(f"{name} has {len(chunk[name])} entries, actions {n}")
        frames = chunk["frames"]
        if self.frames is not None and frames.shape[1:] != self.frames.shape[1:] and len(frames):
            raise ValueError(f"frames of shape {frames.shape[1:]}, the buffer holds {self.frames.shape[1:]}")
        current = self._episodes.get(actor)
        if chunk["chunk"] == 0:
            if chunk["goal"] is None:
                raise ValueError("the first chunk of an episode must carry its goal")
            if len(frames) and chunk["goal"].shape != frames.shape[1:]:
                raise ValueError(f"goal of shape {chunk['goal'].shape}, frames {frames.shape[1:]}")
            local: list[int] = []  # global ids: the goal, then the episode's frames
        elif current is None or current[0] != episode:
            raise OrphanChunk(f"chunk {chunk['chunk']} of episode {episode} of {actor} whose start was not seen")
        else:
            local = current[1]
        seen = max(len(local) - 1, 0)
        if chunk["frame_start"] != seen:
            raise ValueError(f"frame gap: the chunk starts at frame {chunk['frame_start']}, {seen} frames seen")
        known = seen + len(frames)
        if n and (min(chunk["obs_index"].min(), chunk["next_index"].min()) < 0
                  or max(chunk["obs_index"].max(), chunk["next_index"].max()) >= known):
            raise ValueError("a transition points at a frame outside its episode")
        hindsight = chunk["hindsight_goals"]
        if n and (chunk["goal_ref"].min() < -1 or chunk["goal_ref"].max() >= len(hindsight)):
            raise ValueError(f"goal_ref outside -1..{len(hindsight) - 1}")
        # every image of the chunk the buffer's shape, before any is written (nothing half-inserted)
        shapes = {tuple(images.shape[1:]) for images in (frames, hindsight) if len(images)}
        shapes |= {tuple(chunk["goal"].shape)} if chunk["chunk"] == 0 else set()
        shapes |= {tuple(self.frames.shape[1:])} if self.frames is not None else set()
        if len(shapes) > 1:
            raise ValueError(f"images of shapes {sorted(shapes)} (frames, goals, the buffer's) in one chunk")
        if chunk["chunk"] == 0:
            local.extend(self._add_frames(chunk["goal"][None]))
        if len(frames):
            local.extend(self._add_frames(frames))
        # goal ids per transition: the episode's goal (ref -1) or a hindsight goal
        goal_ids = np.asarray([local[0], *(self._add_frames(hindsight) if len(hindsight) else ())], dtype=np.int64)
        ids = np.asarray(local[1:], dtype=np.int64)
        slots = (self.head + np.arange(n)) % self.capacity
        self._obs[slots] = ids[chunk["obs_index"]]
        self._next[slots] = ids[chunk["next_index"]]
        self._goal[slots] = goal_ids[chunk["goal_ref"] + 1]
        self._oldest[slots] = np.minimum(np.minimum(self._obs[slots], self._next[slots]), self._goal[slots])
        self._action[slots] = chunk["actions"]
        self._reward[slots] = chunk["rewards"]
        self._discount[slots] = chunk["discounts"]
        priorities = np.asarray(chunk["priorities"], np.float32)
        self._set_priorities(slots, np.where(priorities < 0, self.max_priority, priorities))
        self.head += n
        if n:
            heapq.heappush(self._needs, (int(self._oldest[slots].min()), self.head - 1))
        self.env_steps += int((chunk["goal_ref"] == -1).sum())
        self._episodes.pop(actor, None)  # re-inserted last: the dict's order is recency
        if chunk["last"]:
            self.episodes_completed += 1
        else:
            self._episodes[actor] = (episode, local)
            while len(self._episodes) > self.max_open_episodes:
                self._episodes.pop(next(iter(self._episodes)))
        self._evict()
        return n

    @property
    def open_episodes(self) -> int:
        return len(self._episodes)

    # -- priorities -------------------------------------------------------------------------------
    def _set_priorities(self, slots: np.ndarray, priorities: np.ndarray) -> None:
        self.clamped_priorities += int(np.count_nonzero(priorities > self.priority_limit))
        priorities = np.clip(priorities, MIN_PRIORITY, self.priority_limit).astype(np.float32)
        self._priority[slots] = priorities
        if len(priorities):
            self.max_priority = max(self.max_priority, float(priorities.max()))
        if self.tree is not None:
            self.tree.set(slots, priorities.astype(np.float64) ** self.priority_exponent)

    def update_priorities(self, ids: np.ndarray, priorities: np.ndarray) -> int:
        """New priorities (the learner's |TD errors|) for transitions by global id; those no
        longer stored are skipped (counted in ``stale_priority_updates``). Returns how many
        applied. Raises ValueError on mismatched lengths or values that are not finite and >= 0."""
        ids, priorities = np.asarray(ids, np.int64), np.asarray(priorities, np.float32)
        if ids.shape != priorities.shape or ids.ndim != 1:
            raise ValueError(f"{ids.shape} ids for {priorities.shape} priorities")
        if not (np.isfinite(priorities).all() and (priorities >= 0).all()):
            raise ValueError("priorities must be finite and >= 0")
        stored = (ids >= self.tail) & (ids < self.head)
        self.stale_priority_updates += int(len(ids) - stored.sum())
        self.priority_updates += int(stored.sum())
        self._set_priorities(ids[stored] % self.capacity, priorities[stored])
        return int(stored.sum())

    # -- state, for snapshots ---------------------------------------------------------------------
    def state(self) -> dict[str, np.ndarray]:
        """Plain arrays of everything stored (open episodes are not part of it)."""
        state = {name.lstrip("_"): getattr(self, name) for name in self.ROWS}
        state.update({name: np.int64(getattr(self, name)) for name in self.COUNTERS})
        state["max_priority"] = np.float64(self.max_priority)
        state["capacity"] = np.int64(self.capacity)
        state["frame_capacity"] = np.int64(self.frame_capacity)
        used = min(self.frames_written, self.frame_capacity)
        state["frames"] = self.frames[:used] if self.frames is not None else np.zeros((0, 0, 0), np.uint8)
        return state

    def restore(self, state: dict[str, np.ndarray]) -> None:
        """Take back a ``state()``; raises ValueError when it does not fit this buffer."""
        needed = ["capacity", "frame_capacity", "frames", *self.COUNTERS, *(n.lstrip("_") for n in self.ROWS)]
        missing = [name for name in needed if name not in state and name != "priority"]
        if missing:
            raise ValueError(f"the snapshot lacks {', '.join(missing)}")
        for name in ("capacity", "frame_capacity", *self.COUNTERS):
            if np.shape(state[name]) != () or not np.issubdtype(np.asarray(state[name]).dtype, np.integer):
                raise ValueError(f"the snapshot's {name} is not a number")
        tail, head = int(state["tail"]), int(state["head"])
        if not 0 <= tail <= head <= tail + self.capacity:
            raise ValueError(f"the snapshot's counters disagree: transitions {tail}..{head} in a capacity of {self.capacity}")
        for name in ("capacity", "frame_capacity"):
            if int(state[name]) != getattr(self, name):
                raise ValueError(f"the snapshot's {name} is {int(state[name])}, this buffer's {getattr(self, name)}")
        for name in self.ROWS:
            if name == "_priority" and "priority" not in state:  # a snapshot from before priorities
                self._priority[:] = 1.0
                continue
            array = state[name.lstrip("_")]
            if array.shape != getattr(self, name).shape or array.dtype != getattr(self, name).dtype:
                raise ValueError(f"the snapshot's {name.lstrip('_')} is {array.dtype}{array.shape}")
            getattr(self, name)[:] = array
        for name in self.COUNTERS:
            setattr(self, name, int(state[name]))
        self.max_priority = float(state.get("max_priority", 1.0))
        frames = state["frames"]
        if len(frames) != min(self.frames_written, self.frame_capacity) or not 0 <= self.tail <= self.head:
            raise ValueError("the snapshot's frames and counters disagree")
        self.frames = None
        if len(frames):
            self.frames = np.empty((self.frame_capacity,) + frames.shape[1:], np.uint8)
            self.frames[: len(frames)] = frames
        self._episodes.clear()
        self._needs = self._needs_of_rows(self.tail, self.head)
        # Ids sent out before the restart may name transitions lost with it, and new inserts
        # would take those ids again: move every id on by a multiple of the capacity (slots
        # stay where they are), so that priority updates from before come in as stale.
        jump = self.capacity * -(-ID_JUMP_ON_RESTORE // self.capacity)
        self.head, self.tail = self.head + jump, self.tail + jump
        self._needs = [(oldest, last + jump) for oldest, last in self._needs]
        if self.tree is not None:  # only stored rows can be drawn
            stored = np.zeros(self.capacity, bool)
            stored[np.arange(self.tail, self.head) % self.capacity] = True
            self.tree.rebuild(np.where(stored, self._priority.astype(np.float64) ** self.priority_exponent, 0.0))

    def _needs_of_rows(self, start: int, stop: int) -> list[tuple[int, int]]:
        """The eviction heap of stored rows ``start``..``stop - 1``: a row is listed only if it
        needs an older frame than every row after it (the others go before it or with it)."""
        if stop <= start:
            return []
        oldest = self._oldest[np.arange(start, stop) % self.capacity]
        later = np.minimum.accumulate(oldest[::-1])[::-1]  # the oldest frame needed from each row on
        keep = np.flatnonzero(oldest < np.append(later[1:], np.iinfo(np.int64).max))
        needs = list(zip(oldest[keep].tolist(), (keep + start).tolist()))
        heapq.heapify(needs)
        return needs

    def _evict(self) -> None:
        before = self.tail
        self.tail = max(self.tail, self.head - self.capacity)
        oldest_frame = self.frames_written - self.frame_capacity
        # Rows are evicted oldest first, by capacity or once a frame they need is overwritten
        # (a frame some rows need is overwritten: they go, and every row before them).
        needs = self._needs
        while needs and needs[0][0] < oldest_frame:
            self.tail = max(self.tail, heapq.heappop(needs)[1] + 1)
        if len(needs) > 2 * self.capacity + 64:  # chunks without frames: keep it to the stored rows
            self._needs = self._needs_of_rows(self.tail, self.head)
        if self.tree is not None:
            # evicted rows whose slot no newer row has taken over must not be drawn
            gone = np.arange(max(before, self.head - self.capacity), self.tail)
            self.tree.set(gone % self.capacity, np.zeros(len(gone)))

    def sample(self, batch_size: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """A batch (with replacement), uniform or prioritized. Raises ValueError when empty."""
        if len(self) == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if self.tree is None:
            ids = self.tail + rng.integers(0, len(self), size=batch_size)
            slots = ids % self.capacity
            weights = np.ones(batch_size, np.float32)
        else:
            slots = self.tree.sample(batch_size, rng)
            ids = self.tail + (slots - self.tail) % self.capacity
            probability = self.tree.values(slots) / self.tree.total
            weights = (len(self) * probability) ** -self.importance_exponent
            weights = (weights / weights.max()).astype(np.float32)
        f = self.frame_capacity
        goal_ids, goal_index = np.unique(self._goal[slots], return_inverse=True)
        return {
            "obs": self.frames[self._obs[slots] % f],
            "next_obs": self.frames[self._next[slots] % f],
            "goals": self.frames[goal_ids % f],
            "goal_index": goal_index.astype(np.int64),
            "actions": self._action[slots],
            "rewards": self._reward[slots],
            "discounts": self._discount[slots],
            "ids": ids.astype(np.int64),
            "weights": weights,
        }
