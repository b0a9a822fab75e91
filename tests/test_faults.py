"""Fault tolerance, piece by piece: the data contract at ingest, replay snapshots, weight
versions across learner restarts, the supervisor's rules, bounded per-sender state."""
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from common import wire
from common.bus import Bus
from common.config import TrainConfig
from common.contract import DataContract
from common.networks import build_network, export_weights
from common.service import CONFIG_ERROR_EXIT_CODE, STACKS_SIGNAL, kill_showing_stacks
from launcher.supervisor import Supervisor
from replay.buffer import ReplayBuffer
from replay.server import ReplayServer
from tests.helpers import ROOT, wait_for
from tests.test_replay import episode_chunks


@pytest.fixture
def offline_bus():
    bus = Bus("faults-test")  # no endpoints: nothing to reach, nothing needed
    yield bus
    bus.close()


@pytest.mark.parametrize("task", ["stacking-2", "grid-5"])
def test_the_contract_matches_what_the_environment_produces(task):
    config = TrainConfig(task=task).resolve()
    contract = DataContract.from_config(config)
    env = config.make_env()
    try:
        assert env.observation_space["observation"].shape == contract.observation_shape
        assert env.action_space.n == contract.n_actions
        from envs import gridworld, stacking

        assert (gridworld if config.is_grid else stacking).ACTIONS == contract.action_names
    finally:
        env.close()


def grid_chunks(config, episodes=3, length=6):
    """Real wire chunks for a grid-5 run (frames 5x5), stamped with its contract."""
    tag = DataContract.from_config(config).tag
    out = []
    for e in range(episodes):
        for chunk in episode_chunks(f"actor-{e % 2}", e, length, n=config.n_step, gamma=config.gamma):
            fields = {k: v for k, v in chunk.items() if k not in ("v", "kind")}
            fields.update(frames=np.zeros((len(fields["frames"]), 5, 5), np.uint8),
                          goal=None if fields["goal"] is None else np.zeros((5, 5), np.uint8))
            fields["contract"] = tag
            fields["rewards"] = np.minimum(fields["rewards"], 1.0)  # synthetic (t); the grid world pays 0 or 1
            out.append(wire.decode(wire.encode("transitions", **fields)))
    return out


def test_replay_rejects_what_would_poison_training_and_keeps_ingesting(offline_bus, tmp_path):
    config = TrainConfig(task="grid-5", min_replay=10).resolve()
    server = ReplayServer(config, offline_bus, run_dir=str(tmp_path))
    good = grid_chunks(config)
    first = good[0]
    poisoned = {
        "not_finite": dict(first, rewards=np.where(np.arange(len(first["rewards"])) == 0, np.nan, first["rewards"]).astype(np.float32)),
        "bad_action": dict(first, actions=np.full_like(first["actions"], 9)),
        "bad_discount": dict(first, discounts=np.full_like(first["discounts"], 7.0)),
        "bad_reward": dict(first, rewards=np.full_like(first["rewards"], 3e38)),  # finite, and far out of range
        "wrong_contract": dict(first, contract="frames5x5-a4-gamma0.5-n1"),
        "wrong_shape": dict(first, frames=np.zeros((len(first["frames"]), 6, 6), np.uint8), goal=np.zeros((6, 6), np.uint8)),
        "bad_name": dict(first, source="../../etc"),
    }
    for reason, chunk in poisoned.items():
        server.insert(chunk)
        assert server.dropped[reason] == 1, (reason, dict(server.dropped))
    assert len(server.buffer) == 0
    for chunk in good:
        server.insert(chunk)
    assert len(server.buffer) == 18 and server.buffer.env_steps == 18
    # A priority far above what any sound network gives is clamped, not obeyed.
    server.insert(dict(good[0], episode=99, priorities=np.full_like(good[0]["priorities"], 3e38)))
    assert server.buffer.clamped_priorities == len(good[0]["priorities"])
    assert server.buffer.max_priority <= server.contract.max_priority * (1 + 1e-6)  # float32
    batch = server.buffer.sample(256, np.random.default_rng(0))
    assert np.isfinite(batch["rewards"]).all() and batch["actions"].max() < 4


