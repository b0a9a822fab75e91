"""The service survives its own processes and hostile input: live runs with tiny budgets."""
import json
import os
import signal
import subprocess
import sys
import time

import msgpack
import pytest
import numpy as np

from bench.recovery import KILLED_IN_TURN, kill_and_wait, start_launcher, wait_for_first_epoch
from common import wire
from common.bus import Bus, open_bus
from common.checkpoint import newest_checkpoint
from recorder.episode_files import read_index
from tests.helpers import ROOT, TimeBudget, free_port, running_hub, stopped_on_failure, tail, wait_for


def finish(launcher, tmp_path, timeout):
    try:
        code = launcher.wait(timeout=timeout)
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait()
    log = tail(str(tmp_path / "launcher.out"), 40)
    assert code == 0, log
    return json.loads((tmp_path / "run" / "summary.json").read_text()), log


@pytest.mark.live
def test_every_role_sigkilled_mid_run_comes_back_and_the_run_completes(tmp_path, port):
    budget = TimeBudget(540)  # every wait below takes from it: under the per-test timeout, with the reason
    run_dir = str(tmp_path / "run")
    launcher = start_launcher(run_dir, port, [
        # A budget that outlasts the nine kills and their recoveries (~2,500 steps/s between
        # them), in epochs (~16 s) longer than the evaluator's restart (~8 s): no boundary
        # passes unseen while it is away (at 10,000-step epochs one did, in CI).
        "--task", "stacking-2", "--total-steps", "360000", "--epoch-steps", "40000", "--test-steps", "200",
        "--min-replay", "300", "--replay-snapshot-every", "2", "--checkpoint-every", "100", "--hang-timeout", "15",
    ], str(tmp_path / "launcher.out"))  # the default episode-log cache: what users run
    bus = open_bus("run", connect=[f"tcp/127.0.0.1:{port}"], timeout=60)
    actor_0 = bus.subscribe(bus.keys.stats_of("actor", "actor-0"), "stats", capacity=4096)
    beats = []  # actor-0's finished episodes, heartbeat by heartbeat (a restart counts from 0 again)
    back = {}
    with stopped_on_failure(launcher):
        try:
            wait_for_first_epoch(launcher, run_dir, budget.left(180))
            for role in KILLED_IN_TURN:  # learner, replay, evaluator, recorder+actor-0, hub, recorder+hub
                back[role] = kill_and_wait(launcher, role, bus, port, timeout=budget.left(90))
                beats += [m["fields"]["episodes"] for _, m in actor_0.poll()]
                time.sleep(1.0)
            # Frozen, not dead: found hung (no stats, then no token) and replaced.
            back["actor-1 (SIGSTOP)"] = kill_and_wait(launcher, "actor-1", bus, port, how=signal.SIGSTOP,
                                                      timeout=budget.left(90))
        finally:
            bus.close()
        summary, log = finish(launcher, tmp_path, budget.left(300))
    restarted = {r["name"] for r in summary["restarts"]}
    assert restarted == {"learner", "replay", "evaluator", "recorder", "actor-0", "hub", "actor-1"}, summary["restarts"]
    reasons = {r["name"]: r["reason"] for r in summary["restarts"]}
    assert reasons.pop("actor-1").startswith("hung: no"), summary["restarts"]
    assert all("killed by signal 9" in reason for reason in reasons.values()), reasons
    assert summary["epochs"] == list(range(1, 10)) and summary["skipped_epochs"] == [], summary["epochs"]
    assert summary["failed"] is None and summary["env_steps"] >= 360000
    assert "restarts:       9" in log
    run = tmp_path / "run"
    assert (run / "best.pt").exists() and (run / "replay-snapshot.npz").exists() and newest_checkpoint(str(run / "checkpoints"))
    assert "restored" in (run / "logs" / "replay.log").read_text()  # the restarted replay took its snapshot back
    assert "resumed from" in (run / "logs" / "learner.log").read_text()
    assert max(back.values()) < 60, back
    assert back["actor-1 (SIGSTOP)"] > 15  # not before the hang timeout
    # No finished episode is missing from the logs, through the recorder's own downtime and the
    # hub's, at the default cache: per source process, episode numbers run 0, 1, 2, ... without
    # a gap and without a repeat. (Once, before the recorder watched for gaps, the restarted
    # actor-0 lost 175 episodes: the hub died while the restarted recorder's history replies
    # were under way, and Zenoh never asked again; docs/RELIABILITY.md.)
    by_process = {}
    for entry in read_index(os.path.join(run_dir, "episodes", "index.jsonl")):
        by_process.setdefault((entry["source"], entry["source_start"]), []).append(entry["episode"])
    assert len(by_process) >= 5  # actor-0 twice, actor-1 twice, the evaluator twice
    for process, episodes in by_process.items():
        assert sorted(episodes) == list(range(len(episodes))), (process, sorted(set(range(max(episodes) + 1)) - set(episodes)))
    # ... and none is missing at the end of the actor-0 that died while the recorder was down:
    # its last heartbeat's count is all there (they came from its successor's spool).
    killed = next((i for i in range(1, len(beats)) if beats[i] < beats[i - 1]), None)
    assert killed is not None, beats
    first_actor_0 = min(start for source, start in by_process if source == "actor-0")
    assert len(by_process[("actor-0", first_actor_0)]) >= beats[killed - 1], (beats[killed - 1], len(by_process[("actor-0", first_actor_0)]))
    # ... nor at the end of any actor's last process: the index holds at least what its last
    # heartbeat counted (a recorder that never came back after the last kill would fail here).
    for source in ("actor-0", "actor-1"):
        last = max(start for s, start in by_process if s == source)
        counted = summary["final_stats"][f"actor/{source}"]["episodes"]
        assert len(by_process[(source, last)]) >= counted > 0, (source, len(by_process[(source, last)]), counted)
    recorder = summary["final_stats"].get("recorder/0", {})
    assert recorder.get("episodes_lost") == 0, recorder


