"""What a test measures: strict and paper SR, tests by episodes per target, the held-out set,
the final test and the saved-agent evaluation command."""
import dataclasses
import json

import numpy as np
import pytest

from common import checkpoint
from common.config import TrainConfig
from common.environment_loop import EnvironmentLoop
from common.policy import Policy
from common.results import paper_sr, success_rates, wilson_interval
from envs.targets import get_target_set
from evaluator import evaluate
from evaluator.testing import episodes_per_target_for, run_test, summarize
from tests.helpers import check_run_dir, launch, wait_for_launcher


def outcome(reason: str) -> dict:
    return {"success": reason == "success", "reason": reason}


def test_strict_and_paper_success_rates_on_hand_made_outcomes():
    episodes = [outcome(r) for r in ("success", "success", "truncated", "collision", "mismatch", "truncated",
                                     "collapse", "success")]
    rates = success_rates(episodes)
    # strict: 3 successes over all 8 ended episodes; the paper's: over the 6 not cut off.
    assert rates == {"SR": 3 / 8, "SR_paper": 3 / 6, "episodes": 8, "finished": 6, "successes": 3}
    assert success_rates([outcome("truncated")] * 4) == {"SR": 0.0, "SR_paper": 0.0, "episodes": 4, "finished": 0,
                                                         "successes": 0}
    assert success_rates([])["SR"] == 0.0
    # Grid world: reaching the goal is finishing; the step limit is "truncated" there too.
    assert success_rates([{"success": False, "reason": "reached"}, {"success": True, "reason": "reached"},
                          {"success": False, "reason": "truncated"}])["SR_paper"] == 0.5


def test_paper_sr_of_a_result_written_before_it_was_recorded():
    old = {"SR": 0.25, "episodes": 20, "reasons": {"success": 5, "truncated": 10, "collision": 5}}
    assert paper_sr(old) == pytest.approx(5 / 10)
    assert paper_sr({"SR": 0.0, "episodes": 3, "reasons": {"truncated": 3}}) == 0.0
    assert paper_sr(dict(old, SR_paper=0.4)) == 0.4


def test_wilson_interval():
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    lo, hi = wilson_interval(5, 10)
    assert (lo, hi) == (pytest.approx(0.2366, abs=1e-4), pytest.approx(0.7634, abs=1e-4))
    lo, hi = wilson_interval(200, 200)
    assert hi == 1.0 and 0.98 < lo < 1.0
    assert wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError, match="successes must be in 0..4, got 5"):
        wilson_interval(5, 4)


def test_episodes_per_target_covers_the_minimum_evenly():
    assert episodes_per_target_for(200, 39) == 6 and episodes_per_target_for(200, 204) == 1
    assert episodes_per_target_for(10, 5) == 2
    with pytest.raises(ValueError):
        episodes_per_target_for(0, 5)


class RandomPolicy:
    version = 0

    def act(self, obs, goal, epsilon, rng):
        return int(rng.integers(3)), np.zeros(3, np.float32)


def test_a_test_by_episodes_runs_every_target_the_same_number_of_times_in_order():
    config = TrainConfig(task="stacking-2").resolve()
    env = config.make_env()
    try:
        names = tuple(t.name for t in env.unwrapped.targets)
        loop = EnvironmentLoop(env, RandomPolicy(), np.random.default_rng(0))
        ticks = []
        episodes = run_test(loop, 1.0, seed=3, episodes_per_target=2, targets=names, tick=lambda: ticks.append(1))
        assert [e["target"] for e in episodes] == [n for n in names for _ in range(2)]
        assert len(ticks) == len(episodes) == 2 * len(names)
        summary = summarize(episodes, with_or=True)
        assert summary["episodes"] == 10 and set(summary["SR_by_target"]) == set(names)
        assert sum(summary["reasons"].values()) == 10 and 0 <= summary["OR"] <= 1
        assert summary["SR_CI"][0] <= summary["SR"] <= summary["SR_CI"][1]
        # The same seeds (environment and exploration) give the same test.
        again = run_test(EnvironmentLoop(env, RandomPolicy(), np.random.default_rng(0)), 1.0, seed=3,
                         episodes_per_target=2, targets=names)
        assert [(e["reason"], e["length"]) for e in again] == [(e["reason"], e["length"]) for e in episodes]
        # By steps: only episodes that ended count (their lengths fit in the budget).
        by_steps = run_test(loop, 1.0, seed=3, steps=100)
        assert sum(e["length"] for e in by_steps) <= 100
        with pytest.raises(ValueError, match="give steps or episodes_per_target"):
            run_test(loop, 1.0, seed=0, steps=10, episodes_per_target=1, targets=names)
    finally:
        env.close()