def test_replay_snapshot_round_trip_keeps_contents_and_the_run_clock(offline_bus, tmp_path):
    config = TrainConfig(task="grid-5", min_replay=5).resolve()
    first = ReplayServer(config, offline_bus, run_dir=str(tmp_path))
    for chunk in grid_chunks(config, episodes=4):
        first.insert(chunk)
    first.limiter.record_sample(64)
    first.save_snapshot()
    assert first.snapshot_info["bytes"] > 0
    restored = ReplayServer(config, offline_bus, run_dir=str(tmp_path))
    assert len(restored.buffer) == len(first.buffer) == 24
    assert restored.buffer.env_steps == first.buffer.env_steps == 24
    assert (restored.limiter.inserts, restored.limiter.samples) == (first.limiter.inserts, 64)
    assert restored.limiter.insert_credit() == first.limiter.insert_credit()
    a, b = (s.buffer.sample(100, np.random.default_rng(3)) for s in (first, restored))
    for key in set(a) - {"ids"}:  # ids move on at a restore (replay/buffer.py, Ids)
        np.testing.assert_array_equal(a[key], b[key])
    # Another data contract (here gamma) must not mix its transitions in.
    other = TrainConfig(task="grid-5", min_replay=5, gamma=0.5).resolve()
    with pytest.raises(SystemExit) as refused:
        ReplayServer(other, offline_bus, run_dir=str(tmp_path))
    assert refused.value.code == CONFIG_ERROR_EXIT_CODE  # refused for good: a restart would meet the same file
    # A snapshot damaged on disk: refused the same way, naming the file.
    path = tmp_path / "replay-snapshot.npz"
    path.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(SystemExit) as damaged:
        ReplayServer(config, offline_bus, run_dir=str(tmp_path))
    assert damaged.value.code == CONFIG_ERROR_EXIT_CODE


def test_snapshot_of_a_wrapped_ring_restores_the_same_samples():
    buffer = ReplayBuffer(20, frame_capacity=30)
    for episode in range(8):
        for chunk in episode_chunks("a", episode, 7, value=episode):
            buffer.insert_chunk(chunk)
    state = buffer.state()
    again = ReplayBuffer(20, frame_capacity=30)
    again.restore(state)
    assert (len(again), again.frames_written) == (len(buffer), buffer.frames_written)
    # ids move on by a multiple of the capacity (replay/buffer.py, Ids); the slots stay
    assert again.tail > buffer.tail and (again.tail - buffer.tail) % 20 == 0
    for key, value in buffer.sample(200, np.random.default_rng(1)).items():
        if key != "ids":
            np.testing.assert_array_equal(again.sample(200, np.random.default_rng(1))[key], value)
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(21, frame_capacity=30).restore(state)


def test_open_episodes_per_sender_are_bounded():
    buffer = ReplayBuffer(10_000, max_open_episodes=8)
    for i in range(50):  # 50 senders that vanish mid-episode
        buffer.insert_chunk(episode_chunks(f"ghost-{i}", 0, 12, send_every=4)[0])
    assert buffer.open_episodes == 8
    # a restarted actor's new episode replaces its predecessor's open one
    buffer.insert_chunk(episode_chunks("ghost-49", 0, 12, send_every=4)[0])
    assert buffer.open_episodes == 8


def _weights(net, incarnation, version, tensors=None):
    tensors = export_weights(net) if tensors is None else tensors
    return wire.decode(wire.encode("weights", incarnation=incarnation, version=version, updates=version, arch=net.arch,
                                   checksum=wire.checksum(tensors), sent_at=0.0, tensors=tensors))


def test_policy_orders_weights_by_incarnation_and_refuses_what_does_not_fit(offline_bus):
    from common.policy import Policy

    config = TrainConfig(task="grid-5").resolve()
    policy = Policy(config, offline_bus)
    net = build_network(config, (5, 5), 4)
    assert policy._load(_weights(net, incarnation=100, version=40))
    assert not policy._load(_weights(net, incarnation=100, version=39))  # older
    assert policy._load(_weights(net, incarnation=200, version=3))  # a restarted learner, behind in versions
    assert (policy.incarnation, policy.version) == (200, 3)
    wrong_shape = {k: np.zeros((2, 2), np.float32) for k in export_weights(net)}
    nan = {k: np.full_like(v, np.nan) for k, v in export_weights(net).items()}
    assert not policy._load(_weights(net, 300, 1, wrong_shape))
    assert not policy._load(_weights(net, 300, 1, nan))
    assert offline_bus.dropped["bad_weights"] == 2 and policy.incarnation == 200
    # A learner "started" far in the future is forged (or its clock is broken): followed, it
    # would hide every real broadcast; a few minutes of clock drift between hosts is fine.
    assert not policy._load(_weights(net, 2**62, 1))
    assert offline_bus.dropped["future_incarnation"] == 1 and policy.incarnation == 200
    assert policy._load(_weights(net, time.time_ns() + 60 * 10**9, 1))


def test_a_restarted_learner_broadcasts_weights_the_actors_take(offline_bus, tmp_path):
    from common.policy import Policy
    from learner.service import LearnerService

    config = TrainConfig(task="grid-5").resolve()
    first = LearnerService(config, offline_bus, str(tmp_path), torch.device("cpu"))
    first.save()  # the checkpoint a crash would leave: version 0
    for _ in range(30):
        first.publish_weights()
    policy = Policy(config, offline_bus)
    assert policy._load(wire.decode(first._latest)) and policy.version == 30
    restarted = LearnerService(config, offline_bus, str(tmp_path), torch.device("cpu"))
    assert restarted.incarnation > first.incarnation
    restarted.publish_weights()
    assert restarted.version == 1 < 30
    assert policy._load(wire.decode(restarted._latest)), "the actors must take the restarted learner's weights"


