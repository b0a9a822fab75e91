import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs
from envs import shaping
from envs.builder import build, builder_action
from envs.physics import PhysicsWorld
from envs.stacking import DOWN, LEFT, RIGHT
from envs.targets import (
    GRID_WIDTH,
    PAPER_TARGETS,
    Block,
    Target,
    get_target_set,
    is_held_out,
    random_targets,
    shape,
    translations_of,
)

envs.register()  # the Gymnasium ids used below


def make(**kwargs):
    return gym.make("TargetStacking-v0", **kwargs).unwrapped


def test_check_env_both():
    for env in (make(reward="distance"), gym.make("GoalGridWorld-v0", size=5).unwrapped):
        check_env(env)
        env.close()
        env.close()  # closing twice is allowed


@pytest.mark.parametrize("n", [2, 3, 4])
def test_builder_builds_every_paper_target(n):
    env = make(target_set=f"paper-{n}", reward="sparse")
    for i, target in enumerate(PAPER_TARGETS[n]):
        info, frames, total = build(env, seed=i, target=i)
        assert info["reason"] == "success", (target.name, info)
        assert info["success"] and info["OR"] == 1.0
        assert total == 1.0
        assert info["blocks_placed"] == n
    env.close()


def _single_block_env(*blocks):
    """An env whose one target is the given blocks (to steer placements by hand)."""
    return make(targets=[Target("hand", tuple(blocks))])


def _drive(env, x):
    """Move the moving block to column x at the top."""
    while env._moving.x != x:
        env.step(RIGHT if env._moving.x < x else LEFT)


def test_the_environments_follow_the_task_spec():
    """What envs.spec says of the tasks is what the environments do: actions, grid, grey levels."""
    from envs import spec

    env = make(target_set="paper-2", image_size=16)
    obs, _ = env.reset(seed=0)
    assert env.action_space.n == len(spec.STACKING_ACTIONS) and (env.grid_width, env.grid_height) == (spec.GRID_WIDTH, spec.GRID_HEIGHT)
    assert set(np.unique(obs["observation"])) == {0, spec.MOVING} and set(np.unique(obs["desired_goal"])) == {0, spec.STRUCTURE}
    grid = gym.make("GoalGridWorld-v0", size=5).unwrapped
    obs, _ = grid.reset(seed=0)
    assert grid.action_space.n == len(spec.GRID_WORLD_ACTIONS) and obs["observation"].max() == spec.GRID_WORLD_MARK
    assert [f"paper-{n}" for n in PAPER_TARGETS] == spec.target_set_names()[: len(PAPER_TARGETS)]


def test_side_hit_ends_episode_but_landing_places():
    env = _single_block_env(Block("standing", 7, 0), Block("lying", 0, 0))
    env.reset(seed=0)
    _drive(env, 7)
    while True:  # the standing block falls to the ground and is placed
        obs, _, terminated, _, info = env.step(DOWN)
        if len(env._placed) == 1:
            break
    assert not terminated
    assert env._moving.orientation == "lying"
    _drive(env, 8)  # the lying block now sits right of the pillar
    while env._moving.z > 0:
        env.step(DOWN)
    obs, _, terminated, _, info = env.step(LEFT)
    assert terminated and info["reason"] == "collision"
    # landing: down onto the pillar releases the block instead of ending the episode
    env.reset(seed=0)
    _drive(env, 7)
    while len(env._placed) == 0:
        env.step(DOWN)
    _drive(env, 5)
    steps = 0
    while len(env._placed) == 1 and steps < 30:
        _, _, terminated, _, info = env.step(DOWN)
        steps += 1
    assert env._placed[1] == Block("lying", 5, 5)
    assert terminated and info["reason"] == "mismatch"  # placed, but not the target's pose


def test_boundary_is_a_collision():
    env = make()
    env.reset(seed=3)
    while env._moving.x > 0:
        env.step(LEFT)
    _, _, terminated, _, info = env.step(LEFT)
    assert terminated and info["reason"] == "collision"


def test_centred_block_on_standing_block_stays_off_centre_collapses():
    world = PhysicsWorld()
    assert world.place(Block("standing", 7, 0))[0]
    stable, moved, _ = world.place(Block("lying", 5, 5))  # centre 7.5 over the pillar
    assert stable and moved < 0.002
    world.clear()
    assert world.place(Block("standing", 7, 0))[0]
    stable, moved, _ = world.place(Block("lying", 6, 5))  # one unit off centre
    assert not stable and moved > 0.05
    world.close()


