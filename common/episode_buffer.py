"""What an actor or the evaluator keeps of the episode in progress, for the episode logs.

An observer of ``common.environment_loop.EnvironmentLoop``. At episode end
``message_fields`` gives the ``episode_log`` wire fields: every observation, the goal,
actions, rewards, the Q-values the policy saw, and the wall-clock time of each step.
Publishing it costs the actor one message per episode; the recorder service does the file
writing (see recorder/).
"""
from __future__ import annotations

import time

import numpy as np


class EpisodeBuffer:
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
        return {
            "frames": np.stack(self.frames),
            "goal": self.goal,
            "actions": np.asarray(self.actions, np.uint8),
            "rewards": np.asarray(self.rewards, np.float32),
            "q": np.asarray(self.q, np.float32).reshape(len(self.q), n_actions),
            "step_times": np.asarray(self.times, np.int64),
        }