def test_the_held_out_set_defaults_and_is_checked():
    assert TrainConfig(task="stacking:random-3").resolve().heldout_targets == "random-3-heldout"
    assert TrainConfig(task="stacking:random-3").resolve().test_sets == ("random-3", "random-3-heldout")
    assert TrainConfig(task="stacking-2").resolve().heldout_targets == "none"
    assert TrainConfig(task="stacking-2").resolve().test_sets == ("paper-2",)
    assert TrainConfig(task="stacking-2", heldout_targets="random-2-heldout").resolve().test_sets == (
        "paper-2", "random-2-heldout")
    with pytest.raises(ValueError, match="unknown heldout_targets 'random-9-heldout'"):
        TrainConfig(task="stacking-2", heldout_targets="random-9-heldout").resolve()
    with pytest.raises(ValueError, match="is the training set"):
        TrainConfig(task="stacking:random-2", heldout_targets="random-2").resolve()
    with pytest.raises(ValueError, match="grid world has no target sets"):
        TrainConfig(task="grid-5", heldout_targets="random-2-heldout").resolve()
    with pytest.raises(ValueError, match="test_episodes must be >= 0, got -1"):
        TrainConfig(test_episodes=-1).resolve()
    with pytest.raises(ValueError, match="final_test_episodes must be >= 0, got -2"):
        TrainConfig(final_test_episodes=-2).resolve()


def saved_agent(path, task="stacking-2", epoch=3, **fields):
    """An untrained agent saved as the evaluator saves best.pt (the test needs weights, not skill)."""
    config = TrainConfig(task=task, **fields).resolve()
    policy = Policy(config, bus=None)
    checkpoint.save_agent(str(path), checkpoint.SavedAgent(online=policy.net.state_dict(), arch=policy.net.arch,
                                                           config=config.to_json(), version=7, epoch=epoch, SR=0.0, OR=0.0))
    return config


def test_the_evaluation_command_tests_a_saved_agent_on_any_target_set(tmp_path, capsys):
    saved_agent(tmp_path / "best.pt")
    out = tmp_path / "results.json"
    code = evaluate.main([str(tmp_path / "best.pt"), "--targets", "paper-2", "random-2-heldout",
                          "--episodes-per-target", "2", "--epsilon", "1", "--json", str(out)])
    assert code == 0
    table = capsys.readouterr().out
    assert "| best.pt (epoch 3) | paper-2 | 10 |" in table and "| best.pt (epoch 3) | random-2-heldout |" in table
    results = json.loads(out.read_text())
    assert [r["targets"] for r in results] == ["paper-2", "random-2-heldout"]
    paper, held = results
    assert paper["episodes"] == 10 and paper["episodes_per_target"] == 2 and len(paper["SR_by_target"]) == 5
    assert held["episodes"] == 2 * len(held["SR_by_target"]) and held["epsilon"] == 1.0
    for r in results:
        assert r["SR"] <= r["SR_paper"] and r["finished"] <= r["episodes"]


def test_the_evaluation_command_takes_a_run_directory_and_defaults_to_train_and_held_out(tmp_path, capsys):
    saved_agent(tmp_path / "best.pt", task="stacking:random-2")
    assert evaluate.main([str(tmp_path), "--episodes", "5", "--json", str(tmp_path / "r.json")]) == 0
    results = json.loads((tmp_path / "r.json").read_text())
    assert [r["targets"] for r in results] == ["random-2", "random-2-heldout"]
    assert results[0]["episodes_per_target"] == 1 and results[0]["episodes"] == len(results[0]["SR_by_target"])


