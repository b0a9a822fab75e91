"""Tests that pin the algorithm to hand-computed numbers: the TD target and its loss, the
n-step returns, the epsilon an actor uses, uniform sampling, pooling on real frames, the
evaluator's best agent and the report's figures. Each would fail on the bug it names."""
import json
import math

import numpy as np
import pytest
import torch
from torch import nn

from actors.adder import NStepAdder
from common import wire
from common.bus import Bus
from common.config import TrainConfig
from common.networks import QNetwork, export_weights, pool_frames
from learner.gdqn import QLearner
from replay.buffer import ReplayBuffer


@pytest.fixture
def offline_bus():
    bus = Bus("algorithm-test")  # no endpoints: nothing to reach, nothing needed
    yield bus
    bus.close()


def linear_body(q_per_state: list[list[float]]) -> nn.Linear:
    """A body whose Q-values for one-hot input i are ``q_per_state[i]``."""
    layer = nn.Linear(len(q_per_state), len(q_per_state[0]), bias=False)
    with torch.no_grad():
        layer.weight.copy_(torch.tensor(q_per_state, dtype=torch.float32).T)
    return layer


def tiny_learner(double_dqn: bool) -> QLearner:
    config = TrainConfig(double_dqn=double_dqn, target_update_every=10**6, lr=0.1, grad_clip=1e9)
    learner = QLearner(QNetwork((1, 2), 3, goal_conditioned=False, hidden=(4,)), config, torch.device("cpu"))
    # Two next states (one-hot inputs). Online and target disagree on purpose:
    #   state 0: online [1, 5, 2] -> argmax 1;  target [3, 0, 4] -> max 4, target at 1 = 0
    #   state 1: online [9, 0, 0] -> argmax 0;  target [2, 7, 1] -> max 7, target at 0 = 2
    learner.online.body = linear_body([[1, 5, 2], [9, 0, 0]])
    learner.target.body = linear_body([[3, 0, 4], [2, 7, 1]])
    return learner


GAMMA = 0.95
CASES = {  # reward, discount (as the adder sets it), next state
    "1-step": (0.5, GAMMA, 0),
    "terminal": (0.5, 0.0, 0),
    "3-step": (1.0 + GAMMA * 0.5 + GAMMA**2 * 2.0, GAMMA**3, 1),
    "3-step terminal": (-1.0, 0.0, 1),
}


@pytest.mark.parametrize("double_dqn", [False, True])
def test_td_target_matches_hand_computed_values(double_dqn):
    learner = tiny_learner(double_dqn)
    rewards = torch.tensor([c[0] for c in CASES.values()])
    discounts = torch.tensor([c[1] for c in CASES.values()])
    x_next = torch.eye(2)[[c[2] for c in CASES.values()]]
    y = learner.td_target(x_next, rewards, discounts)
    # DQN: the target network's max. Double DQN: the online argmax, valued by the target.
    bootstrap = {0: 0.0 if double_dqn else 4.0, 1: 2.0 if double_dqn else 7.0}
    expected = [r + d * bootstrap[s] for r, d, s in CASES.values()]
    np.testing.assert_allclose(y.numpy(), expected, rtol=1e-6)
    assert y[1].item() == pytest.approx(0.5) and y[3].item() == pytest.approx(-1.0)  # terminal: reward only


