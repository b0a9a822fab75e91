"""Which CPU each of a launcher's processes runs on (``--cpu-placement``).

On a machine with fewer cores than busy processes (two cores: a learner, two actors and five
light services), letting the kernel move every process onto whichever core is free costs
more than the moves: each wakeup of a chatty service (the hub, replay, the recorder, the
evaluator, the launcher: thousands a second together) lands on a core that was running a
learner update or a physics step and evicts part of its cache. Measured side by side on a
2-core EPYC (docs/BENCHMARKS.md, "Processes on fixed cores"), a default run went faster with
the learner and one actor on one core and everything else on the other; with the learner
beside replay and the recorder instead, it went slower than unpinned.

So the plan: every service but the learner and the actors shares one core (the first the
launcher may use), the learner has a core of its own, and each actor goes onto the core whose
estimated load is then lowest (``LOAD``, the cores each used in a default run). Two cores:
services and actor-0 on the first, the learner and actor-1 on the second.

``auto`` (the default) pins only where it matters: when this launcher may use fewer CPUs than
it starts busy processes (learner and actors) plus one for the services; with more cores the
kernel has room and is left alone. ``on`` pins whenever there are two CPUs or more; ``off``
never. A restarted process gets its old place. Pinning that the system refuses (a container
without the right) is said once and the run goes on unpinned.
"""
from __future__ import annotations

import os

MODES = ("auto", "on", "off")
# Cores each process used in a default run at ~5,000 steps/s on 2 cores (bench.run_profile):
# only their proportions matter. A process named here by role; actors are "actor".
LOAD = {"learner": 0.56, "actor": 0.40, "replay": 0.18, "recorder": 0.17, "hub": 0.10, "evaluator": 0.07,
        "launcher": 0.03, "web": 0.01}
BUSY = ("learner", "actor")  # the roles that would keep a core busy on their own


def plan(processes: dict[str, str], cpus: list[int], mode: str = "auto") -> dict[str, int]:
    """{process name: CPU} for ``processes`` ({name: role}, the launcher itself included as
    role ``launcher``) on the CPUs ``cpus`` this launcher may use; {} where nothing is pinned."""
    if mode not in MODES:
        raise ValueError(f"cpu placement must be one of {', '.join(MODES)}, got {mode!r}")
    busy = sum(1 for role in processes.values() if role in BUSY)
    if mode == "off" or len(cpus) < 2 or (mode == "auto" and len(cpus) >= busy + 1):
        return {}
    cpus = sorted(cpus)
    services_cpu, rest = cpus[0], cpus[1:]
    load = dict.fromkeys(cpus, 0.0)
    placed: dict[str, int] = {}
    for name, role in processes.items():
        if role not in BUSY:
            placed[name] = services_cpu
            load[services_cpu] += LOAD.get(role, 0.05)
    learners = [name for name, role in processes.items() if role == "learner"]
    for i, name in enumerate(learners):
        placed[name] = rest[i % len(rest)]
        load[placed[name]] += LOAD["learner"]
    for name in sorted((n for n, r in processes.items() if r == "actor"), key=_natural):
        cpu = min(cpus, key=lambda c: (load[c], -c))  # ties: away from the services' core
        placed[name] = cpu
        load[cpu] += LOAD["actor"]
    return placed


def _natural(name: str):
    """actor-2 before actor-10."""
    head, _, tail = name.rpartition("-")
    return (head, int(tail)) if tail.isdigit() else (name, 0)


def pin(pid: int, cpu: int) -> None:
    """Every thread of process ``pid`` onto ``cpu`` (threads it starts later inherit it);
    OSError when the system refuses. A thread that ends meanwhile is skipped."""
    try:
        threads = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
    except OSError:
        threads = [pid]
    for thread in threads:
        try:
            os.sched_setaffinity(thread, {cpu})
        except ProcessLookupError:
            pass


def describe(placed: dict[str, int]) -> str:
    """'cpu 0: hub, replay, ...; cpu 1: learner, actor-1' for the start-up line."""
    by_cpu: dict[int, list[str]] = {}
    for name, cpu in placed.items():
        by_cpu.setdefault(cpu, []).append(name)
    return "; ".join(f"cpu {cpu}: {', '.join(names)}" for cpu, names in sorted(by_cpu.items()))