def test_the_loop_breaker_ends_a_greedy_loop_and_forgets_between_episodes():
    from common.environment_loop import EnvironmentLoop
    from common.networks import moving_block_column, pool_frames
    from evaluator.testing import LoopBreaker

    class Dithering:  # right from even columns, left from odd ones: a loop at the top forever
        version = 0

        def act(self, obs, goal, epsilon, rng):
            column = moving_block_column(pool_frames(obs, 4))
            return (0, np.array([1.0, 0.0, -1.0])) if column % 2 else (1, np.array([0.0, 1.0, -1.0]))

    env = TrainConfig(task="stacking-2").resolve().make_env(max_steps=500)  # broken loops make long episodes
    try:
        plain = EnvironmentLoop(env, Dithering(), np.random.default_rng(0))
        plain.reset(seed=1)
        result = None
        while result is None:
            result = plain.step(0.0)
        assert result.reason == "truncated"
        breaker = LoopBreaker(Dithering())
        loop = EnvironmentLoop(env, breaker, np.random.default_rng(0), observers=[breaker])
        lengths = []
        for episode in range(2):
            loop.reset(seed=1)
            result = None
            while result is None:
                result = loop.step(0.0)
            assert result.reason != "truncated" and result.length < env.max_steps
            lengths.append(result.length)
        assert lengths[0] == lengths[1] and breaker.breaks > 0  # the second episode starts with no memory
    finally:
        env.close()


def test_the_evaluation_command_can_test_with_the_loop_breaker(tmp_path, capsys):
    saved_agent(tmp_path / "best.pt")
    assert evaluate.main([str(tmp_path / "best.pt"), "--targets", "paper-2", "--episodes-per-target", "2",
                          "--epsilon", "0", "--break-loops", "--json", str(tmp_path / "r.json")]) == 0
    assert "| best.pt (epoch 3) + loop breaker | paper-2 | 10 |" in capsys.readouterr().out
    result, = json.loads((tmp_path / "r.json").read_text())
    assert result["break_loops"] is True and result["loop_breaks"] >= 0 and result["episodes"] == 10


def test_an_ensemble_acts_on_the_mean_of_its_members_q_values():
    from evaluator.testing import Ensemble

    class Member:
        n_actions = 3

        def __init__(self, values):
            self.values = np.array(values)

        def q(self, obs, goal):
            return self.values

    # Each member alone would take its own favourite (0, 2); together they agree on 1.
    ensemble = Ensemble([Member([1.0, 0.9, -5.0]), Member([-5.0, 0.8, 1.0])])
    action, q = ensemble.act(None, None, 0.0, np.random.default_rng(0))
    assert action == 1 and np.allclose(q, [-2.0, 0.85, -2.0])
    actions = {ensemble.act(None, None, 1.0, np.random.default_rng(seed))[0] for seed in range(30)}
    assert actions == {0, 1, 2}  # epsilon 1: uniformly random, as a single policy explores
    with pytest.raises(ValueError, match="at least two agents, got 1"):
        Ensemble([Member([0.0, 0.0, 0.0])])


def test_the_evaluation_command_tests_several_agents_as_one_ensemble(tmp_path, capsys):
    for name in ("a.pt", "b.pt"):
        saved_agent(tmp_path / name)
    assert evaluate.main([str(tmp_path / "a.pt"), str(tmp_path / "b.pt"), "--ensemble", "--targets", "paper-2",
                          "--episodes-per-target", "2", "--epsilon", "0", "--break-loops",
                          "--json", str(tmp_path / "r.json")]) == 0
    table = capsys.readouterr().out
    assert "| ensemble of 2 (" in table and "b.pt) + loop breaker | paper-2 | 10 |" in table
    result, = json.loads((tmp_path / "r.json").read_text())  # one agent, not two
    assert result["agent"].startswith("ensemble of 2") and result["episodes"] == 10
    with pytest.raises(SystemExit, match="at least two agents, got 1"):
        evaluate.main([str(tmp_path / "a.pt"), "--ensemble"])
    saved_agent(tmp_path / "sparse.pt", reward="sparse")
    with pytest.raises(SystemExit, match="sparse.pt has reward = 'sparse'.*'overlap': an ensemble's agents must agree"):
        evaluate.main([str(tmp_path / "a.pt"), str(tmp_path / "sparse.pt"), "--ensemble"])


