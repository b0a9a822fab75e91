"""`make run` end to end with a tiny budget, and Ctrl-C."""
import json
import signal
import time

import psutil
import pytest
import torch

from tests.helpers import (check_run_dir, launch, none_killed_at_stop, tail, tensorboard_scalars, wait_for,
                           wait_for_launcher)


@pytest.mark.live
@pytest.mark.parametrize("task", ["stacking-2", "grid-5"])
def test_short_run_ends_cleanly_and_leaves_a_complete_run_dir(tmp_path, port, task):
    # A small rate-limiter slack (in samples), so that its effect is visible at this budget.
    code, log = wait_for_launcher(launch(tmp_path, port, "--task", task, "--total-steps", "3000", "--epoch-steps", "1000",
                                         "--test-steps", "200", "--min-replay", "300", "--no-episode-logs",
                                         "--rate-error-buffer", "640", "--lr-final", "1e-4"), tmp_path, 240)
    assert code == 0, log
    assert "final test epoch 3" in log and "best epoch" in log
    assert not none_killed_at_stop(log, tmp_path / "run"), none_killed_at_stop(log, tmp_path / "run")
    evaluations = check_run_dir(tmp_path / "run")
    epochs = [e["epoch"] for e in evaluations]
    # Every boundary gets a test epoch unless training outruns the evaluator (the grid world
    # trains at thousands of steps/s): then it skips to the newest boundary and says so.
    assert epochs[-1] == 3 and epochs == sorted(set(epochs)) and len(epochs) >= 2
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["env_steps"] >= 3000 and not summary["interrupted"] and summary["failed"] is None
    assert summary["restarts"] == []
    assert summary["token_losses"] == []  # a healthy run: every service's token held throughout
    # The curves also went to TensorBoard, against environment steps: each test epoch's SR.
    scalars = tensorboard_scalars(tmp_path / "run" / "tensorboard")
    assert [step for step, _ in scalars.get("eval/SR", [])] == [e["env_steps"] for e in evaluations], sorted(scalars)
    assert {"eval/SR_paper", "learner/loss", "replay/size", "actors/epsilon/actor-0"} <= set(scalars), sorted(scalars)
    # The learning rate followed replay's step clock from 5e-4 down towards 1e-4 at 3,000 steps
    # (the learner's last batch may come before the last steps: the grid world's actors outrun it).
    assert 1e-4 * 0.999 <= summary["final_stats"]["learner/0"]["lr"] < 4e-4, summary["final_stats"]["learner/0"]
    # The rate limiter held the learner to samples_per_insert / batch (8 / 128 for stacking,
    # 8 / 32 for the grid world) updates per environment step beyond min_replay, within its
    # slack (640 samples) plus the weights in flight (publish_every = 50 updates) and the
    # chunks in flight (two of 32 transitions). The evaluator learns the update count from
    # the weights it holds, and past min_replay it waits for trained ones before it tests:
    # every epoch here tested trained weights (once, before that wait, a cold CI run tested
    # epoch 1 with 0 updates).
    assert all(e["learner_updates"] > 0 for e in evaluations), evaluations
    batch = json.loads((tmp_path / "run" / "config.json").read_text())["batch_size"]
    assert batch == (32 if task.startswith("grid") else 128)
    for e in evaluations:
        expected = (e["env_steps"] - 300) * 8 / batch
        slack = (640 + 2 * 32 * 8) / batch + 50
        assert abs(e["learner_updates"] - expected) <= slack, (e["env_steps"], e["learner_updates"], expected)


@pytest.mark.live
def test_ctrl_c_stops_every_child_and_closes_every_file(tmp_path, port):
    proc = launch(tmp_path, port, "--task", "stacking-2", "--total-steps", "1000000", "--epoch-steps", "1000",
                  "--test-steps", "100", "--min-replay", "300", "--checkpoint-every", "100000")
    children = []
    try:
        wait_for(lambda: (tmp_path / "run" / "evaluations.jsonl").exists(), 180, what="a first test epoch")
        children = psutil.Process(proc.pid).children()
        assert len(children) == 7  # hub, replay, learner, evaluator, recorder, 2 actors
        proc.send_signal(signal.SIGINT)
        code = proc.wait(timeout=90)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert code == 130, tail(str(tmp_path / "launcher.log"))
    log = (tmp_path / "launcher.log").read_text()
    assert not none_killed_at_stop(log, tmp_path / "run"), none_killed_at_stop(log, tmp_path / "run")  # each stopped by itself
    time.sleep(0.5)
    assert not [c.pid for c in children if c.is_running() and c.status() != psutil.STATUS_ZOMBIE]
    check_run_dir(tmp_path / "run")  # the learner checkpointed on the way out
    assert "interrupted" in tail(str(tmp_path / "launcher.log"))


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusal on a machine without CUDA")
def test_device_cuda_without_cuda_stops_the_run_at_once_with_the_reason(tmp_path, port):
    code, log = wait_for_launcher(launch(tmp_path, port, "--task", "stacking-2", "--total-steps", "3000", "--device", "cuda",
                                         "--no-episode-logs"), tmp_path, 120)
    assert code != 0 and "learner refused its configuration" in log and "sees no CUDA device" in log, log
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["restarts"] == [] and "refused its configuration" in summary["failed"]


def test_init_weights_the_learner_cannot_start_from_stops_the_run_before_it_starts(tmp_path, port):
    code, log = wait_for_launcher(launch(tmp_path, port, "--task", "stacking-3", "--init-weights", str(tmp_path / "absent.pt"),
                                         "--no-episode-logs"), tmp_path, 60)
    assert code != 0 and "init_weights" in log and "absent.pt" in log and "no such file" in log, log
    assert not (tmp_path / "run").exists()  # nothing started, nothing written


def test_a_run_continued_with_a_larger_budget_keeps_its_replay_capacity(tmp_path):
    """Training longer is the commonest reason to continue a run: its replay (whose capacity
    followed the first budget) must carry over, not be refused as another buffer's."""
    from launcher.__main__ import Launcher, parse

    run = tmp_path / "run"
    first = Launcher(parse(["--run-dir", str(run), "--task", "grid-5", "--total-steps", "20000"]))
    longer = Launcher(parse(["--run-dir", str(run), "--task", "grid-5", "--total-steps", "40000"]))
    assert longer.continued and longer.config.total_steps == 40000
    assert longer.config.replay_capacity == first.config.replay_capacity == 4000
    assert json.loads((run / "config.json").read_text())["replay_capacity"] == 4000
    asked = Launcher(parse(["--run-dir", str(run), "--task", "grid-5", "--total-steps", "40000",
                            "--replay-capacity", "9000"]))
    assert asked.config.replay_capacity == 9000
