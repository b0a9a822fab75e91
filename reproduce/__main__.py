"""python -m reproduce: the paper's two result tables, through the real service.

    python -m reproduce --profile quick            # every cell, ~50 min on 2 cores
    python -m reproduce --profile paper            # the paper's protocol (many hours)
    python -m reproduce --profile quick --only grid-5-gdqn --seeds 0

Every cell runs ``python -m launcher`` (hub, replay, learner, evaluator, actors over Zenoh)
with a fixed seed, two runs side by side by default (--jobs). Finished runs (a summary.json
that says neither failed nor interrupted) are kept, and a run that was interrupted (Ctrl-C,
or killed) is continued from its checkpoints and replay snapshot, so an interrupted sweep
resumes where it stopped; a failed run starts again. A continued run's wall clock is the sum
of its parts. At the end it writes ``results.md`` (reproduce/report.py: beside each of the
paper's numbers ours by the same measure, the best test epoch's; our steady measure, the final
agent on 200+ episodes, in tables of its own; per run and over seeds, with mean, IQM and
bootstrap intervals; GDQN's probability of improvement over DQN; the sensitivity table of
``--ablation``), ``results.json`` and learning-curve PNGs into the sweep directory. Every
setting a run depends on is on its command line (``PINNED``), so the report's commands
recreate its runs at any later commit.

Profiles:
  paper  the paper's protocol: 100 epochs (10,000 steps stacking; 1,000 / 3,000 grid),
         epsilon annealed over the first 20, replay = the annealing length, test epochs of
         1,000 / 100 steps, MLP 2x64, 1-step targets (preset paper).
  quick  the fast preset (3-step double DQN), shorter: grid 20 epochs of the paper's size,
         stacking 15 (2 blocks) or 25 (3, 4 blocks) epochs of 10,000 steps; one actor each.
Cells beyond the paper, run only when --only names them: stacking-N-gdqn-per (sparse GDQN
with prioritized replay) and stacking-N-gdqn-her (sparse GDQN with hindsight relabelling).
Runs start longest first, so the sweep does not end on one long run beside an idle core.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor, as_completed

from tqdm import tqdm

from bench.common import cpu_model
from common.cli import program_name
from reproduce.report import write_report

PAPER_GRID = {"grid-5": {"dqn": 0.67, "gdqn": 0.97}, "grid-7": {"dqn": 0.67, "gdqn": 0.95}}
PAPER_STACKING = {  # (OR, SR)
    2: {"DQN": (0.70, 0.70), "GDQN": (0.82, 0.72), "GDQN+OR": (0.84, 0.77), "GDQN+DT": (0.88, 0.78)},
    3: {"DQN": (0.43, 0.43), "GDQN": (0.76, 0.67), "GDQN+OR": (0.86, 0.63), "GDQN+DT": (0.83, 0.65)},
    4: {"DQN": (0.03, 0.0), "GDQN": (0.41, 0.17), "GDQN+OR": (0.73, 0.55), "GDQN+DT": (0.79, 0.56)},
}
VARIANTS = {"DQN": ("dqn", "sparse"), "GDQN": ("gdqn", "sparse"), "GDQN+OR": ("gdqn", "overlap"), "GDQN+DT": ("gdqn", "distance")}
# Beyond the paper, run only when --only names them: sparse GDQN with prioritized replay or
# with hindsight relabelling (HER's "future" strategy).
SPARSE_VARIANTS = {"GDQN+PER": ["--prioritized", "true"], "GDQN+HER": ["--her", "true"]}

# Every setting a profile's runs depend on, written out on each run's command line, so that a
# table's commands recreate it at any later commit whatever the presets' defaults have become.
# The paper states the budget, the epochs, the exploration schedule and the replay size; the
# rest (marked) it leaves unstated, and these are our picks (docs/RESULTS.md, sensitivity).
#
# The stacking values the ablation started from (ABLATIONS change one at a time; its runs are in
# results/paper). The profile's own values were then picked from that table: PROFILE_PICKS.
ABLATION_BASE = ["--preset", "paper", "--hidden", "64,64", "--n-step", "1", "--double-dqn", "false",
                 "--epsilon-start", "1.0", "--epsilon-end", "0.1", "--epsilon-anneal-fraction", "0.2",
                 # unstated by the paper:
                 "--gamma", "0.95", "--lr", "5e-4", "--lr-final", "5e-4", "--batch-size", "32",
                 "--samples-per-insert", "8", "--target-update-every", "2000", "--steps-per-block", "32",
                 "--pool", "4", "--image-size", "64", "--eval-epsilon", "0.05"]
PROFILE_PICKS = {"--steps-per-block": "512", "--batch-size": "128",
                 "--target-update-every": "500"}  # in updates: every 8,000 environment steps, as before


def with_values(flags: list[str], values: dict[str, str]) -> list[str]:
    """``flags`` with the values of the flags named in ``values`` replaced (each must be there)."""
    out = list(flags)
    for flag, value in values.items():
        out[out.index(flag) + 1] = value
    return out


PINNED = {
    "paper": {
        "stacking": with_values(ABLATION_BASE, PROFILE_PICKS),
        "grid": ["--preset", "paper", "--hidden", "64,64", "--n-step", "1", "--double-dqn", "false",
                 "--epsilon-start", "1.0", "--epsilon-end", "0.1", "--epsilon-anneal-fraction", "0.2",
                 # unstated by the paper:
                 "--gamma", "0.9", "--lr", "5e-4", "--lr-final", "5e-4", "--batch-size", "32",
                 "--samples-per-insert", "8", "--target-update-every", "500", "--eval-epsilon", "0"],
    },
    "quick": {
        "stacking": ["--preset", "fast", "--hidden", "64,64", "--lr", "5e-4", "--lr-final", "5e-4"],
        "grid": ["--preset", "fast"],
    },
}

# The sensitivity of sparse GDQN at the paper profile to each choice the paper leaves unstated:
# one change at a time from ABLATION_BASE, on ABLATION_CELLS (``--ablation``). Name:
# (what changes, the flags that change it; later flags win over the pinned ones).
ABLATIONS = {  # in the order they run: those run first were thought the likeliest levers
    "gamma-0.99": ("discount 0.99 (pinned 0.95)", ["--gamma", "0.99"]),
    "gamma-0.9": ("discount 0.9 (pinned 0.95)", ["--gamma", "0.9"]),
    "steps-128": ("step limit 128 per block (pinned 32): closer to the paper's none", ["--steps-per-block", "128"]),
    "sync-2k": ("target sync every 2,000 environment steps (pinned 8,000)", ["--target-update-every", "500"]),
    "steps-512": ("step limit 512 per block (pinned 32): closer still", ["--steps-per-block", "512"]),
    "anneal-0.5": ("epsilon annealed over the first 50 epochs (the paper: 20)", ["--epsilon-anneal-fraction", "0.5"]),
    "lr-1e-3": ("learning rate 1e-3 (pinned 5e-4)", ["--lr", "1e-3", "--lr-final", "1e-3"]),
    "replay-ratio-4x": ("one update per environment step (32 samples per insert; pinned 8: one per 4 steps)",
                        ["--samples-per-insert", "32", "--target-update-every", "8000"]),
    "eps-0.01": ("final epsilon 0.01 (the paper: 0.1)", ["--epsilon-end", "0.01"]),
    "batch-128": ("batch 128 at the same samples per insert (one update per 16 steps)",
                  ["--batch-size", "128", "--target-update-every", "500"]),
    "pool-2": ("network input 32 x 32 (pool 2; pinned 16 x 16, one input per grid cell)", ["--pool", "2"]),
    "lr-2.5e-4": ("learning rate 2.5e-4, Nature DQN's (pinned 5e-4)", ["--lr", "2.5e-4", "--lr-final", "2.5e-4"]),
    "sync-40k": ("target sync every 40,000 environment steps, Nature DQN's 10,000 updates", ["--target-update-every", "10000"]),
    # Not one change: the largest single gains together, to choose the profile from (2 blocks).
    "steps-512+batch-128": ("step limit 512 per block and batch 128 together",
                            ["--steps-per-block", "512", "--batch-size", "128", "--target-update-every", "500"]),
    "steps-512+batch-128+gamma-0.9": ("step limit 512 per block, batch 128 and discount 0.9 together",
                                      ["--steps-per-block", "512", "--batch-size", "128", "--target-update-every", "500",
                                       "--gamma", "0.9"]),
}
ABLATION_CELLS = ("stacking-2-gdqn", "stacking-3-gdqn")


@dataclasses.dataclass
class Cell:
    name: str
    table: str  # "grid" or "stacking"
    task: str
    agent: str
    reward: str
    column: str
    flags: list
    optional: bool = False  # run only when named with --only
    variant: str = ""  # an ABLATIONS name: this cell is ``base`` with one setting changed
    base: str = ""  # the cell a variant changes (its own name when not a variant)
    description: str = ""  # what the variant changes, in words

    def __post_init__(self):
        self.base = self.base or self.name

    @property
    def total_steps(self) -> int:
        return int(self.flags[self.flags.index("--total-steps") + 1])

    def run_dir(self, root: str, seed: int) -> str:
        return os.path.join(root, f"{self.name}-s{seed}")


def _stacking_budget(profile: str, blocks: int) -> list[str]:
    epochs = 100 if profile == "paper" else (15 if blocks == 2 else 25)
    return ["--epoch-steps", "10000", "--total-steps", str(epochs * 10000)]


def cells(profile: str, ablation: bool = False) -> list[Cell]:
    """The profile's cells; ``ablation``: its stacking cells as the ablation ran them (from
    ABLATION_BASE), for the ablation's own sweep directory."""
    stacking = ABLATION_BASE if ablation and profile == "paper" else PINNED[profile]["stacking"]
    out = []
    for size, epoch in (("grid-5", 1000), ("grid-7", 3000)):
        epochs = 100 if profile == "paper" else 20
        for agent in ("dqn", "gdqn"):
            flags = PINNED[profile]["grid"] + ["--epoch-steps", str(epoch), "--total-steps", str(epochs * epoch)]
            out.append(Cell(f"{size}-{agent}", "grid", size, agent, "sparse", agent.upper(), flags))
    for n in (2, 3, 4):
        flags = stacking + _stacking_budget(profile, n)
        for column, (agent, reward) in VARIANTS.items():
            name = f"stacking-{n}-{column.lower().replace('+', '-')}"
            out.append(Cell(name, "stacking", f"stacking-{n}", agent, reward, column, flags))
        for column, extra in SPARSE_VARIANTS.items():
            name = f"stacking-{n}-{column.lower().replace('+', '-')}"
            out.append(Cell(name, "stacking", f"stacking-{n}", "gdqn", "sparse", column, flags + extra, optional=True))
    if profile == "paper":
        bases = {c.name: c for c in out}
        for variant, (description, extra) in ABLATIONS.items():  # both cells of a variant in turn
            for base in ABLATION_CELLS:
                c = bases[base]
                flags = ABLATION_BASE + _stacking_budget(profile, int(c.task.split("-")[1])) + extra
                out.append(dataclasses.replace(c, name=f"{base}~{variant}", table="ablation", flags=flags,
                                               optional=True, variant=variant, base=base, description=description))
    return out