ACTOR_STATS = dict(steps=1, episodes=1, weight_version=1, weight_load_latency_ms=None, epsilon=0.5, throttled_s=0.0, flow_age_s=None,
                   dropped={})
LEARNER_STATS = dict(updates=10**6, version=10**6, incarnation=1, loss=0.0, q_mean=0.0, updates_per_s=100.0, device="cpu",
                     wait_s=0.0, dropped={})


def hostile_messages(run_bus: Bus, rng) -> list[tuple[str, bytes]]:
    """Malformed and hostile payloads for every key of a run (none is a valid stop)."""
    k = run_bus.keys
    good_tensors = {"body.0.weight": np.zeros((64, 512), np.float32)}
    frames = np.zeros((3, 16, 16), np.uint8)
    chunk = dict(source="actor-0", contract="frames16x16-a3-gamma0.95-n3-roverlap", episode=0, chunk=0, frame_start=0, frames=frames,
                 goal=frames[0], obs_index=np.array([0, 1], np.int32), next_index=np.array([1, 2], np.int32),
                 actions=np.array([1, 2], np.uint8), rewards=np.array([0.5, 1.0], np.float32),
                 discounts=np.array([0.9, 0.0], np.float32), last=True, hindsight_goals=np.zeros((0, 16, 16), np.uint8),
                 goal_ref=np.array([-1, -1], np.int32), priorities=np.array([-1, -1], np.float32))
    episode_fields = {"return": 1.0, "length": 2, "success": False, "OR": 0.1, "reason": "x", "target": "t", "epsilon": 0.1,
                      "weight_version": 1}
    log = dict(role="actor", source="actor-0", episode=5, fields=episode_fields, frames=np.zeros((3, 64, 64), np.uint8),
               goal=np.zeros((64, 64), np.uint8), frame_scale=1, actions=np.array([1, 2], np.uint8), rewards=np.zeros(2, np.float32),
               q=np.zeros((2, 3), np.float32), step_times=np.arange(3, dtype=np.int64))
    ghost = f"ghost-{rng.integers(1e9)}"
    forged_log = dict(log, source="evaluator", fields=dict(episode_fields, target="forged"))
    evaluation = dict(epoch=1, env_steps=10, SR=0.5, SR_paper=0.5, OR=0.1, episodes=3, weight_version=2, best_epoch=1, best_SR=0.5, best_OR=0.1)
    well_formed = [
        (k.transitions_of("actor-0"), wire.encode("transitions", **dict(chunk, rewards=np.array([np.nan, np.inf], np.float32)))),
        (k.transitions_of("actor-0"), wire.encode("transitions", **dict(chunk, actions=np.array([9, 200], np.uint8)))),
        (k.transitions_of("actor-0"), wire.encode("transitions", **dict(chunk, discounts=np.array([5.0, -1.0], np.float32)))),
        (k.transitions_of("actor-0"), wire.encode("transitions", **dict(chunk, contract="frames16x16-a3-gamma0.5-n1"))),
        (k.transitions_of("actor-0"), wire.encode("transitions", **dict(chunk, frames=np.zeros((3, 32, 32), np.uint8), goal=np.zeros((32, 32), np.uint8)))),
        (k.transitions_of("x" * 5000), wire.encode("transitions", **dict(chunk, source="x" * 5000))),
        (k.transitions_of(ghost), wire.encode("transitions", **dict(chunk, source=ghost, last=False))),
        (k.weights, wire.encode("weights", incarnation=1, version=10**9, updates=0, arch="mlp-evil", checksum="0", sent_at=0.0,
                                tensors=good_tensors)),
        (k.flow, wire.encode("flow", inserts=-5, env_steps=-1, credit=-10, actors=0)),
        (k.priorities, wire.encode("priorities", ids=np.array([0, 1]), priorities=np.array([np.nan, -3.0], np.float32))),
        (k.priorities, wire.encode("priorities", ids=np.array([0, 1, 2]), priorities=np.array([1.0], np.float32))),
        # well formed, for transitions that were never stored: skipped and counted as stale
        (k.priorities, wire.encode("priorities", ids=np.array([10**12, -7]), priorities=np.array([1e30, 2.0], np.float32))),
        (k.episode_logs + "/actor/actor-0", wire.encode("episode_log", **dict(log, actions=np.array([7, 250], np.uint8)))),
        (k.episode_logs + "/actor/actor-0", wire.encode("episode_log", **dict(log, frames=np.zeros((3, 8, 8), np.uint8)))),
        (k.episode_logs + "/actor/actor-0", wire.encode("episode_log", **dict(log, frame_scale=3))),  # does not divide 64
        (k.episode_logs + "/actor/evil", wire.encode("episode_log", **dict(log, source="../../../tmp/evil"))),
        (k.episodes + "/actor/actor-0", msgpack.packb({"v": wire.SCHEMA_VERSION, "kind": "episode", "role": "actor", "source": "a",
                                                        "episode": 1, "fields": {"success": "yes"}})),
        (k.evaluation, msgpack.packb({"v": wire.SCHEMA_VERSION, "kind": "evaluation", "fields": {"epoch": 1}})),
        (k.evaluation, msgpack.packb({"v": wire.SCHEMA_VERSION, "kind": "evaluation", "fields": dict(evaluation, SR="high")})),
        (k.stats_of("replay", "0"), wire.encode("stats", role="replay", source="0", fields={"env_steps": "many", "size": [1]})),
        (k.stats_of("evil", "x"), wire.encode("stats", role="actor", source="evil", fields={"epsilon": {"a": 1}})),
        # Forged senders: a payload that names another sender than its key is dropped and counted
        # (sender_mismatch); the same payload under its own sender's key is the positive control,
        # and arrives (checked in the summary and the episode index).
        (k.stats_of("actor", "intruder-2"), wire.encode("stats", role="learner", source="forged", fields=LEARNER_STATS)),
        (k.stats_of("actor", "intruder-2"), wire.encode("stats", role="actor", source="intruder-2", fields=ACTOR_STATS)),
        (k.episode_logs_of("actor", "actor-0"), wire.encode("episode_log", **forged_log)),
        (k.episode_logs_of("actor", "actor-0"), wire.encode("episode_log", **dict(forged_log, role="evaluator"))),
        (k.episode_logs_of("actor", "intruder-1"), wire.encode("episode_log", **dict(forged_log, source="intruder-1"))),
        (k.transitions_of("intruder-3"), wire.encode("transitions", **dict(chunk, source="actor-0", episode=10**6, last=False))),
        (k.control, wire.encode("stats", role="x", source="y", fields={})),
        (k.control, msgpack.packb({"v": wire.SCHEMA_VERSION, "kind": "control", "command": "explode"})),
    ]
    out = []
    keys = [k.transitions_of("actor-0"), k.priorities, k.weights, k.flow, k.episode_logs + "/actor/actor-0", k.episodes + "/actor/actor-0", k.evaluation,
            k.stats_of("learner", "0"), k.stats_of("launcher", "0"), k.episode_logs + "/evaluator/evaluator", k.control]
    for key, payload in well_formed:
        out.append((key, payload))
        out.append((key, payload[: len(payload) // 2]))  # truncated
        flipped = bytearray(payload)
        flipped[int(rng.integers(len(flipped)))] ^= 0xFF
        out.append((key, bytes(flipped)))  # bit-flipped
    for key in keys:
        out.append((key, rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8).tobytes()))  # random bytes
        out.append((key, msgpack.packb({"v": wire.SCHEMA_VERSION, "kind": "transitions", "source": 1})))  # wrong shape
    return out


@pytest.mark.live
def test_hostile_messages_on_every_key_are_dropped_and_counted_and_the_run_completes(tmp_path, port):
    budget = TimeBudget(540)
    run_dir = str(tmp_path / "run")
    launcher = start_launcher(run_dir, port, [
        "--task", "stacking-2", "--total-steps", "16000", "--epoch-steps", "4000", "--test-steps", "200", "--min-replay", "300",
        "--prioritized", "true",  # so that the priorities key has a listener that acts on it
    ], str(tmp_path / "launcher.out"))
    bus = open_bus("run", connect=[f"tcp/127.0.0.1:{port}"], timeout=60)
    rng = np.random.default_rng(0)
    sent = 0
    everyone = {"replay/0", "learner/0", "evaluator/0", "recorder/0", "actor/actor-0", "actor/actor-1"}
    with stopped_on_failure(launcher):
        try:
            wait_for_first_epoch(launcher, run_dir, budget.left(180))
            # Who is alive, as `make status` answers it: a liveliness subscriber with history.
            alive = bus.watch_alive()
            wait_for(lambda: everyone <= alive.poll(), budget.left(30), what=f"every token of {sorted(everyone)}")
            launcher_beats = bus.subscribe(bus.keys.stats_of("launcher", "0"), "stats", drop_oldest=True)
            # Liveliness too: tokens of made-up services come and go (the launcher watches alive/**).
            ghosts = [bus.declare_alive("actor", f"ghost-{i}") for i in range(200)]
            for _ in range(70):
                for key, payload in hostile_messages(bus, rng):
                    bus.put(key, payload)
                    sent += 1
            for _ in range(50):  # garbage sample requests and weight queries
                for reply in bus.request(bus.keys.sample, rng.integers(0, 256, 40, dtype=np.uint8).tobytes(), timeout=2.0):
                    pass
            bus.undeclare(*ghosts)
            assert everyone <= alive.poll(), f"tokens gone in the flood: {sorted(everyone - alive.alive)}"
            # The launcher's own loop was not frozen by the flood (it once was, in a put inside
            # its own subscription's callback): its heartbeat still comes, fresh, after it.
            for _ in launcher_beats.poll():
                pass
            assert launcher_beats.wait(budget.left(15)) is not None, "the launcher's heartbeat stopped after the flood"
        finally:
            bus.close()
        summary, _ = finish(launcher, tmp_path, budget.left(300))
    assert summary["token_losses"] == [], summary["token_losses"]  # the launcher saw every token throughout
    assert summary["restarts"] == [], summary["restarts"]  # nothing died
    assert summary["epochs"][-1] == 4 and summary["failed"] is None
    dropped = summary["dropped"]
    assert sent > 5000
    for role in ("replay/0", "recorder/0", "launcher/0", "actor/actor-0", "evaluator/0"):
        assert sum(dropped.get(role, {}).values()) > 0, (role, dropped)
    for reason in ("not_finite", "bad_action", "bad_discount", "wrong_contract", "wrong_shape", "bad_name"):
        assert dropped["replay/0"].get(reason), (reason, dropped["replay/0"])
    assert dropped["actor/actor-0"].get("bad_weights") or dropped["actor/actor-0"].get("bad_value")
    # Forged senders were dropped where they were aimed, and the same payloads under their own
    # sender's keys arrived: stats by the key (no learner/forged), episodes under the key's source.
    for role in ("replay/0", "recorder/0", "launcher/0"):
        assert dropped[role].get("sender_mismatch"), (role, dropped[role])
    assert "actor/intruder-2" in summary["final_stats"] and "learner/forged" not in summary["final_stats"]
    assert summary["final_stats"]["learner/0"]["updates"] < 10**6
    entries = read_index(os.path.join(run_dir, "episodes", "index.jsonl"))
    assert any(e["source"] == "intruder-1" and e["target"] == "forged" for e in entries)
    assert not any(e["target"] == "forged" and e["source"] != "intruder-1" for e in entries)
    assert {e["role"] for e in entries if e["source"].startswith("evaluator")} == {"evaluator"}
    # the learner's priority updates arrived and applied; the made-up ones were skipped
    replay = summary["final_stats"]["replay/0"]
    assert replay["priority_updates"] > 1000 and replay["stale_priority_updates"] > 0, replay


@pytest.mark.live
def test_an_unreachable_router_is_reported_by_name_and_the_launcher_gives_up(tmp_path):
    nobody = f"tcp/127.0.0.1:{free_port()}"
    started = time.monotonic()
    result = subprocess.run([sys.executable, "-m", "launcher", "--connect", nobody, "--connect-timeout", "4",
                             "--run-dir", str(tmp_path / "run")], capture_output=True, text=True, cwd=ROOT, timeout=120,
                            env=dict(os.environ, HOME=str(tmp_path)))
    assert result.returncode != 0 and f"cannot reach the router at {nobody}" in result.stderr, result.stderr[-2000:]
    assert time.monotonic() - started < 60
    # A service on its own keeps retrying, and says so within seconds.
    log = tmp_path / "replay.log"
    from tests.helpers import start, stop

    replay = start(["replay", "--connect", nobody, "--run", "lonely", "--run-dir", str(tmp_path / "lonely")], str(log))
    try:
        wait_for(lambda: f"cannot reach the router at {nobody}" in log.read_text(), 30, what="the replay's warning")
        assert replay.poll() is None
    finally:
        assert stop(replay) == 0, tail(str(log))


def test_cached_messages_put_while_the_hub_was_down_are_recovered_after_it_is_back(tmp_path):
    """The episode logs' path (``send_cached`` and a subscriber with history): what a source put
    while the hub was dead reaches the subscriber once the hub is back, from the source's cache
    (Zenoh's miss detection: the next message or heartbeat shows the gap, recovery asks)."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"

    def hub():
        return subprocess.Popen([sys.executable, "-m", "launcher.hub", "--listen", endpoint], cwd=ROOT,
                                stdout=open(tmp_path / "hub.log", "ab"), stderr=subprocess.STDOUT)

    first = hub()
    source = sink = None
    processes = [first]
    try:
        source, sink = (open_bus("cached", connect=[endpoint], timeout=30) for _ in range(2))
        key = source.keys.prefix + "/test/cached"
        inbox = sink.subscribe(key, "flow", history=100)
        got: set[int] = set()

        def put(numbers):
            for i in numbers:
                source.send_cached(key, "flow", 200, inserts=i, env_steps=i, credit=1, actors=1)

        def collect(want: set[int], seconds: float) -> None:
            deadline = time.monotonic() + seconds
            while not want <= got and time.monotonic() < deadline:
                got.update(m["inserts"] for _, m in inbox.poll())
                time.sleep(0.05)

        put(range(10))
        collect(set(range(10)), 20)
        assert got == set(range(10))  # the positive control: live delivery
        first.kill()
        first.wait()
        put(range(10, 30))  # nobody routes these now
        second = hub()
        processes.append(second)
        wait_for(lambda: source.connected() and sink.connected(), 60, what="both sessions back on the new hub")
        put(range(30, 35))
        collect(set(range(35)), 30)
        assert got == set(range(35)), sorted(set(range(35)) - got)
        assert sink.dropped.get("missed", 0) == 0
    finally:
        for bus in (source, sink):
            if bus is not None:
                bus.close()
        for proc in processes:
            if proc.poll() is None:
                proc.terminate()
                proc.wait(timeout=30)


def test_a_subscriber_asking_a_cache_for_a_range_gets_exactly_that_range(tmp_path):
    """``Inbox.ask_cached`` (the recorder's answer to a gap Zenoh's recovery left open): the
    cached messages numbered first..last of that key's publisher, not the rest of its cache
    nor another key's, and live messages still arrive once."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with running_hub(tmp_path, endpoint):
        source, sink = (open_bus("again", connect=[endpoint], timeout=30) for _ in range(2))
        try:
            key, other = source.keys.prefix + "/test/cached/a", source.keys.prefix + "/test/cached/b"
            inbox = sink.subscribe(source.keys.prefix + "/test/cached/*", "flow", history=100)
            got: list[tuple[str, int]] = []

            def collect(count: int, seconds: float) -> None:
                deadline = time.monotonic() + seconds
                while len(got) < count and time.monotonic() < deadline:
                    got.extend((k.rsplit("/", 1)[1], m["inserts"]) for k, m in inbox.poll())
                    time.sleep(0.05)

            for i in range(10):
                source.send_cached(key, "flow", 200, inserts=i, env_steps=i, credit=1, actors=1)
                source.send_cached(other, "flow", 200, inserts=100 + i, env_steps=i, credit=1, actors=1)
            collect(20, 20)
            assert sorted(n for k, n in got if k == "a") == list(range(10)) and len(got) == 20  # live delivery first
            inbox.ask_cached(source.keys.prefix + "/test/cached/a", 3, 6)
            collect(24, 20)
            assert got[20:] == [("a", 3), ("a", 4), ("a", 5), ("a", 6)], got[20:]  # that range of that key, in order
            source.send_cached(key, "flow", 200, inserts=10, env_steps=10, credit=1, actors=1)
            collect(25, 20)
            time.sleep(0.5)
            got.extend((k.rsplit("/", 1)[1], m["inserts"]) for k, m in inbox.poll())
            assert got[24:] == [("a", 10)], got[24:]  # one live message, once
            with pytest.raises(ValueError, match="first=5, last=2"):
                inbox.ask_cached(key, 5, 2)
        finally:
            source.close()
            sink.close()