def test_collapse_ends_episode_with_or_of_last_stable_structure():
    env = _single_block_env(Block("standing", 7, 0), Block("lying", 5, 5))
    env.reset(seed=0)
    _drive(env, 7)
    while len(env._placed) == 0:
        env.step(DOWN)
    _drive(env, 6)
    while True:
        _, reward, terminated, _, info = env.step(DOWN)
        if terminated:
            break
    assert info["reason"] == "collapse" and not info["success"]
    assert info["OR"] == pytest.approx(5 / 10)  # only the pillar counts


def test_overlap_ratio_and_distance_transform_on_hand_made_masks():
    goal = np.zeros((8, 8), np.uint8)
    goal[6:8, 2:6] = 255  # 8 pixels
    scene = np.zeros((8, 8), np.uint8)
    scene[7, 0:4] = 255  # overlaps 2 goal pixels
    assert shaping.overlap_ratio(scene, goal) == pytest.approx(2 / 8)
    field = shaping.distance_field(goal)
    assert field[7, 2] == 0 and field[7, 1] == 1 and field[7, 0] == 2
    assert field[4, 2] == 2  # two rows above the goal
    assert shaping.goal_distance(scene, field) == pytest.approx(2 + 1)
    # a move towards the goal: +1 in both modes; away: -1; no change: 0
    before = np.zeros((8, 8), np.uint8)
    before[2, 2:6] = shaping.MOVING
    closer = np.zeros((8, 8), np.uint8)
    closer[5, 2:6] = shaping.MOVING
    sideways = np.zeros((8, 8), np.uint8)
    sideways[2, 1:5] = shaping.MOVING
    assert shaping.shaped_reward("distance", before, closer, goal) == 1
    assert shaping.shaped_reward("distance", closer, before, goal) == -1
    overlapping = np.zeros((8, 8), np.uint8)
    overlapping[6, 2:6] = shaping.MOVING
    assert shaping.shaped_reward("overlap", closer, overlapping, goal) == 1
    assert shaping.shaped_reward("overlap", overlapping, closer, goal) == -1
    assert shaping.shaped_reward("overlap", before, sideways, goal) == 0
    assert shaping.shaped_reward("sparse", before, closer, goal) == 0
    # completion pays +1 in every mode; vectorised over a batch
    done = goal.copy()
    batch = shaping.shaped_reward("overlap", np.stack([before, done]), np.stack([closer, done]), np.stack([goal, goal]))
    assert batch.tolist() == [0.0, 1.0]


def test_success_only_on_exact_reproduction():
    env = make(target_set="paper-2")
    info, _, total = build(env, seed=0, target="2-tower")
    assert info["success"] and total == 1.0
    # the same blocks one column off: everything placed, OR < 1, no success, no reward
    env.reset(seed=0, options={"target": "2-tower"})
    goal_x = [b.x + 1 for b in env.target.blocks]
    total = 0.0
    while True:
        x = goal_x[len(env._placed)]
        a = RIGHT if env._moving.x < x else LEFT if env._moving.x > x else DOWN
        _, r, terminated, truncated, info = env.step(a)
        total += r
        if terminated or truncated:
            break
    assert info["reason"] == "mismatch" and not info["success"]
    assert 0 < info["OR"] < 1 and total == 0.0


@pytest.mark.parametrize("reward", ["sparse", "overlap", "distance"])
def test_compute_reward_matches_step_rewards(reward):
    env = make(target_set="paper-3", reward=reward)
    obs, _ = env.reset(seed=5)
    rng = np.random.default_rng(0)
    achieved, desired, infos, rewards = [], [], [], []
    for _ in range(200):
        a = builder_action(env) if rng.random() < 0.8 else int(rng.integers(3))
        obs, r, terminated, truncated, info = env.step(a)
        achieved.append(obs["achieved_goal"])
        desired.append(obs["desired_goal"])
        infos.append(info)
        rewards.append(r)
        if terminated or truncated:
            obs, _ = env.reset()
    recomputed = env.compute_reward(np.stack(achieved), np.stack(desired), infos)
    assert recomputed.tolist() == rewards
    assert any(r != 0 for r in rewards)


