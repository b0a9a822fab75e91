"""The sweep report's statistics (reproduce/stats.py) on hand-computed inputs, and the report
(reproduce/report.py) on small run directories written here by hand: which measure stands
beside the paper's, the steady measure apart, intervals, P(X > Y), ablations, test-time aids,
and results.json holding everything results.md shows."""
import dataclasses
import json
import os

import numpy as np
import pytest
import scipy.stats

from common.results import wilson_interval
from reproduce import report, stats

# --- stats ------------------------------------------------------------------------------------


def test_iqm_is_the_mean_of_the_middle_half_as_scipy_trims_it():
    assert stats.iqm(np.array([1.0, 2.0, 3.0, 4.0])) == 2.5
    assert stats.iqm(np.array([0.0, 1.0, 1.0, 1.0, 100.0])) == 1.0  # one cut from each end
    assert stats.iqm(np.array([1.0, 2.0, 6.0])) == 3.0  # under 4 runs nothing is cut: the mean
    rng = np.random.default_rng(1)
    for n in range(1, 12):
        x = rng.random(n)
        assert stats.iqm(x) == pytest.approx(scipy.stats.trim_mean(x, 0.25))


def test_a_bootstrap_interval_of_identical_values_is_that_value():
    for statistic in (stats.mean, stats.iqm):
        e = stats.aggregate(statistic, [[0.5, 0.5, 0.5]])
        assert (e.value, e.interval, e.runs) == (0.5, (0.5, 0.5), 3)


def test_one_seed_gives_its_value_and_no_interval():
    e = stats.aggregate(stats.mean, [[0.3]])
    assert e.value == 0.3 and e.interval is None and e.runs == 1
    assert e.as_json() == {"value": 0.3, "CI": None, "n": 1}


def test_over_two_or_three_seeds_the_interval_of_the_mean_is_their_range():
    assert stats.aggregate(stats.mean, [[0.2, 0.6]]).interval == pytest.approx((0.2, 0.6))
    e = stats.aggregate(stats.mean, [[0.1, 0.5, 0.3]])
    assert e.value == pytest.approx(0.3) and e.interval == pytest.approx((0.1, 0.5))


def test_the_bootstrap_is_stratified_by_task_and_reproducible():
    # Task A's runs all score 0, task B's all 1: a resample within each task always pools to
    # a mean of 0.5 (resampling all four runs together would not).
    assert stats.aggregate(stats.mean, [[0.0, 0.0], [1.0, 1.0]]).interval == (0.5, 0.5)
    tasks = [[0.1, 0.4, 0.9, 0.2], [0.5, 0.7, 0.3]]
    assert stats.aggregate(stats.iqm, tasks) == stats.aggregate(stats.iqm, tasks)
    with pytest.raises(ValueError):
        stats.aggregate(stats.mean, [[0.1], []])


def test_probability_of_improvement_by_hand():
    def p(x, y):
        return stats.probability_of_improvement([x], [y]).value

    assert p([1, 1], [0, 0]) == 1.0
    assert p([0, 0], [1, 1]) == 0.0
    assert p([0.5, 0.5], [0.5, 0.5]) == 0.5  # ties count half
    assert p([1, 3], [2, 2]) == 0.5
    assert p([2, 3], [1, 2]) == 0.875  # (1 + 0.5 + 1 + 1) / 4
    assert p([1, 2, 3], [2]) == 0.5  # unequal run counts
    over_tasks = stats.probability_of_improvement([[1, 1], [0, 0]], [[0, 0], [1, 1]])
    assert over_tasks.value == 0.5 and over_tasks.interval == (0.5, 0.5)  # the mean of 1 and 0
    assert stats.probability_of_improvement([[1, 1]], [[0, 0]]).interval == (1.0, 1.0)
    assert stats.probability_of_improvement([[1]], [[0, 0]]).interval is None  # X has one seed


