"""The paper's metrics and reward shaping, on images, vectorised over leading batch axes.

Images are uint8 front views: 0 is background, anything else is foreground. In observations
the placed structure is ``STRUCTURE`` (255) and the moving block ``MOVING`` (128), so the
structure placed so far can be read back from an observation.

* overlap ratio  o(s, g) = |s ∩ g| / |g|   (foregrounds of the scene and of the goal)
* distance       d(s, g) = Σ_{p in s} D_g(p), D_g the Euclidean distance transform of g
  (distance in pixels from p to the nearest goal pixel; 0 inside the goal)

Shaped reward of a transition s -> s' (the paper's two equations): +1 if o rose / d fell,
-1 if o fell / d rose, 0 otherwise. The scene is everything in view, the moving block
included, so moving the block towards the target pays at once. A transition that releases a
block leaves the scene unchanged (the block stays where it was; the next block then spawns
at the top, which is the start of a new move, not the effect of this action), so it carries
no shaping term, only the completion reward. Every mode pays +1 on complete reproduction.
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage

from envs.spec import MOVING, REWARD_MODES, STRUCTURE  # noqa: F401  (MOVING re-exported)


def check_reward_mode(mode: str) -> str:
    if mode not in REWARD_MODES:
        raise ValueError(f"unknown reward mode {mode!r}; allowed: {', '.join(REWARD_MODES)}")
    return mode


def _count(mask: np.ndarray) -> np.ndarray:
    """Non-zero pixels per image (the last two axes). One image takes numpy's flat count,
    several times faster than a reduction over axes: the actors' environments call this
    for every step."""
    return np.count_nonzero(mask) if mask.ndim == 2 else np.count_nonzero(mask, axis=(-2, -1))


def overlap_ratio(scene: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """|scene ∩ goal| / |goal| over the last two axes (1.0 for an empty goal)."""
    scene, goal = np.asarray(scene), np.asarray(goal)
    inter = _count(np.logical_and(scene, goal))
    total = _count(goal)
    return np.where(total > 0, inter / np.maximum(total, 1), 1.0)


def distance_field(goal: np.ndarray) -> np.ndarray:
    """Euclidean distance transform of one goal image: pixels to the nearest goal pixel."""
    goal = np.asarray(goal) > 0
    if goal.ndim != 2:
        raise ValueError(f"distance_field takes one 2-D goal image, got shape {goal.shape}")
    if not goal.any():
        return np.zeros(goal.shape, dtype=np.float64)
    return ndimage.distance_transform_edt(~goal)


def goal_distance(scene: np.ndarray, field: np.ndarray) -> np.ndarray:
    """d(s, g) = sum of the goal's distance field over the scene's foreground pixels."""
    return ((np.asarray(scene) > 0) * field).sum(axis=(-2, -1))


def structure_of(observation: np.ndarray) -> np.ndarray:
    """The placed structure in an observation (the moving block removed), as 0/255."""
    return (np.asarray(observation) == STRUCTURE).astype(np.uint8) * np.uint8(STRUCTURE)


def completed(achieved_goal: np.ndarray, desired_goal: np.ndarray) -> np.ndarray:
    """True where the structure's foreground equals the target's, pixel for pixel."""
    return _count(np.logical_xor(np.asarray(achieved_goal), np.asarray(desired_goal))) == 0


def shaped_reward(
    mode: str,
    prev_observation: np.ndarray,
    observation: np.ndarray,
    desired_goal: np.ndarray,
    distance_fields: np.ndarray | None = None,
    achieved_goal: np.ndarray | None = None,
) -> np.ndarray:
    """Reward of transitions prev_observation -> observation towards desired_goal.

    Vectorised over leading axes. ``distance_fields`` (same shape as the goals) may be passed
    to save recomputing the distance transform of each goal. The completion term compares
    ``achieved_goal`` (default: the structure read from ``observation``) with the goal.
    """
    check_reward_mode(mode)
    prev_observation, observation = np.asarray(prev_observation), np.asarray(observation)
    desired_goal = np.asarray(desired_goal)
    if achieved_goal is None:
        achieved_goal = structure_of(observation)
    reward = completed(achieved_goal, desired_goal).astype(np.float32)
    if mode == "sparse":
        return reward
    released = _count(observation == STRUCTURE) != _count(prev_observation == STRUCTURE)
    if mode == "overlap":
        # Both ratios share the denominator |g|: the change has the sign of the change in
        # overlapping pixels, an exact integer.
        change = _count(np.logical_and(observation, desired_goal)) - _count(np.logical_and(prev_observation, desired_goal))
    else:
        if distance_fields is None:
            goals = desired_goal.reshape((-1,) + desired_goal.shape[-2:])
            distance_fields = np.stack([distance_field(g) for g in goals]).reshape(desired_goal.shape)
        change = goal_distance(prev_observation, distance_fields) - goal_distance(
            observation, distance_fields
        )
        # Equal sums of square roots can differ in the last bits: treat those as no change.
        change = np.where(np.abs(change) < 1e-6, 0.0, change)
    shaping = np.where(released, 0.0, np.sign(change)).astype(np.float32)
    return reward + shaping