def test_determinism_under_seed():
    def rollout(seed):
        env = make(target_set="paper-4", reward="overlap")
        obs, _ = env.reset(seed=seed)
        actions = np.random.default_rng(1).integers(0, 3, 300)
        trace = [obs["observation"].tobytes()]
        for a in actions:
            obs, r, terminated, truncated, info = env.step(int(a))
            trace.append((obs["observation"].tobytes(), r))
            if terminated or truncated:
                obs, _ = env.reset()
                trace.append(obs["observation"].tobytes())
        return trace

    assert rollout(11) == rollout(11)
    assert rollout(11) != rollout(12)


@pytest.mark.parametrize("reward", ["overlap", "distance"])
def test_the_task_is_mirror_symmetric(reward):
    """What the learner's ``mirror`` rests on: a target and its mirror image, with mirrored
    spawn columns and left/right swapped, give mirrored observations and the same rewards,
    ends and overlap ratios, step by step (physics stability included)."""
    rng = np.random.default_rng(3)
    targets = get_target_set("random-2")[:6] + get_target_set("random-3")[:6] + PAPER_TARGETS[4][:2]
    for target in targets:
        mirrored = Target(target.name + "-m", tuple(Block(b.orientation, GRID_WIDTH - b.x - b.width, b.z)
                                                    for b in target.blocks))
        env, twin = make(targets=[target], reward=reward), make(targets=[mirrored], reward=reward)
        for episode in range(4):
            obs, _ = env.reset(seed=episode)
            twin.reset(seed=episode)

            def follow():  # the twin's moving block onto the mirror of the env's
                block = env._moving
                twin._moving = Block(block.orientation, GRID_WIDTH - block.x - block.width, block.z)
                twin._last_observation = twin._observation()["observation"]
                assert np.array_equal(twin._last_observation, env._last_observation[:, ::-1])

            follow()
            for _ in range(env.max_steps):
                action = int(rng.choice([LEFT, LEFT, RIGHT, RIGHT, DOWN, DOWN, DOWN]))
                placed = len(env._placed)
                obs, r, terminated, truncated, info = env.step(action)
                twin_obs, twin_r, twin_term, twin_trunc, twin_info = twin.step({LEFT: RIGHT, RIGHT: LEFT}.get(action, action))
                assert (r, terminated, truncated) == pytest.approx((twin_r, twin_term, twin_trunc)), (target.name, action)
                if terminated or truncated:
                    assert (info["reason"], info["OR"]) == (twin_info["reason"], pytest.approx(twin_info["OR"]))
                    break
                if len(env._placed) > placed:  # a new block spawned, at a random column in each
                    follow()
                else:
                    assert np.array_equal(twin_obs["observation"], obs["observation"][:, ::-1])
                assert np.array_equal(twin_obs["desired_goal"], obs["desired_goal"][:, ::-1])
        env.close()
        twin.close()


def test_tinyrenderer_matches_observation_mask():
    for size in (64, 128):
        env = make(target_set="paper-3", image_size=size, render_mode="rgb_array", render_size=size)
        env.reset(seed=1, options={"target": "3-arch"})
        for _ in range(25):
            obs, *_ = env.step(builder_action(env))
        rgb = env.render()
        foreground = np.abs(rgb.astype(int) - rgb[0, 0].astype(int)).sum(-1) > 30
        assert np.array_equal(foreground, obs["observation"] > 0)
        env.close()


def test_bad_input_names_the_value():
    with pytest.raises(ValueError, match="paper-9"):
        make(target_set="paper-9")
    with pytest.raises(ValueError, match="shiny"):
        make(reward="shiny")
    with pytest.raises(ValueError, match="image_size"):
        make(image_size=3)
    with pytest.raises(ValueError, match="cannot be placed"):
        make(targets=[Target("floating", (Block("lying", 0, 3),))])
    with pytest.raises(ValueError, match="upright"):
        Block("upright", 0, 0).width
    env = make()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="invalid action 7"):
        env.step(7)
    with pytest.raises(ValueError, match="grid size"):
        gym.make("GoalGridWorld-v0", size=1)
    grid = gym.make("GoalGridWorld-v0", size=5).unwrapped
    grid.reset(seed=0)
    with pytest.raises(ValueError, match="invalid action -1"):
        grid.step(-1)