def test_difference_of_means_resamples_each_side_on_its_own():
    e = stats.difference_of_means([0.2, 0.4], [0.1, 0.1])
    assert e.value == pytest.approx(0.2) and e.interval == pytest.approx((0.1, 0.3))
    assert stats.difference_of_means([1, 1], [0, 0]).interval == (1.0, 1.0)


# --- the report, on run directories written by hand -----------------------------------------


@dataclasses.dataclass
class FakeCell:
    """The fields of reproduce.__main__.Cell the report reads, and the ablation ones."""
    name: str
    table: str
    task: str
    column: str
    variant: str = ""
    base: str = ""
    description: str = ""

    def run_dir(self, root: str, seed: int) -> str:
        return os.path.join(root, f"{self.name}-s{seed}")


PAPER_GRID = {"grid-5": {"dqn": 0.67, "gdqn": 0.97}}
PAPER_STACKING = {2: {"DQN": (0.70, 0.70), "GDQN": (0.82, 0.72), "GDQN+OR": (0.84, 0.77)}}


def epoch(n, sr, sr_paper, or_=None, episodes=10, truncated=0):
    return {"epoch": n, "env_steps": 1000 * n, "SR": sr, "SR_paper": sr_paper, "OR": or_, "episodes": episodes,
            "finished": episodes - truncated, "reasons": {"truncated": truncated} if truncated else {}}


def final_test(successes, episodes, finished, targets="grid-5", others=(), with_ci=True):
    def test(s):
        t = {"SR": s / episodes, "SR_paper": s / finished, "episodes": episodes, "finished": finished,
             "successes": s, "OR": None, "reasons": {"truncated": episodes - finished}}
        if with_ci:
            t.update(SR_CI=list(wilson_interval(s, episodes)), SR_paper_CI=list(wilson_interval(s, finished)))
        return {targets: t}

    agents = {"final": {"label": "final agent", "tests": test(successes)},
              "best": {"label": "best agent", "tests": test(successes)}}
    agents.update({name: {"label": label, "tests": test(s)} for name, label, s in others})
    return {"epoch": 3, "agents": agents}


def write_run(root, cell, seed, evaluations, final=None, wall_s=120.0, finished=True):
    run = root / f"{cell.name}-s{seed}"
    run.mkdir()
    (run / "evaluations.jsonl").write_text("".join(json.dumps(e) + "\n" for e in evaluations))
    summary = {"failed": False, "interrupted": not finished, "final_evaluation": evaluations[-1] if finished else None}
    (run / "summary.json").write_text(json.dumps(summary))
    if final is not None:
        (run / "final_test.json").write_text(json.dumps(final))
    (run / "cell.json").write_text(json.dumps({"wall_s": wall_s, "command": [
        "/x/python", "-m", "launcher", "--task", cell.task, "--seed", str(seed), "--listen", "tcp/127.0.0.1:1"]}))


def write(root, cells, seeds=(0,), command=None, monkeypatch=None):
    monkeypatch.setattr(report, "plot_curves", lambda *args: [])  # matplotlib's time; test_reproduce plots
    results = report.write_report(str(root), cells, list(seeds), "quick", PAPER_GRID, PAPER_STACKING, None, command=command)
    return results, (root / "results.md").read_text()


def row(markdown: str, start: str, after: str = "") -> list[str]:
    """The cells of the first table row starting with ``start`` after the line ``after``."""
    lines = markdown.splitlines()
    lines = lines[next(i for i, line in enumerate(lines) if line.startswith(after)):] if after else lines
    return [c.strip() for c in next(line for line in lines if line.startswith(start)).strip("|").split("|")]


GRID_DQN = FakeCell("grid-5-dqn", "grid", "grid-5", "DQN")
GRID_GDQN = FakeCell("grid-5-gdqn", "grid", "grid-5", "GDQN")
STACK_GDQN = FakeCell("stacking-2-gdqn", "stacking", "stacking-2", "GDQN")
STACK_OR = FakeCell("stacking-2-gdqn-or", "stacking", "stacking-2", "GDQN+OR")


