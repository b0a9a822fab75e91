"""The adder: an actor's steps -> n-step transitions -> chunks for the wire (Acme's term).

For step t of an episode (frame t observed, action a_t, reward r_t, frame t+1 observed) the
n-step transition is (frame t, a_t, R_t, γ_t, frame t+k) with k = min(n, T - t),
R_t = Σ_{i<k} γ^i r_{t+i}, and γ_t = γ^k, or 0 when the episode terminated at T = t + k.
A truncated episode keeps γ^k: its last state is not terminal, the learner bootstraps.

Frames are numbered within the episode; each is sent once. ``chunk()`` returns the wire
fields of everything not yet sent: the new frames, the transitions that became complete, and
the goal in the episode's first chunk.

Priorities. When ``add`` is given the Q-values the policy acted on (Q(s_t, g, ·) for the
frame the step started from), each transition also carries its |TD error| under the
actor's network, |R_t + γ_t max_a Q(s_{t+k}, g, a) - Q(s_t, g, a_t)| (Ape-X's initial
priority, computed with the actor's own Q-values instead of a second pass of the learner):
known once the frame t+k has been acted on, or at once when the step terminated the
episode. Where it is not known when the chunk goes out (the newest transition of a chunk,
the last one of a truncated episode, relabelled ones), the priority is -1: replay gives
those its largest priority seen.

Hindsight relabelling (``relabel``, stacking only): HER's "future" strategy. At episode end
every step t is also stored under up to ``her_goals`` (k) more goals, each a structure the
episode achieved later: the structure right after a placement at step p >= t (drawn without
replacement from those placements when there are more than k; HER's k = 4 takes every later
structure at 2 to 5 blocks). Under the goal reached at step p the steps t..p are a
successful episode of their own: rewards come from the environment's own
``compute_reward(achieved_goal, desired_goal, infos)`` (the completion reward at p, the
shaping terms at every step), and p is terminal. Only structures are goals: between two
placements the achieved goal does not change, and a goal equal to the structure a step
starts from, which no real episode asks for, is never used. A placement that completed the
real target is not relabelled (it would repeat itself). The adder reads placements and goals
from the environment's ``achieved_goal`` (a placement is a step after which the achieved
structure has grown), so it knows nothing of how the environment draws its images.

Frames and goals go on the wire pooled by ``pool`` (``common.networks.pool_frames``: replay
stores them at the network's input resolution; ``cell_aligned``: by a strided copy, the same
array for frames whose every pool x pool square is one value); the adder itself keeps full-size frames, so
relabelled rewards are computed exactly as the environment computes them.
"""
from __future__ import annotations

import numpy as np

from common.networks import frame_pooling


def nstep_return(rewards, gamma: float) -> float:
    """R = Σ_i γ^i r_i over the rewards of the (at most n) steps a transition spans."""
    return float(sum(gamma**i * float(r) for i, r in enumerate(rewards)))