def test_the_final_test_can_add_the_final_agent_greedy_and_with_the_loop_breaker(tmp_path, monkeypatch):
    from common.bus import Bus
    from evaluator import service
    from evaluator.service import Evaluator
    from evaluator.testing import LoopBreaker

    tests_run = []

    def recording_run_test(loop, epsilon, **kwargs):  # what each test really ran with
        tests_run.append((epsilon, isinstance(loop.policy, LoopBreaker), loop.policy in loop.observers))
        return run_test(loop, epsilon, **kwargs)

    monkeypatch.setattr(service, "run_test", recording_run_test)

    config = TrainConfig(task="stacking-2", final_test_episodes=5, final_test_greedy=True).resolve()
    for name in ("final", "best"):
        saved_agent(tmp_path / f"{name}.pt", epoch=4)
    bus = Bus("final-test-test")  # no endpoints: the final test needs no other process
    evaluator = Evaluator(config, bus, str(tmp_path), log_episodes=False)
    try:
        report = evaluator.final_test()
    finally:
        evaluator.close()
        bus.close()
    agents = report["agents"]
    assert list(agents) == ["final", "best", "final_greedy", "final_greedy_loop_breaker"]
    assert [(a["epsilon"], a["break_loops"]) for a in agents.values()] == [(0.05, False), (0.05, False), (0.0, False),
                                                                         (0.0, True)]
    assert tests_run == [(0.05, False, False), (0.05, False, False), (0.0, False, False), (0.0, True, True)]
    assert agents["final_greedy_loop_breaker"]["label"] == "final agent, greedy + loop breaker"
    for agent in agents.values():
        assert agent["epoch"] == 4 and agent["tests"]["paper-2"]["episodes"] == 5
    assert agents["final_greedy_loop_breaker"]["tests"]["paper-2"]["loop_breaks"] >= 0
    assert "loop_breaks" not in agents["final_greedy"]["tests"]["paper-2"]
    assert json.loads((tmp_path / "final_test.json").read_text())["agents"].keys() == agents.keys()
    with pytest.raises(ValueError, match="final_test_greedy is for stacking tasks"):
        TrainConfig(task="grid-5", final_test_greedy=True).resolve()


def test_the_evaluation_command_names_what_is_wrong(tmp_path):
    with pytest.raises(SystemExit, match="no saved agent at"):
        evaluate.main([str(tmp_path / "missing.pt")])
    with pytest.raises(SystemExit, match="without best.pt or final.pt"):
        evaluate.main([str(tmp_path)])
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(SystemExit, match="junk.pt is not a saved agent"):
        evaluate.main([str(tmp_path / "junk.pt")])
    saved_agent(tmp_path / "best.pt")
    with pytest.raises(SystemExit, match="unknown target set 'paper-9'"):
        evaluate.main([str(tmp_path / "best.pt"), "--targets", "paper-9"])
    with pytest.raises(SystemExit):
        evaluate.main([str(tmp_path / "best.pt"), "--episodes-per-target", "0"])
    # Weights of another architecture: the message names both.
    config = dataclasses.replace(TrainConfig(task="stacking-2"), hidden=(8,)).resolve()
    state = checkpoint.load(str(tmp_path / "best.pt"))
    state["config"] = config.to_json()
    checkpoint.save_atomic(str(tmp_path / "other.pt"), state)
    with pytest.raises(SystemExit, match="mlp-128x128.*mlp-8"):
        evaluate.main([str(tmp_path / "other.pt")])


