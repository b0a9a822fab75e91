"""The mesh test: one run over three network hosts joined by a mesh of Zenoh routers (`make mesh-test`).

    python tests/mesh/run.py [--secure]

Three network namespaces stand for three hosts, made here and removed at the end (also when a
check fails), joined by veth pairs whose addresses are assigned only inside them, from
198.18.0.0/15 (the range set aside for network test beds; nothing is routed out):

    host A  198.18.1.1 --- 198.18.1.2  host B      A: the run's home: its router (hub) on
            198.18.2.1 --- 198.18.2.2  host C         tcp/0.0.0.0:7447, replay, learner,
                                                      evaluator, recorder
    B and C: a launcher each with two actors (actor-0, actor-1 on B; actor-2, actor-3 on C) and
    a router of their own linked to A's (`--router-link`); their actors attach to it.

Once the first test epoch is in, B's link is taken down for 30 s and brought back; at the same
moment C's router process is SIGKILLed (its launcher's supervisor restarts it) and C's link is
capped at 10 Mbit/s (`tc ... tbf`, a 4 KB burst: this kernel has no netem) for the same 30 s.
Once the fourth test epoch is in, C's link is cut again, through the run's end: the run's stop
goes out while C cannot hear it, so A's launcher must keep its router up and send the stop
again; C's link comes back once A's launcher says it is waiting for C.

Checks: the run ends by itself with exit 0 on every host (C included: it hears the stop
late); B's launcher saw the run unheard through its cut (summary.json `run_unreachable`); C's last
outage, the cut at the end, was ended by the stop A sent again; each of B's and C's actors
plays with weights broadcast after the cut and the restart (the weights cross the mesh again) and
their episodes reach A's recorder; no episode of any actor is missing from A's episode index
(those made while a host was cut off come from the actors' caches; C's last episodes, made
after the run's recorder stopped, never reach it); C's summary shows the hub's restart; A
heard every host say it ended (`hosts_not_confirming_the_stop` empty) and B and C read that
it did. Needs root (namespaces); fails under TGS_CI without it.

With ``--secure`` the same over the secure profile: TLS links only, A's router as the main
router, B's and C's as its edge routers (credentials of their own, each host's actors' identities
behind its own router).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, ROOT)
from tests.helpers import stop, tail, wait_for  # noqa: E402  (after the path is set)

STARTED = time.monotonic()
# What A's launcher says while it keeps its router up for a host that has not heard the stop
# (launcher/__main__.py, Launcher.wait_for_joined_hosts).
WAITING_FOR_HOSTS = "the run's stop is not yet confirmed by"
CUT_S = 30
# 400k steps (~2-3 min on 2 cores): the cut and the router restart, both at the first test
# epoch (80k), and the recoveries (up to a minute) end well before the run does, also on a fast
# machine: in CI a 200k-step run went on at ~5,500 steps/s once the cut was over and ended ~20 s
# later, before the checks of the recovery were through.
RUN = ["--task", "stacking-2", "--total-steps", "400000", "--epoch-steps", "80000", "--test-steps", "300",
       "--min-replay", "500", "--final-test-episodes", "20"]


def say(text: str) -> None:
    print(f"[mesh-test {time.monotonic() - STARTED:5.0f} s {time.strftime('%H:%M:%S')}] {text}", flush=True)


class Skip(Exception):
    pass


def sh(*argv, check: bool = True) -> subprocess.CompletedProcess:
    result = subprocess.run(argv, capture_output=True, text=True, timeout=60)
    if check and result.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)}: exit {result.returncode}: {result.stderr.strip()}")
    return result


class Hosts:
    """The namespaces and the veth pairs between them, removed by ``close``."""

    def __init__(self, tag: str):
        self.names = {h: f"tgs-{h}-{tag}" for h in "abc"}
        self.links = {}  # host -> (A's end, the host's end)
        self.made: list[str] = []

    def make(self) -> None:
        for name in self.names.values():
            sh("ip", "netns", "add", name)
            self.made.append(name)
            sh("ip", "-n", name, "link", "set", "lo", "up")
        for k, host in ((1, "b"), (2, "c")):
            near, far = f"tg{host}a{os.getpid() % 100000}", f"tg{host}{os.getpid() % 100000}"
            sh("ip", "link", "add", near, "netns", self.names["a"], "type", "veth", "peer", "name", far,
               "netns", self.names[host])
            sh("ip", "-n", self.names["a"], "addr", "add", f"198.18.{k}.1/30", "dev", near)
            sh("ip", "-n", self.names[host], "addr", "add", f"198.18.{k}.2/30", "dev", far)
            sh("ip", "-n", self.names["a"], "link", "set", near, "up")
            sh("ip", "-n", self.names[host], "link", "set", far, "up")
            self.links[host] = (near, far)

    def _ends(self, host: str):
        """(namespace, device) of both ends of A's link to ``host``."""
        return (self.names["a"], self.links[host][0]), (self.names[host], self.links[host][1])

    def cap(self, host: str, rate: str) -> None:
        for ns, dev in self._ends(host):
            sh("ip", "netns", "exec", ns, "tc", "qdisc", "add", "dev", dev, "root", "tbf", "rate", rate,
               "burst", "32kbit", "latency", "50ms")

    def uncap(self, host: str) -> None:
        for ns, dev in self._ends(host):
            sh("ip", "netns", "exec", ns, "tc", "qdisc", "del", "dev", dev, "root")

    def link(self, host: str, up: bool) -> None:
        sh("ip", "-n", self.names[host], "link", "set", self.links[host][1], "up" if up else "down")

    def start(self, host: str, argv: list[str], log_path: str) -> subprocess.Popen:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        with open(log_path, "ab") as log:
            return subprocess.Popen(["ip", "netns", "exec", self.names[host], sys.executable, "-m", *argv],
                                    cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, env=env)

    def close(self) -> None:
        for name in reversed(self.made):  # deleting a namespace deletes its veth ends too
            sh("ip", "netns", "del", name, check=False)


