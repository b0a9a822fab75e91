"""The tasks' facts, each written once: what the rest of the system may know without a simulator.

The run configuration, the data contract, the networks, the learner and the recorder read the
task from here: its actions, the stacking scene's grid, the reward modes and the range of one
step's reward, the grey levels of an observation, the names of the target sets and of the
tasks. This module imports only the standard library, so reading it loads no pybullet, no
Gymnasium, no numpy. The environments (``envs.stacking``, ``envs.gridworld``, ``envs.shaping``,
``envs.targets``) import these facts from here rather than defining them.
"""
from __future__ import annotations

import re

# -- actions ------------------------------------------------------------------------------------
STACKING_ACTIONS = ("left", "right", "down")
"""The stacking task's actions, by id: a move of the moving block one grid unit sideways or
down (``down`` onto the ground or the structure releases the block)."""

LEFT, RIGHT, DOWN = range(len(STACKING_ACTIONS))
"""Ids of the stacking actions. Mirroring a scene left to right swaps ``LEFT`` and ``RIGHT``."""

GRID_WORLD_ACTIONS = ("left", "right", "up", "down")
"""The grid world's actions, by id: a move of the agent one cell (off the grid: no move)."""

# -- the stacking scene -------------------------------------------------------------------------
GRID_WIDTH = 16
"""Width of the stacking scene in grid units (a block is 5 units long)."""

GRID_HEIGHT = 16
"""Height of the stacking scene in grid units; row 0 is the ground."""

# -- rewards --------------------------------------------------------------------------------------
REWARD_MODES = ("sparse", "overlap", "distance")
"""The stacking task's reward modes (``envs.shaping``): the completion reward alone, or with the
paper's shaping term from the overlap ratio or from the distance to the goal. The grid world
has only ``sparse``."""

STEP_REWARD_BOUNDS = {"sparse": (0.0, 1.0), "overlap": (-1.0, 2.0), "distance": (-1.0, 2.0)}
"""The lowest and highest reward of one step, per mode: the completion reward (0 or 1) plus,
when shaped, a term of -1, 0 or +1. The grid world pays 0 or 1, as sparse."""

# -- observations ---------------------------------------------------------------------------------
STRUCTURE = 255
"""Grey level of a placed block in a stacking observation (and of every goal cell); the
background is 0."""

MOVING = 128
"""Grey level of the moving block in a stacking observation."""

GRID_WORLD_MARK = 255
"""Grey level of the agent's (or the goal's) cell in a grid-world plane; the rest is 0."""

# -- target sets ----------------------------------------------------------------------------------
PAPER_BLOCK_COUNTS = (2, 3, 4)
"""Block counts of the paper's target groups: the sets ``paper-2``, ``paper-3``, ``paper-4``
(``envs.targets.PAPER_TARGETS``)."""

RANDOM_BLOCK_COUNTS = (2, 3, 4, 5, 6)
"""Block counts N of the random target sets ``random-N``, ``random-N-heldout`` (the fixed
held-out split of the same pool), ``random-N-more`` (a larger training set) and ``random-N-novel``
(a test set of shapes no training set has)."""


def target_set_names() -> list[str]:
    """Every named target set, in a fixed order. Naming one builds nothing (a random set is
    built, with a physics check per target, only by ``envs.targets.get_target_set``)."""
    names = [f"paper-{n}" for n in PAPER_BLOCK_COUNTS]
    for n in RANDOM_BLOCK_COUNTS:
        names += [f"random-{n}", f"random-{n}-heldout", f"random-{n}-more", f"random-{n}-novel"]
    return names


def heldout_set_of(target_set: str) -> str | None:
    """The held-out set that goes with a training set: ``random-N-heldout`` for ``random-N``
    and ``random-N-more`` (whatever N), None for any other set."""
    random_set = re.fullmatch(r"random-(\d+)(-more)?", target_set)
    return f"random-{random_set.group(1)}-heldout" if random_set else None


# -- task names -----------------------------------------------------------------------------------
TASK_FORMS = tuple(f"stacking-{n}" for n in PAPER_BLOCK_COUNTS) + ("stacking:SET", "grid-N")
"""The forms of a task name: ``stacking-N`` (the paper's N-block targets), ``stacking:SET``
(any named target set, e.g. ``stacking:random-4``) or ``grid-N`` (the N x N grid world)."""


def check_task_name(task: str) -> str:
    """``task`` if it has one of the ``TASK_FORMS`` (the set's name is checked elsewhere: against
    ``target_set_names()``), else ValueError."""
    if not (
        task in {f"stacking-{n}" for n in PAPER_BLOCK_COUNTS}
        or re.fullmatch(r"stacking:[\w-]+", task)
        or re.fullmatch(r"grid-\d+", task)
    ):
        paper = ", ".join(f"stacking-{n}" for n in PAPER_BLOCK_COUNTS)
        raise ValueError(f"unknown task {task!r}; allowed: {paper}, stacking:<target set>, grid-N (N >= 2)")
    return task


def is_grid_task(task: str) -> bool:
    """True for a grid-world task (``grid-N``)."""
    return task.startswith("grid-")


def task_target_set(task: str) -> str:
    """The target set a stacking task trains on: ``SET`` of ``stacking:SET``, ``paper-N`` of
    ``stacking-N``."""
    if task.startswith("stacking:"):
        return task.split(":", 1)[1]
    return f"paper-{task.split('-')[1]}"


def task_grid_size(task: str) -> int:
    """N, the side of the grid world of a ``grid-N`` task."""
    return int(task.split("-")[1])
