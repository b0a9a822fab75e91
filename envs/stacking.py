"""Target stacking (the paper's task) as a goal-conditioned Gymnasium environment.

An episode draws a target from a target set. Its blocks arrive one at a time, in the
target's order and orientations, each at a random column of the top boundary. Actions move
the block one grid unit: ``0 = left``, ``1 = right``, ``2 = down``. Free motion is kinematic.

* ``down`` into the ground or onto the structure releases the block where it is (the
  placement); pybullet then checks the structure's stability (``PhysicsParams``). A collapse
  ends the episode.
* ``left``/``right`` into the structure or past the side boundary ends the episode as a
  collision; the block stays where it was.
* The episode ends when every block is placed (``success`` if the structure is an exact
  reproduction, else ``mismatch``), on a failure (``collision``, ``collapse``), or, truncated,
  at ``max_steps`` (``truncated``).

*Exact reproduction* means the placed structure fills exactly the target's grid cells: at
every image size its front view equals the target's pixel for pixel. (With the order and
orientations fixed by the target this is the same as every block at its target pose for all
built-in targets.)

Observations follow the GoalEnv convention: ``observation`` is the front view with the
structure at 255 and the moving block at 128; ``achieved_goal`` the structure placed so far
(255); ``desired_goal`` the target drawn the same way. ``compute_reward`` recomputes rewards
for any goal (hindsight relabelling); in shaping modes it needs the ``prev_observation`` and
``observation`` that every step's ``info`` carries.

The final ``info`` carries the paper's metrics: ``OR`` (overlap ratio of the final structure
with the target; after a collapse, of the structure as it stood before the collapsing
placement, since toppled blocks are off the grid), ``success``/``is_success`` and ``reason``.
"""
from __future__ import annotations

from typing import Any, Sequence

import gymnasium as gym
import numpy as np

from envs import shaping
from envs.checks import check_step
from envs.physics import PhysicsParams, PhysicsWorld
from envs.spec import DOWN, LEFT, MOVING, RIGHT, STRUCTURE  # noqa: F401  (re-exported: the action ids)
from envs.spec import STACKING_ACTIONS as ACTIONS
from envs.targets import (
    GRID_HEIGHT,
    GRID_WIDTH,
    Block,
    Target,
    block_extent,
    fits,
    get_target_set,
    paint,
    validate_targets,
)


