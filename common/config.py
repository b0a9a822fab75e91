"""One configuration for a training run, shared by every service.

Every service (actors, replay, learner, evaluator, launcher) takes the same flags, generated
from ``TrainConfig``'s fields, so a run is described once. ``TrainConfig.resolve()`` fills the
fields left at ``None`` from the task and the preset, following the paper where it says
something and what was measured on this project's machines where it does not (each field's
reason is given below; the measurements are in docs/RESULTS.md and docs/BENCHMARKS.md).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import textwrap
import tomllib
from typing import Any

from common import wire
from envs import spec
from envs.spec import REWARD_MODES, TASK_FORMS

PRESETS = ("fast", "paper")
AGENTS = ("gdqn", "dqn")
NETWORKS = ("mlp", "cnn")
DEVICES = ("auto", "cpu", "cuda")
# The fields with a fixed set of values: resolve() checks them, --help lists them.
CHOICES = {"reward": REWARD_MODES, "agent": AGENTS, "preset": PRESETS, "network": NETWORKS, "device": DEVICES}
# Fields a former version had, each with the value at which it changed nothing: saved agents
# and run directories that carry one at that value still load (TrainConfig.from_json).
REMOVED_FIELDS = {"egocentric_rows": False}


def described(default, help: str) -> Any:
    """A ``TrainConfig`` field: its default and what it means. ``help`` is written as in a
    docstring (reStructuredText ``literal`` quotes, wrapped lines); ``--help`` shows it as one
    paragraph without the quotes."""
    return dataclasses.field(default=default, metadata={"help": " ".join(help.split())})


@dataclasses.dataclass
class TrainConfig:
    """Hyperparameters and budget of one run: each field's ``help`` (its metadata, shown
    by ``--help`` and appended to this docstring) says what it is and why its default."""

    task: str = described("stacking-2", """
        ``stacking-N`` (the paper's N-block targets, N in 2..4), ``stacking:SET`` for any
        named target set (e.g. ``stacking:random-4``), or ``grid-N`` (the N x N grid world).""")
    reward: str | None = described(None, """
        stacking reward: ``sparse`` (+1 on exact reproduction), ``overlap`` or
        ``distance`` (the paper's shaping, plus the completion reward). Default ``overlap``
        with the fast preset (sparse rewards learn nothing within minutes here), ``sparse``
        with the paper preset. Grid world: sparse.""")
    agent: str = described("gdqn", "``gdqn`` (Q(s, g, a), the goal image is a second input) or ``dqn`` (Q(s, a)).")
    preset: str = described("fast", """
        ``fast`` (3-step returns and double DQN: what learned fastest on these CPUs) or
        ``paper`` (1-step DQN targets, the paper's protocol).""")
    network: str = described("mlp", """
        ``mlp`` (ReLU layers of ``hidden`` units; the paper's are 2 of 64) or ``cnn`` (Nature DQN).""")
    hidden: tuple[int, ...] | None = described(None, """
        hidden layer sizes of the MLP. Default 128, 128 for stacking with the fast preset
        (it reached a test SR of 0.9 at 2 blocks in 3 of 3 seeds where 64, 64 did in 1, and 0.8
        at 3 blocks in 3 of 3 where 64, 64 did in 2; docs/BENCHMARKS.md), the paper's 64, 64
        with the paper preset and in the grid world.""")
    egocentric: bool = described(False, """
        the MLP sees state and goal shifted sideways so that the moving block's left
        column is always the same input (the outside of the scene marked as wall): one set of
        weights for every column, which is what lets a policy reach targets it never trained on
        (docs/RESULTS.md, generalisation). Stacking only; off by default (the paper's network).""")
    remaining_goal: bool = described(False, """
        GDQN's MLP also sees what is left to build, the goal's cells that hold no
        placed block yet, as a third image beside state and goal (in the egocentric view when
        that is on). Stacking GDQN with the MLP only; off by default.""")
    mirror: bool = described(False, """
        the learner trains on every sampled transition mirrored left to right with
        probability 1/2 (state, goal and next state flipped, ``left`` and ``right`` swapped).
        The task is symmetric (random spawn column, kinematic moves, the stability check and
        both shapings are mirror-invariant; tests/test_envs.py checks it step by step), so a
        mirrored transition is one the environment could have produced: twice the targets and
        positions for the same experience. Stacking only; off by default.""")
    pool: int | None = described(None, """
        the MLP averages the image over ``pool`` x ``pool`` pixel squares first (4 brings a
        64x64 view back to the 16x16 grid, one input per grid cell). Default 4 for stacking,
        1 for the grid world.""")
    image_size: int = described(64, "side of the stacking observation in pixels.")
    steps_per_block: int = described(32, """
        a stacking episode's step limit, per block of the largest target (32: a
        block spawned at the top needs ~15 moves down plus its moves sideways). The paper's
        episodes have no limit; an episode cut off here is truncated (the learner bootstraps
        from its last state) and the paper's SR leaves it out (common/results.py).""")
    gamma: float | None = described(None, """
        discount factor (the paper does not give one). Default 0.95 for stacking: at 0.99
        a step spent moving sideways at the top costs 1% of the value, less than the
        network's error, and greedy agents looped left/right until the step limit
        (docs/RESULTS.md); 0.9 for the grid world, where the success measure is the shortest
        path and a steeper discount separates it from detours.""")
    n_step: int | None = described(None, """
        length of the multi-step return the actors' adder computes (1 = plain DQN).""")
    double_dqn: bool | None = described(None, """
        pick the bootstrap action with the online network, value it with the target.""")
    her: bool = described(False, """
        hindsight relabelling (stacking), HER's "future" strategy: the actors also store
        every step under up to ``her_goals`` structures the episode built later (the
        structure right after a later placement), rewards from the environment's
        ``compute_reward`` and that placement terminal (actors/adder.py). Relabelled
        transitions count as inserts for the rate limiter, so the learner trains more per
        environment step; the budget, epoch boundaries and epsilon follow environment steps.""")
    her_goals: int = described(4, """
        k, the most relabelled goals per step (HER's 4: every later structure at up to
        5 blocks).""")
    lr: float = described(5e-4, "Adam learning rate (at the start of the run).")
    lr_final: float | None = described(None, """
        the learning rate at the end of the budget: it falls linearly from ``lr`` with
        the run's environment steps (the replay server's clock), so that late updates move the
        policy less and the end-of-training agent stays near the best one. Default ``lr`` / 10
        for stacking with the fast preset (over two seeds at 2, 3 and 4 blocks the last three
        test epochs came within 0.02-0.05 of the best one, against 0.04-0.14 at a constant
        rate, and the final agent scored as well or better: docs/RESULTS.md, steady
        measurement); ``lr`` (constant, as DQN has it) with the paper preset and in the grid
        world.""")
    batch_size: int | None = described(None, """
        transitions per learner update. Default 128 for stacking with the fast
        preset: at 8 samples per insert that is one update per 16 environment steps, which
        made whole runs 2.2-2.5x as fast as batch 32 with the same test SR per environment
        step within the noise, over four pairs of runs (docs/BENCHMARKS.md); 32 with the
        paper preset (DQN's batch) and for the grid world.""")
    target_update_every: int | None = described(None, """
        learner updates between target-network syncs. Default: every
        8,000 environment steps for stacking (near Nature DQN's 10,000; 2,000 steps was less
        stable here, docs/RESULTS.md), every 2,000 for the grid world, whose runs are
        20-60k steps; in updates, steps x samples_per_insert / batch_size (500 at batch 128,
        2,000 at batch 32).""")
    grad_clip: float = described(10.0, "gradient norm clip.")
    samples_per_insert: float = described(8.0, """
        replay rate limit: sampled transitions allowed per inserted one
        (batch 32 at 8 per insert = one update every 4 environment steps).""")
    prioritized: bool = described(False, """
        prioritized replay (Schaul et al., distributed as in Ape-X): replay samples
        transition i with probability p_i^α / Σ p^α, p its last |TD error| (first the actor's,
        from its own Q-values, then the learner's after each update, sent back over the bus),
        and the learner weighs its loss by importance weights (replay/priorities.py).""")
    priority_exponent: float = described(0.6, "α of prioritized replay (0 = uniform; Ape-X and Schaul: 0.6).")
    importance_exponent: float = described(0.4, """
        β of the importance weights (N P(i))^-β, normalised by the batch's
        largest (1 = full correction; Ape-X: 0.4).""")
    min_replay: int = described(1000, "transitions in replay before the learner may sample.")
    replay_capacity: int | None = described(None, """
        replay ring size; default the epsilon annealing length (the paper).""")
    rate_error_buffer: float | None = described(None, """
        slack of the rate limiter, in samples (Reverb's ``error_buffer``).""")
    replay_snapshot_every: float = described(30.0, """
        seconds between replay snapshots (``<run-dir>/replay-snapshot.npz``;
        one is also written at stop); a restarted replay server restores the newest and
        loses at most this much. 0 = at stop only.""")
    epsilon_start: float = described(1.0, """
        exploration's epsilon at the start of the run; it falls linearly to ``epsilon_end``
        over ``epsilon_anneal_fraction`` of ``total_steps``.""")
    epsilon_end: float = described(0.1, "exploration's epsilon once annealed, to the end of the run.")
    epsilon_anneal_fraction: float = described(0.2, """
        the fraction of ``total_steps`` over which epsilon falls from ``epsilon_start`` to
        ``epsilon_end`` (paper: 0.2).""")
    apex_epsilons: bool = described(False, """
        give actor i the fixed epsilon 0.4 ** (1 + 7 i / (N - 1)) (Ape-X)
        instead of the annealed one.""")
    eval_epsilon: float | None = described(None, """
        exploration during test epochs (default 0.05 for stacking, as DQN tested,
        which breaks greedy left/right loops; 0 (greedy) for the grid world, where any random
        step can spoil a shortest path: at 0.05 a 4-step path succeeds at most ~86% of the time).
        A stacking agent can also be tested greedily with a loop breaker: in the final test
        (``final_test_greedy``) or offline, ``python -m evaluator.evaluate RUN/final.pt
        --epsilon 0 --break-loops``.""")
    total_steps: int | None = described(None, """
        environment steps of the run, over all actors (default: 100 epochs with the
        paper preset, 40 with the fast one).""")
    epoch_steps: int | None = described(None, """
        training epoch length in environment steps (paper: 10,000 stacking; 1,000
        and 3,000 for the 5x5 and 7x7 grid worlds). A test epoch runs at each boundary.""")
    test_steps: int | None = described(None, """
        environment steps of a test epoch (paper: 1,000 stacking, 100 grid world);
        used when ``test_episodes`` is 0.""")
    test_episodes: int = described(0, """
        0 = a test epoch is ``test_steps`` steps with random targets (the paper's
        protocol; 10-25 episodes at 1,000 stacking steps, so SR moves by 0.2-0.4 between
        epochs); E > 0 = each test set gets the same number of episodes of every one of its
        targets, ceil(E / targets), in a fixed order, each run to its end (grid world: E
        episodes). See evaluator/testing.py.""")
    heldout_targets: str | None = described(None, """
        a second target set the evaluator tests on at every test epoch beside
        the training targets (e.g. ``random-3-heldout``), reported as ``heldout``; it never
        chooses the best agent. Default: ``random-N-heldout`` when training on ``random-N`` or
        ``random-N-more``, else ``none``.""")
    practice_targets: str = described("none", """
        more target sets the actors also train on, comma-separated (e.g.
        ``paper-2,paper-3`` with ``stacking-4``): a curriculum within one run. Each actor
        episode draws its target uniformly from the task's targets and these together, so the
        smaller structures give a sparse-reward agent successes to learn from long before it
        completes a target of the task; the evaluator still tests the task's targets (and the
        held-out set) only, so the best agent and every reported SR are about the task. Their
        step limit is the one of the largest target. Measured at 4 blocks, sparse, egocentric:
        no gain over two seeds (docs/RESULTS.md). Stacking only; ``none`` (the default) = the
        task's targets alone.""")
    final_test_episodes: int = described(200, """
        after the final test epoch the evaluator tests the final agent and
        the best one on at least this many episodes of each test set, spread evenly over the
        targets, with 95% intervals (``<run-dir>/final_test.json``); 0 = no final test.""")
    final_test_greedy: bool = described(False, """
        the final test also tests the final agent greedily (epsilon 0) and
        greedily with the loop breaker (evaluator/testing.py ``LoopBreaker``: a per-episode
        memory that stops it repeating an action in a state it came back to), as
        ``python -m evaluator.evaluate RUN/final.pt --epsilon 0 [--break-loops]`` would;
        stacking only (the grid world tests greedily already). Two more tests of the final
        agent, the greedy one the slower (its looping episodes run to the step limit).""")
    actors: int = described(2, "number of actor processes the launcher starts.")
    send_every: int = described(32, "an actor publishes its transitions in chunks of this many.")
    episode_log_cache: int = described(1024, """
        finished episodes each actor (and the evaluator) keeps for the
        recorder's logs, so that a restarted recorder, or one cut off while the hub
        restarted, still writes the ones that finished meanwhile (Zenoh advanced publisher
        cache, asked again when a gap shows; with frames at cell resolution an episode log of
        40 steps is ~12 KB: ~12 MB an actor at 1,024, which is ~20 s of an actor's short
        early episodes; 64 lost episodes in a restart that took a few seconds). Its spool on
        disk keeps at least as many, and every episode of its last minute up to four times as
        many (common/episode_spool.py).""")
    publish_every: int = described(50, "learner updates between weight broadcasts.")
    batches_per_request: int | None = described(None, """
        batches the learner asks replay for in one sample request; it trains
        on them one after another (rows i, i+k, i+2k, ... make batch i, so each batch spans
        the whole of a stratified prioritized draw). Fewer round trips and decodes per update;
        the rate limiter counts every row, and priorities of a request's later batches are
        up to k-1 updates older. Default 8 with the fast preset and 16 with the paper's
        (1,024 and 512 rows; at most what the wire carries): a request and its reply are two
        messages through the hub, each costing the machine a few tenths of a millisecond of
        wakeups whatever its size; against 4 per request, whole runs were 1.10x (fast, 5
        seeds) and 1.52x (paper, 3 seeds) as fast, with the same test SR per step within
        the noise (docs/BENCHMARKS.md).""")
    checkpoint_every: int = described(2000, "learner updates between checkpoints.")
    device: str = described("auto", "learner device: ``auto`` (CUDA if present), ``cpu`` or ``cuda``.")
    hand_gradients: bool = described(True, """
        the plain MLP on a CPU trains through hand-written numpy gradients
        (learner/mlp_gradients.py: autograd's loss and gradients, checked against it in
        tests/test_learner.py, ~3x faster at the paper's batch); false: through autograd,
        as every other network does (to check that learning per step is the same either way:
        docs/BENCHMARKS.md).""")
    init_weights: str = described("", """
        a saved agent (``best.pt``, ``final.pt`` or a learner checkpoint) whose
        network the learner starts from instead of random weights: a curriculum (the 2-block
        agent starts a 3-block run; measured so far, it gained nothing: docs/RESULTS.md) or
        fine-tuning on new targets. The network must be the same one (its architecture is
        checked); the optimizer, update count, replay and exploration schedule start fresh. A
        run resuming from its own checkpoint ignores it. Empty = random weights.""")
    seed: int = described(0, "base seed; actor i uses seed + 1000 (i + 1), the evaluator seed + 999.")

    # -- derived views ------------------------------------------------------------------------
    @property
    def is_grid(self) -> bool:
        return spec.is_grid_task(self.task)

    @property
    def frames_cell_aligned(self) -> bool:
        """Every pool x pool square of a frame is one value: a stacking run with the MLP whose
        image is a whole number of pool-wide squares per grid cell (what the configuration
        check requires). Pooling is then a strided copy (``common.networks.pool_cell_frames``)."""
        pool = self.pool or 1
        return (not self.is_grid and self.network == "mlp" and spec.GRID_WIDTH == spec.GRID_HEIGHT
                and self.image_size % (spec.GRID_WIDTH * pool) == 0)

    @property
    def target_set(self) -> str:
        return spec.task_target_set(self.task)

    @property
    def grid_size(self) -> int:
        return spec.task_grid_size(self.task)

    @property
    def goal_conditioned(self) -> bool:
        return self.agent == "gdqn"

    @property
    def test_sets(self) -> tuple[str, ...]:
        """The target sets a test epoch covers: the training set first, then the held-out one
        (the grid world has no target sets: its task name)."""
        if self.is_grid:
            return (self.task,)
        return (self.target_set,) + (() if self.heldout_targets in (None, "none") else (self.heldout_targets,))

    def env_id_and_kwargs(self, target_set: str | None = None) -> tuple[str, dict[str, Any]]:
        if self.is_grid:
            return "GoalGridWorld-v0", {"size": self.grid_size}
        return "TargetStacking-v0", {
            "target_set": target_set or self.target_set,
            "reward": self.reward,
            "image_size": self.image_size,
            "steps_per_block": self.steps_per_block,
        }

    def make_env(self, target_set: str | None = None, **extra):
        """The run's environment; ``target_set`` swaps the training targets for another set.

        Only actors and the evaluator build environments: the simulator is imported here, on
        the first call, so that reading the configuration loads none."""
        import envs

        env_id, kwargs = self.env_id_and_kwargs(target_set)
        return envs.make(env_id, **kwargs, **extra)

    @property
    def practice_sets(self) -> tuple[str, ...]:
        return () if self.practice_targets in ("", "none") else tuple(self.practice_targets.split(","))

    def make_actor_env(self):
        """The environment actors train in: the task's targets plus ``practice_targets``
        (building them is the simulator's business, imported here as in ``make_env``)."""
        if not self.practice_sets:
            return self.make_env()
        from envs.targets import get_target_set

        targets = [t for name in (self.target_set,) + self.practice_sets for t in get_target_set(name)]
        return self.make_env(targets=targets)

    @property
    def final_epoch(self) -> int:
        """The last epoch's number: its boundary is ``total_steps`` (a short last epoch counts)."""
        return -(-self.total_steps // self.epoch_steps)

    @property
    def anneal_steps(self) -> int:
        return int(self.total_steps * self.epsilon_anneal_fraction)

    def epsilon(self, global_step: int) -> float:
        """The paper's schedule: linear from start to end over the annealing steps."""
        if self.anneal_steps <= 0:
            return self.epsilon_end
        frac = min(1.0, max(0.0, global_step / self.anneal_steps))
        return self.epsilon_start + frac * (self.epsilon_end - self.epsilon_start)

    def learning_rate(self, env_steps: int) -> float:
        """``lr`` at the start, ``lr_final`` from the end of the budget on, linear between."""
        frac = min(1.0, max(0.0, env_steps / self.total_steps))
        return (1.0 - frac) * self.lr + frac * self.lr_final  # exactly lr_final at the end

    def actor_epsilon(self, actor_index: int, global_step: int) -> float:
        if self.apex_epsilons:
            if self.actors <= 1:
                return 0.4
            return 0.4 ** (1 + 7 * actor_index / (self.actors - 1))
        return self.epsilon(global_step)

    def actor_seed(self, actor_index: int) -> int:
        return self.seed + 1000 * (actor_index + 1)

    # -- resolution and validation --------------------------------------------------------------
    def resolve(self) -> "TrainConfig":
        """A copy with every ``None`` filled in and every value checked, in that order of steps:
        the task and its target sets, the named choices, the options that only some tasks
        take, the preset's defaults, then every range and the limits of the wire and grid."""
        c = dataclasses.replace(self)
        _resolve_task(c)
        _resolve_choices(c)
        _check_options_fit_the_task(c)
        _fill_preset_defaults(c)
        _check_ranges(c)
        return c

    # -- (de)serialisation ---------------------------------------------------------------------
    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "TrainConfig":
        return cls.from_dict(json.loads(text))

    @classmethod
    def from_dict(cls, data: dict) -> "TrainConfig":
        """A saved configuration (``config.json``, a ``--config`` file), field names as keys;
        fields it leaves out keep their defaults. Each value must have its field's type (an
        integer passes for a float, a list of sizes for ``hidden``). A field since removed is
        accepted at the value that made it a no-op (``REMOVED_FIELDS``), so agents saved before
        the removal still load; at any other value the agent needs code this version lacks, and
        that is an error naming the field."""
        if not isinstance(data, dict):
            raise ValueError(f"a configuration maps field names to values, got {type(data).__name__}")
        data = dict(data)
        for name, inert in REMOVED_FIELDS.items():
            value = data.pop(name, inert)
            if value != inert:
                raise ValueError(f"it was trained with {name} = {value!r}, an option this version no "
                                 f"longer has (only {name} = {inert!r} loads)")
        fields = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - set(fields))
        if unknown:
            raise ValueError(f"unknown config fields {unknown}")
        return cls(**{name: _typed(fields[name], value) for name, value in data.items()})



# help(TrainConfig) and the API docs explain every field too, from the same texts.
if _undescribed := [f.name for f in dataclasses.fields(TrainConfig) if "help" not in f.metadata]:
    raise TypeError(f"TrainConfig fields {_undescribed} say nothing of themselves: declare each with described(default, help)")
TrainConfig.__doc__ += "\n\n" + "\n".join(
    textwrap.fill(f.metadata["help"], 96, initial_indent=f"    {f.name}: ", subsequent_indent=" " * 8)
    for f in dataclasses.fields(TrainConfig))


# -- the steps of TrainConfig.resolve, in order; each changes or checks ``c`` in place -----------
def _resolve_task(c: TrainConfig) -> None:
    """The task name, the grid size, and the target sets (training, held-out, practice)."""
    spec.check_task_name(c.task)
    if c.is_grid and c.grid_size < 2:
        raise ValueError(f"grid world size must be >= 2, got {c.task!r}")
    if c.heldout_targets is None:
        c.heldout_targets = (None if c.is_grid else spec.heldout_set_of(c.target_set)) or "none"
    if c.is_grid:
        for field, given in (("heldout_targets", c.heldout_targets != "none"),
                             ("practice_targets", bool(c.practice_sets))):
            if given:
                raise ValueError(f"{field} is for stacking tasks; the grid world has no target sets, "
                                 f"got {getattr(c, field)!r}")
    else:
        known = spec.target_set_names()  # by name: building a random set runs physics
        if c.target_set not in known:
            raise ValueError(f"unknown target set {c.target_set!r} (task {c.task!r}); allowed: {', '.join(known)}")
        if c.heldout_targets != "none":
            if c.heldout_targets not in known:
                raise ValueError(f"unknown heldout_targets {c.heldout_targets!r}; allowed: none, {', '.join(known)}")
            if c.heldout_targets == c.target_set:
                raise ValueError(f"heldout_targets {c.heldout_targets!r} is the training set: a held-out test "
                                 "needs targets the agent does not train on")
        for name in c.practice_sets:
            if name not in known:
                raise ValueError(f"unknown set {name!r} in practice_targets {c.practice_targets!r}; allowed: "
                                 f"none or a comma-separated list of {', '.join(known)}")
            if name in (c.target_set, c.heldout_targets):
                role = "the training set" if name == c.target_set else "the held-out set"
                raise ValueError(f"practice_targets {c.practice_targets!r} names {role} {name!r}")


def _resolve_choices(c: TrainConfig) -> None:
    """The fields with a fixed set of values; the reward's default depends on preset and task."""
    for name in ("agent", "preset", "network", "device"):
        _choice(name, getattr(c, name), CHOICES[name])
    if c.reward is None:
        c.reward = "overlap" if c.preset == "fast" and not c.is_grid else "sparse"
    _choice("reward", c.reward, CHOICES["reward"])


def _check_options_fit_the_task(c: TrainConfig) -> None:
    """Options that only some tasks, agents or networks take."""
    if c.egocentric and (c.is_grid or c.network != "mlp"):
        raise ValueError(f"egocentric is for the MLP on stacking tasks (it centres the view on the moving block), "
                         f"got task {c.task!r} with network {c.network!r}")
    if c.remaining_goal and (c.is_grid or c.network != "mlp" or not c.goal_conditioned):
        raise ValueError(f"remaining_goal is for GDQN's MLP on stacking tasks (it shows the goal's unbuilt cells), "
                         f"got task {c.task!r}, agent {c.agent!r}, network {c.network!r}")
    if c.is_grid and c.final_test_greedy:
        raise ValueError("final_test_greedy is for stacking tasks: the grid world's tests are greedy already")
    if c.is_grid and c.mirror:
        raise ValueError("mirror is for stacking tasks: the grid world's goals are not mirrored with its actions")
    if c.is_grid and c.her:
        raise ValueError("her (hindsight relabelling) is for stacking tasks, not the grid world")
    if c.is_grid and c.reward != "sparse":
        raise ValueError(f"the grid world has only the sparse reward, got reward={c.reward!r}")


def _fill_preset_defaults(c: TrainConfig) -> None:
    """Every field left ``None``, from the preset (fast or paper) and the task."""
    fast = c.preset == "fast"
    if c.gamma is None:
        c.gamma = 0.9 if c.is_grid else 0.95
    if c.batch_size is None:
        c.batch_size = 128 if fast and not c.is_grid else 32
    if c.hidden is None:
        c.hidden = (128, 128) if fast and not c.is_grid else (64, 64)
    if c.target_update_every is None:
        sync_steps = 2000 if c.is_grid else 8000  # environment steps between syncs
        c.target_update_every = max(1, round(sync_steps * c.samples_per_insert / max(1, c.batch_size)))
    if c.lr_final is None:
        c.lr_final = c.lr / 10 if fast and not c.is_grid else c.lr
    if c.eval_epsilon is None:
        c.eval_epsilon = 0.0 if c.is_grid else 0.05
    if c.n_step is None:
        c.n_step = 3 if fast else 1
    if c.double_dqn is None:
        c.double_dqn = fast
    if c.pool is None:
        c.pool = 1 if c.is_grid else 4
    if c.epoch_steps is None:
        c.epoch_steps = (1000 if c.grid_size <= 5 else 3000) if c.is_grid else 10_000
    if c.test_steps is None:
        c.test_steps = 100 if c.is_grid else 1000
    if c.total_steps is None:
        # the paper's 100 epochs; the fast preset's 40 (about 10 minutes for 2 blocks here)
        c.total_steps = (40 if fast else 100) * c.epoch_steps
    if c.replay_capacity is None:
        c.replay_capacity = max(c.anneal_steps, 10 * c.batch_size, c.min_replay)
    if c.rate_error_buffer is None:
        c.rate_error_buffer = c.samples_per_insert * max(2000, 4 * c.actors * c.send_every)
    if c.batches_per_request is None:
        c.batches_per_request = max(1, min(8 if fast else 16, wire.MAX_BATCH // max(1, c.batch_size)))


def _check_ranges(c: TrainConfig) -> None:
    """Every number in its range, and the limits of the wire and of exact pooling."""
    for name in ("image_size", "n_step", "batch_size", "target_update_every", "min_replay",
                 "replay_capacity", "total_steps", "epoch_steps", "test_steps", "actors",
                 "send_every", "publish_every", "batches_per_request", "checkpoint_every", "pool", "episode_log_cache", "her_goals",
                 "steps_per_block"):
        if getattr(c, name) < 1:
            raise ValueError(f"{name} must be >= 1, got {getattr(c, name)}")
    for name in ("test_episodes", "final_test_episodes"):
        if getattr(c, name) < 0:
            raise ValueError(f"{name} must be >= 0, got {getattr(c, name)}")
    if c.batch_size * c.batches_per_request > wire.MAX_BATCH:
        raise ValueError(f"batch_size x batches_per_request must be <= {wire.MAX_BATCH} rows a request, "
                         f"got {c.batch_size} x {c.batches_per_request}")
    if not c.hidden or any(h < 1 for h in c.hidden):
        raise ValueError(f"hidden sizes must be positive integers, got {c.hidden}")
    for name in ("priority_exponent", "importance_exponent"):
        if not 0 <= getattr(c, name) <= 1:
            raise ValueError(f"{name} must be in [0, 1], got {getattr(c, name)}")
    if c.replay_snapshot_every < 0:
        raise ValueError(f"replay_snapshot_every must be >= 0, got {c.replay_snapshot_every}")
    for name in ("lr", "lr_final", "samples_per_insert", "grad_clip", "rate_error_buffer"):
        if getattr(c, name) <= 0:
            raise ValueError(f"{name} must be > 0, got {getattr(c, name)}")
    if not 0 <= c.gamma <= 1:
        raise ValueError(f"gamma must be in [0, 1], got {c.gamma}")
    for name in ("epsilon_start", "epsilon_end", "epsilon_anneal_fraction", "eval_epsilon"):
        if not 0 <= getattr(c, name) <= 1:
            raise ValueError(f"{name} must be in [0, 1], got {getattr(c, name)}")
    if c.min_replay > c.replay_capacity:
        raise ValueError(
            f"min_replay ({c.min_replay}) must not exceed replay_capacity ({c.replay_capacity})"
        )
    if not c.is_grid and c.network == "mlp":
        # Actors pool frames before the wire; that is exact (the same input the network
        # would compute itself) only when every pool x pool square lies in one grid cell.
        cells = spec.GRID_WIDTH * c.pool
        if spec.GRID_WIDTH != spec.GRID_HEIGHT or c.image_size % cells:
            raise ValueError(f"image_size {c.image_size} with pool {c.pool}: pooling is exact only when each "
                             f"{c.pool}x{c.pool} square lies in one of the {spec.GRID_WIDTH} grid cells across, i.e. "
                             f"image_size a multiple of {cells}")


def _choice(name: str, value: str, allowed) -> None:
    if value not in allowed:
        raise ValueError(f"unknown {name} {value!r}; allowed: {', '.join(allowed)}")


def _field_kind(field: dataclasses.Field) -> str:
    """``bool``, ``int``, ``float``, ``str`` or ``tuple``: a field's type less its ``| None``."""
    return str(field.type).split(" |")[0].split("[")[0]


_KIND_CHECKS = {
    "bool": (lambda v: isinstance(v, bool), "true or false"),
    "int": (lambda v: isinstance(v, int) and not isinstance(v, bool), "an integer"),
    "float": (lambda v: isinstance(v, (int, float)) and not isinstance(v, bool), "a number"),
    "str": (lambda v: isinstance(v, str), "a string"),
    "tuple": (lambda v: isinstance(v, (list, tuple)) and all(isinstance(x, int) and not isinstance(x, bool) for x in v),
              "a list of integers"),
}


def _typed(field: dataclasses.Field, value):
    """``value`` for ``field``, checked against its type (``None`` only where that is the
    default, i.e. derived); a ValueError naming the field otherwise."""
    if value is None and field.default is None:
        return None
    kind = _field_kind(field)
    check, expected = _KIND_CHECKS[kind]
    if not check(value):
        raise ValueError(f"{field.name} must be {expected}, got {value!r}")
    return {"float": float, "tuple": tuple}.get(kind, lambda v: v)(value)


def _field_help() -> dict[str, str]:
    """Each field's help as plain text (reStructuredText's ``literal`` quotes dropped)."""
    return {f.name: f.metadata["help"].replace("``", "") for f in dataclasses.fields(TrainConfig)}


def _parse_bool(text: str) -> bool:
    lowered = text.lower()
    if lowered in ("1", "true", "yes", "on"):
        return True
    if lowered in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


def _parse_hidden(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected sizes like 64,64, got {text!r}") from None


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


CONFIG_FILE_TYPES = (".json", ".toml", ".yaml", ".yml")


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--config FILE``, ``--config-json TEXT`` and one flag per ``TrainConfig`` field
    (``--total-steps`` for ``total_steps``). A yes/no field takes a value (``--her true``) or
    none (``--her``: true), and has its negation (``--no-her``: false)."""
    helps = _field_help()
    group = parser.add_argument_group(
        "run configuration (shared by every service)",
        # line breaks of its own: the launcher's formatter keeps descriptions as written
        "A whole configuration from --config FILE or --config-json TEXT, then the flags below over it.\n"
        "Yes/no flags: --her or --her true for true, --no-her or --her false for false.")
    whole = group.add_mutually_exclusive_group()
    whole.add_argument("--config", metavar="FILE",
                       help="a configuration file: JSON (a run's config.json, or a run directory for its config.json) "
                            "or TOML (.toml) or YAML (.yaml, .yml), TrainConfig field names as keys; flags override it. A saved config.json "
                            "holds every derived value too (replay_capacity, lr_final ...): they stay as saved when a "
                            "flag changes what they were derived from")
    whole.add_argument("--config-json", metavar="TEXT", help="a whole TrainConfig as JSON text (flags override it)")
    for field in dataclasses.fields(TrainConfig):
        kind = _field_kind(field)
        default = "derived" if field.default is None else field.default
        help_text = f"{helps.get(field.name, '')} (default: {default})".replace("%", "%%")
        if kind == "bool":
            group.add_argument(_flag(field.name), nargs="?", const=True, type=_parse_bool, default=None,
                               dest=field.name, metavar="BOOL", help=help_text)
            # listed once, in the group's description: one line each would double the help
            group.add_argument("--no-" + _flag(field.name)[2:], action="store_const", const=False,
                               dest=field.name, help=argparse.SUPPRESS)
            continue
        if field.name in CHOICES:
            metavar = "{" + ",".join(CHOICES[field.name]) + "}"
        elif field.name == "task":
            metavar = "{" + ",".join(TASK_FORMS) + "}"
        else:
            metavar = field.name.upper()
        parse = _parse_hidden if field.name == "hidden" else {"int": int, "float": float}.get(kind, str)
        group.add_argument(_flag(field.name), type=parse, default=None, dest=field.name, metavar=metavar,
                           help=help_text)


def config_given(args: argparse.Namespace) -> bool:
    """Whether the command line says anything about the run's configuration."""
    return bool(getattr(args, "config", None) or args.config_json) or bool(_flags_given(args))


def _flags_given(args: argparse.Namespace) -> dict[str, Any]:
    return {f.name: getattr(args, f.name) for f in dataclasses.fields(TrainConfig)
            if getattr(args, f.name, None) is not None}


def _read_config_file(path: str) -> dict:
    """The mapping a ``--config`` file holds (a run directory stands for its config.json)."""
    if os.path.isdir(path):
        path = os.path.join(path, "config.json")
    extension = os.path.splitext(path)[1].lower()
    if extension not in CONFIG_FILE_TYPES:
        raise ValueError(f"a configuration file is {' or '.join(CONFIG_FILE_TYPES)}, got {path!r}")
    with open(path, "rb") as f:
        if extension == ".toml":
            data = tomllib.load(f)
        elif extension in (".yaml", ".yml"):
            import yaml  # only here: every service imports this module

            try:
                data = yaml.safe_load(f)
            except yaml.YAMLError as error:
                raise ValueError(f"not YAML: {error}") from None
        else:
            data = json.load(f)
    if not isinstance(data, dict):
        raise ValueError(f"it holds a {type(data).__name__}, not a mapping of TrainConfig fields")
    return data


def _whole_config(args: argparse.Namespace) -> tuple[str, dict]:
    """Where the command line's whole configuration comes from (for messages) and its fields."""
    path, text = getattr(args, "config", None), args.config_json
    if path:
        source = f"--config {path}"
        try:
            return source, _read_config_file(path)
        except OSError as error:
            raise SystemExit(f"error: {source}: cannot read it: {error.strerror}") from None
        except ValueError as error:  # json.JSONDecodeError and tomllib.TOMLDecodeError are ValueErrors
            raise SystemExit(f"error: {source}: {error}") from None
    if text:
        if os.path.isfile(text):
            raise SystemExit(f"error: --config-json takes the configuration itself, as JSON text; {text!r} is a "
                             f"file: give it with --config {text}")
        try:
            return "--config-json", json.loads(text)
        except ValueError as error:
            raise SystemExit(f"error: --config-json: {error}") from None
    return "", {}


def _blame(message: str, flags: dict, source: str, from_source: dict) -> str:
    """Who set the values ``message`` names: their flags, or the configuration they came from
    (a field the message names that neither set was derived, and stays unnamed)."""
    named = [f.name for f in dataclasses.fields(TrainConfig) if re.search(rf"\b{f.name}\b", message)]
    who = [_flag(name) for name in named if name in flags]
    who += [f"{name} in {source}" for name in named if name not in flags and name in from_source]
    return ", ".join(who)


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The resolved config: the ``--config`` file or ``--config-json`` text, the flags over it.
    A bad value exits with a message naming its flag (or the file that set it)."""
    source, data = _whole_config(args)
    flags = _flags_given(args)
    try:
        base = TrainConfig.from_dict(data)
    except ValueError as error:
        raise SystemExit(f"error: {source}: {error}") from None
    try:
        return dataclasses.replace(base, **flags).resolve()
    except ValueError as error:
        who = _blame(str(error), flags, source, data)
        raise SystemExit(f"error: {who + ': ' if who else ''}{error}") from None