@pytest.mark.live
def test_a_run_tests_on_its_held_out_set_chooses_on_its_training_set_and_ends_with_a_final_test(tmp_path, port):
    code, log = wait_for_launcher(launch(tmp_path, port, "--task", "stacking-2", "--heldout-targets", "random-2-heldout",
                                         "--total-steps", "3000", "--epoch-steps", "1500", "--test-episodes", "10",
                                         "--final-test-episodes", "40", "--min-replay", "300"), tmp_path, 300)
    assert code == 0, log
    run = tmp_path / "run"
    evaluations = check_run_dir(run)  # best.pt is the best on the training targets
    assert [e["epoch"] for e in evaluations][-1] == 2
    for e in evaluations:  # at least 10 episodes a set, the same number of every target
        assert e["targets"] == "paper-2" and (e["episodes"], e["episodes_per_target"]) == (10, 2)
        assert len(e["SR_by_target"]) == 5
        held = e["heldout"]
        assert held["targets"] == "random-2-heldout" and (held["episodes"], held["episodes_per_target"]) == (39, 1)
        assert len(held["SR_by_target"]) == 39
        for result in (e, held):
            assert result["SR"] <= result["SR_paper"] and result["SR_CI"][0] <= result["SR"] <= result["SR_CI"][1]
    report = json.loads((run / "final_test.json").read_text())
    assert report["epoch"] == 2 and set(report["agents"]) == {"final", "best"}
    assert report["agents"]["final"]["epoch"] == 2
    for agent in report["agents"].values():
        paper, held = agent["tests"]["paper-2"], agent["tests"]["random-2-heldout"]
        assert (paper["episodes"], paper["episodes_per_target"]) == (40, 8)
        assert (held["episodes"], held["episodes_per_target"]) == (78, 2)
    assert checkpoint.load(str(run / "final.pt"))["epoch"] == 2
    assert "| final agent (epoch 2) | random-2-heldout | 78 |" in log
    # The held-out episodes are logged beside the training set's, as their own source.
    assert (run / "episodes" / "evaluator-heldout").is_dir() and (run / "episodes" / "evaluator").is_dir()


def test_practice_targets_join_the_actors_targets_but_not_the_tests():
    config = TrainConfig(task="stacking-4", reward="sparse", practice_targets="paper-2,paper-3").resolve()
    assert config.test_sets == ("paper-4",)
    env, practice = config.make_env(), config.make_actor_env()
    try:
        assert sorted(t.name for t in practice.unwrapped.targets) == sorted(
            t.name for t in env.unwrapped.targets + get_target_set("paper-2") + get_target_set("paper-3"))
        assert practice.unwrapped.max_steps == env.unwrapped.max_steps == 128  # the largest target's
        seen = {practice.reset(seed=s)[1]["target"][0] for s in range(60)}
        assert seen == {"2", "3", "4"}  # every size is drawn
    finally:
        env.close()
        practice.close()
    plain = TrainConfig(task="stacking-4").resolve().make_actor_env()
    assert plain.unwrapped.target_set == "paper-4"
    plain.close()
    with pytest.raises(ValueError, match="unknown set 'paper-9' in practice_targets 'paper-2,paper-9'"):
        TrainConfig(task="stacking-4", practice_targets="paper-2,paper-9").resolve()
    with pytest.raises(ValueError, match="names the training set 'paper-4'"):
        TrainConfig(task="stacking-4", practice_targets="paper-4").resolve()
    with pytest.raises(ValueError, match="names the held-out set 'random-3-heldout'"):
        TrainConfig(task="stacking:random-3", practice_targets="random-3-heldout").resolve()
    with pytest.raises(ValueError, match="grid world has no target sets"):
        TrainConfig(task="grid-5", practice_targets="paper-2").resolve()


def test_an_epoch_that_tested_untrained_weights_is_never_the_best():
    from common.results import best_evaluation
    from reproduce.report import best_by_paper_sr

    untrained = {"epoch": 1, "SR": 1.0, "SR_paper": 1.0, "OR": 1.0, "learner_updates": 0}
    trained_epoch = {"epoch": 2, "SR": 0.3, "SR_paper": 0.4, "OR": 0.5, "learner_updates": 900}
    older = {"epoch": 3, "SR": 0.2, "SR_paper": 0.2, "OR": 0.5}  # written before learner_updates was: trained
    assert best_evaluation([untrained, trained_epoch, older]) is trained_epoch
    assert best_by_paper_sr([untrained, trained_epoch, older]) is trained_epoch
    assert best_evaluation([untrained]) is None