def test_loss_is_huber_of_q_taken_at_the_action_minus_the_target():
    learner = tiny_learner(double_dqn=False)
    learner.online.prepare = lambda images, goal=None: images.float().flatten(1)  # inputs are one-hot already
    obs = torch.tensor([[[1, 0]], [[0, 1]]])  # online Q: state 0 [1, 5, 2], state 1 [9, 0, 0]
    batch = {"obs": obs, "next_obs": obs, "goal": obs, "action": torch.tensor([1, 0]),
             "reward": torch.tensor([0.5, 0.0]), "discount": torch.tensor([0.9, 0.0]), "weight": torch.ones(2)}
    loss, q, td_abs = learner.loss(batch)
    assert q.tolist() == [5.0, 9.0]
    y = [0.5 + 0.9 * 4.0, 0.0]  # 4.1, 0
    huber = lambda d: 0.5 * d * d if abs(d) < 1 else abs(d) - 0.5  # noqa: E731
    assert loss.item() == pytest.approx((huber(5.0 - y[0]) + huber(9.0 - y[1])) / 2)  # (0.405 + 8.5) / 2
    np.testing.assert_allclose(td_abs.numpy(), [0.9, 9.0], rtol=1e-6)  # |y - Q|: the new priorities
    # Importance weights scale each transition's term of the mean (prioritized replay).
    weighted, _, _ = learner.loss(dict(batch, weight=torch.tensor([1.0, 0.25])))
    assert weighted.item() == pytest.approx((huber(5.0 - y[0]) + 0.25 * huber(9.0 - y[1])) / 2)
    # One step lowers Q at the taken action towards y, and does not move the target network.
    before = learner.target.body.weight.clone()
    learner.optimizer = torch.optim.SGD(learner.online.parameters(), lr=0.1)
    learner.optimizer.zero_grad()
    loss.backward()
    learner.optimizer.step()
    after = learner.online.body(torch.eye(2))
    assert after[0, 1] < 5.0 and after[1, 0] < 9.0
    assert torch.equal(learner.target.body.weight, before)


def test_nstep_returns_with_varying_rewards_terminal_and_truncated():
    gamma, rewards = 0.9, [1.0, -2.0, 0.5, 3.0]
    for end in ("terminated", "truncated"):
        adder = NStepAdder(3, gamma)
        adder.reset(np.zeros((2, 2), np.uint8), np.zeros((2, 2), np.uint8))
        for t, r in enumerate(rewards):
            last = t == len(rewards) - 1
            adder.add(0, r, np.full((2, 2), t + 1, np.uint8), last and end == "terminated", last and end == "truncated")
        c = adder.chunk("a")
        expected = [1 - 2 * 0.9 + 0.5 * 0.81, -2 + 0.5 * 0.9 + 3 * 0.81, 0.5 + 3 * 0.9, 3.0]
        np.testing.assert_allclose(c["rewards"], expected, rtol=1e-6)
        assert c["next_index"].tolist() == [3, 4, 4, 4]
        if end == "terminated":  # the last three reach the terminal step: no bootstrap
            np.testing.assert_allclose(c["discounts"], [0.729, 0, 0, 0], rtol=1e-6)
        else:  # truncated: bootstrap with gamma^k from the last state
            np.testing.assert_allclose(c["discounts"], [0.729, 0.729, 0.81, 0.9], rtol=1e-6)


def test_the_epsilon_an_actor_uses_follows_the_run_clock_in_flow(offline_bus):
    from actors.service import ActorService

    config = TrainConfig(task="grid-5", total_steps=10_000, epsilon_anneal_fraction=0.2).resolve()  # anneal 2,000 steps
    actor = ActorService(config, offline_bus, 0, log_episodes=False)
    try:
        assert actor.epsilon() == 1.0  # no flow yet: step 0
        actor.flow = {"inserts": 99_999, "env_steps": 500, "credit": 10, "actors": 1}
        actor.steps_since_flow = 500
        assert actor.epsilon() == pytest.approx(1.0 - 0.9 * 1000 / 2000)  # 0.55, from env steps, not inserts
        actor.flow["env_steps"] = 5000
        assert actor.epsilon() == pytest.approx(0.1)
    finally:
        actor.close()
    apex = TrainConfig(task="grid-5", apex_epsilons=True, actors=3).resolve()
    assert [round(apex.actor_epsilon(i, 0), 5) for i in range(3)] == [0.4, round(0.4 ** 4.5, 5), round(0.4**8, 5)]


def _unique_reward_chunks(episodes: int, length: int):
    """Chunks whose every transition has its own reward (a global counter): a sampled reward
    names the row it came from."""
    counter = 0
    for episode in range(episodes):
        adder = NStepAdder(1, 0.9)
        adder.episode = episode - 1
        adder.reset(np.full((4, 4), episode % 256, np.uint8), np.full((4, 4), 200, np.uint8))
        for t in range(length):
            adder.add(t % 3, float(counter), np.full((4, 4), (episode + t) % 256, np.uint8), t == length - 1, False)
            counter += 1
            if adder.pending >= 4 or t == length - 1:
                yield wire.decode(wire.encode("transitions", contract="t", **adder.chunk("a")))