def test_paper_measure_is_strict_in_the_grid_world_and_over_finished_episodes_in_stacking():
    assert report.paper_measure("grid") == "best_strict_SR"
    assert report.paper_measure("stacking") == "best_paper_SR"


def test_a_run_gives_the_papers_best_epoch_and_ours_apart(tmp_path):
    cell = STACK_OR
    # Epoch 2 has the highest paper SR (its loops left out), epoch 3 the highest strict SR.
    write_run(tmp_path, cell, 0, [epoch(1, 0.1, 0.1, 0.3), epoch(2, 0.4, 0.8, 0.6, truncated=5),
                                  epoch(3, 0.5, 0.5, 0.7), epoch(4, 0.3, 0.3, 0.5)],
              final_test(60, 200, 150, targets="paper-2", with_ci=False))
    r = report.load_run(str(tmp_path / "stacking-2-gdqn-or-s0"))
    assert (r["best_paper_epoch"], r["best_paper_SR"], r["best_paper_OR"]) == (2, 0.8, 0.6)
    assert (r["best_strict_epoch"], r["best_strict_SR"]) == (3, 0.5)
    assert r["last3_strict_SR"] == pytest.approx(0.4)
    assert (r["final_strict_SR"], r["final_paper_SR"], r["final_episodes"]) == (0.3, 0.4, 200)
    assert r["final_strict_SR_CI"] == list(wilson_interval(60, 200))  # recomputed: the file lacks it
    assert r["step_limit_share"] == 5 / 40
    assert r["command_line"] == "python -m launcher --task stacking-2 --seed 0"  # its free port left out


def test_the_grid_table_puts_the_best_epochs_strict_sr_beside_the_paper(tmp_path, monkeypatch):
    for seed, (strict, paper, final) in enumerate(((0.6, 1.0, 0.5), (0.8, 1.0, 0.7))):
        write_run(tmp_path, GRID_GDQN, seed, [epoch(1, strict, paper), epoch(2, strict - 0.1, paper)],
                  final_test(round(final * 200), 200, 200))
    results, md = write(tmp_path, [GRID_DQN, GRID_GDQN], seeds=(0, 1), monkeypatch=monkeypatch)
    header = row(md, "| grid |")
    assert header[2:4] == ["paper SR", "ours: best-epoch strict SR, mean [95% CI]"]
    assert row(md, "| 5x5 | GDQN |") == ["5x5", "GDQN", "0.97", "0.70 [0.60, 0.80]", "0.70 [0.60, 0.80]", "2"]
    assert row(md, "| 5x5 | DQN |") == ["5x5", "DQN", "0.67", "–", "–", "0"]
    assert "in the grid world" in md and "strict SR of the best test epoch" in md
    # Our steady measure, and the grid's paper SR, stand apart and say they are ours.
    steady = row(md, "| 5x5 | GDQN |", after="### Steady measure (ours, not comparable with the paper's column)")
    assert steady[2] == "0.60 [0.50, 0.70]" and steady[5] == "1.00 [1.00, 1.00]"
    cell = results["cells"]["grid-5-gdqn"]["measures"]
    assert cell["best_strict_SR"]["mean"] == {"value": pytest.approx(0.7), "CI": pytest.approx([0.6, 0.8]), "n": 2}


