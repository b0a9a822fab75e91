import argparse
import dataclasses
import json

import pytest

from common.config import REMOVED_FIELDS, TrainConfig, add_config_arguments, config_from_args, config_given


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


def test_the_task_spec_is_read_without_the_simulator_modules():
    """Config, contract, networks, learner and recorder take the task's facts from ``envs.spec``
    (issue 34): importing them, resolving a configuration and deriving its contract loads no
    simulator module, and ``envs.spec`` itself loads nothing heavy (not even numpy)."""
    import subprocess
    import sys

    from tests.helpers import ROOT

    heavy = ("pybullet", "gymnasium", "torch", "numpy", "scipy")
    spec_alone = f"import sys\nimport envs.spec\nprint([m for m in {heavy!r} if m in sys.modules])\n"
    result = subprocess.run([sys.executable, "-c", spec_alone], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]", result.stdout

    program = ("import sys\nimport common.config, common.contract, common.networks, learner.gdqn, recorder.episode_files\n"
               "print('pybullet' in sys.modules, 'envs.blocks' in sys.modules)\n"
               "from common.config import TrainConfig\nfrom common.contract import DataContract\n"
               "for task in ('stacking-2', 'stacking:random-3', 'grid-5'):\n"
               "    DataContract.from_config(TrainConfig(task=task).resolve())\n"
               "print(sorted(m for m in sys.modules if m == 'pybullet' or m.startswith('envs.')))\n")
    result = subprocess.run([sys.executable, "-c", program], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.split("\n")[:2] == ["False False", "['envs.spec']"], result.stdout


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


def test_a_config_file_in_json_toml_or_yaml_gives_the_whole_configuration_and_flags_override_it(tmp_path):
    saved = TrainConfig(task="stacking-3", reward="distance", her=True, hidden=(32, 16)).resolve()
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps(json.loads(saved.to_json()), indent=1))  # as the launcher saves it
    assert parse("--config", str(run / "config.json")) == saved
    assert parse("--config", str(run)) == saved  # a run directory stands for its config.json
    assert parse("--config", str(run / "config.json"), "--seed", "7") == dataclasses.replace(saved, seed=7)
    toml = tmp_path / "run.toml"
    toml.write_text('task = "stacking:random-3"\nreward = "overlap"\nhidden = [64, 64]\nlr = 1\nprioritized = true\n')
    c = parse("--config", str(toml), "--no-prioritized")
    assert c.task == "stacking:random-3" and c.hidden == (64, 64) and c.lr == 1.0 and not c.prioritized
    assert c.lr_final == pytest.approx(0.1)  # fields the file leaves out are derived as usual
    yaml_file = tmp_path / "run.yml"
    yaml_file.write_text("task: stacking:random-3\nreward: overlap\nhidden: [64, 64]\nlr: 1\nprioritized: true\n")
    assert parse("--config", str(yaml_file), "--no-prioritized") == c  # the same configuration as the TOML's


@pytest.mark.parametrize(
    "text, message",
    [
        ('lr = 0\n', "error: lr in --config {path}: lr must be > 0, got 0.0"),
        ('lr = "fast"\n', "error: --config {path}: lr must be a number, got 'fast'"),
        ('her = "yes"\n', "her must be true or false"),
        ('hidden = [64, "a"]\n', "hidden must be a list of integers"),
        ('shiny = 1\n', "unknown config fields ['shiny']"),
        ('task = \n', "--config {path}: Invalid value"),
    ],
)
def test_a_bad_config_file_is_an_error_naming_the_file_and_the_field(tmp_path, text, message):
    path = tmp_path / "run.toml"
    path.write_text(text)
    with pytest.raises(SystemExit) as info:
        parse("--config", str(path))
    assert message.format(path=path) in str(info.value)


def test_config_files_are_json_toml_or_yaml_and_config_json_takes_text_not_a_path(tmp_path):
    path = tmp_path / "run.ini"
    path.write_text("task = stacking-3\n")
    with pytest.raises(SystemExit, match=r"is \.json or \.toml or \.yaml or \.yml, got"):
        parse("--config", str(path))
    for text, said in (("- stacking-3\n", "holds a list, not a mapping"), ("task: [\n", "not YAML")):
        path = tmp_path / "run.yaml"
        path.write_text(text)
        with pytest.raises(SystemExit, match=f"error: --config {path}: .*{said}"):
            parse("--config", str(path))
    with pytest.raises(SystemExit, match="cannot read it"):
        parse("--config", str(tmp_path / "absent.json"))
    saved = tmp_path / "config.json"
    saved.write_text(TrainConfig().to_json())
    with pytest.raises(SystemExit, match=f"is a file: give it with --config {saved}"):
        parse("--config-json", str(saved))
    assert parse("--config-json", '{"task": "grid-5"}', "--seed", "3").task == "grid-5"
    with pytest.raises(SystemExit):  # one whole configuration, not two
        parse("--config", str(saved), "--config-json", "{}")


@pytest.mark.parametrize(
    "argv, her, double_dqn",
    [
        ([], False, True),
        (["--her"], True, True),
        (["--her", "true"], True, True),
        (["--her", "false"], False, True),
        (["--no-her"], False, True),
        (["--her", "--no-double-dqn"], True, False),
        (["--double-dqn", "no", "--her", "yes"], True, False),
    ],
)
def test_yes_no_flags_work_bare_negated_or_with_a_value(argv, her, double_dqn):
    c = parse("--task", "stacking-2", *argv)
    assert (c.her, c.double_dqn) == (her, double_dqn)


def test_a_bad_value_names_its_flag():
    for argv, flags in [
        (["--lr", "0"], "--lr: "),
        (["--min-replay", "5000", "--replay-capacity", "100"], "--min-replay, --replay-capacity: "),
        (["--task", "grid-5", "--reward", "overlap"], "--reward: "),
        (["--task", "stacking:nope"], "--task: "),
        (["--task", "grid-5", "--egocentric"], "--task, --egocentric: "),
    ]:
        with pytest.raises(SystemExit) as info:
            parse(*argv)
        assert str(info.value).startswith("error: " + flags), str(info.value)


def test_help_lists_the_choices_and_reads_as_plain_text():
    parser = argparse.ArgumentParser()
    add_config_arguments(parser)
    text = parser.format_help()
    for choices in ("--reward {sparse,overlap,distance}", "--preset {fast,paper}", "--agent {gdqn,dqn}",
                    "--device {auto,cpu,cuda}", "--task {stacking-2,stacking-3,stacking-4,stacking:SET,grid-N}",
                    "--her [BOOL]", "--no-her", "--config FILE"):
        assert choices in text, choices
    assert "``" not in text


def test_every_field_explains_itself_in_help_and_docstring():
    """Each field's help is its metadata (``described``): a field declared without one is a
    mistake, and the class docstring (help(TrainConfig)) carries every field's text."""
    import dataclasses

    from common.config import TrainConfig, _field_help

    helps = _field_help()
    fields = [f.name for f in dataclasses.fields(TrainConfig)]
    assert [name for name in fields if len(helps.get(name, "")) < 10] == []
    assert [name for name in fields if f"\n    {name}: " not in TrainConfig.__doc__] == []


def test_a_config_file_counts_as_configuration_given(tmp_path):
    parser = argparse.ArgumentParser()
    add_config_arguments(parser)
    assert not config_given(parser.parse_args([]))
    assert config_given(parser.parse_args(["--config", str(tmp_path / "c.json")]))
    assert config_given(parser.parse_args(["--no-her"]))