def test_replay_samples_uniformly_also_after_wrapping_and_frame_eviction():
    rng = np.random.default_rng(0)
    for capacity, frame_capacity in ((60, None), (60, 64)):  # the second also evicts by frames
        buffer = ReplayBuffer(capacity, frame_capacity=frame_capacity)
        for chunk in _unique_reward_chunks(episodes=40, length=9):  # 360 transitions: wrapped many times
            buffer.insert_chunk(chunk)
        stored = [float(buffer._reward[i % capacity]) for i in range(buffer.tail, buffer.head)]
        assert len(set(stored)) == len(buffer) >= 30 and min(stored) > 300 - capacity  # only the newest are left
        draws = 30_000
        sampled = buffer.sample(draws, rng)["rewards"]
        assert set(sampled.tolist()) == set(stored)  # nothing evicted comes back; everything stored does
        counts = np.array([np.count_nonzero(sampled == r) for r in stored])
        expected = draws / len(stored)
        chi2 = float(((counts - expected) ** 2 / expected).sum())
        # dof = n - 1 (~59); the 99.9% quantile of chi-square(59) is ~98.
        assert chi2 < 100, (chi2, counts.min(), counts.max())


def test_real_stacking_observations_pool_exactly_and_a_misaligned_size_is_refused():
    config = TrainConfig(task="stacking-3").resolve()
    env = config.make_env()
    rng = np.random.default_rng(0)
    try:
        obs, _ = env.reset(seed=0)
        seen = 0
        for _ in range(300):
            for image in (obs["observation"], obs["desired_goal"]):
                pooled = pool_frames(image, config.pool)
                np.testing.assert_array_equal(np.kron(pooled, np.ones((config.pool, config.pool), np.uint8)), image)
                seen += 1
            obs, _, terminated, truncated, _ = env.step(int(rng.integers(3)))
            if terminated or truncated:
                obs, _ = env.reset()
        assert seen == 600
    finally:
        env.close()
    with pytest.raises(ValueError, match="image_size 60 with pool 4"):
        TrainConfig(task="stacking-2", image_size=60).resolve()
    TrainConfig(task="stacking-2", image_size=60, network="cnn").resolve()  # the CNN is fed unpooled frames


def _weights_message(net, version, fill):
    tensors = {k: np.full_like(v, fill) for k, v in export_weights(net).items()}
    return wire.decode(wire.encode("weights", incarnation=1, version=version, updates=version * 10, arch=net.arch,
                                   checksum=wire.checksum(tensors), sent_at=0.0, tensors=tensors))


def test_evaluator_keeps_the_best_epoch_and_its_weights_ties_go_to_the_earlier(offline_bus, tmp_path):
    from common import checkpoint
    from common.results import best_evaluation, rank, read_evaluations
    from evaluator.service import Evaluator

    evaluator = Evaluator(TrainConfig(task="grid-5").resolve(), offline_bus, str(tmp_path), log_episodes=False)
    try:
        def epoch(n, sr, fill):
            assert evaluator.policy._load(_weights_message(evaluator.policy.net, n, fill))
            evaluator.record({"epoch": n, "env_steps": n * 100, "weight_version": n, "SR": sr, "SR_paper": sr, "OR": None,
                              "episodes": 4, "learner_updates": n * 10})

        epoch(1, 0.5, 0.01)
        epoch(2, 0.5, 0.02)  # a tie: the earlier epoch stays the best
        best = checkpoint.load(str(tmp_path / "best.pt"))
        assert best["epoch"] == 1 and torch.all(best["online"]["body.0.weight"] == 0.01)
        epoch(3, 0.75, 0.03)
        epoch(4, 0.25, 0.04)
        best = checkpoint.load(str(tmp_path / "best.pt"))
        assert best["epoch"] == 3 and best["version"] == 3 and torch.all(best["online"]["body.0.weight"] == 0.03)
        results = read_evaluations(str(tmp_path / "evaluations.jsonl"))
        assert [r["epoch"] for r in results] == [1, 2, 3, 4] and best_evaluation(results)["epoch"] == 3
        assert rank({"SR": 0.5, "OR": 0.9}) > rank({"SR": 0.5, "OR": 0.8}) > rank({"SR": 0.4, "OR": 1.0})
    finally:
        evaluator.close()


