"""What an actor or the evaluator keeps of the episode in progress, for the episode logs.

An observer of ``common.environment_loop.EnvironmentLoop``. At episode end
``message_fields`` gives the ``episode_log`` wire fields: every observation, the goal,
actions, rewards, the Q-values the policy saw, and the wall-clock time of each step.
Publishing it costs the actor one message per episode; the recorder service does the file
writing (see recorder/).

Frames travel at the scene's cell resolution when the environment draws them as scaled-up
cells: a stacking frame is a rasterised grid in which every k x k square of pixels is one
cell (the environment's ``pixels_per_cell``, 4 for 64 x 64 frames of a 16 x 16 grid), so the
buffer keeps ``frame[::k, ::k]`` and sends ``frame_scale = k``: 16x fewer bytes to copy, route,
compress and store, and exactly the environment's images again after ``expand_frames``.
"""
from __future__ import annotations

import time

import numpy as np


def pixels_per_cell(env) -> int:
    """The environment's ``pixels_per_cell`` (1 for one that does not draw scaled-up cells)."""
    return int(getattr(env.unwrapped, "pixels_per_cell", 1))


def expand_frames(images: np.ndarray, k: int) -> np.ndarray:
    """The full-size images of frames kept at cell resolution: each pixel a k x k square."""
    if k == 1:
        return images
    *lead, height, width = images.shape
    full = np.broadcast_to(images[..., :, None, :, None], (*lead, height, k, width, k))
    return full.reshape(*lead, height * k, width * k)


class EpisodeBuffer:
    def __init__(self, frame_scale: int = 1):
        """``frame_scale``: the environment's ``pixels_per_cell`` (1: frames as they are)."""
        if frame_scale < 1:
            raise ValueError(f"frame_scale must be >= 1, got {frame_scale}")
        self.frame_scale = frame_scale

    def _cells(self, image: np.ndarray) -> np.ndarray:
        k = self.frame_scale
        return image[::k, ::k] if k > 1 else image

    def begin(self, obs: dict) -> None:
        self.frames = [self._cells(obs["observation"])]
        self.goal = self._cells(obs["desired_goal"])
        self.actions: list[int] = []
        self.rewards: list[float] = []
        self.q: list[np.ndarray] = []
        self.times = [time.time_ns()]

    def step(self, step) -> None:
        self.frames.append(self._cells(step.next_obs["observation"]))
        self.actions.append(step.action)
        self.rewards.append(step.reward)
        self.q.append(step.q)
        self.times.append(time.time_ns())

    def message_fields(self) -> dict:
        n_actions = len(self.q[0]) if self.q else 0
        return {
            "frames": np.stack(self.frames),
            "goal": self.goal,
            "frame_scale": self.frame_scale,
            "actions": np.asarray(self.actions, np.uint8),
            "rewards": np.asarray(self.rewards, np.float32),
            "q": np.asarray(self.q, np.float32).reshape(len(self.q), n_actions),
            "step_times": np.asarray(self.times, np.int64),
        }
