"""The paper's toy example: navigate to a goal in an N x N grid world.

Start and goal are drawn at random and distinct each episode. Actions ``0 = left``,
``1 = right``, ``2 = up``, ``3 = down``; a move off the grid leaves the agent where it is.
Reaching the goal pays +1 and ends the episode; ``max_steps`` truncates it (default 4 (N - 1):
twice the longest shortest path, so that a policy caught in a loop does not use up a whole
100-step test epoch with one episode).

Observations follow the GoalEnv convention with N x N uint8 planes: ``observation`` and
``achieved_goal`` mark the agent (255), ``desired_goal`` the goal. The final ``info`` says
whether the goal was reached in the fewest possible steps (``shortest``: the Manhattan
distance from the start), the paper's success measure, also given as ``success``.
"""
from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from envs.checks import check_step
from envs.spec import GRID_WORLD_ACTIONS as ACTIONS
from envs.spec import GRID_WORLD_MARK

_MOVES = ((0, -1), (0, 1), (-1, 0), (1, 0))  # (row, column) steps; row 0 is the top


class GoalGridWorldEnv(gym.Env):
    """See the module docstring.

    size: N, the side of the grid (>= 2; the paper uses 5 and 7).
    max_steps: step limit (default 4 * (N - 1), twice the longest shortest path).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 8}

    def __init__(self, size: int = 5, max_steps: int | None = None, render_mode: str | None = None):
        if not isinstance(size, (int, np.integer)) or size < 2:
            raise ValueError(f"grid size must be an integer >= 2, got {size!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"unknown render_mode {render_mode!r}; allowed: None, 'rgb_array'")
        self.size = int(size)
        self.max_steps = int(max_steps) if max_steps is not None else 4 * (self.size - 1)
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        self.render_mode = render_mode
        plane = gym.spaces.Box(0, 255, (self.size, self.size), np.uint8)
        self.observation_space = gym.spaces.Dict(
            {"observation": plane, "achieved_goal": plane, "desired_goal": plane}
        )
        self.action_space = gym.spaces.Discrete(len(ACTIONS))
        self._done = True

    def _plane(self, cell) -> np.ndarray:
        plane = np.zeros((self.size, self.size), dtype=np.uint8)
        plane[cell] = GRID_WORLD_MARK
        return plane

    def _observation(self) -> dict[str, np.ndarray]:
        agent = self._plane(self._agent)
        return {"observation": agent, "achieved_goal": agent.copy(), "desired_goal": self._goal_plane.copy()}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        n = self.size * self.size
        start, goal = self.np_random.choice(n, size=2, replace=False)
        self._agent = divmod(int(start), self.size)
        self._goal = divmod(int(goal), self.size)
        self._goal_plane = self._plane(self._goal)
        self._shortest = abs(self._agent[0] - self._goal[0]) + abs(self._agent[1] - self._goal[1])
        self._steps = 0
        self._done = False
        return self._observation(), {"shortest_path": self._shortest}

    def step(self, action):
        check_step(self._done, action, ACTIONS)
        dr, dc = _MOVES[int(action)]
        row = min(max(self._agent[0] + dr, 0), self.size - 1)
        col = min(max(self._agent[1] + dc, 0), self.size - 1)
        self._agent = (row, col)
        self._steps += 1
        terminated = self._agent == self._goal
        truncated = not terminated and self._steps >= self.max_steps
        info: dict[str, Any] = {}
        if terminated or truncated:
            self._done = True
            shortest = terminated and self._steps == self._shortest
            info.update(
                reason="reached" if terminated else "truncated",
                reached=terminated,
                shortest=shortest,
                success=shortest,
                is_success=shortest,
                steps=self._steps,
                shortest_path=self._shortest,
            )
        return self._observation(), float(terminated), terminated, truncated, info

    def compute_reward(self, achieved_goal, desired_goal, info=None):
        """+1 where the agent plane equals the goal plane (vectorised)."""
        return np.all(np.asarray(achieved_goal) == np.asarray(desired_goal), axis=(-2, -1)).astype(
            np.float32
        )

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        image = np.full((self.size, self.size, 3), 240, dtype=np.uint8)
        image[self._goal] = (60, 180, 75)
        image[self._agent] = (230, 25, 75)
        return np.kron(image, np.ones((16, 16, 1), dtype=np.uint8))

    def close(self):
        pass
