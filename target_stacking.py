"""Importing this module registers the project's environments with Gymnasium.

    import gymnasium as gym
    env = gym.make("target_stacking:TargetStacking-v0", target_set="paper-3", reward="overlap")
    env = gym.make("target_stacking:GoalGridWorld-v0", size=7)

Gymnasium imports the module named before the colon of an id, and that is how Gymnasium 1.x
finds third-party environments: it has no plugin entry points any more (they went in 1.0). After
``import target_stacking`` the plain ids work too. ``envs`` itself registers nothing on import,
so that the services that only read its constants (replay, learner) never load Gymnasium. The
options and their defaults: docs/ENVIRONMENTS.md (the environment's own default reward is
``sparse``; a training run's is ``overlap``).
"""
import envs

envs.register()
