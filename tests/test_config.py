import argparse
import json

import pytest

from common.config import REMOVED_FIELDS, TrainConfig, add_config_arguments, config_from_args


def parse(*argv):
    parser = argparse.ArgumentParser()
    add_config_arguments(parser)
    return config_from_args(parser.parse_args(list(argv)))


def test_defaults_follow_the_paper_where_it_speaks():
    paper = parse("--preset", "paper", "--task", "stacking-3")
    assert paper.n_step == 1 and not paper.double_dqn
    assert paper.epoch_steps == 10_000 and paper.test_steps == 1000 and paper.total_steps == 1_000_000
    assert paper.replay_capacity == 200_000  # the annealing length: 20 of 100 epochs
    assert paper.hidden == (64, 64) and paper.network == "mlp"
    assert parse("--task", "stacking-3").hidden == (128, 128) and parse("--task", "grid-5").hidden == (64, 64)
    grid = parse("--preset", "paper", "--task", "grid-7")
    assert grid.epoch_steps == 3000 and grid.test_steps == 100 and grid.replay_capacity == 60_000 and grid.pool == 1
    assert grid.epsilon(0) == 1.0 and grid.epsilon(60_000) == pytest.approx(0.1) and grid.epsilon(10**9) == pytest.approx(0.1)
    assert grid.epsilon(30_000) == pytest.approx(0.55)


def test_flags_override_and_round_trip_through_json():
    c = parse("--task", "stacking:random-4", "--reward", "distance", "--hidden", "128,32", "--double-dqn", "false")
    assert c.target_set == "random-4" and c.hidden == (128, 32) and c.double_dqn is False
    assert TrainConfig.from_json(c.to_json()) == c
    apex = TrainConfig(apex_epsilons=True, actors=4).resolve()
    assert apex.actor_epsilon(0, 0) == pytest.approx(0.4) and apex.actor_epsilon(3, 0) == pytest.approx(0.4**8)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--task", "stacking-9"], "stacking-9"),
        (["--task", "stacking:nope"], "nope"),
        (["--agent", "ppo"], "ppo"),
        (["--reward", "shiny"], "shiny"),
        (["--task", "grid-5", "--reward", "overlap"], "overlap"),
        (["--total-steps", "0"], "total_steps"),
        (["--gamma", "1.5"], "gamma"),
        (["--min-replay", "5000", "--replay-capacity", "100"], "min_replay"),
        (["--task", "grid-5", "--mirror", "true"], "mirror is for stacking"),
    ],
)
def test_bad_values_exit_with_a_message_naming_them(argv, message):
    with pytest.raises(SystemExit) as info:
        parse(*argv)
    assert message in str(info.value)


def test_malformed_flag_values_are_argparse_errors(capsys):
    with pytest.raises(SystemExit):
        parse("--hidden", "a,b")
    assert "64,64" in capsys.readouterr().err


def test_replay_learner_recorder_and_launcher_load_no_simulator():
    """The environments are the actors' and the evaluator's business: the other services read
    the run's shapes from the configuration, and import neither pybullet nor Gymnasium."""
    import subprocess
    import sys

    from tests.helpers import ROOT

    program = ("import sys\nimport replay.__main__, learner.__main__, recorder.__main__, launcher.__main__\n"
               "from common.config import TrainConfig\nTrainConfig(task='stacking:random-3').resolve()\n"
               "print(sorted(m for m in ('pybullet', 'gymnasium', 'scipy') if m in sys.modules))\n")
    result = subprocess.run([sys.executable, "-c", program], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]", result.stdout


def test_the_learning_rate_falls_linearly_with_environment_steps_to_lr_final():
    constant = TrainConfig(task="stacking-2", lr=1e-3, preset="paper").resolve()
    assert constant.lr_final == 1e-3 and constant.learning_rate(10**9) == 1e-3
    assert TrainConfig(task="grid-5").resolve().lr_final == TrainConfig().lr
    assert TrainConfig(task="stacking-3", lr=1e-3).resolve().lr_final == pytest.approx(1e-4)  # the fast preset's
    c = TrainConfig(task="stacking-2", lr=1e-3, lr_final=1e-4, total_steps=100_000).resolve()
    assert c.learning_rate(0) == 1e-3 and c.learning_rate(100_000) == 1e-4
    assert c.learning_rate(50_000) == pytest.approx(5.5e-4) and c.learning_rate(200_000) == pytest.approx(1e-4)
    with pytest.raises(ValueError, match="lr_final must be > 0, got 0"):
        TrainConfig(task="stacking-2", lr_final=0.0).resolve()


def test_a_saved_config_with_a_since_removed_option_loads_only_where_it_changed_nothing():
    config = TrainConfig(task="stacking-2").resolve()
    for name, inert in REMOVED_FIELDS.items():
        saved = json.loads(config.to_json())
        assert TrainConfig.from_json(json.dumps({**saved, name: inert})) == config
        with pytest.raises(ValueError, match=f"trained with {name} = 'other', an option this version no longer has"):
            TrainConfig.from_json(json.dumps({**saved, name: "other"}))
