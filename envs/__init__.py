"""The environments: pybullet target stacking and the goal grid world.

Importing the package is cheap (no pybullet, no Gymnasium): the replay server and the learner
read the task's facts (``envs.spec``: actions, grid, reward modes, target-set names) through
the run configuration without loading any simulator.
``make(task_id, **options)`` registers ``TargetStacking-v0`` and ``GoalGridWorld-v0`` with
Gymnasium on first use and builds one; ``register()`` only registers them (for
``gymnasium.make`` or ``check_env``).

Modules: ``spec`` (the tasks' facts, which the others import), ``stacking`` (the task),
``physics`` (pybullet: placement, stability, rendering),
``targets`` (target structures and named sets), ``shaping`` (rewards), ``gridworld``,
``builder`` (a scripted policy that builds any target), ``checks`` (step-argument checks).
"""
from __future__ import annotations

ENV_IDS = {"TargetStacking-v0": "envs.stacking:TargetStackingEnv", "GoalGridWorld-v0": "envs.gridworld:GoalGridWorldEnv"}


def register() -> None:
    import gymnasium as gym

    for env_id, entry_point in ENV_IDS.items():
        if env_id not in gym.registry:
            # The environments enforce their own step limits (and report them as truncation).
            gym.register(id=env_id, entry_point=entry_point, disable_env_checker=True)


def make(env_id: str, **options):
    """A new environment (unwrapped) of ``env_id`` with keyword ``options``."""
    import gymnasium as gym

    if env_id not in ENV_IDS:
        raise ValueError(f"unknown environment {env_id!r}; allowed: {', '.join(ENV_IDS)}")
    register()
    return gym.make(env_id, **options).unwrapped
