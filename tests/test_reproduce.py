"""One tiny cell through the reproduction command, end to end, and its resume."""
import json
import os
import signal
import subprocess
import sys

import pytest

from common.results import best_evaluation, paper_sr, read_evaluations
from tests.helpers import ROOT, wait_for

# Ten epoch boundaries: the grid world trains at thousands of steps/s, and an evaluator that
# falls behind skips to the newest boundary (CI once saw only epoch 2 of 2; under the loaded
# suite a run of five boundaries once had its first test at the last), so a run that must show
# two test epochs needs many more than two boundaries.
TINY = "--total-steps 3000 --epoch-steps 300 --test-steps 60 --min-replay 100"


@pytest.mark.live
def test_tiny_cell_writes_its_row_and_plot_and_resumes(tmp_path):
    out = tmp_path / "sweep"
    argv = [sys.executable, "-m", "reproduce", "--profile", "quick", "--only", "grid-5-gdqn", "--seeds", "0",
            "--jobs", "1", "--out", str(out), "--extra", TINY]
    env = dict(os.environ, HOME=str(tmp_path / "home"))
    first = subprocess.run(argv, capture_output=True, text=True, cwd=ROOT, env=env, timeout=300)
    assert first.returncode == 0, first.stdout[-2000:] + first.stderr[-2000:]
    results = (out / "results.md").read_text()
    row = next(line for line in results.splitlines() if line.startswith("| 5x5 | GDQN "))
    cells = [c.strip() for c in row.strip("|").split("|")]
    # Beside the paper's figure, ours by the same measure (in the grid world the best epoch's
    # strict SR); one seed: its value, no interval. The run's own row has the rest.
    evaluations = read_evaluations(str(out / "grid-5-gdqn-s0" / "evaluations.jsonl"))
    assert len(evaluations) >= 2
    assert cells[2] == "0.97"  # the paper's GDQN
    assert cells[3] == f"{best_evaluation(evaluations)['SR']:.2f} (1 seed)" and cells[5] == "1"
    run = next(line for line in results.splitlines() if line.startswith("| `grid-5-gdqn` | 0 |"))
    run = [c.strip() for c in run.strip("|").split("|")]
    assert run[3].startswith(f"{max(paper_sr(e) for e in evaluations):.2f} (")  # (k of n finished episodes)
    assert run[5] == f"{best_evaluation(evaluations)['SR']:.2f}"
    assert run[6] == f"{sum(e['SR'] for e in evaluations[-3:]) / len(evaluations[-3:]):.2f}"
    final = json.loads((out / "grid-5-gdqn-s0" / "final_test.json").read_text())["agents"]["final"]["tests"]["grid-5"]
    assert run[7].startswith(f"{final['SR']:.2f} [") and run[9] == str(final["episodes"]) and final["episodes"] >= 200
    assert (out / "curves-grid.png").stat().st_size > 10_000
    assert (out / "grid-5-gdqn-s0" / "evaluations.jsonl").exists()
    assert "python -m launcher --task grid-5 --agent gdqn" in results
    assert f"--run-dir {out / 'grid-5-gdqn-s0'} " in results  # outside the repository: shown absolute
    again = subprocess.run(argv, capture_output=True, text=True, cwd=ROOT, env=env, timeout=300)
    assert again.returncode == 0 and "already done" in again.stdout + again.stderr
    bad = subprocess.run([sys.executable, "-m", "reproduce", "--only", "grid-9-gdqn", "--out", str(out)],
                         capture_output=True, text=True, cwd=ROOT, env=env, timeout=60)
    assert bad.returncode != 0 and "grid-9-gdqn" in bad.stderr