def test_recorder_drops_an_episode_with_an_action_out_of_range(offline_bus, tmp_path):
    from recorder.service import Recorder

    config = TrainConfig(task="grid-5").resolve()
    recorder = Recorder(config, offline_bus, "r", str(tmp_path))
    fields = {"return": 0.0, "length": 2, "success": False, "OR": None, "reason": "x", "target": "t", "epsilon": 0.1,
              "weight_version": 0}
    log = dict(role="actor", source="actor-0", episode=0, fields=fields, frames=np.zeros((3, 5, 5), np.uint8),
               goal=np.zeros((5, 5), np.uint8), frame_scale=1, actions=np.array([1, 7], np.uint8), rewards=np.zeros(2, np.float32),
               q=np.zeros((2, 4), np.float32), step_times=np.arange(3, dtype=np.int64))
    recorder.write_or_drop(wire.decode(wire.encode("episode_log", **log)))
    assert offline_bus.dropped["bad_action"] == 1 and recorder.episodes == 0
    recorder.write_or_drop(wire.decode(wire.encode("episode_log", **dict(log, actions=np.array([1, 3], np.uint8)))))
    assert recorder.episodes == 1
    recorder.close()


class FakeProc:
    def __init__(self):
        self.code = None
        self.killed = False
        self.signals = []

    def poll(self):
        return self.code

    def send_signal(self, signum):
        self.signals.append(signum)

    def kill(self):
        self.killed, self.code = True, -9

    def terminate(self):
        self.killed, self.code = True, -15

    def wait(self, timeout=None):
        return self.code


class Clock:
    def __init__(self):
        self.now = 1000.0

    def __call__(self):
        return self.now


def make_supervisor(**kwargs):
    clock, spawned, lines = Clock(), [], []

    def spawn(name, argv):
        spawned.append(name)
        return FakeProc()

    supervisor = Supervisor(spawn, clock=clock, report=lines.append, **kwargs)
    return supervisor, clock, spawned, lines


def test_supervisor_does_not_restart_a_service_that_refused_its_configuration():
    from common.service import CONFIG_ERROR_EXIT_CODE

    supervisor, clock, spawned, lines = make_supervisor(max_failures=5)
    learner = supervisor.add("learner", "learner", ["learner"], "learner/0")
    learner.proc.code = CONFIG_ERROR_EXIT_CODE
    message = supervisor.check({"learner/0"}, {"learner/0": clock.now})
    assert "refused its configuration" in message and "logs/learner.log" in message
    clock.now += 60
    supervisor.check(set(), {})
    assert spawned == ["learner"] and supervisor.restarts == []  # a restart would fail the same way


def test_supervisor_restarts_a_dead_service_with_backoff_and_gives_up_on_a_failing_one():
    supervisor, clock, spawned, lines = make_supervisor(max_failures=3, failure_window=100, backoff_start=1, backoff_max=30)
    learner = supervisor.add("learner", "learner", ["learner"], "learner/0")
    alive, seen = {"learner/0"}, {"learner/0": clock.now}
    learner.proc.code = -9
    assert supervisor.check(alive, seen) is None
    assert spawned == ["learner"] and "killed by signal 9" in lines[0]
    clock.now += 0.5
    supervisor.check(alive, seen)
    assert spawned == ["learner"]  # still in its 1 s backoff
    clock.now += 0.6
    supervisor.check(alive, seen)
    assert spawned == ["learner", "learner"]
    seen["learner/0"] = clock.now + 0.1
    clock.now += 0.2
    supervisor.check(alive, seen)
    assert supervisor.summary()[0]["back_after_s"] == pytest.approx(1.2, abs=0.01)
    learner.proc.code = 1
    supervisor.check(alive, seen)
    assert supervisor.restarts[-1]["restart_in_s"] == 2  # second failure: 2 s
    clock.now += 2.1
    supervisor.check(alive, seen)
    learner.proc.code = 1
    message = supervisor.check(alive, seen)
    assert message and "learner failed 3 times" in message and "logs/learner.log" in message


def test_a_service_still_starting_gets_the_start_grace_then_the_hang_timeout():
    supervisor, clock, spawned, lines = make_supervisor(hang_timeout=10, backoff_start=0)
    learner = supervisor.add("learner", "learner", ["learner"], "learner/0")
    clock.now += 60  # importing torch on a loaded machine: no stats yet, not hung
    assert supervisor.check(set(), {}) is None and not learner.proc.killed
    clock.now += 61
    first = learner.proc
    supervisor.check(set(), {})
    assert first.killed and "no stats for 121 s since it started" in lines[-1]
    assert first.signals == [STACKS_SIGNAL]  # asked where its threads were before it was killed
    supervisor.check(set(), {})  # restarted; once heard from, the hang timeout counts
    seen = {"learner/0": clock.now + 1}
    clock.now += 5
    assert supervisor.check({"learner/0"}, seen) is None
    clock.now += 7
    second = learner.proc
    supervisor.check({"learner/0"}, seen)
    assert second.killed and "hung: no stats for 11 s" in lines[-1]