def test_random_targets_are_seeded_stable_and_split():
    a = random_targets(3, attempts=60, seed=7)
    b = random_targets(3, attempts=60, seed=7)
    assert [t.blocks for t in a] == [t.blocks for t in b] and len(a) >= 5
    world = PhysicsWorld()
    assert all(world.builds_stably(t.blocks) for t in a)
    world.close()
    train, held = get_target_set("random-3"), get_target_set("random-3-heldout")
    assert train and held
    assert not any(is_held_out(t) for t in train) and all(is_held_out(t) for t in held)
    env = make(target_set="random-3-heldout")
    for i in range(min(4, len(held))):
        assert build(env, seed=i, target=i)[0]["success"]
    # The larger training set: more targets, none held out, none the same structure as a held-out one.
    more = get_target_set("random-2-more")
    held_2 = {t.occupancy().tobytes() for t in get_target_set("random-2-heldout")}
    assert len(more) > 1.5 * len(get_target_set("random-2")) and len({t.name for t in more}) == len(more)
    assert not any(is_held_out(t) or t.occupancy().tobytes() in held_2 for t in more)
    # The new-shapes test set: no target is a training target moved sideways, one target per
    # shape, and the scripted builder builds each.
    novel = get_target_set("random-2-novel")
    assert novel and not translations_of(novel, get_target_set("random-2") + more)
    assert len({shape(t) for t in novel}) == len(novel)
    env = make(target_set="random-2-novel")
    for i in range(len(novel)):
        assert build(env, seed=i, target=i)[0]["success"]


def _walk_to_goal(env):
    while True:
        (ar, ac), (gr, gc) = env._agent, env._goal
        a = 0 if ac > gc else 1 if ac < gc else 2 if ar > gr else 3
        obs, r, terminated, truncated, info = env.step(a)
        if terminated or truncated:
            return obs, r, terminated, truncated, info


def test_gridworld_rules():
    env = gym.make("GoalGridWorld-v0", size=5).unwrapped
    obs, info = env.reset(seed=0)
    assert (obs["observation"] == 255).sum() == 1 and (obs["desired_goal"] == 255).sum() == 1
    assert not np.array_equal(obs["observation"], obs["desired_goal"])
    env._agent = (0, 0)
    obs, r, terminated, _, _ = env.step(0)  # left, off the grid: stay
    assert env._agent == (0, 0) and r == 0 and not terminated
    # walk the shortest path to the goal
    env.reset(seed=3)
    obs, r, terminated, truncated, info = _walk_to_goal(env)
    assert terminated and r == 1.0 and info["shortest"] and info["success"]
    # a detour (one step away from the goal first) reaches it, but is not a success
    env.reset(seed=3)
    (ar, ac), (gr, gc) = env._agent, env._goal
    away = 1 if ac >= gc and ac < env.size - 1 else 0 if ac <= gc and ac > 0 else 3 if ar >= gr and ar < env.size - 1 else 2
    env.step(away)
    obs, r, terminated, truncated, info = _walk_to_goal(env)
    assert info["reached"] and not info["shortest"]
    elsewhere = np.zeros_like(obs["desired_goal"])
    elsewhere[(gr + 1) % env.size, gc] = 255  # a goal the agent is not on
    batch = env.compute_reward(np.stack([obs["achieved_goal"]] * 2), np.stack([obs["desired_goal"], elsewhere]), None)
    assert batch.tolist() == [1.0, 0.0]


def test_a_translation_is_the_same_blocks_in_the_same_order_moved_sideways():
    from envs.targets import LYING, STANDING, Block, Target, translations_of

    base = Target("base", (Block(LYING, 2, 0), Block(STANDING, 3, 1)))
    moved = Target("moved", (Block(LYING, 7, 0), Block(STANDING, 8, 1)))
    other_order = Target("order", (Block(STANDING, 8, 1), Block(LYING, 7, 0)))
    raised = Target("raised", (Block(LYING, 2, 1), Block(STANDING, 3, 2)))
    assert translations_of([moved, other_order, raised, base], of=[base]) == [moved, base]


def test_random_play_counts_every_episode_once_by_target_and_by_end():
    from tools.random_play import play, table

    result = play("stacking-2", episodes=30, steps_per_block=8, seed=3)
    assert sum(t["episodes"] for t in result["targets"].values()) == 30 == sum(result["reasons"].values())
    assert sum(t["successes"] for t in result["targets"].values()) == result["reasons"].get("success", 0)
    assert set(result["reasons"]) <= {"success", "mismatch", "collision", "collapse", "truncated"}
    assert any(line.startswith("| stacking-2 | **all** | 30 |") for line in table([result]))