def _summary(run_dir: str) -> dict | None:
    """A run's summary.json, or None where there is none (not started, or killed)."""
    try:
        with open(os.path.join(run_dir, "summary.json")) as f:
            return json.load(f)
    except (OSError, json.JSONDecodeError):
        return None


def finished(run_dir: str) -> bool:
    summary = _summary(run_dir) or {}
    return not summary.get("failed") and not summary.get("interrupted") and summary.get("final_evaluation") is not None


class Runs:
    """The launcher processes in flight, so that an interrupt reaches them too."""

    def __init__(self):
        self.lock = threading.Lock()
        self.processes: set[subprocess.Popen] = set()
        self.stopping = False

    def start(self, argv: list[str], log) -> subprocess.Popen | None:
        with self.lock:
            if self.stopping:
                return None
            process = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT)
            self.processes.add(process)
            return process

    def finish(self, process: subprocess.Popen) -> int:
        code = process.wait()
        with self.lock:
            self.processes.discard(process)
        return code

    def interrupt(self) -> None:
        """No new runs; each running launcher gets SIGINT and stops itself cleanly."""
        with self.lock:
            self.stopping = True
            for process in self.processes:
                process.send_signal(signal.SIGINT)


RUNS = Runs()


def _commit() -> str:
    """The commit the sweep runs (with ``+`` when the tree has uncommitted changes)."""
    def git(*args):
        return subprocess.run(["git", *args], capture_output=True, text=True, cwd=os.path.dirname(__file__)).stdout.strip()
    head = git("rev-parse", "--short", "HEAD")
    return head + ("+" if git("status", "--porcelain", "--untracked-files=no") else "") if head else ""