def test_the_stacking_table_puts_the_papers_best_epoch_beside_the_paper_and_never_the_strict_sr(tmp_path, monkeypatch):
    write_run(tmp_path, STACK_OR, 0, [epoch(1, 0.31, 0.93, 0.88, truncated=6), epoch(2, 0.42, 0.52, 0.61)],
              final_test(22, 200, 180, targets="paper-2"))
    _, md = write(tmp_path, [STACK_GDQN, STACK_OR], monkeypatch=monkeypatch)
    assert row(md, "| blocks |") == ["blocks", "variant", "paper OR", "ours: OR of the best epoch by paper SR, mean [95% CI]", "paper SR",
                                     "ours: best-epoch paper SR, mean [95% CI]", "ours: IQM [95% CI]", "seeds"]
    ours = row(md, "| 2 | GDQN+OR |")
    assert ours == ["2", "GDQN+OR", "0.84", "0.88 (1 seed)", "0.77", "0.93 (1 seed)", "0.93 (1 seed)", "1"]
    assert not any(strict in " ".join(ours) for strict in ("0.31", "0.42", "0.11"))
    steady = row(md.split("## Table 2")[1], "| 2 | GDQN+OR |", after="### Steady measure (ours")
    assert steady[2] == "0.11 (1 seed)" and steady[5] == "0.42 (1 seed)"  # final agent; best-epoch strict SR
    run = row(md, "| `stacking-2-gdqn-or` | 0 |")
    assert run[2:5] == ["1", "0.93", "0.88"] and run[8] == "0.11 [0.07, 0.16]"


def test_probability_of_improvement_of_gdqn_over_dqn_per_task_and_over_tasks(tmp_path, monkeypatch):
    grid_7_dqn, grid_7_gdqn = FakeCell("grid-7-dqn", "grid", "grid-7", "DQN"), FakeCell("grid-7-gdqn", "grid", "grid-7", "GDQN")
    finals = [(GRID_GDQN, (0.8, 0.9)), (GRID_DQN, (0.1, 0.9)), (grid_7_gdqn, (0.5, 0.5)), (grid_7_dqn, (0.2, 0.3))]
    for cell, values in finals:
        for seed, value in enumerate(values):
            write_run(tmp_path, cell, seed, [epoch(1, value, 1.0)], final_test(round(value * 200), 200, 200))
    results, md = write(tmp_path, [cell for cell, _ in finals], seeds=(0, 1), monkeypatch=monkeypatch)
    grid_5, grid_7, both = results["probability_of_improvement"]
    assert (grid_5["x"], grid_5["y"], grid_5["tasks"]) == ("GDQN", "DQN", ["grid-5"])
    # (0.8 > 0.1) + (0.8 > 0.9) + (0.9 > 0.1) + (0.9 == 0.9) / 2, over 4 pairs; both measures alike here.
    assert grid_5["measures"]["final_strict_SR"]["value"] == 0.625
    assert grid_5["measures"]["best_strict_SR"]["value"] == 0.625
    assert grid_7["measures"]["final_strict_SR"] == {"value": 1.0, "CI": [1.0, 1.0], "n": 4}
    assert both["tasks"] == ["grid-5", "grid-7"] and both["measures"]["final_strict_SR"]["value"] == 0.8125
    assert row(md, "| Table 1 | GDQN > DQN | mean over grid-5, grid-7 |")[3] == "4 / 4"


def test_test_time_aids_are_listed_apart_and_never_in_the_tables(tmp_path, monkeypatch):
    write_run(tmp_path, STACK_OR, 0, [epoch(1, 0.2, 0.2, 0.5)],
              final_test(40, 200, 200, targets="paper-2", others=[("final_greedy", "final agent, greedy", 190)]))
    _, md = write(tmp_path, [STACK_OR], monkeypatch=monkeypatch)
    aids = md.split("## Other agents (test-time aids; not compared with the paper)")[1]
    assert "final agent, greedy | paper-2 | 200 | 0.950" in aids
    assert "0.95" not in md.split("## Other agents")[0]


