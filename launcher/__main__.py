"""python -m launcher (what `make run` runs): a whole training run on one machine.

Starts the embedded Zenoh hub on loopback, then the replay server, the learner, the
evaluator and N actors, each its own process (started fresh with subprocess, never forked
from a process with a Zenoh session). Shows a progress bar (environment steps, learner
updates, weight version, exploration, SR and OR of the last test epoch) and ends when the
evaluator has run the final test epoch, or on Ctrl-C: actors stop first, then the
evaluator, the learner (which saves a checkpoint) and the replay server, then the hub.
Every child's output goes to <run-dir>/logs/.

With --connect ENDPOINT the services join a router elsewhere instead of the embedded hub.
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import signal
import socket
import subprocess
import sys
import time

from tqdm import tqdm

from common.bus import Bus
from common.config import add_config_arguments, config_from_args
from common.service import PARENT_ENV
from launcher.curves import TrainingCurves
from launcher.monitor import Monitor

STOP_ORDER = ("actor", "evaluator", "recorder", "learner", "replay", "hub")


def parse(argv):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run-dir", default=None, help="run directory (default runs/<time>-<task>-<agent>)")
    parser.add_argument("--listen", default="tcp/127.0.0.1:7447",
                        help="endpoint of the embedded hub (use tcp/0.0.0.0:7447 to let other machines join)")
    parser.add_argument("--connect", default=None, help="join the router at this endpoint instead of starting a hub")
    parser.add_argument("--no-episode-logs", action="store_true", help="no MCAP/Rerun episode logs (no recorder)")
    parser.add_argument("--rrd-every", type=int, default=1, help="a Rerun .rrd for every K-th episode of each actor (MCAP gets every one)")
    parser.add_argument("--rerun-connect", default=None, help="stream training curves to a Rerun viewer (e.g. rerun+http://127.0.0.1:9876/proxy)")
    parser.add_argument("--stop-timeout", type=float, default=30.0, help="seconds a service gets to stop before it is killed")
    add_config_arguments(parser)
    args = parser.parse_args(argv)
    if args.rrd_every < 1:
        parser.error(f"--rrd-every must be >= 1, got {args.rrd_every}")
    if args.stop_timeout <= 0:
        parser.error(f"--stop-timeout must be > 0, got {args.stop_timeout}")
    return args


def _host_port(endpoint: str) -> tuple[str, int]:
    address = endpoint.split("/", 1)[1]
    host, _, port = address.rpartition(":")
    if not port.isdigit():
        raise SystemExit(f"error: endpoint {endpoint!r} must look like tcp/HOST:PORT")
    return host.strip("[]"), int(port)


def _wait_for_port(host: str, port: int, timeout: float, proc) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"error: the hub exited at start (is {host}:{port} already in use?); see its log")
        try:
            with socket.create_connection((host, port), timeout=0.5):
                return
        except OSError:
            time.sleep(0.1)
    raise SystemExit(f"error: the hub did not start listening on {host}:{port} within {timeout:.0f} s")


class Launcher:
    def __init__(self, args):
        self.args = args
        self.config = config_from_args(args)
        c = self.config
        stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
        self.run_dir = os.path.abspath(args.run_dir or os.path.join("runs", f"{stamp}-{c.task.replace(':', '-')}-{c.agent}-{c.reward}"))
        self.run = os.path.basename(self.run_dir)
        os.makedirs(os.path.join(self.run_dir, "logs"), exist_ok=True)
        with open(os.path.join(self.run_dir, "config.json"), "w") as f:
            json.dump(json.loads(c.to_json()), f, indent=1, sort_keys=True)
        self.children: list[tuple[str, str, subprocess.Popen]] = []
        self.bus: Bus | None = None
        self.interrupted = False
        self.failed: str | None = None

    def spawn(self, role: str, name: str, argv: list[str]) -> subprocess.Popen:
        log = open(os.path.join(self.run_dir, "logs", f"{name}.log"), "ab")
        env = dict(os.environ, PYTHONUNBUFFERED="1", **{PARENT_ENV: str(os.getpid())})
        # Its own session: the terminal's Ctrl-C reaches only the launcher, which then stops
        # the services in order (actors first, hub last).
        proc = subprocess.Popen([sys.executable, "-m", *argv], stdout=log, stderr=subprocess.STDOUT,
                                env=env, start_new_session=True, cwd=os.getcwd())
        log.close()
        self.children.append((role, name, proc))
        return proc

    def service_argv(self, module: str, connect: str, extra=()) -> list[str]:
        argv = [module, "--connect", connect, "--run", self.run, "--run-dir", self.run_dir, "--config-json", self.config.to_json(), *extra]
        if self.args.no_episode_logs and module in ("actors", "evaluator"):
            argv.append("--no-episode-logs")
        return argv

    def start(self, bus_factory) -> tuple[str, Bus]:
        if self.args.connect:
            connect = self.args.connect
        else:
            host, port = _host_port(self.args.listen)
            hub = self.spawn("hub", "hub", ["launcher.hub", "--listen", self.args.listen])
            local = "127.0.0.1" if host in ("0.0.0.0", "", "::") else host
            _wait_for_port(local, port, 15, hub)
            connect = f"tcp/{local}:{port}"
        self.spawn("replay", "replay", self.service_argv("replay", connect))
        self.spawn("learner", "learner", self.service_argv("learner", connect))
        self.spawn("evaluator", "evaluator", self.service_argv("evaluator", connect))
        needed = {"replay/0", "learner/0", "evaluator/0"}
        if not self.args.no_episode_logs:
            self.spawn("recorder", "recorder", self.service_argv("recorder", connect, ["--rrd-every", str(self.args.rrd_every)]))
            needed.add("recorder/0")
        bus = self.bus = bus_factory(connect)
        # Actors start once the others are up, so that no early epoch boundary goes by
        # before the evaluator can see it.
        deadline = time.monotonic() + 120
        while not needed <= set(bus.alive(timeout=0.5)):
            if not self.check_children() or self.interrupted:
                return connect, bus
            if time.monotonic() > deadline:
                raise SystemExit(f"error: {sorted(needed - set(bus.alive()))} did not come up within 120 s; see {self.run_dir}/logs")
            time.sleep(0.2)
        for i in range(self.config.actors):
            self.spawn("actor", f"actor-{i}", self.service_argv("actors", connect, ["--index", str(i)]))
        return connect, bus

    def check_children(self) -> bool:
        """False when the run is over (a service stopped after the final test epoch's
        control stop) or a service failed. Actors end by themselves at the step budget."""
        for role, name, proc in self.children:
            code = proc.poll()
            if code is None or (role == "actor" and code == 0):
                continue
            if code != 0:
                self.failed = f"{name} exited with code {code}"
            return False
        return True

    def stop_all(self, bus: Bus | None) -> None:
        if bus is not None:
            try:
                bus.send(bus.keys.control, "control", command="stop")
            except Exception:
                pass
        for role in STOP_ORDER:
            group = [(n, p) for r, n, p in self.children if r == role and p.poll() is None]
            for _, proc in group:
                proc.send_signal(signal.SIGINT)
            deadline = time.monotonic() + self.args.stop_timeout
            for name, proc in group:
                try:
                    proc.wait(timeout=max(0.1, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    print(f"{name} did not stop within {self.args.stop_timeout:.0f} s: killed", file=sys.stderr)
                    proc.kill()
                    proc.wait()

    def tail(self, name: str, lines: int = 15) -> str:
        path = os.path.join(self.run_dir, "logs", f"{name}.log")
        try:
            with open(path, errors="replace") as f:
                return "".join(f.readlines()[-lines:])
        except OSError:
            return ""


def main(argv=None) -> int:
    args = parse(argv)
    launcher = Launcher(args)
    c = launcher.config
    print(f"run {launcher.run}: {c.task}, {c.agent}, reward {c.reward}, preset {c.preset}, {c.actors} actors, "
          f"{c.total_steps:,} steps\nrun directory {launcher.run_dir}", flush=True)

    def interrupt(signum, frame):
        launcher.interrupted = True

    signal.signal(signal.SIGINT, interrupt)
    signal.signal(signal.SIGTERM, interrupt)
    curves = monitor = bar = None
    try:
        connect, bus = launcher.start(lambda endpoint: Bus(launcher.run, connect=[endpoint]))
        curves = TrainingCurves(launcher.run_dir, launcher.run, args.rerun_connect)
        monitor = Monitor(bus, c.total_steps, curves)
        # On a terminal the bar redraws in place; in a log file, a line every 15 s.
        bar = tqdm(total=c.total_steps, unit="step", dynamic_ncols=True, smoothing=0.05,
                   mininterval=0.5 if sys.stderr.isatty() else 15.0)
        while not launcher.interrupted and launcher.check_children():
            monitor.poll()
            bar.n = min(monitor.env_steps, c.total_steps)
            bar.set_postfix(monitor.postfix(), refresh=False)
            bar.update(0)
            time.sleep(0.25)
        monitor.poll()
        bar.n = min(monitor.env_steps, c.total_steps)
        bar.refresh()
    finally:
        if bar is not None:
            bar.close()
        if launcher.interrupted:
            print("interrupted: stopping every service ...", flush=True)
        launcher.stop_all(launcher.bus)
        if curves is not None:
            curves.close()
        if launcher.bus is not None:
            launcher.bus.close()
    evaluations = monitor.evaluations if monitor else []
    summary = {
        "run": launcher.run, "run_dir": launcher.run_dir, "interrupted": launcher.interrupted,
        "failed": launcher.failed, "env_steps": monitor.env_steps if monitor else 0,
        "config": json.loads(c.to_json()), "final_evaluation": evaluations[-1] if evaluations else None,
        "evaluations": len(evaluations),
    }
    with open(os.path.join(launcher.run_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1)
    if launcher.failed:
        name = launcher.failed.split()[0]
        print(f"error: {launcher.failed}; the end of its log:\n{launcher.tail(name)}", file=sys.stderr)
        return 1
    _print_summary(launcher, evaluations)
    return 130 if launcher.interrupted else 0


def _print_summary(launcher: Launcher, evaluations: list[dict]) -> None:
    d = launcher.run_dir
    last = evaluations[-1] if evaluations else None
    if last:
        orr = "" if last.get("OR") is None else f", OR {last['OR']:.3f}"
        print(f"final test epoch {last['epoch']} at {last['env_steps']:,} steps: SR {last['SR']:.3f}{orr} "
              f"over {last['episodes']} episodes (weights v{last['weight_version']})")
        print(f"best epoch {last['best_epoch']}: SR {last['best_SR']:.3f}" + ("" if last.get("best_OR") is None else f", OR {last['best_OR']:.3f}"))
    else:
        print("no test epoch finished")
    print(f"checkpoints:    {os.path.join(d, 'checkpoints')} (best agent: {os.path.join(d, 'best.pt')})")
    print(f"evaluations:    {os.path.join(d, 'evaluations.jsonl')}")
    print(f"episode logs:   {os.path.join(d, 'episodes')} (make view RUN={d})")
    print(f"curves:         {os.path.join(d, 'training.rrd')} (rerun {os.path.join(d, 'training.rrd')})")


if __name__ == "__main__":
    sys.exit(main())