class NStepAdder:
    def __init__(self, n: int, gamma: float, relabel=None, pool: int = 1, her_goals: int = 4,
                 rng: np.random.Generator | None = None, cell_aligned: bool = False):
        if n < 1:
            raise ValueError(f"n-step length must be >= 1, got {n}")
        if pool < 1:
            raise ValueError(f"pool must be >= 1, got {pool}")
        if her_goals < 1:
            raise ValueError(f"her_goals must be >= 1, got {her_goals}")
        self.n, self.gamma, self.relabel, self.pool, self.her_goals = n, gamma, relabel, pool, her_goals
        self.pool_frames = frame_pooling(cell_aligned)  # cell_aligned: TrainConfig.frames_cell_aligned
        self.rng = rng or np.random.default_rng(0)
        self.episode = -1

    def reset(self, first_obs: np.ndarray, goal: np.ndarray, achieved_goal: np.ndarray | None = None) -> None:
        self.episode += 1
        self.goal = goal
        self.achieved = [achieved_goal]  # what the structure was after each step (HER)
        self.infos: list[dict] = []
        self.wire_goal = self.pool_frames(goal, self.pool)  # once per episode, not per chunk
        self.frames = [first_obs]
        self.actions: list[int] = []
        self.rewards: list[float] = []
        self.q: list[np.ndarray] = []  # Q(s_t, g, ·) the policy acted on, per step (priorities)
        self.emitted = 0  # transitions complete so far (they are for steps 0..emitted-1)
        self.ready: list[tuple[int, int, int, float, float, int]] = []
        self.hindsight_goals: list[np.ndarray] = []
        self.frames_sent = 0
        self.chunks_sent = 0
        self.done = False

    def _transition(self, t: int, last: int, rewards, terminal: bool, goal_ref: int) -> tuple:
        """Step t's n-step transition within steps t..last-1 (``rewards`` indexed from t)."""
        end = min(t + self.n, last)
        discount = 0.0 if terminal and end == last else self.gamma ** (end - t)
        return (int(t), int(end), self.actions[t], nstep_return(rewards[: end - t], self.gamma), discount, goal_ref)

    def _emit(self, t: int, terminal: bool) -> None:
        self.ready.append(self._transition(t, len(self.rewards), self.rewards[t:], terminal, -1))

    def _relabel_episode(self) -> None:
        achieved = np.stack(self.achieved)
        built = (achieved > 0).reshape(len(achieved), -1).sum(axis=1)
        placements = [int(p) for p in np.flatnonzero(built[1:] > built[:-1])  # step p placed a block
                      if not np.array_equal(achieved[p + 1] > 0, self.goal > 0)]
        chosen = []  # (t, p): step t is also stored under the structure that placement p made
        for t in range(len(self.rewards)):
            later = [p for p in placements if p >= t]
            if len(later) > self.her_goals:
                later = sorted(self.rng.choice(later, self.her_goals, replace=False).tolist())
            chosen += [(t, p) for p in later]
        rewards, refs = {}, {}
        for p in sorted({p for _, p in chosen}):  # a goal goes out only if some step is stored under it
            goal = achieved[p + 1]
            refs[p] = len(self.hindsight_goals)
            self.hindsight_goals.append(goal)
            rewards[p] = self.relabel(achieved[1 : p + 2], np.broadcast_to(goal, achieved[1 : p + 2].shape),
                                      self.infos[: p + 1])  # its rewards for steps 0..p, once
        for t, p in chosen:
            self.ready.append(self._transition(t, p + 1, rewards[p][t:], True, refs[p]))

    def add(self, action: int, reward: float, next_obs: np.ndarray, terminated: bool, truncated: bool,
            achieved_goal: np.ndarray | None = None, info: dict | None = None, q: np.ndarray | None = None) -> None:
        """One step. With relabelling on, ``achieved_goal`` and ``info`` (as the environment
        returned them) are needed for ``compute_reward``; ``q`` (the Q-values the action was
        chosen from) gives the transitions their priorities."""
        if q is not None and len(self.q) == len(self.actions):
            self.q.append(np.asarray(q, np.float32))
        self.actions.append(action)
        self.rewards.append(float(reward))
        self.frames.append(next_obs)
        if self.relabel is not None:
            if achieved_goal is None or info is None or self.achieved[0] is None:
                raise ValueError("hindsight relabelling needs each step's achieved_goal and info")
            self.achieved.append(achieved_goal)
            self.infos.append(info)
        if terminated or truncated:
            for t in range(self.emitted, len(self.rewards)):
                self._emit(t, terminated)
            self.emitted = len(self.rewards)
            self.done = True
            if self.relabel is not None:
                self._relabel_episode()
        elif len(self.rewards) - self.emitted >= self.n:
            self._emit(self.emitted, False)
            self.emitted += 1

    def _priority(self, row: tuple) -> float:
        """|TD error| of a ready transition under the actor's Q-values; -1 when not known."""
        t, end, action, ret, discount, goal_ref = row
        if goal_ref != -1 or t >= len(self.q) or (discount > 0 and end >= len(self.q)):
            return -1.0
        bootstrap = discount * float(self.q[end].max()) if discount > 0 else 0.0
        return abs(ret + bootstrap - float(self.q[t][action]))

    @property
    def pending(self) -> int:
        """Complete transitions not yet in a chunk."""
        return len(self.ready)

    def chunk(self, source: str) -> dict:
        """Wire fields of a ``transitions`` message with everything not yet sent."""
        ready, self.ready = self.ready, []
        hindsight, self.hindsight_goals = self.hindsight_goals, []
        new_frames = self.frames[self.frames_sent :]
        wire_images = lambda images: self.pool_frames(np.stack(images), self.pool)  # noqa: E731
        empty = np.zeros((0,) + self.wire_goal.shape, np.uint8)
        fields = {
            "source": source,
            "episode": self.episode,
            "chunk": self.chunks_sent,
            "frame_start": self.frames_sent,
            "frames": wire_images(new_frames) if new_frames else empty,
            "goal": self.wire_goal if self.chunks_sent == 0 else None,
            "obs_index": np.array([r[0] for r in ready], np.int32),
            "next_index": np.array([r[1] for r in ready], np.int32),
            "actions": np.array([r[2] for r in ready], np.uint8),
            "rewards": np.array([r[3] for r in ready], np.float32),
            "discounts": np.array([r[4] for r in ready], np.float32),
            "last": self.done,
            "hindsight_goals": wire_images(hindsight) if hindsight else empty,
            "goal_ref": np.array([r[5] for r in ready], np.int32),
            "priorities": np.array([self._priority(r) for r in ready], np.float32),
        }
        self.frames_sent = len(self.frames)
        self.chunks_sent += 1
        return fields