def test_ablation_rows_are_variants_of_base_cells_with_differences_from_the_profile_as_is(tmp_path, monkeypatch):
    # As the sweep files them: under a table of their own, the base's table read through the base.
    slow = FakeCell("grid-5-gdqn~lr", "ablation", "grid-5", "GDQN", variant="lr/2", base="grid-5-gdqn",
                    description="half the learning rate")
    never_ran = FakeCell("grid-5-gdqn~gamma", "ablation", "grid-5", "GDQN", variant="gamma", base="grid-5-gdqn")
    for cell, values in ((GRID_GDQN, (0.6, 0.8)), (slow, (0.4, 0.4))):
        for seed, value in enumerate(values):
            write_run(tmp_path, cell, seed, [epoch(1, value, 1.0)], final_test(round(value * 200), 200, 200))
    results, md = write(tmp_path, [GRID_GDQN, slow, never_ran], seeds=(0, 1), monkeypatch=monkeypatch)
    as_is, variant = results["ablation"]  # no row for the variant that never ran
    assert as_is["label"] == "profile as is" and as_is["cells"] == {"grid-5-gdqn": "grid-5-gdqn"}
    difference = variant["difference"]["grid-5-gdqn"]["best_strict_SR"]  # the grid's paper measure
    assert difference["value"] == pytest.approx(-0.3) and difference["CI"] == pytest.approx([-0.4, -0.2])
    section = md.split("## Sensitivity (ablation)")[1]
    assert row(section, "| profile as is |")[2:7] == ["0.70 [0.60, 0.80]", "0.70 [0.60, 0.80]", "0.70 [0.60, 0.80]", "–", "2"]
    assert row(section, "| lr/2 |")[:2] == ["lr/2", "half the learning rate"]
    assert row(section, "| lr/2 |")[7] == "-0.30 [-0.40, -0.20]"
    paper_table = md.split("## Table 1")[1].split("###")[0]
    assert [line for line in paper_table.splitlines() if line.startswith("| 5x5 | GDQN |")] == [
        "| 5x5 | GDQN | 0.97 | 0.70 [0.60, 0.80] | 0.70 [0.60, 0.80] | 2 |"]  # the base cell's alone
    assert results["cells"]["grid-5-gdqn~lr"]["paper"] is None and len(results["over_tasks"]) == 1
    assert row(md.split("### Runs: grid world")[1], "| `grid-5-gdqn~lr` | 1 |")[6] == "0.40"


def test_results_json_holds_every_number_of_results_md(tmp_path, monkeypatch):
    for cell, values in ((GRID_GDQN, (0.6, 0.8)), (GRID_DQN, (0.2, 0.3)), (STACK_OR, (0.5, 0.7))):
        for seed, value in enumerate(values):
            write_run(tmp_path, cell, seed, [epoch(1, value, 1.0, 0.4 if cell.table == "stacking" else None)],
                      final_test(round(value * 200), 200, 200))
    _, md = write(tmp_path, [GRID_DQN, GRID_GDQN, STACK_GDQN, STACK_OR], seeds=(0, 1),
                  command="python -m reproduce --profile quick --seeds 0,1", monkeypatch=monkeypatch)
    on_disk = json.loads((tmp_path / "results.json").read_text())
    assert "\n".join(report.render_markdown(on_disk)) + "\n" == md  # the Markdown is rendered from it alone
    assert "Generated by: `python -m reproduce --profile quick --seeds 0,1`" in md
    assert "seeds 0, 1: `grid-5-dqn`, `grid-5-gdqn`, `stacking-2-gdqn-or`" in md
    assert [r["seed"] for r in on_disk["runs"]["grid-5-gdqn"]] == [0, 1]


def test_the_report_works_with_the_sweeps_own_cells_and_positional_call(tmp_path, monkeypatch):
    from reproduce.__main__ import PAPER_GRID as grid, PAPER_STACKING as stacking, cells

    profile_cells = cells("quick")
    cell = next(c for c in profile_cells if c.name == "grid-5-gdqn")
    write_run(tmp_path, cell, 0, [epoch(1, 0.5, 1.0)])  # no final test yet
    monkeypatch.setattr(report, "plot_curves", lambda *args: [])
    report.write_report(str(tmp_path), profile_cells, [0], "quick", grid, stacking, None)
    md = (tmp_path / "results.md").read_text()
    assert row(md, "| 5x5 | GDQN |") == ["5x5", "GDQN", "0.97", "0.50 (1 seed)", "0.50 (1 seed)", "1"]
    assert "Generated by: `python -m reproduce --profile quick ...`" in md
    assert row(md, "| 5x5 | GDQN |", after="### Steady measure")[2] == "–"


