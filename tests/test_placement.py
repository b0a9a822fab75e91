"""launcher/placement.py: which CPU each of a launcher's processes runs on."""
import os
import subprocess
import sys

import pytest

from launcher.placement import describe, pin, plan

DEFAULT_RUN = {"launcher": "launcher", "hub": "hub", "replay": "replay", "learner": "learner", "evaluator": "evaluator",
               "recorder": "recorder", "actor-0": "actor", "actor-1": "actor"}


def test_two_cores_put_the_learner_and_one_actor_on_one_and_everything_else_on_the_other():
    placed = plan(DEFAULT_RUN, [0, 1])
    assert describe(placed) == "cpu 0: launcher, hub, replay, evaluator, recorder, actor-0; cpu 1: learner, actor-1"
    # The CPUs the launcher may use, not necessarily 0 and 1 (taskset, a container's cpuset).
    assert plan(DEFAULT_RUN, [5, 3]) == {name: {0: 3, 1: 5}[cpu] for name, cpu in placed.items()}


def test_more_actors_go_where_the_estimated_load_is_least_in_their_order():
    run = {**DEFAULT_RUN, **{f"actor-{i}": "actor" for i in (2, 3, 10)}}
    placed = plan(run, [0, 1])
    assert [placed[f"actor-{i}"] for i in (0, 1, 2, 3, 10)] == [0, 1, 0, 1, 0]
    on_four = plan(run, [0, 1, 2, 3], "on")  # the empty cores first, then the services' (lighter than the learner's)
    assert on_four["learner"] == 1 and [on_four[f"actor-{i}"] for i in (0, 1, 2, 3, 10)] == [3, 2, 3, 2, 0]


def test_pinning_is_left_to_the_kernel_where_it_has_room_or_is_told_to():
    assert plan(DEFAULT_RUN, [0, 1, 2, 3]) == {}  # auto: 4 CPUs for a learner, two actors and the services
    assert plan(DEFAULT_RUN, [0, 1, 2, 3], "on")["learner"] == 1
    assert plan(DEFAULT_RUN, [0, 1], "off") == {}
    assert plan(DEFAULT_RUN, [0], "on") == {}  # one CPU: nothing to choose
    # A joined host with actors only: the hub and its launcher on one CPU, the actors spread.
    assert plan({"launcher": "launcher", "hub": "hub", "actor-2": "actor", "actor-3": "actor"}, [0, 1]) == \
        {"launcher": 0, "hub": 0, "actor-2": 1, "actor-3": 0}
    with pytest.raises(ValueError, match="'sometimes'"):
        plan(DEFAULT_RUN, [0, 1], "sometimes")


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity") or len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs")
def test_pin_moves_every_thread_of_a_running_process_and_those_it_starts_later():
    cpu = max(os.sched_getaffinity(0))
    child = subprocess.Popen([sys.executable, "-c", """
import sys, threading, time, os
threading.Thread(target=time.sleep, args=(30,), daemon=True).start()
sys.stdin.readline()  # pinned by now: a thread started after it inherits the CPU
late = threading.Thread(target=time.sleep, args=(30,), daemon=True)
late.start()
print(sorted(os.sched_getaffinity(late.native_id)), flush=True)
sys.stdin.readline()
"""], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        for _ in range(100):  # its first thread is up
            if len(os.listdir(f"/proc/{child.pid}/task")) >= 2:
                break
            subprocess.run(["sleep", "0.05"])
        pin(child.pid, cpu)
        assert all(os.sched_getaffinity(int(t)) == {cpu} for t in os.listdir(f"/proc/{child.pid}/task"))
        child.stdin.write("\n")
        child.stdin.flush()
        assert child.stdout.readline().strip() == str([cpu])
    finally:
        child.kill()
        child.wait(10)