def test_silence_while_the_launchers_own_bus_is_down_hangs_nobody():
    supervisor, clock, spawned, lines = make_supervisor(hang_timeout=10, backoff_start=0)
    learner = supervisor.add("learner", "learner", ["learner"], "learner/0")
    seen = {"learner/0": clock.now}
    for _ in range(30):  # the hub restarting for 30 s: no stats, no token, yet not hung
        clock.now += 1
        assert supervisor.check(set(), seen, bus_up=False) is None
    clock.now += 5  # back on the bus: the count starts again
    assert supervisor.check({"learner/0"}, seen) is None and not learner.proc.killed
    clock.now += 6  # 11 s since the bus came back, still silent: hung now
    first = learner.proc
    supervisor.check({"learner/0"}, seen)
    assert first.killed and "hung: no stats for 41 s" in lines[-1]


def test_supervisor_kills_and_restarts_a_hung_service_and_lets_actors_finish():
    supervisor, clock, spawned, lines = make_supervisor(hang_timeout=10, backoff_start=0)
    actor = supervisor.add("actor", "actor-0", ["actors"], "actor/actor-0")
    replay = supervisor.add("replay", "replay", ["replay"], "replay/0")
    hub = supervisor.add("hub", "hub", ["launcher.hub"], None)
    seen = {"actor/actor-0": clock.now, "replay/0": clock.now}
    clock.now += 5
    seen["actor/actor-0"] = clock.now
    assert supervisor.check({"actor/actor-0", "replay/0"}, seen) is None and not replay.proc.killed
    clock.now += 6  # replay's stats are 11 s old
    seen["actor/actor-0"] = clock.now
    old_replay = replay.proc
    supervisor.check({"actor/actor-0", "replay/0"}, seen)
    assert old_replay.killed and "hung: no stats" in lines[-1]
    supervisor.check({"actor/actor-0", "replay/0"}, seen)
    assert spawned.count("replay") == 2
    # a token that disappears counts too, even while stats still come
    clock.now += 1
    seen.update({"actor/actor-0": clock.now, "replay/0": clock.now})
    supervisor.check({"replay/0"}, seen)
    for _ in range(11):
        clock.now += 1
        seen.update({"actor/actor-0": clock.now, "replay/0": clock.now})
        supervisor.check({"replay/0"}, seen)
    assert "no liveliness token" in lines[-1]
    assert [(loss["name"], loss["missing_s"]) for loss in supervisor.token_losses] == [("actor-0", 11.0)]
    # the hub has no heartbeat: only its death counts
    clock.now += 100
    seen.update({"actor/actor-0": clock.now, "replay/0": clock.now})
    hub_spawns = spawned.count("hub")
    assert supervisor.check({"actor/actor-0", "replay/0"}, seen) is None
    assert not hub.proc.killed and spawned.count("hub") == hub_spawns == 1
    # an actor that ends at the budget is done, not restarted
    actor.proc.code = 0
    seen.update({"replay/0": clock.now})
    supervisor.check({"replay/0"}, seen, finished={"actor"})
    assert actor.done and spawned.count("actor-0") == 2


