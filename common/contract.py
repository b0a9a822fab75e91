"""The run's data contract: what every message about transitions must agree on.

``common.wire`` checks that a message is well formed (kinds, field types, array dtypes and
byte lengths). That is not enough to store it: a well-formed chunk can still carry a NaN
reward, a discount of 7, action 9 of a 3-action task, 32x32 frames in a 16x16 run, or
transitions computed with another gamma or n-step length. Stored, any of these poisons the
loss (NaN), crashes the learner's ``gather`` whenever it is sampled (and again after every
restart, since replay snapshots keep it), or silently trains on the wrong targets.

``DataContract`` is derived from the run's ``TrainConfig`` alone (no environment is built),
so replay, learner, recorder and actors all hold the same one. Actors stamp each
``transitions`` message with ``contract.tag``; receivers compare it and then check the
values. A violation raises ``wire.WireError`` with a short reason: the receiver drops the
message, counts the reason and goes on.
"""
from __future__ import annotations

import dataclasses
import functools

import numpy as np

from common.wire import BATCH_ROWS, WireError, check_name
from envs.spec import GRID_WORLD_ACTIONS, STACKING_ACTIONS, STEP_REWARD_BOUNDS  # noqa: F401  (re-exported)

MAX_CHUNK_TRANSITIONS = 65_536  # far above send_every; bounds the work one message can cause


def frame_pool(config) -> int:
    """The pooling actors apply to frames before the wire: the MLP's own, none for the CNN."""
    return config.pool if config.network == "mlp" else 1