@pytest.mark.live
def test_sigterm_stops_the_sweep_cleanly_and_the_next_sweep_continues_the_run(tmp_path):
    """Even started in the background (SIGINT ignored), the sweep stops its runs and exits; run
    again, it continues the interrupted run from its checkpoints instead of starting it over."""
    out = tmp_path / "sweep"
    argv = [sys.executable, "-m", "reproduce", "--only", "grid-5-gdqn", "--seeds", "0", "--jobs", "1",
            "--out", str(out), "--extra", "--total-steps 500000 --epoch-steps 300 --test-steps 60 --min-replay 100"]
    env = dict(os.environ, HOME=str(tmp_path / "home"))
    run = out / "grid-5-gdqn-s0"
    evaluations = run / "evaluations.jsonl"

    def sweep_until(ready, what):
        sweep = subprocess.Popen(argv, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                 preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
        try:
            wait_for(ready, 120, what=what)
            sweep.send_signal(signal.SIGTERM)
            assert sweep.wait(timeout=90) == 130
        finally:
            if sweep.poll() is None:
                sweep.kill()
                sweep.wait()
        assert "interrupted" in sweep.stderr.read()
        assert json.loads((run / "summary.json").read_text())["interrupted"] is True

    sweep_until(lambda: evaluations.exists() and evaluations.stat().st_size > 0, "the run's first test epoch")
    first = read_evaluations(str(evaluations))
    first_part = json.loads((run / "cell.json").read_text())["wall_s"]
    sweep_until(lambda: len(read_evaluations(str(evaluations))) > len(first), "a test epoch of the continued run")
    log = (run / "launcher.log").read_text()
    assert "continuing the run in this directory" in log
    epochs = [e["epoch"] for e in read_evaluations(str(evaluations))]
    assert epochs == sorted(set(epochs)) and epochs[0] == first[0]["epoch"]  # carried on, not started over
    cell = json.loads((run / "cell.json").read_text())
    assert cell["continued_after_s"] == first_part and cell["wall_s"] > first_part


def test_sparse_variants_beyond_the_paper_are_cells_run_only_by_name():
    from reproduce.__main__ import cells

    by_name = {c.name: c for c in cells("paper")}
    per, her = by_name["stacking-3-gdqn-per"], by_name["stacking-3-gdqn-her"]
    assert per.optional and her.optional and not by_name["stacking-3-gdqn"].optional
    assert per.reward == her.reward == "sparse" and per.total_steps == 1_000_000
    assert per.flags[-2:] == ["--prioritized", "true"] and her.flags[-2:] == ["--her", "true"]


def test_the_report_covers_every_run_in_the_sweep_not_only_this_invocations_seeds(tmp_path):
    """A sweep run in pieces (one seed now, another next session) reports as one: each run under
    its own seed, in the table, the commands and results.json."""
    from reproduce.__main__ import PAPER_GRID, PAPER_STACKING, cells
    from reproduce.report import write_report

    profile_cells = cells("quick")
    cell = next(c for c in profile_cells if c.name == "grid-5-gdqn")
    for seed, sr in ((0, 0.25), (3, 0.75)):
        run = tmp_path / f"grid-5-gdqn-s{seed}"
        run.mkdir()
        epochs = [{"epoch": e, "env_steps": 300 * e, "SR": sr, "SR_paper": sr, "OR": None, "episodes": 4,
                   "finished": 4, "reasons": {"success": 1}} for e in (1, 2, 3)]
        (run / "evaluations.jsonl").write_text("".join(json.dumps(e) + "\n" for e in epochs))
        (run / "summary.json").write_text(json.dumps({"failed": False, "interrupted": False, "final_evaluation": epochs[-1]}))
        (run / "cell.json").write_text(json.dumps({"wall_s": 60.0, "command": [
            "python", "-m", "launcher", "--seed", str(seed), "--run-dir", cell.run_dir(str(tmp_path), seed)]}))
    write_report(str(tmp_path), profile_cells, [3], "quick", PAPER_GRID, PAPER_STACKING, None)
    results = (tmp_path / "results.md").read_text()
    assert "seeds 0, 3" in results.splitlines()[0]
    row = next(line for line in results.splitlines() if line.startswith("| 5x5 | GDQN "))
    assert "0.50 [0.25, 0.75]" in row  # the mean over both seeds, its bootstrap interval (2 seeds: their range)
    assert "`grid-5-gdqn` seed 0: `python -m launcher --seed 0 " in results
    assert "`grid-5-gdqn` seed 3: `python -m launcher --seed 3 " in results
    assert [r["seed"] for r in json.loads((tmp_path / "results.json").read_text())["runs"]["grid-5-gdqn"]] == [0, 3]


def test_runs_made_with_other_settings_are_named_not_kept(tmp_path):
    """A sweep directory's runs are matched to cells by name; when a profile's pinned values
    change, the old runs must not pass for the new cells' (nor be continued under them)."""
    from reproduce.__main__ import cells, launcher_argv, runs_of_other_settings

    cell = next(c for c in cells("paper") if c.name == "stacking-2-gdqn")
    run_dir = cell.run_dir(str(tmp_path), 0)
    os.makedirs(run_dir)
    same = launcher_argv(cell, 0, run_dir, 2, [])
    with open(os.path.join(run_dir, "cell.json"), "w") as f:  # another interpreter, and a port (runs made before
        json.dump({"command": ["/elsewhere/python", *same[1:3], "--listen", "tcp/127.0.0.1:1234", *same[3:]]}, f)
    assert runs_of_other_settings([(cell, 0)], str(tmp_path), 2, []) == []  # the private default): the same run
    with open(os.path.join(run_dir, "cell.json"), "w") as f:
        json.dump({"command": same[:-1] + ["999"]}, f)  # another budget
    assert runs_of_other_settings([(cell, 0)], str(tmp_path), 2, []) == ["stacking-2-gdqn seed 0"]
