"""The two-process smoke test: replay + learner in one process, an actor in another (and a
second actor that joins with no run flags, as one on another machine would)."""
import os
import subprocess
import sys

import msgpack

from common import wire
from common.bus import open_bus
from tests.helpers import ROOT, start, stop, tail, wait_for

TINY = ["--task", "stacking-2", "--reward", "overlap", "--min-replay", "200", "--publish-every", "10",
        "--total-steps", "100000", "--replay-capacity", "5000"]


def test_transitions_flow_learner_updates_actor_loads_newer_weights(tmp_path, port):
    endpoint = f"tcp/127.0.0.1:{port}"
    run = f"smoke{port}"
    server = start(["launcher.together", "replay", "learner", "--listen", endpoint, "--run", run,
                    "--run-dir", str(tmp_path), *TINY], str(tmp_path / "server.log"))
    actor = start(["actors", "--connect", endpoint, "--run", run, "--run-dir", str(tmp_path), "--index", "0",
                   "--no-episode-logs", *TINY], str(tmp_path / "actor.log"))
    # A second actor joins as one on another machine would: no run flags, it asks the bus.
    joiner = start(["actors", "--connect", endpoint, "--run", run, "--run-dir", str(tmp_path / "joiner"), "--index", "1",
                    "--no-episode-logs"], str(tmp_path / "joiner.log"))
    bus = open_bus(run, connect=[endpoint], timeout=60)
    stats = bus.subscribe(bus.keys.stats + "/**", "stats")
    seen = {}

    def observed(key, check):
        def probe():
            for _, m in stats.poll():
                seen[f"{m['role']}/{m['source']}"] = m["fields"]
            assert server.poll() is None, tail(str(tmp_path / "server.log"))
            assert actor.poll() is None, tail(str(tmp_path / "actor.log"))
            return key in seen and check(seen[key])
        return probe

    try:
        wait_for(observed("replay/0", lambda f: f["inserts"] >= 200), 90, what="transitions in replay")
        wait_for(observed("learner/0", lambda f: f["updates"] >= 20), 90, what="learner updates")
        wait_for(observed("actor/actor-0", lambda f: f["weight_version"] >= 2), 90, what="actor loading new weights")
        wait_for(observed("actor/actor-1", lambda f: f["steps"] >= 100), 90, what="the joining actor at work")
        assert "took the run's configuration from the bus" in (tmp_path / "joiner.log").read_text()
        # Who is alive, as `make status` answers it (a liveliness subscriber with history).
        alive, expected = bus.watch_alive(), {"replay/0", "learner/0", "actor/actor-0", "actor/actor-1"}
        wait_for(lambda: expected <= alive.poll(), 10, what=f"the tokens of {sorted(expected)}")
        assert seen["replay/0"]["dropped"] == {}  # its transitions fit the run's contract
        assert seen["replay/0"]["actors"] == 2
        # Malformed messages on the replay's key: dropped and counted, and ingest goes on.
        good = wire.encode("control", command="stop")  # valid, but not a transitions message
        for payload in (b"\x00garbage\xff", msgpack.packb({"v": 99, "kind": "transitions"}), good, good[:-3]):
            bus.put(bus.keys.transitions_of("actor-9"), payload)
        inserted = seen["replay/0"]["inserts"]
        wait_for(observed("replay/0", lambda f: sum(f["dropped"].values()) >= 4 and f["inserts"] > inserted + 100), 60,
                 what="the replay to count the bad messages and keep ingesting")
        assert set(seen["replay/0"]["dropped"]) >= {"garbage", "wrong_version", "unexpected_kind"}
        status = subprocess.run([sys.executable, "-m", "launcher.status", "--run", run, "--connect", endpoint, "--seconds", "1.5"],
                                capture_output=True, text=True, timeout=60, cwd=ROOT)
        assert status.returncode == 0, status.stderr
        for expected in ("alive (4)", "replay:", "learner:", "actor/actor-0:", "garbage"):
            assert expected in status.stdout, status.stdout
        # The containers' healthcheck: 0 for a service that holds its token, 2 for one that does not.
        for who, code in (("actor/actor-1", 0), ("actor/actor-7", 2)):
            health = subprocess.run([sys.executable, "-m", "launcher.status", "--run", run, "--connect", endpoint,
                                     "--seconds", "3", "--alive", who], capture_output=True, text=True, timeout=60, cwd=ROOT)
            assert health.returncode == code, (who, health.returncode, health.stderr)
    finally:
        bus.close()
        codes = stop(joiner), stop(actor), stop(server)
    assert codes == (0, 0, 0), (tail(str(tmp_path / "joiner.log")), tail(str(tmp_path / "actor.log")),
                                tail(str(tmp_path / "server.log")))
    assert os.listdir(tmp_path / "checkpoints")  # the learner checkpointed on stop