@dataclasses.dataclass(frozen=True)
class DataContract:
    """What the run's messages must agree on.

    observation_shape: an observation as the environment renders it (episode logs).
    frame_shape: a frame as replay stores it (pooled by the actors to the MLP's input).
    action_names: the task's actions; their number bounds every action id.
    gamma, n_step: how the actors' adder computed the returns and discounts.
    reward: the reward mode: with gamma and n_step it bounds every stored return
        (``return_bounds``), and so the largest priority that means anything.
    """

    observation_shape: tuple[int, int]
    frame_shape: tuple[int, int]
    action_names: tuple[str, ...]
    gamma: float
    n_step: int
    reward: str = "sparse"

    @classmethod
    def from_config(cls, config) -> "DataContract":
        side = config.grid_size if config.is_grid else config.image_size
        pool = frame_pool(config)
        return cls(
            observation_shape=(side, side),
            frame_shape=(side // pool, side // pool),
            action_names=GRID_WORLD_ACTIONS if config.is_grid else STACKING_ACTIONS,
            gamma=float(config.gamma),
            n_step=int(config.n_step),
            reward=config.reward,
        )

    @property
    def n_actions(self) -> int:
        return len(self.action_names)

    @property
    def tag(self) -> str:
        """A short string that differs whenever stored transitions would mean something else."""
        h, w = self.frame_shape
        return f"frames{h}x{w}-a{self.n_actions}-gamma{self.gamma:g}-n{self.n_step}-r{self.reward}"

    @functools.cached_property  # checked on every chunk replay inserts
    def return_bounds(self) -> tuple[float, float]:
        """The lowest and highest n-step return a transition can carry: k <= n steps of the
        mode's step rewards, discounted (HER's relabelled rewards come from the same
        ``compute_reward``). A little slack covers float32 rounding."""
        low, high = STEP_REWARD_BOUNDS[self.reward]
        horizon = sum(self.gamma ** i for i in range(self.n_step))
        return min(0.0, low * horizon) - 1e-4, max(0.0, high * horizon) + 1e-4

    @property
    def max_priority(self) -> float:
        """A bound on any |TD error| a sound network gives: the largest return plus a
        bootstrap of at most the largest discounted sum of rewards, twice over (Q(s, a) and
        Q(s', a')). Replay clamps priorities to it, so no sender can make one transition the
        whole of every batch."""
        low, high = STEP_REWARD_BOUNDS[self.reward]
        largest = max(abs(low), abs(high)) / (1.0 - self.gamma) if self.gamma < 1 else 1e4
        return 2.0 * largest + max(map(abs, self.return_bounds))

    # -- checks ---------------------------------------------------------------------------------
    def _images(self, name: str, images: np.ndarray, shape: tuple[int, int]) -> None:
        if tuple(images.shape[-2:]) != shape:
            raise WireError("wrong_shape", f"{name} are {tuple(images.shape[-2:])}, the run's are {shape}")

    def _actions(self, actions: np.ndarray) -> None:
        if len(actions) and int(actions.max()) >= self.n_actions:
            raise WireError("bad_action", f"action {int(actions.max())} >= {self.n_actions} actions")

    @staticmethod
    def _finite(name: str, values: np.ndarray) -> None:
        if not np.isfinite(values).all():
            raise WireError("not_finite", f"{name} holds NaN or inf")

    def _returns(self, rewards: np.ndarray) -> None:
        self._finite("rewards", rewards)
        low, high = self.return_bounds
        if len(rewards) and (rewards.min() < low or rewards.max() > high):
            raise WireError("bad_reward", f"a return outside [{low:.3f}, {high:.3f}], the {self.reward} reward's "
                                          f"at n-step {self.n_step} and gamma {self.gamma:g}")

    @staticmethod
    def _discounts(discounts: np.ndarray) -> None:
        if len(discounts) and not (np.isfinite(discounts).all() and discounts.min() >= 0 and discounts.max() <= 1):
            raise WireError("bad_discount", "a discount outside [0, 1]")

    @staticmethod
    def _name(name: str) -> None:
        check_name(name)

    def check_transitions(self, chunk: dict) -> None:
        """A decoded ``transitions`` message, before it may touch the buffer."""
        if chunk["contract"] != self.tag:
            raise WireError("wrong_contract", f"{chunk['contract'][:80]!r}, this run's is {self.tag!r}")
        self._name(chunk["source"])
        n = len(chunk["actions"])
        if n > MAX_CHUNK_TRANSITIONS or chunk["episode"] < 0 or chunk["chunk"] < 0 or chunk["frame_start"] < 0:
            raise WireError("bad_field", "negative counters or an oversized chunk")
        self._images("frames", chunk["frames"], self.frame_shape)
        # Each environment step makes one frame and, n steps later at most, one transition for
        # the episode's own goal (goal_ref -1); the first chunk also carries the first frame.
        # So a chunk's frames are bounded by its own transitions: more would be frames no step
        # made (and would advance replay's clock, which follows steps, for nothing).
        steps = int((np.asarray(chunk["goal_ref"]) == -1).sum())
        if len(chunk["frames"]) > steps + self.n_step + 1:
            raise WireError("bad_field", f"{len(chunk['frames'])} frames for {steps} steps' transitions "
                                         f"(at most {steps + self.n_step + 1} at n-step {self.n_step})")
        if len(chunk["hindsight_goals"]) > n:
            raise WireError("bad_field", f"{len(chunk['hindsight_goals'])} hindsight goals for {n} transitions")
        if chunk["goal"] is not None:
            self._images("goal", chunk["goal"], self.frame_shape)
        if len(chunk["hindsight_goals"]):
            self._images("hindsight goals", chunk["hindsight_goals"], self.frame_shape)
        self._actions(chunk["actions"])
        self._returns(chunk["rewards"])
        self._discounts(chunk["discounts"])
        priorities = chunk["priorities"]
        if len(priorities) and not (np.isfinite(priorities).all() and ((priorities >= 0) | (priorities == -1)).all()):
            raise WireError("bad_priority", "a priority that is neither >= 0 nor -1 (not known)")

    def check_batch(self, batch: dict) -> None:
        """A decoded ``batch`` reply, before the learner trains on it."""
        n = len(batch["actions"])
        for name in BATCH_ROWS:
            if len(batch[name]) != n:
                raise WireError("bad_batch", f"{name} has {len(batch[name])} rows, actions {n}")
        for name in ("obs", "next_obs", "goals"):
            self._images(name, batch[name], self.frame_shape)
        if n and (batch["goal_index"].min() < 0 or batch["goal_index"].max() >= len(batch["goals"])):
            raise WireError("bad_batch", "goal_index outside the batch's goals")
        self._actions(batch["actions"])
        self._returns(batch["rewards"])
        self._discounts(batch["discounts"])
        weights = batch["weights"]
        if n and not (np.isfinite(weights).all() and weights.min() > 0 and weights.max() <= 1):
            raise WireError("bad_batch", "an importance weight outside (0, 1]")

    def check_episode_log(self, log: dict) -> None:
        """A decoded ``episode_log`` message, before the recorder writes it."""
        self._name(log["source"])
        n = len(log["actions"])
        lengths = {"frames": n + 1, "rewards": n, "q": n, "step_times": n + 1}
        for name, expected in lengths.items():
            if len(log[name]) != expected:
                raise WireError("bad_episode_log", f"{name} has {len(log[name])} entries for {n} steps")
        k = log["frame_scale"]
        height, width = self.observation_shape
        if height % k or width % k:
            raise WireError("wrong_shape", f"frame_scale {k} does not divide the run's {self.observation_shape} frames")
        self._images("frames", log["frames"], (height // k, width // k))
        self._images("goal", log["goal"], (height // k, width // k))
        if n and log["q"].shape[1] != self.n_actions:
            raise WireError("bad_episode_log", f"{log['q'].shape[1]} Q-values per step for {self.n_actions} actions")
        self._actions(log["actions"])
        self._finite("rewards", log["rewards"])