def _pixels_per_cell(pixels: np.ndarray, grid_width: int, size: int) -> int:
    """k if every frame is exactly its cell image scaled up k times (each cell a k x k square
    of pixels, and every pixel of a square the same cell), else 1. Episode logs then carry
    frames[::k, ::k] (common/episode_buffer.py)."""
    k = size // grid_width
    if k > 1 and size % k == 0:
        squares = pixels.reshape(size // k, k, size // k, k)
        if (squares == pixels[::k, ::k][:, None, :, None]).all():
            return k
    return 1


def pixel_index(grid_width: int, grid_height: int, size: int) -> np.ndarray:
    """Flat cell index of every pixel of a size x size front view (row 0 is the top).

    A pixel shows the cell under its centre: an exact orthographic rasterisation of
    grid-aligned blocks.
    """
    centres = (np.arange(size) + 0.5) / size
    cols = np.floor(centres * grid_width).astype(np.int64)
    rows = grid_height - 1 - np.floor(centres * grid_height).astype(np.int64)
    return rows[:, None] * grid_width + cols[None, :]


class TargetStackingEnv(gym.Env):
    """See the module docstring. Options are keyword arguments of ``gymnasium.make``.

    target_set: name of a target set (``paper-2``, ``paper-3``, ``paper-4``, ``random-N``,
        ``random-N-heldout``); ignored when ``targets`` is given.
    targets: explicit targets instead of a named set (each is checked to be buildable).
    reward: ``sparse``, ``overlap`` or ``distance`` (see ``envs.shaping``).
    image_size: side of the square observation in pixels (8..512).
    max_steps: step limit; default ``steps_per_block`` per block of the largest target.
    steps_per_block: the default step limit's allowance per block (32: a block spawned at the
        top needs ~15 moves down plus its moves sideways).
    grid_width, grid_height: scene size in grid units (block length is 5 units).
    physics: ``PhysicsParams`` or a dict of its fields.
    render_mode: ``rgb_array`` renders the pybullet scene with TinyRenderer (orthographic).
    render_size: side of the rendered RGB image.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 8}

    def __init__(
        self,
        target_set: str = "paper-2",
        targets: Sequence[Target] | None = None,
        reward: str = "sparse",
        image_size: int = 64,
        max_steps: int | None = None,
        steps_per_block: int = 32,
        grid_width: int = GRID_WIDTH,
        grid_height: int = GRID_HEIGHT,
        physics: PhysicsParams | dict | None = None,
        render_mode: str | None = None,
        render_size: int = 256,
    ):
        self.reward_mode = shaping.check_reward_mode(reward)
        if not isinstance(image_size, (int, np.integer)) or not 8 <= image_size <= 512:
            raise ValueError(f"image_size must be an integer in 8..512, got {image_size!r}")
        if grid_width < 5 or grid_height < 6:
            raise ValueError(
                f"the grid must be at least 5 wide and 6 tall, got {grid_width}x{grid_height}"
            )
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"unknown render_mode {render_mode!r}; allowed: None, 'rgb_array'")
        self.target_set = target_set if targets is None else "custom"
        self.targets = validate_targets(
            get_target_set(target_set) if targets is None else targets, grid_width, grid_height
        )
        for target in self.targets:
            self._check_spawnable(target, grid_width, grid_height)
        self.n_blocks = max(len(t.blocks) for t in self.targets)
        if not isinstance(steps_per_block, (int, np.integer)) or steps_per_block < 1:
            raise ValueError(f"steps_per_block must be an integer >= 1, got {steps_per_block!r}")
        self.max_steps = int(max_steps) if max_steps is not None else steps_per_block * self.n_blocks
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        self.grid_width, self.grid_height = grid_width, grid_height
        self.image_size = int(image_size)
        self.render_mode, self.render_size = render_mode, render_size
        if isinstance(physics, dict):
            physics = PhysicsParams(**physics)
        self.world = PhysicsWorld(physics)
        self._pixels = pixel_index(grid_width, grid_height, self.image_size)
        self.pixels_per_cell = _pixels_per_cell(self._pixels, grid_width, self.image_size)
        self._goal_images = [self._draw(t.occupancy(grid_width, grid_height) * STRUCTURE) for t in self.targets]
        self._distance_fields: dict[int, np.ndarray] = {}
        image = gym.spaces.Box(0, 255, (self.image_size, self.image_size), np.uint8)
        self.observation_space = gym.spaces.Dict(
            {"observation": image, "achieved_goal": image, "desired_goal": image}
        )
        self.action_space = gym.spaces.Discrete(len(ACTIONS))
        self._cells = np.zeros((grid_height, grid_width), dtype=np.uint8)
        self._done = True

    @staticmethod
    def _check_spawnable(target: Target, width: int, height: int) -> None:
        grid = np.zeros((height, width), dtype=bool)
        for i, block in enumerate(target.blocks):
            top = height - block.height
            if grid[top:].any():
                raise ValueError(
                    f"target {target.name!r}: before block {i} the structure reaches the spawn "
                    f"rows (>= {top}) of a {height}-tall grid; the block could not spawn"
                )
            paint(grid, block)

    # -- drawing ------------------------------------------------------------------------------
    def _draw(self, cells: np.ndarray) -> np.ndarray:
        return np.take(np.asarray(cells, dtype=np.uint8), self._pixels)

    def _observation(self) -> dict[str, np.ndarray]:
        structure = self._draw(self._cells)
        if self._moving is None:
            scene = structure.copy()
        else:
            cells = self._cells.copy()
            paint(cells, self._moving, MOVING)
            scene = self._draw(cells)
        return {
            "observation": scene,
            "achieved_goal": structure,
            "desired_goal": self._goal_images[self._target_index].copy(),
        }

    def distance_field(self) -> np.ndarray:
        """Distance transform of the current target image (cached per target)."""
        i = self._target_index
        if i not in self._distance_fields:
            self._distance_fields[i] = shaping.distance_field(self._goal_images[i])
        return self._distance_fields[i]

    # -- Gymnasium API ------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start an episode. ``options={"target": i or name}`` picks the target."""
        super().reset(seed=seed)
        choice = (options or {}).get("target")
        if choice is None:
            self._target_index = int(self.np_random.integers(len(self.targets)))
        else:
            names = [t.name for t in self.targets]
            if isinstance(choice, str) and choice in names:
                self._target_index = names.index(choice)
            elif isinstance(choice, (int, np.integer)) and 0 <= choice < len(self.targets):
                self._target_index = int(choice)
            else:
                raise ValueError(f"unknown target {choice!r}; allowed: 0..{len(names) - 1} or {names}")
        self.target = self.targets[self._target_index]
        self.world.clear()
        self._cells[:] = 0
        self._placed: list[Block] = []
        self._steps = 0
        self._done = False
        self._moving: Block | None = None
        self._spawn()
        obs = self._observation()
        self._last_observation = obs["observation"]
        return obs, {"target": self.target.name, "target_index": self._target_index}

    def _spawn(self) -> bool:
        orientation = self.target.orientations[len(self._placed)]
        width, height = block_extent(orientation)
        x = int(self.np_random.integers(0, self.grid_width - width + 1))
        block = Block(orientation, x, self.grid_height - height)
        self._moving = block
        return fits(self._cells > 0, block)

    def step(self, action):
        check_step(self._done, action, ACTIONS)
        self._steps += 1
        block = self._moving
        occupied = self._cells > 0
        reason = None
        if action == DOWN:
            lower = Block(block.orientation, block.x, block.z - 1)
            if not fits(occupied, lower):
                reason = self._release(block)
            else:
                self._moving = lower
        else:
            shifted = Block(block.orientation, block.x + (1 if action == RIGHT else -1), block.z)
            if fits(occupied, shifted):
                self._moving = shifted
            else:
                reason = "collision"
        terminated = reason is not None
        truncated = not terminated and self._steps >= self.max_steps
        if truncated:
            reason = "truncated"
        obs = self._observation()
        info: dict[str, Any] = {
            "prev_observation": self._last_observation,
            "observation": obs["observation"],
        }
        fields = self.distance_field() if self.reward_mode == "distance" else None
        reward = float(
            shaping.shaped_reward(
                self.reward_mode, self._last_observation, obs["observation"], obs["desired_goal"], fields,
                achieved_goal=obs["achieved_goal"],
            )
        )
        self._last_observation = obs["observation"]
        if terminated or truncated:
            self._done = True
            success = reason == "success"
            info.update(
                reason=reason,
                success=success,
                is_success=success,
                OR=float(shaping.overlap_ratio(obs["achieved_goal"], obs["desired_goal"])),
                blocks_placed=len(self._placed),
                target=self.target.name,
                target_index=self._target_index,
            )
        return obs, reward, terminated, truncated, info

    def _release(self, block: Block) -> str | None:
        """Place the moving block; return why the episode ends, or None to go on."""
        stable, _, _ = self.world.place(block)
        if not stable:
            self.world.remove_last()
            self._moving = None
            return "collapse"
        self._placed.append(block)
        paint(self._cells, block, STRUCTURE)
        self._moving = None
        if len(self._placed) == len(self.target.blocks):
            exact = np.array_equal(self._cells > 0, self.target.occupancy(self.grid_width, self.grid_height))
            return "success" if exact else "mismatch"
        if not self._spawn():
            return "collision"
        return None

    def compute_reward(self, achieved_goal, desired_goal, info):
        """Vectorised reward for (possibly relabelled) goals, GoalEnv style.

        ``info`` is one step's info dict or a sequence of them; shaping modes read their
        ``prev_observation`` and ``observation``. The completion term compares
        ``achieved_goal`` with ``desired_goal``.
        """
        achieved_goal, desired_goal = np.asarray(achieved_goal), np.asarray(desired_goal)
        if self.reward_mode == "sparse":
            return shaping.completed(achieved_goal, desired_goal).astype(np.float32)
        infos = [info] if isinstance(info, dict) else list(info)
        try:
            prev = np.stack([i["prev_observation"] for i in infos])
            now = np.stack([i["observation"] for i in infos])
        except (KeyError, TypeError) as error:
            raise ValueError(
                f"compute_reward in {self.reward_mode!r} mode needs each info to carry "
                "'prev_observation' and 'observation' (as every step's info does)"
            ) from error
        if isinstance(info, dict):
            prev, now = prev[0], now[0]
        return shaping.shaped_reward(
            self.reward_mode, prev, now, desired_goal, achieved_goal=achieved_goal
        )

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        moving = None if self._done else self._moving
        return self.world.render(self.grid_width, self.grid_height, self.render_size, moving)

    def close(self):
        if getattr(self, "world", None) is not None:
            self.world.close()
