"""Helpers shared by the benchmarks: machine description, a baseline checkout, a realistic
transitions chunk."""
from __future__ import annotations

import contextlib
import os
import platform
import signal
import subprocess
import tempfile
import time

import numpy as np

from actors.adder import NStepAdder
from common import wire
from common.config import TrainConfig
from common.contract import DataContract, frame_pool
from tools.net import free_port  # noqa: F401  (the benchmarks take it from here)


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            return next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor() or platform.machine()


def machine() -> str:
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    return f"commit {commit}; {cpu_model()}; {os.cpu_count()} cores; python {platform.python_version()}"


def end_process(process: subprocess.Popen, sig: int = signal.SIGTERM, timeout: float = 15.0) -> None:
    """Signal a child this benchmark started and wait for it; SIGKILL if it outlives ``timeout``."""
    process.send_signal(sig)
    try:
        process.wait(timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


def calls_per_second(call, n: int, warmup: int = 0) -> float:
    """Rate of ``call(i)`` over ``n`` timed calls, after ``warmup`` untimed ones."""
    for i in range(warmup):
        call(i)
    start = time.perf_counter()
    for i in range(n):
        call(i)
    return n / (time.perf_counter() - start)


ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@contextlib.contextmanager
def checked_out(commit: str):
    """``commit`` in a temporary git worktree (its path), removed afterwards."""
    worktree = tempfile.mkdtemp(prefix="tgs-baseline-")
    subprocess.run(["git", "worktree", "add", "--detach", "-f", worktree, commit], cwd=ROOT, check=True, capture_output=True)
    try:
        yield worktree
    finally:
        subprocess.run(["git", "worktree", "remove", "--force", worktree], cwd=ROOT, capture_output=True)


def realistic_chunks(n_chunks: int, send_every: int = 32, seed: int = 0, source: str = "bench") -> list[bytes]:
    """Encoded ``transitions`` messages from real 2-block episodes with a random policy,
    frames pooled on the wire as the actors do, from the actor ``source``."""
    config = TrainConfig(task="stacking-2", reward="overlap").resolve()
    env = config.make_env()
    rng = np.random.default_rng(seed)
    adder = NStepAdder(config.n_step, config.gamma, pool=frame_pool(config))
    out: list[bytes] = []
    tag = DataContract.from_config(config).tag
    obs, _ = env.reset(seed=seed)
    adder.reset(obs["observation"], obs["desired_goal"])
    while len(out) < n_chunks:
        obs, r, terminated, truncated, _ = env.step(int(rng.integers(3)))
        adder.add(0, r, obs["observation"], terminated, truncated)
        if terminated or truncated or adder.pending >= send_every:
            out.append(wire.encode("transitions", contract=tag, **adder.chunk(source)))
        if terminated or truncated:
            obs, _ = env.reset()
            adder.reset(obs["observation"], obs["desired_goal"])
    env.close()
    return out
