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

import numpy as np

from common.wire import WireError

STACKING_ACTIONS = ("left", "right", "down")
GRID_ACTIONS = ("left", "right", "up", "down")
MAX_CHUNK_TRANSITIONS = 65_536  # far above send_every; bounds the work one message can cause
MAX_NAME = 128  # actor / source ids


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
    """

    observation_shape: tuple[int, int]
    frame_shape: tuple[int, int]
    action_names: tuple[str, ...]
    gamma: float
    n_step: int

    @classmethod
    def from_config(cls, config) -> "DataContract":
        side = config.grid_size if config.is_grid else config.image_size
        pool = frame_pool(config)
        return cls(
            observation_shape=(side, side),
            frame_shape=(side // pool, side // pool),
            action_names=GRID_ACTIONS if config.is_grid else STACKING_ACTIONS,
            gamma=float(config.gamma),
            n_step=int(config.n_step),
        )

    @property
    def n_actions(self) -> int:
        return len(self.action_names)

    @property
    def tag(self) -> str:
        """A short string that differs whenever stored transitions would mean something else."""
        h, w = self.frame_shape
        return f"frames{h}x{w}-a{self.n_actions}-gamma{self.gamma:g}-n{self.n_step}"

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

    @staticmethod
    def _discounts(discounts: np.ndarray) -> None:
        if len(discounts) and not (np.isfinite(discounts).all() and discounts.min() >= 0 and discounts.max() <= 1):
            raise WireError("bad_discount", "a discount outside [0, 1]")

    @staticmethod
    def _name(name: str) -> None:
        if not name or len(name) > MAX_NAME or any(c in name for c in "/\\*$?#\0") or name.startswith("."):
            raise WireError("bad_name", f"sender id {name[:40]!r}")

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
        self._finite("rewards", chunk["rewards"])
        self._discounts(chunk["discounts"])
        priorities = chunk["priorities"]
        if len(priorities) and not (np.isfinite(priorities).all() and ((priorities >= 0) | (priorities == -1)).all()):
            raise WireError("bad_priority", "a priority that is neither >= 0 nor -1 (not known)")

    def check_batch(self, batch: dict) -> None:
        """A decoded ``batch`` reply, before the learner trains on it."""
        n = len(batch["actions"])
        for name in ("obs", "next_obs", "goal_index", "rewards", "discounts", "ids", "weights"):
            if len(batch[name]) != n:
                raise WireError("bad_batch", f"{name} has {len(batch[name])} rows, actions {n}")
        for name in ("obs", "next_obs", "goals"):
            self._images(name, batch[name], self.frame_shape)
        if n and (batch["goal_index"].min() < 0 or batch["goal_index"].max() >= len(batch["goals"])):
            raise WireError("bad_batch", "goal_index outside the batch's goals")
        self._actions(batch["actions"])
        self._finite("rewards", batch["rewards"])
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