COMMIT, MACHINE = _commit(), f"{cpu_model()}, {os.cpu_count()} cores"


def resumable(run_dir: str) -> bool:
    """A run stopped before its end (Ctrl-C, or killed with the machine): its checkpoints and
    replay snapshot let the launcher continue it. One that failed starts again."""
    if not os.path.exists(os.path.join(run_dir, "config.json")):
        return False
    summary = _summary(run_dir)
    return summary is None or not summary.get("failed")  # no summary: it was killed, not failed


def launcher_argv(cell: Cell, seed: int, run_dir: str, actors: int, extra: list[str]) -> list[str]:
    # No --listen: each run's bus is a Unix socket of its own that only this user reaches
    # (runs side by side need no free ports).
    return [sys.executable, "-m", "launcher", "--task", cell.task, "--agent", cell.agent, "--reward", cell.reward,
            "--seed", str(seed), "--actors", str(actors),
            "--run-dir", run_dir, "--no-episode-logs", *cell.flags, *extra]


def settings(argv: list[str]) -> list[str]:
    """What a run's launcher command says about the run: its flags, less the interpreter, the
    run directory and the port of runs made before the private default (which differ between
    machines, checkouts and tries)."""
    out, skip = [], False
    for a in argv[1:]:
        if skip:
            skip = False
        elif a in ("--run-dir", "--listen"):
            skip = True
        else:
            out.append(a)
    return out


