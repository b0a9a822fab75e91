"""Starting and stopping the project's real entry points in tests (by PID, on loopback)."""
from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import time

from common import checkpoint
from common.results import best_evaluation
from tools.net import free_port  # noqa: F401  (the tests take it from here)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def start(module_args: list[str], log_path: str, env_extra: dict | None = None) -> subprocess.Popen:
    env = dict(os.environ, PYTHONUNBUFFERED="1", HOME=os.environ.get("TGS_TEST_HOME", os.environ.get("HOME", "/tmp")))
    env.update(env_extra or {})
    log = open(log_path, "ab")
    proc = subprocess.Popen([sys.executable, "-m", *module_args], cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, env=env)
    log.close()
    return proc


def stop(proc: subprocess.Popen, timeout: float = 20.0) -> int:
    """SIGINT, then SIGKILL after ``timeout``; returns the exit code."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


@contextlib.contextmanager
def stopped_on_failure(proc: subprocess.Popen, timeout: float = 30.0):
    """Run the body; if it fails, ``stop`` ``proc`` (SIGINT, SIGKILL after ``timeout``) before
    the failure propagates, so that a failed assertion never leaves a run going on beside the
    rest of the suite. On success ``proc`` is left to the test (which waits for its end)."""
    try:
        yield proc
    except BaseException:
        stop(proc, timeout)
        raise


class TimeBudget:
    """One test's time, shared by its waits: each wait gets what is left of it (at most its own
    cap), so that the waits together end before the test's own timeout does, with the reason."""

    def __init__(self, seconds: float):
        self.end = time.monotonic() + seconds

    def left(self, at_most: float | None = None) -> float:
        left = self.end - time.monotonic()
        assert left > 0, "this test's time budget is spent"
        return left if at_most is None else min(at_most, left)


@contextlib.contextmanager
def running_hub(tmp_path, endpoint: str):
    """The project's hub listening on ``endpoint`` for one test (its output in
    ``tmp_path/hub.log``), stopped afterwards, also when the test fails."""
    hub = subprocess.Popen([sys.executable, "-m", "launcher.hub", "--listen", endpoint], cwd=ROOT,
                           stdout=open(os.path.join(str(tmp_path), "hub.log"), "ab"), stderr=subprocess.STDOUT)
    try:
        yield hub
    finally:
        hub.terminate()
        hub.wait(timeout=30)


def wait_for(predicate, timeout: float, interval: float = 0.2, what: str = "condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


def tail(path: str, n: int = 30) -> str:
    try:
        with open(path, errors="replace") as f:
            return "".join(f.readlines()[-n:])
    except OSError:
        return ""


def launch(tmp_path, port, *extra):
    env = dict(os.environ, HOME=str(tmp_path / "home"), PYTHONUNBUFFERED="1")
    log = open(tmp_path / "launcher.log", "wb")
    proc = subprocess.Popen(
        [sys.executable, "-m", "launcher", "--listen", f"tcp/127.0.0.1:{port}", "--run-dir", str(tmp_path / "run"), *extra],
        cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, env=env)
    log.close()
    return proc


def wait_for_launcher(proc, tmp_path, timeout: float) -> tuple[int, str]:
    """The launcher's exit code and the end of its log (killed if it outlives ``timeout``)."""
    try:
        code = proc.wait(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
    return code, tail(str(tmp_path / "launcher.log"), 40)


def check_run_dir(run):
    for name in ("config.json", "summary.json", "evaluations.jsonl", "training.rrd", "best.pt", "logs/learner.log"):
        assert (run / name).exists(), name
    evaluations = [json.loads(line) for line in (run / "evaluations.jsonl").read_text().splitlines()]
    newest = checkpoint.newest_checkpoint(str(run / "checkpoints"))
    state = checkpoint.load(newest)
    assert state["updates"] > 0 and "online" in state
    best = checkpoint.load(str(run / "best.pt"))
    assert best["epoch"] == best_evaluation(evaluations)["epoch"]  # the best, not just one of them
    return evaluations


def tensorboard_scalars(logdir) -> dict[str, list[tuple[int, float]]]:
    """Every scalar in a directory's TensorBoard event files, by tag: (step, value) pairs.
    Reads the TFRecord framing (length, its CRC, the record, its CRC) and tensorboardX's
    Event message: what TensorBoard itself reads."""
    import glob
    import struct

    from tensorboardX.proto import event_pb2

    scalars: dict[str, list[tuple[int, float]]] = {}
    for path in sorted(glob.glob(os.path.join(str(logdir), "events.out.tfevents.*"))):
        data = open(path, "rb").read()
        at = 0
        while at + 12 <= len(data):
            (length,) = struct.unpack("<Q", data[at:at + 8])
            event = event_pb2.Event()
            event.ParseFromString(data[at + 12:at + 12 + length])
            at += 12 + length + 4
            for value in event.summary.value:
                scalars.setdefault(value.tag, []).append((event.step, value.simple_value))
    return scalars


def none_killed_at_stop(launcher_log: str, run_dir) -> str:
    """``""`` when every service stopped by itself; else which did not, each with the end of its
    log (where its threads were when it was killed: the launcher asks for their stacks first)."""
    names = re.findall(r"^(\S+) did not stop within", launcher_log, re.M)
    return "".join(f"{name} did not stop; the end of its log:\n{tail(os.path.join(str(run_dir), 'logs', name + '.log'), 60)}\n"
                   for name in names)