def episodes_by_source(run_dir: str) -> dict[str, list[dict]]:
    from recorder.episode_files import read_index

    found: dict[str, list[dict]] = {}
    path = os.path.join(run_dir, "episodes", "index.jsonl")
    for entry in read_index(path) if os.path.exists(path) else []:
        found.setdefault(entry["source"], []).append(entry)
    return found


def newest_weights(by_source: dict[str, list[dict]], sources) -> int:
    return max((e["weight_version"] for s in sources for e in by_source.get(s, [])), default=-1)


def test_epochs(run_dir: str) -> int:
    path = os.path.join(run_dir, "evaluations.jsonl")
    return sum(1 for line in open(path) if line.strip()) if os.path.exists(path) else 0


def wait_until(predicate, timeout: float, what: str, procs) -> None:
    """``wait_for``, failing at once when a host's launcher has exited meanwhile."""
    def done():
        if predicate():
            return True
        for name, proc in procs.items():
            if proc.poll() is not None:
                raise AssertionError(f"{name}'s launcher exited ({proc.returncode}) while waiting for {what}")
        return False

    wait_for(done, timeout, interval=1.0, what=what)


def secure_flags(work: str) -> dict[str, list[str]]:
    """--secure: the run's secure profile, made here, with an edge router for B and for C; each
    host's launcher flags for it (A's router reached at its two addresses)."""
    from launcher.security import generate

    secrets = os.path.join(work, "secrets")
    generate(secrets, "mesh", hosts=["198.18.1.1", "198.18.2.1"], connect="tls/198.18.1.1:7447", listen="tls/0.0.0.0:7447",
             edges={"b": ["actor-0", "actor-1"], "c": ["actor-2", "actor-3"]})
    return {"a": ["--secure", "--secrets", secrets],
            **{h: ["--secure", "--secrets", os.path.join(secrets, f"edge-{h}")] for h in "bc"}}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--secure", action="store_true",
                        help="the secure profile: TLS links, B's and C's routers as its edge routers")
    args = parser.parse_args()
    scheme = "tls" if args.secure else "tcp"
    if os.geteuid() != 0 or shutil.which("ip") is None or shutil.which("tc") is None:
        why = "needs root and the ip and tc tools (network namespaces)"
        if os.environ.get("TGS_CI"):
            say(f"FAILED under TGS_CI, which needs the mesh test to run: {why}")
            return 1
        say(f"SKIPPED: {why}")
        return 0
    work = tempfile.mkdtemp(prefix="tgs-mesh-")
    hosts = Hosts(str(os.getpid()))
    procs: dict[str, subprocess.Popen] = {}
    logs = {h: os.path.join(work, f"launcher-{h}.log") for h in "abc"}
    dirs = {h: os.path.join(work, h) for h in "abc"}
    try:
        hosts.make()
        say(f"namespaces {', '.join(hosts.names.values())}; B at 198.18.1.2, C at 198.18.2.2; files in {work}")
        flags = secure_flags(work) if args.secure else {h: [] for h in "abc"}
        procs["a"] = hosts.start("a", ["launcher", "--listen", f"{scheme}/0.0.0.0:7447", "--run", "mesh", "--run-dir", dirs["a"],
                                       "--roles", "replay,learner,evaluator,recorder", "--actors", "4",
                                       # room for C's link to come back and its router to relink
                                       "--hosts-stop-wait", "90", *flags["a"], *RUN], logs["a"])
        for host, first, k in (("b", 0, 1), ("c", 2, 2)):
            procs[host] = hosts.start(host, ["launcher", "--roles", "actor", "--actors", "2", "--first-actor", str(first),
                                             "--run", "mesh", "--run-dir", dirs[host],
                                             "--router-link", f"{scheme}/198.18.{k}.1:7447", *flags[host]], logs[host])

        def sources_seen(*sources):
            return lambda: all(episodes_by_source(dirs["a"]).get(s) for s in sources)

        wait_until(sources_seen("actor-0", "actor-1", "actor-2", "actor-3"), 300,
                   "episodes of all four actors (two hosts) in A's recorder", procs)
        wait_until(lambda: os.path.exists(os.path.join(dirs["a"], "evaluations.jsonl")), 400, "the first test epoch", procs)
        import psutil

        hub = next(p for p in psutil.Process(procs["c"].pid).children() if "launcher.hub" in " ".join(p.cmdline()))
        hosts.link("b", up=False)
        hub.kill()
        hosts.cap("c", "10mbit")
        say(f"all four actors' episodes reach A; the first test epoch is in: B's link cut for {CUT_S} s, "
            f"C's router (pid {hub.pid}) SIGKILLed and its link capped at 10 Mbit/s")
        time.sleep(CUT_S)
        hosts.link("b", up=True)
        hosts.uncap("c")
        at_rejoin = newest_weights(episodes_by_source(dirs["a"]), ["actor-0", "actor-1", "actor-2", "actor-3"])
        say(f"B's link is back, C's no longer capped (the learner's weights were at version >= {at_rejoin}); "
            "waiting for each of B's and C's actors to play with newer weights")
        # Each actor, not only one per host: one of C's once never heard replay's flow again
        # after its router's restart (a subscription the new router never served) and waited
        # for credit through the run's end, its heartbeat and token fine.
        for host, actor in (("B", "actor-0"), ("B", "actor-1"), ("C", "actor-2"), ("C", "actor-3")):
            wait_until(lambda: newest_weights(episodes_by_source(dirs["a"]), [actor]) > at_rejoin, 240,
                       f"an episode of {host}'s {actor} with weights sent after the cut and the restart", procs)
        say("B's and C's actors are back, with new weights; waiting for the fourth test epoch")
        wait_until(lambda: test_epochs(dirs["a"]) >= 4, 400, "the fourth test epoch", procs)
        hosts.link("c", up=False)
        say("the fourth test epoch is in: C's link cut through the run's end, until A's launcher waits for C")
        wait_until(lambda: WAITING_FOR_HOSTS in open(logs["a"], errors="replace").read(), 400,
                   "A's launcher keeping its router up for C at the run's end",
                   {h: procs[h] for h in "ac"})  # B ends as the stop goes out
        hosts.link("c", up=True)
        say("A's launcher is waiting for C to hear the run's stop: C's link is back; waiting for the run's end")
        deadline = time.monotonic() + 600
        while any(p.poll() is None for p in procs.values()) and time.monotonic() < deadline:
            time.sleep(1.0)
        codes = {h: p.poll() for h, p in procs.items()}
        assert codes == {"a": 0, "b": 0, "c": 0}, f"exit codes {codes}"
        summaries = {h: json.load(open(os.path.join(dirs[h], "summary.json"))) for h in "abc"}
        final, failed = summaries["a"]["final_evaluation"], summaries["a"]["failed"]
        assert final and final["epoch"] == 5 and failed is None, f"A's final evaluation {final}, failed {failed}"
        # Each host saw the run unheard for a while: B through its cut, C while its router came
        # back (and at times on its capped link); each outage ended.
        outages, c_outages = summaries["b"]["run_unreachable"], summaries["c"]["run_unreachable"]
        # B saw its cut as one outage of about its length, and every outage ended. (B was also
        # unheard ~21 s while C's link was dead in some runs, with or without DROP for the
        # latest-value keys: docs/RELIABILITY.md; shorter than a cut, so not counted as one:
        # printed, not asserted away, since the product does not yet prevent it.)
        cuts = [o for o in outages if CUT_S - 5 <= o["seconds"] <= CUT_S + 20]
        assert len(cuts) == 1 and not any(o.get("ongoing") for o in outages), f"B's outages as B saw them: {outages}"
        # C's: its last, from the cut at the run's end, ended by the stop A sent again. (Before
        # it, its router's restart and the 10 Mbit/s cap, below what two actors and the weights
        # need, left the run unheard there for 6-34 s: not bounded here.)
        assert c_outages and c_outages[-1].get("ended_by") == "stop" and not any(o.get("ongoing") for o in c_outages), \
            f"C's outages as C saw them: {c_outages}"
        # Its router once, killed; besides, an actor whose session the restarted router no longer
        # served is restarted, as deaf (it beats but hears nothing: launcher/monitor.py
        # deaf_actors) or as hung (not even its heartbeat reached its own launcher: seen once),
        # and the router again for a fresh link when the run stays unheard (launcher
        # RELINK_AFTER_S: the cut at the end, or a link that routes nothing after the restart);
        # all said below. Each actor's play with new weights, checked above, is what counts.
        c_restarts = summaries["c"]["restarts"]
        killed = [r for r in c_restarts if r["name"] == "hub" and r["reason"] == "killed by signal 9"]
        assert len(killed) == 1 and all(
            r in killed or (r["role"] == "actor" and r["reason"].startswith(("deaf", "hung")))
            or (r["name"] == "hub" and r["reason"].startswith("the run unheard")) for r in c_restarts), \
            f"C's restarts: {c_restarts}"
        # The end's handshake: A heard B and C say they ended, and they read that it did.
        assert summaries["a"]["hosts_not_confirming_the_stop"] == [], \
            f"hosts A did not hear end: {summaries['a']['hosts_not_confirming_the_stop']}"
        for h in "bc":
            assert "did not confirm" not in open(logs[h], errors="replace").read(), f"{h.upper()} had no word from A"
        by_source = episodes_by_source(dirs["a"])
        for source in ("actor-0", "actor-1", "actor-2", "actor-3"):
            for start in sorted({e["source_start"] for e in by_source[source]}):  # each process of it numbers from 0
                numbers = sorted(e["episode"] for e in by_source[source] if e["source_start"] == start)
                missing = sorted(set(range(numbers[0], numbers[-1] + 1)) - set(numbers))
                assert not missing, (f"{source} (started {start}): episodes missing from A's index: {missing[:20]} "
                                     f"({len(missing)}); A's services dropped {summaries['a']['dropped']}")
        steps = {s: summaries["a"]["final_stats"].get(f"actor/{s}", {}).get("steps") for s in by_source}
        say(f"passed{' (secure)' if args.secure else ''} in {time.monotonic() - STARTED:.0f} s: exit 0 on every host; B's outages as B saw them {outages}; "
            f"C's {c_outages} (the last ended by the stop A sent again); C's restarts "
            f"{[(r['name'], r['reason']) for r in c_restarts]}; no episode missing; episodes per actor "
            f"{ {s: len(v) for s, v in sorted(by_source.items())} }; steps per actor as A last heard {steps}; "
            f"messages A's services dropped {summaries['a']['dropped']}")
        return 0
    except (AssertionError, RuntimeError, StopIteration) as error:
        for h in "abc":
            print(f"--- launcher {h}:\n{tail(logs[h])}", flush=True)
        # Last, so that the reason is in the few lines a CI log keeps.
        say(f"FAILED: {error or type(error).__name__}")
        return 1
    finally:
        for host in ("b", "c", "a"):
            if host in procs:
                stop(procs[host], timeout=40.0)
        hosts.close()
        if os.environ.get("TGS_KEEP_MESH_FILES"):
            say(f"files kept in {work}")
        else:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