def runs_of_other_settings(jobs, root: str, actors: int, extra: list[str]) -> list[str]:
    """Runs in the sweep directory made with other settings than these cells have now (a
    profile's pinned values changed since): a finished one would be kept as if it were this
    cell's, an unfinished one continued under new settings."""
    stale = []
    for cell, seed in jobs:
        run_dir = cell.run_dir(root, seed)
        try:
            with open(os.path.join(run_dir, "cell.json")) as f:
                recorded = json.load(f)["command"]
        except (OSError, json.JSONDecodeError, KeyError):
            continue
        if settings(recorded) != settings(launcher_argv(cell, seed, run_dir, actors, extra)):
            stale.append(f"{cell.name} seed {seed}")
    return stale


def run_cell(cell: Cell, seed: int, root: str, profile: str, actors: int, extra: list[str]) -> dict:
    run_dir = cell.run_dir(root, seed)
    if finished(run_dir) or RUNS.stopping:
        return {"cell": cell.name, "seed": seed, "skipped": True}
    earlier_s = 0.0  # wall clock of the earlier part of a continued run
    if resumable(run_dir):
        try:
            with open(os.path.join(run_dir, "cell.json")) as f:
                earlier_s = json.load(f)["wall_s"]
        except (OSError, json.JSONDecodeError, KeyError):
            pass
    else:
        shutil.rmtree(run_dir, ignore_errors=True)
        os.makedirs(run_dir)
    argv = launcher_argv(cell, seed, run_dir, actors, extra)
    started = time.time()
    with open(os.path.join(run_dir, "launcher.log"), "ab") as log:
        process = RUNS.start(argv, log)
        if process is None:
            return {"cell": cell.name, "seed": seed, "skipped": True}
        code = RUNS.finish(process)
    elapsed = time.time() - started + earlier_s
    with open(os.path.join(run_dir, "cell.json"), "w") as f:
        json.dump({"cell": dataclasses.asdict(cell), "seed": seed, "command": argv, "exit_code": code,
                   "commit": COMMIT, "machine": MACHINE,
                   "wall_s": round(elapsed, 1), "continued_after_s": round(earlier_s, 1) if earlier_s else None,
                   "profile": profile}, f, indent=1)
    return {"cell": cell.name, "seed": seed, "exit_code": code, "wall_s": elapsed}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog=program_name(), description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--profile", choices=("quick", "paper"), default="quick")
    parser.add_argument("--out", default=None, help="sweep directory (default runs/reproduce-PROFILE)")
    parser.add_argument("--seeds", default="0,1", help="comma-separated seeds (at least two for stacking)")
    parser.add_argument("--jobs", type=int, default=2, help="runs side by side")
    parser.add_argument("--actors", type=int, default=None, help="actors per run (quick: 1, paper: 2)")
    parser.add_argument("--only", default=None, help="comma-separated cell names (default: all)")
    parser.add_argument("--ablation", action="store_true",
                        help="the paper profile's sensitivity runs: every ABLATIONS variant of "
                             f"{', '.join(ABLATION_CELLS)}, and those cells as they are")
    parser.add_argument("--extra", default="", help="more launcher flags for every run, e.g. '--total-steps 600'")
    parser.add_argument("--publish", default=None, help="also copy results.md and plots here (e.g. docs)")
    parser.add_argument("--report-only", action="store_true",
                        help="run nothing: write the report of the finished runs in the sweep directory")
    args = parser.parse_args(argv)
    # Ctrl-C, and SIGTERM alike, stop the sweep (even when started in the background, where
    # the shell leaves SIGINT ignored).
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    root = os.path.abspath(args.out or os.path.join("runs", f"reproduce-{args.profile}"))
    os.makedirs(root, exist_ok=True)
    try:
        seeds = [int(s) for s in args.seeds.split(",") if s != ""]
    except ValueError:
        raise SystemExit(f"error: --seeds must be integers like 0,1, got {args.seeds!r}") from None
    all_cells = cells(args.profile, ablation=args.ablation)
    if args.ablation:
        if args.profile != "paper":
            raise SystemExit("error: --ablation is for --profile paper")
        all_cells = [c for c in all_cells if c.base in ABLATION_CELLS]
    elif args.only:
        wanted = args.only.split(",")
        unknown = sorted(set(wanted) - {c.name for c in all_cells})
        if unknown:
            raise SystemExit(f"error: unknown cells {unknown}; allowed: {[c.name for c in all_cells]}")
        all_cells = [c for c in all_cells if c.name in wanted]
    else:
        all_cells = [c for c in all_cells if not c.optional]
    if args.jobs < 1:
        raise SystemExit(f"error: --jobs must be >= 1, got {args.jobs}")
    actors = args.actors or (1 if args.profile == "quick" else 2)
    jobs = [] if args.report_only else sorted(((c, s) for c in all_cells for s in seeds), key=lambda job: -job[0].total_steps)
    stale = runs_of_other_settings(jobs, root, actors, args.extra.split())
    if stale:
        raise SystemExit(f"error: {root} holds runs made with other settings than these cells have now: "
                         f"{', '.join(stale[:8])}{' ...' if len(stale) > 8 else ''}; give another --out for the new "
                         "settings (or move those runs away)")
    print(f"{len(jobs)} runs ({len(all_cells)} cells x {len(seeds)} seeds), {args.jobs} at a time, into {root}", flush=True)
    failed = []
    pool = ThreadPoolExecutor(args.jobs)
    futures = {pool.submit(run_cell, c, s, root, args.profile, actors, args.extra.split()): (c, s) for c, s in jobs}
    try:
        with tqdm(total=len(jobs), unit="run") as bar:
            for future in as_completed(futures):
                result = future.result()
                bar.update(1)
                if result.get("skipped"):
                    bar.write(f"{result['cell']} seed {result['seed']}: already done")
                elif result["exit_code"] != 0:
                    failed.append(result)
                    bar.write(f"{result['cell']} seed {result['seed']}: FAILED (exit {result['exit_code']}); see its launcher.log")
                else:
                    bar.write(f"{result['cell']} seed {result['seed']}: done in {result['wall_s']:.0f} s")
    except KeyboardInterrupt:
        print("interrupted: stopping the runs in progress; run the same command again to resume", file=sys.stderr)
        RUNS.interrupt()
        pool.shutdown(wait=True, cancel_futures=True)
        return 130
    pool.shutdown()
    write_report(root, cells(args.profile, ablation=args.ablation), seeds, args.profile, PAPER_GRID, PAPER_STACKING, args.publish,
                 command=" ".join(["python -m reproduce", *(argv if argv is not None else sys.argv[1:])]))
    print(f"wrote {os.path.join(root, 'results.md')}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