def test_a_run_not_finished_is_in_no_figure_and_is_listed(tmp_path, monkeypatch):
    cell = GRID_GDQN
    write_run(tmp_path, cell, 0, [epoch(1, 0.5, 0.5), epoch(2, 0.7, 0.7)], final_test(150, 200, 200))
    write_run(tmp_path, cell, 1, [epoch(1, 0.1, 0.1)], finished=False)
    results, markdown = write(tmp_path, [cell], seeds=(0, 1), monkeypatch=monkeypatch)
    assert [r["seed"] for r in results["runs"]["grid-5-gdqn"]] == [0]
    assert results["unfinished"] == [{"cell": "grid-5-gdqn", "seed": 1, "env_steps": 1000}]
    assert "Not finished, so in no figure: `grid-5-gdqn` seed 1" in markdown


def test_targets_solved_counts_the_final_agents_targets_at_or_above_half(tmp_path, monkeypatch):
    final = final_test(60, 200, 150, targets="paper-2")
    final["agents"]["final"]["tests"]["paper-2"]["SR_by_target"] = {"2-a": 1.0, "2-b": 0.5, "2-c": 0.45, "2-d": 0.0}
    write_run(tmp_path, STACK_GDQN, 0, [epoch(1, 0.3, 0.4, 0.5)], final)
    assert report.load_run(str(tmp_path / "stacking-2-gdqn-s0"))["final_targets_solved"] == 2
    results, markdown = write(tmp_path, [STACK_GDQN], monkeypatch=monkeypatch)
    assert results["cells"]["stacking-2-gdqn"]["targets_solved"] == 2
    assert "2 of 4" in row(markdown, "| `stacking-2-gdqn` | 0 |")


# --- the generalisation table (tools/generalisation.py) -----------------------------------------


def test_the_generalisation_table_splits_held_out_targets_into_shifts_and_new_shapes(tmp_path, capsys):
    from envs.targets import get_target_set, translations_of
    from tools import generalisation

    held = get_target_set("random-2-heldout")
    shifts = {t.name for t in translations_of(held, get_target_set("random-2"))}
    assert shifts and len(shifts) < len(held)  # both kinds are there to tell apart
    novel = get_target_set("random-2-novel")

    def test_of(set_name, by_target):
        return {"agent": f"{tmp_path}/recipe-s{seed}/final.pt", "targets": set_name, "epsilon": 0.05,
                "break_loops": False, "episodes_per_target": 10, "episodes": 10 * len(by_target),
                "SR": sum(by_target.values()) / len(by_target), "SR_by_target": by_target}

    for seed, novel_sr in ((0, 0.5), (1, 0.25)):
        # Every shift solved, every new held-out shape failed: the split must show 1 and 0.
        results = [test_of("random-2-heldout", {t.name: float(t.name in shifts) for t in held}),
                   test_of("random-2-novel", {t.name: novel_sr for t in novel})]
        (tmp_path / f"recipe-s{seed}").mkdir()
        (tmp_path / f"recipe-s{seed}" / "novel.json").write_text(json.dumps(results))
    generalisation.main([str(tmp_path)])
    out = capsys.readouterr().out
    n_shift, n_new = 10 * len(shifts), 10 * (len(held) - len(shifts))
    assert f"| recipe | 0 | ε 0.05 | {len(shifts) / len(held):.2f} " in out
    assert f"| 1.00 (" in out and f"), {n_shift} | 0.00 (0.00-" in out and f"), {n_new} | 0.50 (" in out
    assert "| recipe | ε 0.05 | 2 | " in out and "| 0.38 [0.25, 0.50] |" in out  # novel: mean of 0.5 and 0.25
