"""What an actor or the evaluator keeps of the episode in progress, for the episode logs.

An observer of ``common.environment_loop.EnvironmentLoop``. At episode end
``message_fields`` gives the ``episode_log`` wire fields: every observation, the goal,
actions, rewards, the Q-values the policy saw, and the wall-clock time of each step.
Publishing it costs the actor one message per episode; the recorder service does the file
writing (see recorder/).

Frames travel at the scene's cell resolution when that is exact: a stacking frame is a
rasterised grid (every ``frame_scale`` x ``frame_scale`` square of pixels one cell), so the
buffer sends ``frames[:, ::k, ::k]`` with ``frame_scale = k`` (16x fewer bytes to copy, route
and decode at k = 4) and the recorder expands them back (``expand_frames``) to exactly the
images the environment produced. An episode whose frames are not k-blocky goes at full size.
"""
from __future__ import annotations

import time

import numpy as np


def shrink_frames(images: np.ndarray, k: int) -> np.ndarray | None:
    """``images[..., ::k, ::k]`` if every k x k square of ``images`` holds one value, else None."""
    if k == 1:
        return images
    *lead, height, width = images.shape
    if height % k or width % k:
        return None
    small = images[..., ::k, ::k]
    squares = images.reshape(*lead, height // k, k, width // k, k)
    if not (squares == small[..., :, None, :, None]).all():
        return None
    return small


def expand_frames(images: np.ndarray, k: int) -> np.ndarray:
    """The full-size images of frames shrunk by ``shrink_frames``: each pixel a k x k square."""
    if k == 1:
        return images
    *lead, height, width = images.shape
    full = np.broadcast_to(images[..., :, None, :, None], (*lead, height, k, width, k))
    return full.reshape(*lead, height * k, width * k)


class EpisodeBuffer:
    def __init__(self, frame_scale: int = 1):
        if frame_scale < 1:
            raise ValueError(f"frame_scale must be >= 1, got {frame_scale}")
        self.frame_scale = frame_scale

    def begin(self, obs: dict) -> None:
        self.frames = [obs["observation"]]
        self.goal = obs["desired_goal"]
        self.actions: list[int] = []
        self.rewards: list[float] = []
        self.q: list[np.ndarray] = []
        self.times = [time.time_ns()]

    def step(self, step) -> None:
        self.frames.append(step.next_obs["observation"])
        self.actions.append(step.action)
        self.rewards.append(step.reward)
        self.q.append(step.q)
        self.times.append(time.time_ns())

    def message_fields(self) -> dict:
        n_actions = len(self.q[0]) if self.q else 0
        frames, goal, scale = np.stack(self.frames), self.goal, self.frame_scale
        small_frames = shrink_frames(frames, scale)
        small_goal = shrink_frames(goal, scale) if small_frames is not None else None
        if small_goal is not None:
            frames, goal = small_frames, small_goal
        else:
            scale = 1
        return {
            "frames": frames,
            "goal": goal,
            "frame_scale": scale,
            "actions": np.asarray(self.actions, np.uint8),
            "rewards": np.asarray(self.rewards, np.float32),
            "q": np.asarray(self.q, np.float32).reshape(len(self.q), n_actions),
            "step_times": np.asarray(self.times, np.int64),
        }