def test_the_launchers_monitor_keeps_every_epoch_number_but_only_the_best_and_newest_summaries():
    """(A joined launcher's end-of-run lines come from what it heard; a long run tests
    thousands of epochs, and their summaries were its slowest growth.)"""
    import types

    from common.results import best_evaluation
    from launcher.monitor import Monitor

    no_bus = types.SimpleNamespace(keys=types.SimpleNamespace(stats="s", evaluation="e", episodes="ep"),
                                   subscribe=lambda *args, **kwargs: None)  # fed by hand below
    monitor = Monitor(no_bus, total_steps=100)
    heard = [{"epoch": 1, "SR": 1.0, "OR": 1.0, "learner_updates": 0, "env_steps": 10}]  # untrained: never the best
    heard += [{"epoch": e, "SR": sr, "OR": 0.5, "learner_updates": 9, "env_steps": 10 * e}
              for e, sr in ((2, 0.3), (3, 0.7), (4, 0.7), (5, 0.2), (6, 0.4), (7, 0.1))]
    for k, fields in enumerate(heard):
        monitor._evaluation(fields)
        kept = monitor.kept_evaluations()
        assert best_evaluation(kept) is best_evaluation(heard[: k + 1])  # ties: the earlier epoch (3, not 4)
        assert kept[-1] is heard[k] and len(kept) <= 4
    assert monitor.epochs_heard == list(range(1, 8)) and monitor.newest_epoch == 7
    assert [e["epoch"] for e in monitor.kept_evaluations()] == [3, 5, 6, 7] and monitor.last_evaluation is heard[-1]


def test_a_file_that_is_not_a_saved_agent_is_named_so_without_torchs_advice(tmp_path):
    from common import checkpoint

    junk = tmp_path / "random.pt"
    junk.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(ValueError, match="random.pt is not a saved agent or checkpoint of this project") as caught:
        checkpoint.load(str(junk))
    assert "weights_only" not in str(caught.value)


def test_a_test_epoch_is_put_in_words_the_same_way_everywhere():
    from common.results import describe_best, describe_test_epoch

    result = {"epoch": 3, "env_steps": 12000, "SR": 0.5, "SR_paper": 0.6, "OR": 0.7, "episodes": 20, "weight_version": 9,
              "heldout": {"targets": "random-2-heldout", "SR": 0.2, "SR_paper": 0.25, "OR": None, "episodes": 10}}
    assert describe_test_epoch(result, "final test epoch", weights=True) == (
        "final test epoch 3 at 12,000 steps: SR 0.500 (paper's SR 0.600), OR 0.700 over 20 episodes (weights v9); "
        "held-out random-2-heldout: SR 0.200 (paper's SR 0.250)")
    grid = {"epoch": 1, "env_steps": 100, "SR": 0.5, "OR": None, "episodes": 4, "reasons": {"truncated": 2}}
    assert describe_test_epoch(grid) == "epoch 1 at 100 steps: SR 0.500 (paper's SR 1.000) over 4 episodes"
    assert describe_best(result) == "best epoch 3: SR 0.500 (paper's SR 0.600), OR 0.700"
    assert describe_best(None) == "best epoch: none (no test epoch had trained weights)"


def test_a_saved_agent_has_one_shape_written_and_read_back(tmp_path):
    import torch

    config = TrainConfig(task="stacking-2").resolve()
    policy = Policy(config, bus=None)
    agent = checkpoint.SavedAgent(online=policy.net.state_dict(), arch=policy.net.arch, config=config.to_json(),
                                  version=7, epoch=3, env_steps=4500, SR=0.25, OR=0.5)
    checkpoint.save_agent(str(tmp_path / "best.pt"), agent)
    back = checkpoint.load_agent(str(tmp_path / "best.pt"))
    assert (back.arch, back.config, back.version, back.epoch, back.env_steps, back.SR, back.OR) == \
        (agent.arch, agent.config, 7, 3, 4500, 0.25, 0.5)
    assert all(torch.equal(back.online[k], v) for k, v in agent.online.items())
    # A plain torch file that holds something else: refused by name, no advice about weights_only.
    for content, what in (({"weights": 1}, "no 'online' network"), ([1, 2], "no 'online' network"),
                          (dict(agent.to_state(), epoch="3"), "its 'epoch' is a str")):
        torch.save(content, tmp_path / "other.pt")
        with pytest.raises(ValueError, match="other.pt is not a saved agent") as refused:
            checkpoint.load_agent(str(tmp_path / "other.pt"))
        assert what in str(refused.value) and "weights_only" not in str(refused.value)