def test_a_service_whose_loop_stops_beating_exits_for_a_restart():
    import subprocess
    import sys

    from common.service import HUNG_EXIT_CODE
    from tests.helpers import ROOT

    program = ("import threading, time\nfrom common.service import StatsPublisher, start_watchdog\n"
               "start_watchdog(1.0, threading.Event())\ntime.sleep(30)\n")
    result = subprocess.run([sys.executable, "-c", program], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert result.returncode == HUNG_EXIT_CODE and "no progress" in result.stderr


def test_a_service_whose_loop_beats_is_left_running_by_the_watchdog():
    """The other half: beats from a StatsPublisher made after the watchdog started reach it."""
    import subprocess
    import sys

    from tests.helpers import ROOT

    program = ("import threading, time, types\nfrom common.service import StatsPublisher, start_watchdog\n"
               "bus = types.SimpleNamespace(keys=types.SimpleNamespace(stats_of=lambda role, source: 'stats'),\n"
               "                            dropped={}, send=lambda *args, **fields: None)\n"
               "start_watchdog(1.0, threading.Event())\nheartbeat = StatsPublisher(bus, 'test', '0')\n"
               "for _ in range(15):\n    heartbeat.beat(dict)\n    time.sleep(0.2)\n")
    result = subprocess.run([sys.executable, "-c", program], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0 and "no progress" not in result.stderr, result.stderr


def test_an_actor_that_ignores_its_credit_is_not_obeyed(offline_bus, tmp_path):
    """The credit replay publishes is enforced: inserts more than another error buffer past it
    are refused and counted; once the learner samples, inserts are taken again."""
    config = TrainConfig(task="grid-5", min_replay=10, samples_per_insert=8, rate_error_buffer=16).resolve()
    server = ReplayServer(config, offline_bus, run_dir=str(tmp_path))
    firsts = [c for c in grid_chunks(config, episodes=24) if c["chunk"] == 0]  # 4 transitions each
    for episode, chunk in enumerate(firsts):
        server.insert(dict(chunk, episode=episode, last=True))
    # allowance: (10 * 8 + 16) / 8 = 12 inserts, slack another 4 x 16 / 8 = 8: at most 20 of 96 go in
    assert 12 <= server.limiter.inserts <= 20 and offline_bus.dropped["over_credit"] > 0
    assert set(offline_bus.dropped) == {"over_credit"}
    server.limiter.record_sample(400)  # the learner took 50 inserts' worth
    before = server.limiter.inserts
    server.insert(dict(firsts[0], episode=500, last=True))
    assert server.limiter.inserts > before


def test_supervisor_records_every_liveliness_token_gap_even_a_short_one():
    supervisor, clock, spawned, lines = make_supervisor(hang_timeout=10, backoff_start=0)
    supervisor.add("actor", "actor-0", ["actors"], "actor/actor-0")
    seen = {"actor/actor-0": clock.now}
    assert supervisor.check({"actor/actor-0"}, seen) is None
    for alive in (set(), set(), {"actor/actor-0"}):  # gone for two rounds, then back
        clock.now += 1
        seen["actor/actor-0"] = clock.now
        assert supervisor.check(alive, seen) is None
    assert [(loss["name"], loss["missing_s"]) for loss in supervisor.token_losses] == [("actor-0", 2.0)]
    assert spawned == ["actor-0"]  # short of the hang timeout: recorded, not restarted


def test_a_service_killed_for_hanging_first_writes_where_each_thread_was(tmp_path):
    script = ("import sys, time; from common.service import stop_on_signals; stop = stop_on_signals(); "
              "print('ready', flush=True); time.sleep(60)")
    with open(tmp_path / "service.log", "w") as log:
        proc = subprocess.Popen([sys.executable, "-c", script], stdout=log, stderr=subprocess.STDOUT)
    try:
        wait_for(lambda: "ready" in (tmp_path / "service.log").read_text(), 30, what="the service to start")
        kill_showing_stacks(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    text = (tmp_path / "service.log").read_text()
    assert "Current thread" in text and 'File "<string>", line 1' in text, text


def test_a_signal_arriving_inside_the_stop_events_own_set_stops_the_service_not_hangs_it():
    """A stop command and a Ctrl-C at once: the signal's handler runs while the main thread
    is inside ``stop.set()``, holding the event's lock (an actor hung so in CI)."""
    script = ("import os, signal; from common.service import stop_on_signals; stop = stop_on_signals()\n"
              "with stop._cond:\n"  # where the main thread is, inside stop.set()
              "    os.kill(os.getpid(), signal.SIGINT)\n"
              "    sum(range(100000))\n"  # bytecodes: the handler runs among them
              "print('stopped' if stop.wait(10) else 'not stopped', flush=True)")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=30, cwd=ROOT)
    assert done.stdout.strip() == "stopped", (done.stdout, done.stderr)


def test_an_actor_that_ends_a_moment_before_the_launcher_learns_the_budget_is_spent_is_finished_not_failed():
    # Seen once the services stopped exiting slowly: an actor reads the spent budget in replay's
    # flow and exits 0 before replay's stats have told the launcher.
    supervisor, clock, spawned, lines = make_supervisor(finish_grace=5.0)
    early = supervisor.add("actor", "actor-0", ["actors"], "actor/actor-0")
    stray = supervisor.add("actor", "actor-1", ["actors"], "actor/actor-1")
    early.proc.code = 0
    assert supervisor.check(set(), {}) is None and not early.done and supervisor.restarts == []
    clock.now += 2
    assert supervisor.check(set(), {}, finished={"actor"}) is None
    assert early.done and supervisor.restarts == [] and spawned == ["actor-0", "actor-1"]
    # An exit 0 that the run's end never follows (a stray control stop) is a failure, once the grace is over.
    stray.proc.code = 0
    for _ in range(6):
        clock.now += 1
        supervisor.check(set(), {})
    assert [r["name"] for r in supervisor.restarts] == ["actor-1"] and "exited with code 0" in lines[-1]


def test_a_child_the_run_can_do_without_is_given_up_alone():
    supervisor, clock, spawned, lines = make_supervisor(max_failures=2, backoff_start=1)
    web = supervisor.add("web", "web", ["launcher.web"], None, essential=False)
    for _ in range(2):
        web.proc.code = 1
        assert supervisor.check(set(), {}) is None  # the run goes on
        clock.now += 2
        supervisor.check(set(), {})
    assert web.done and spawned == ["web", "web"] and "giving up" in lines[-1] and "the run goes on without it" in lines[-1]
    clock.now += 60
    assert supervisor.check(set(), {}) is None and spawned == ["web", "web"]  # not started again


def test_a_joined_host_notes_each_stretch_the_runs_home_went_unheard():
    from launcher.monitor import RunReach

    said = []
    reach = RunReach(said.append, after=5.0)
    t0 = reach.started
    assert not reach.update({}, now=t0 + 30)  # the home not heard yet: still starting, not an outage
    seen = {"replay/0": t0 + 1}
    assert not reach.update(seen, now=t0 + 5.5)  # 4.5 s: within the allowance
    assert reach.update(seen, now=t0 + 7) and "unreachable" in said[-1]
    assert reach.update(seen, now=t0 + 30) and len(said) == 1  # said once per outage
    seen["replay/0"] = t0 + 31  # heard again
    assert not reach.update(seen, now=t0 + 31.2) and "reachable again, after 30 s" in said[-1]
    assert reach.outages == [{"from_s": 1.0, "seconds": 30.0}]
    assert reach.update(seen, now=t0 + 40)
    reach.close(now=t0 + 45)
    assert reach.outages[-1] == {"from_s": 31.0, "seconds": 14.0, "ongoing": True}


def test_an_outage_open_when_word_of_the_runs_end_comes_through_is_over():
    """Word of the run's end reached this host after the outage began, so its link was back:
    the outage ends there, not ongoing; word heard before it began says nothing of the link."""
    from launcher.monitor import RunReach

    reach = RunReach(lambda line: None, after=5.0)
    t0 = reach.started
    assert reach.update({"replay/0": t0 + 1}, now=t0 + 10)
    reach.close(end_heard_at=t0 + 18, now=t0 + 20)
    assert reach.outages == [{"from_s": 1.0, "seconds": 17.0, "ended_by": "stop"}]
    reach = RunReach(lambda line: None, after=5.0)
    assert reach.update({"replay/0": t0 + 1}, now=t0 + 10)
    reach.close(end_heard_at=t0 + 0.5, now=t0 + 20)
    assert reach.outages == [{"from_s": 1.0, "seconds": 19.0, "ongoing": True}]


def test_a_joined_host_hears_the_runs_end_from_the_homes_last_beat_or_its_stop():
    """The home sends its last beat (``run_complete``) and then its stop: a host whose link came
    back may end on the beat before the stop arrives (seen in CI's mesh test, where C's outage
    was then reported as ongoing). Either one, or the final epoch's summary, is word of the end."""
    import types

    from launcher.__main__ import Launcher

    now = time.monotonic()
    monitor = types.SimpleNamespace(stats={"launcher/0": {"run_complete": False}, "launcher/c": {"run_complete": True},
                                           "evaluator/0": {"last": {"epoch": 4}}},
                                    seen_at={"launcher/0": now - 1, "launcher/c": now - 3, "evaluator/0": now - 9},
                                    newest_epoch=4, evaluation_heard_at=now - 60)
    joined = types.SimpleNamespace(stats_id="c", config=types.SimpleNamespace(final_epoch=5), stop_heard_at=None)
    joined.final_epoch_heard_at = lambda monitor: Launcher.final_epoch_heard_at(joined, monitor)
    assert Launcher.end_heard_at(joined, monitor) is None  # its own beat and epoch 4 are not word of the end
    monitor.stats["launcher/0"]["run_complete"] = True
    assert Launcher.end_heard_at(joined, monitor) == now - 1
    joined.stop_heard_at = now
    assert Launcher.end_heard_at(joined, monitor) == now
    joined.stop_heard_at, monitor.stats["launcher/0"]["run_complete"] = None, False
    monitor.stats["evaluator/0"]["last"]["epoch"] = 5
    assert Launcher.end_heard_at(joined, monitor) == now - 9
    monitor.newest_epoch, monitor.evaluation_heard_at = 5, now - 2
    assert Launcher.end_heard_at(joined, monitor) == now - 2


@pytest.mark.live
def test_the_runs_home_keeps_sending_the_stop_until_every_joined_host_has_ended():
    """A host cut off when the stop went out: the home keeps its router up and sends the stop
    again until that host's heartbeat says it ended; a host unheard for longer than the
    run-lost timeout (gone long ago) is not waited for; the wait is bounded."""
    import types

    from launcher.__main__ import Launcher

    class FakeMonitor:
        def __init__(self, polls_until_ended):
            now = time.monotonic()
            self.stats = {"launcher/0": {"ended": False}, "launcher/b": {"ended": False}, "launcher/c": {"ended": True},
                          "launcher/gone": {"ended": False}, "replay/0": {}}
            self.seen_at = {"launcher/0": now, "launcher/b": now, "launcher/c": now, "launcher/gone": now - 500, "replay/0": now}
            self.polls, self.polls_until_ended = 0, polls_until_ended

        def poll(self):
            self.polls += 1
            if self.polls == self.polls_until_ended:
                self.stats["launcher/b"] = {"ended": True}

    sent, said = [], []
    bus = types.SimpleNamespace(keys=types.SimpleNamespace(control="tgs/x/control"),
                                send=lambda key, kind, **fields: sent.append((key, kind, fields)))
    home = types.SimpleNamespace(stops_run=True, stats_id="0", say=said.append, unconfirmed_hosts=[], interrupts=0,
                                 args=types.SimpleNamespace(hosts_stop_wait=10.0, run_lost_timeout=180.0))
    monitor = FakeMonitor(polls_until_ended=25)  # ~2.5 s of polls
    started = time.monotonic()
    beats = []
    Launcher.wait_for_joined_hosts(home, monitor, bus, lambda: beats.append(len(sent)))
    assert 2.0 < time.monotonic() - started < 5.0 and home.unconfirmed_hosts == []
    assert len(sent) >= 2 and all(s == ("tgs/x/control", "control", {"command": "stop"}) for s in sent)
    # This launcher's last beat again before each stop, and at once when it hears another host
    # end (the last: b's), so that host learns it was heard and lets its router go.
    assert sorted(set(beats)) == list(range(len(sent) + 1)) and beats[-1] == len(sent)
    assert "not yet confirmed by launcher/b" in said[0] and "every host has heard the run's stop" in said[-1]
    # Never confirmed: given up after --hosts-stop-wait, and named in the summary.
    home.args.hosts_stop_wait, said[:] = 1.0, []
    Launcher.wait_for_joined_hosts(home, FakeMonitor(polls_until_ended=-1), bus, lambda: None)
    assert home.unconfirmed_hosts == ["launcher/b"] and "gave up waiting for launcher/b" in said[-1]
    # Ctrl-C (once more, after the one that may have stopped the run) ends the wait at once.
    class Interrupted(FakeMonitor):
        def poll(self):
            super().poll()
            if self.polls == 3:
                home.interrupts += 1

    home.args.hosts_stop_wait = 30.0
    started = time.monotonic()
    Launcher.wait_for_joined_hosts(home, Interrupted(polls_until_ended=-1), bus, lambda: None)
    assert time.monotonic() - started < 2.0 and home.unconfirmed_hosts == ["launcher/b"] and "(Ctrl-C)" in said[-1]
    # A launcher that does not stop the run (actors only, joined) does not wait.
    actors_only = types.SimpleNamespace(**{**vars(home), "stops_run": False, "unconfirmed_hosts": []})
    started = time.monotonic()
    Launcher.wait_for_joined_hosts(actors_only, FakeMonitor(polls_until_ended=-1), bus, lambda: None)
    assert time.monotonic() - started < 0.5
    # A host that ended but still repeats its last beat has not read that it was heard (the beat
    # saying so can go with this router): the home's last beat again until that host is quiet.
    class StillRepeating(FakeMonitor):
        def poll(self):
            super().poll()
            self.stats["launcher/b"] = {"ended": True}
            if self.polls <= 6:  # it reads the confirmation after ~1 s and stops repeating
                self.seen_at["launcher/b"] = time.monotonic()

    home.args.hosts_stop_wait, beats[:] = 10.0, []
    started = time.monotonic()
    Launcher.wait_for_joined_hosts(home, StillRepeating(polls_until_ended=-1), bus, lambda: beats.append(time.monotonic()))
    assert 0.9 < time.monotonic() - started < 3.0 and home.unconfirmed_hosts == [] and len(beats) >= 4


def test_a_joined_launcher_keeps_its_router_up_until_the_home_confirms_it_heard_the_end(monkeypatch):
    """A joined host's last heartbeat can still be queued in its router when the router goes
    (the home then waited for it its whole --hosts-stop-wait): it sends the beat again every
    0.5 s until the home's heartbeat names it in ``heard_ended``, for a bounded time."""
    import types

    import launcher.__main__ as launcher_main
    from launcher.__main__ import Launcher

    class FakeMonitor:
        def __init__(self, polls_until_heard):
            self.stats = {"launcher/0": {"heard_ended": ["b"]}, "launcher/c": {}, "launcher/b": {"heard_ended": []}}
            self.polls, self.polls_until_heard = 0, polls_until_heard

        def poll(self):
            self.polls += 1
            if self.polls == self.polls_until_heard:
                self.stats["launcher/0"] = {"heard_ended": ["b", "c"]}

    said, beats = [], []
    joined = types.SimpleNamespace(stops_run=False, stats_id="c", say=said.append, interrupts=0)
    started = time.monotonic()
    monitor = FakeMonitor(polls_until_heard=30)  # ~1.5 s of polls: the home names c
    assert Launcher.wait_for_the_home_to_hear_the_end(joined, monitor, lambda: beats.append(time.monotonic()))
    assert 1.0 < time.monotonic() - started < 4.0 and len(beats) >= 2 and not said
    # Never confirmed (the home gone): given up after HOME_CONFIRM_WAIT_S, and said.
    monkeypatch.setattr(launcher_main, "HOME_CONFIRM_WAIT_S", 1.0)
    started = time.monotonic()
    assert not Launcher.wait_for_the_home_to_hear_the_end(joined, FakeMonitor(polls_until_heard=-1), lambda: None)
    assert 0.9 < time.monotonic() - started < 2.0 and "did not confirm" in said[-1]
    # The launcher that stops the run waits for nobody's confirmation.
    home = types.SimpleNamespace(**{**vars(joined), "stops_run": True})
    assert Launcher.wait_for_the_home_to_hear_the_end(home, FakeMonitor(polls_until_heard=-1), lambda: None)


def test_a_deaf_actor_is_restarted_and_deafness_needs_the_run_heard_all_along():
    """An actor that beats but has heard no flow for DEAF_S while this launcher heard replay
    the whole time is killed and restarted (after a router's restart one actor's session was
    never served again); one cut off with its launcher (a link down), one that just started,
    or one whose stats are old is not judged deaf."""
    from launcher.monitor import DEAF_S, Monitor

    supervisor, clock, spawned, lines = make_supervisor(hang_timeout=60, backoff_start=0)
    actor = supervisor.add("actor", "actor-0", ["actors"], "actor/actor-0")
    seen = {"actor/actor-0": clock.now}
    assert supervisor.check({"actor/actor-0"}, seen, deaf={}) is None and not actor.proc.killed
    first = actor.proc
    supervisor.check({"actor/actor-0"}, seen, deaf={"actor/actor-0": 31.0})
    assert first.killed and "deaf: heard nothing from replay for 31 s" in lines[-1]
    supervisor.check({"actor/actor-0"}, seen)
    assert spawned.count("actor-0") == 2 and supervisor.restarts[-1]["reason"].startswith("deaf")

    monitor = Monitor.__new__(Monitor)  # the rule alone, without a bus
    now = 5000.0
    monitor.stats = {"replay/0": {}, "actor/actor-0": {"flow_age_s": DEAF_S + 5}, "actor/actor-1": {"flow_age_s": 0.1},
                     "actor/actor-2": {"flow_age_s": None}, "actor/actor-3": {"flow_age_s": DEAF_S + 5}}
    monitor.seen_at = {"replay/0": now - 0.5, "actor/actor-0": now - 0.5, "actor/actor-1": now - 0.5,
                       "actor/actor-2": now - 0.5, "actor/actor-3": now - 30}
    monitor.heard_since = {"replay/0": now - 100}
    assert monitor.deaf_actors(now) == {"actor/actor-0": DEAF_S + 5}  # not 1 (hears), 2 (no flow yet), 3 (stale)
    monitor.heard_since["replay/0"] = now - 10  # the run heard again only lately (a cut just ended)
    assert monitor.deaf_actors(now) == {}
    monitor.heard_since["replay/0"], monitor.seen_at["replay/0"] = now - 100, now - 6  # the run unheard now
    assert monitor.deaf_actors(now) == {}


def test_a_restart_on_purpose_is_recorded_and_is_no_failure():
    supervisor, clock, spawned, lines = make_supervisor(max_failures=2, backoff_start=0)
    hub = supervisor.add("hub", "hub", ["launcher.hub"], None)
    for k in range(3):  # more than max_failures: none counts toward giving up
        first = hub.proc
        assert supervisor.restart("hub", "a fresh link")
        assert first.killed and hub.proc is not first and "hub restarted: a fresh link" in lines[-1]
        assert supervisor.check(set(), {}) is None
    assert spawned.count("hub") == 4 and [r["reason"] for r in supervisor.summary()] == ["a fresh link"] * 3
    hub.proc.code = 1  # dead: its own restart is due, not one on purpose
    assert not supervisor.restart("hub", "a fresh link")


def test_a_joined_host_relinks_its_router_when_the_run_stays_unheard():
    """--router-link: a fresh router link after RELINK_AFTER_S of the run unheard, again each
    RELINK_AFTER_S it stays so, counted anew for the next outage; never without a router of its own."""
    import types

    from launcher.__main__ import RELINK_AFTER_S, Launcher

    restarted = []
    launcher = types.SimpleNamespace(args=types.SimpleNamespace(router_link="tcp/198.18.2.1:7447"), _relinked_at=0.0,
                                     supervisor=types.SimpleNamespace(restart=lambda name, why: restarted.append((name, why))))
    reach = types.SimpleNamespace(unheard_for=lambda: unheard)
    for unheard in (10.0, RELINK_AFTER_S - 1, RELINK_AFTER_S + 1, RELINK_AFTER_S + 30, 2 * RELINK_AFTER_S + 2, 3.0,
                    RELINK_AFTER_S + 5):
        Launcher.relink_if_unheard(launcher, reach)
    assert [name for name, _ in restarted] == ["hub"] * 3 and "the run unheard for 46 s" in restarted[0][1]
    launcher.args.router_link, restarted[:] = None, []
    unheard = 10 * RELINK_AFTER_S
    Launcher.relink_if_unheard(launcher, reach)
    assert restarted == []


def test_an_idle_loop_sleeps_longer_the_longer_it_is_idle_and_short_again_after_work(monkeypatch):
    from common import service

    slept = []
    monkeypatch.setattr(service.time, "sleep", slept.append)
    idle = service.IdleWait(0.0005, 0.002)
    for _ in range(4):
        idle.idle()
    idle.busy()
    idle.idle()
    assert slept == [0.0005, 0.001, 0.002, 0.002, 0.0005]
    with pytest.raises(ValueError, match="0.003 and 0.001"):
        service.IdleWait(0.003, 0.001)
