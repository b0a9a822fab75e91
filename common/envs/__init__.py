"""The environments: pybullet target stacking and the goal grid world.

Importing this package registers ``TargetStacking-v0`` and ``GoalGridWorld-v0`` with
Gymnasium; their options are keyword arguments of ``gymnasium.make``.
"""
import gymnasium as gym

from common.envs.gridworld import GoalGridWorldEnv
from common.envs.stacking import TargetStackingEnv

for _id, _entry in (
    ("TargetStacking-v0", "common.envs.stacking:TargetStackingEnv"),
    ("GoalGridWorld-v0", "common.envs.gridworld:GoalGridWorldEnv"),
):
    if _id not in gym.registry:
        # The environments enforce their own step limits (and report them as truncation).
        gym.register(id=_id, entry_point=_entry, disable_env_checker=True)

__all__ = ["GoalGridWorldEnv", "TargetStackingEnv"]