def test_report_figures_from_a_hand_made_evaluations_file(tmp_path):
    from reproduce.report import load_run

    rows = [(1, 0.2, 0.5, 1, 10), (2, 0.9, 0.8, 0, 10), (3, 0.9, 0.95, 1, 10), (4, 0.4, 0.6, 2, 10), (5, 0.6, 0.7, 2, 10)]
    with open(tmp_path / "evaluations.jsonl", "w") as f:
        for epoch, sr, orr, truncated, episodes in rows:
            successes = round(sr * episodes)
            f.write(json.dumps({"epoch": epoch, "env_steps": epoch * 1000, "SR": sr, "OR": orr, "episodes": episodes,
                                "reasons": {"truncated": truncated, "success": successes,
                                            "collision": episodes - truncated - successes}}) + "\n")
        f.write('{"epoch": 6, "SR": 0.')  # a line cut short by a crash is ignored
    run = load_run(str(tmp_path))
    # The evaluator's best agent: OR breaks the strict SR tie.
    assert run["best_strict_epoch"] == 3 and run["best_strict_SR"] == 0.9 and run["best_strict_OR"] == 0.95
    assert run["last3_strict_SR"] == pytest.approx((0.9 + 0.4 + 0.6) / 3)
    assert run["step_limit_share"] == pytest.approx(6 / 50) and run["env_steps"] == 5000
    # The paper's SR, from the reason counts (these results predate SR_paper): 2/9, 9/10, 9/9, 4/8, 6/8.
    assert run["best_paper_epoch"] == 3 and run["best_paper_SR"] == pytest.approx(1.0) and run["best_paper_OR"] == 0.95
    assert run["final_strict_SR"] is None and not run["finished"]  # no final_test.json, no summary.json


@pytest.mark.parametrize("reward", ["sparse", "overlap"])
def test_hindsight_rewards_come_from_the_environments_compute_reward(reward):
    """HER relabelling reads placements from achieved_goal and asks the environment for the
    rewards; they must be the rewards the environment would have given for that goal."""
    from envs import shaping
    from envs.builder import builder_action

    config = TrainConfig(task="stacking-3", reward=reward, her=True).resolve()
    env = config.make_env()
    try:
        adder = NStepAdder(1, 0.9, relabel=env.compute_reward)
        obs, _ = env.reset(seed=3)
        adder.reset(obs["observation"], obs["desired_goal"], obs["achieved_goal"])
        frames, rng = [obs["observation"]], np.random.default_rng(0)
        while True:
            action = builder_action(env) if rng.random() < 0.85 else int(rng.integers(3))
            obs, r, terminated, truncated, info = env.step(action)
            adder.add(action, r, obs["observation"], terminated, truncated, obs["achieved_goal"], info)
            frames.append(obs["observation"])
            if terminated or truncated:
                break
        chunk = adder.chunk("a")
    finally:
        env.close()
    hindsight = np.flatnonzero(chunk["goal_ref"] >= 0)
    assert len(chunk["hindsight_goals"]) >= 1 and len(hindsight) >= 1
    frames = np.stack(frames)
    for i in hindsight:
        t, goal = chunk["obs_index"][i], chunk["hindsight_goals"][chunk["goal_ref"][i]]
        expected = shaping.shaped_reward(reward, frames[t], frames[t + 1], goal)
        assert chunk["rewards"][i] == pytest.approx(float(expected)), (t, reward)
    # each relabelled goal is reached at its placement: reward includes the completion term
    last_of_each = [max(i for i in hindsight if chunk["goal_ref"][i] == g) for g in range(len(chunk["hindsight_goals"]))]
    assert all(chunk["rewards"][i] >= 1.0 for i in last_of_each) and all(chunk["discounts"][i] == 0 for i in last_of_each)
