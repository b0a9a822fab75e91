"""Where a `make run`'s time goes, window by window: rate, CPU per service, memory.

    python -m bench.run_profile [--every 30] [launcher flags, e.g. --total-steps 400000]

Starts the launcher as `make run` does and, every ``--every`` seconds, reads the replay's
environment-step count from the bus and each service's CPU time and resident memory from
/proc (psutil). Prints one row per window: environment steps/s, the cores each role used
(user + system), the actors' mean episode length in the window, the recorder's and
replay's memory, and how long each role's threads waited for a CPU while ready to run
(run-queue delay from /proc/<pid>/task/*/schedstat, in seconds per second: the role that
waits most is the one the machine is short for), and the whole machine's busy cores beside
those of the run's processes (``other``: kernel threads, page writeback, this profiler,
anything else on the machine; ``steal``: time the hypervisor gave to other guests). That is what shows whether the rate decays,
and which process is then taking the machine.
"""
from __future__ import annotations

import argparse
import collections
import os
import subprocess
import sys
import tempfile
import time

import psutil

from bench.common import free_port, machine
from common.bus import open_bus

ROLES = ("replay", "learner", "evaluator", "recorder", "actors", "launcher.hub", "launcher")


def role_of(process: psutil.Process) -> str | None:
    try:
        command = process.cmdline()
    except psutil.Error:
        return None
    if "-m" in command:
        module = command[command.index("-m") + 1]
        return module if module in ROLES else None
    return None


def run_queue_delay(pid: int) -> float:
    """Seconds the process's live threads have spent ready to run but waiting for a CPU."""
    total = 0
    try:
        for task in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{task}/schedstat") as f:
                total += int(f.read().split()[1])
    except (OSError, IndexError, ValueError):
        pass  # a thread or the process ended meanwhile
    return total / 1e9


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--every", type=float, default=30.0, help="seconds per window")
    args, flags = parser.parse_known_args(argv)
    port = free_port()
    run_dir = tempfile.mkdtemp(prefix="tgs-profile-")
    print(machine())
    print(f"launcher flags: {' '.join(flags) or '(defaults)'}; a row every {args.every:.0f} s")
    launcher = subprocess.Popen([sys.executable, "-m", "launcher", "--listen", f"tcp/127.0.0.1:{port}",
                                 "--run-dir", os.path.join(run_dir, "run"), *flags],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=dict(os.environ, HOME=run_dir))
    bus = open_bus("run", connect=[f"tcp/127.0.0.1:{port}"], timeout=60)
    stats = bus.subscribe(bus.keys.stats + "/**", "stats", capacity=4096)
    latest: dict[str, dict] = {}
    header = (f"{'t s':>6} {'steps':>9} {'steps/s':>8} " + " ".join(f"{r.split('.')[-1][:8]:>8}" for r in ROLES)
              + f" {'ep len':>6} {'rec MiB':>8} {'rep MiB':>8} {'other':>6} {'steal':>6} | CPU wait: "
              + " ".join(f"{r.split('.')[-1][:8]:>8}" for r in ROLES))
    print(header + "\n" + "-" * len(header), flush=True)
    started = last_t = time.monotonic()
    last_steps, last_cpu, last_delay, last_acted = 0, {}, {}, (0, 0)
    last_machine = psutil.cpu_times()
    try:
        while launcher.poll() is None:
            deadline = time.monotonic() + args.every
            while time.monotonic() < deadline and launcher.poll() is None:
                for _, m in stats.poll():
                    latest[f"{m['role']}/{m['source']}"] = m["fields"]
                time.sleep(0.2)
            now = time.monotonic()
            cpu, rss, delay = collections.Counter(), collections.Counter(), collections.Counter()
            try:
                tree = [psutil.Process(launcher.pid), *psutil.Process(launcher.pid).children(recursive=True)]
            except psutil.NoSuchProcess:  # the run ended within this window
                break
            for process in tree:
                role = role_of(process)
                try:
                    if role:
                        times = process.cpu_times()
                        cpu[(role, process.pid)] = times.user + times.system
                        delay[(role, process.pid)] = run_queue_delay(process.pid)
                        rss[role] += process.memory_info().rss
                except psutil.Error:
                    pass
            per_role, waits = collections.Counter(), collections.Counter()
            for key, seconds in cpu.items():
                per_role[key[0]] += seconds - last_cpu.get(key, 0.0)
            for key, seconds in delay.items():
                waits[key[0]] += seconds - last_delay.get(key, 0.0)
            steps = latest.get("replay/0", {}).get("env_steps", last_steps)
            actors = [f for k, f in latest.items() if k.startswith("actor/")]
            acted = (sum(f["steps"] for f in actors), sum(f["episodes"] for f in actors))
            episodes = acted[1] - last_acted[1]
            length = (acted[0] - last_acted[0]) / episodes if episodes > 0 else 0.0
            window = now - last_t
            machine_now = psutil.cpu_times()
            spent = {f: getattr(machine_now, f) - getattr(last_machine, f) for f in machine_now._fields}
            busy = sum(spent.values()) - spent["idle"] - spent.get("iowait", 0.0) - spent.get("steal", 0.0)
            other = busy - sum(per_role.values())
            print(f"{now - started:6.0f} {steps:9,} {(steps - last_steps) / window:8,.0f} "
                  + " ".join(f"{per_role[r] / window:8.2f}" for r in ROLES)
                  + f" {length:6.1f} {rss['recorder'] / 2**20:8.0f}"
                  f" {rss['replay'] / 2**20:8.0f} {other / window:6.2f} {spent.get('steal', 0.0) / window:6.2f} |           "
                  + " ".join(f"{waits[r] / window:8.2f}" for r in ROLES), flush=True)
            last_t, last_steps, last_cpu, last_delay, last_acted = now, steps, dict(cpu), dict(delay), acted
            last_machine = machine_now
    except KeyboardInterrupt:
        launcher.send_signal(2)
    finally:
        launcher.wait()
        bus.close()
    print(f"cores per role: user + system CPU seconds over the window; CPU wait: run-queue delay of the role's "
          f"threads over the window; run dir {run_dir}")


if __name__ == "__main__":
    main()
