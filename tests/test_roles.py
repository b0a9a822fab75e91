"""Roles per host (`python -m launcher --roles ...`): one run, several launchers, each with its share."""
import json
import os
import socket
import subprocess
import sys
import time

import pytest

from launcher.__main__ import ROLES, Launcher, parse
from tests.helpers import ROOT, free_port, start, stop, tail, wait_for


def test_a_bad_role_is_named_with_the_allowed_ones(capsys):
    with pytest.raises(SystemExit):
        parse(["--roles", "learner,actors"])
    assert "unknown role 'actors' (allowed: replay, learner, evaluator, recorder, actor)" in capsys.readouterr().err
    assert parse(["--roles", "actor,replay"]).roles == ("replay", "actor")  # in the order they start
    assert parse([]).roles == ROLES


def test_a_launcher_without_replay_takes_the_run_from_the_bus_and_writes_no_config(tmp_path, capsys):
    with pytest.raises(SystemExit):
        parse(["--roles", "actor", "--connect", "tcp/127.0.0.1:1"])
    assert "name it with --run NAME" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        parse(["--roles", "actor", "--run", "r", "--task", "grid-5"])
    assert "takes the run's configuration from the bus" in capsys.readouterr().err
    joiner = Launcher(parse(["--roles", "actor", "--connect", "tcp/127.0.0.1:1", "--run", "r", "--actors", "3",
                             "--first-actor", "4", "--run-dir", str(tmp_path / "actors")]))
    assert joiner.config is None and joiner.run == "r" and not joiner.home
    assert not (tmp_path / "actors" / "config.json").exists() and (tmp_path / "actors" / "logs").is_dir()
    assert joiner.stats_id != "0" and not joiner.stops_run  # its Ctrl-C stops only its own actors
    home = Launcher(parse(["--roles", "replay,learner,evaluator,recorder", "--run-dir", str(tmp_path / "home"),
                           "--task", "grid-5"]))
    assert home.home and home.stats_id == "0" and home.stops_run and (tmp_path / "home" / "config.json").exists()
    joiner.config = home.config  # as it comes from the bus: --actors is this host's own count
    assert joiner.actor_ids() == ["actor-4", "actor-5", "actor-6"]
    for flags, said in ((["--router-link", "tls/127.0.0.1:1", "--secure"], "--secrets DIR"),
                        (["--router-link", "tcp/127.0.0.1:1", "--secure", "--secrets", "s"], "tls/HOST:PORT with --secure"),
                        (["--connect", "tls/127.0.0.1:1", "--secure"], "needs a router of its own")):
        with pytest.raises(SystemExit):
            parse(["--roles", "actor", "--run", "r", *flags])
        assert said in capsys.readouterr().err, flags
    with pytest.raises(SystemExit, match="give this launcher a --run-dir of its own"):
        Launcher(parse(["--roles", "actor", "--run-dir", str(tmp_path / "home")]))


# The tiny budget of the launcher's short run (tests/test_launcher.py), with a short final test.
# Long enough (~20 s of one actor on a quiet machine) that the run is still going when the
# test asks `launcher.status` about it: at 3,000 steps it was over within the status's 3 s.
TINY = ["--task", "stacking-2", "--total-steps", "24000", "--epoch-steps", "8000", "--test-steps", "200",
        "--min-replay", "300", "--final-test-episodes", "20"]


@pytest.mark.live
@pytest.mark.parametrize("join", ["--connect", "--router-link", "--router-link --secure"])
def test_two_launchers_split_the_roles_and_both_end_with_the_run(tmp_path, port, join):
    """The run's home (hub, replay, learner, evaluator, recorder) and a second launcher with its
    one actor, joined on loopback, either straight to the home's router (--connect) or through
    a router of its own linked to it (--router-link, a router mesh; with --secure, an edge
    router of the run's secure profile, over TLS with credentials of its own): the run reaches
    its end, both exit 0 on their own."""
    secure = "--secure" in join
    endpoint = f"{'tls' if secure else 'tcp'}/127.0.0.1:{port}"
    home_flags, joiner_flags, status_flags = [], [], []
    if secure:
        from launcher.security import generate

        secrets = tmp_path / "secrets"
        edge_endpoint = f"tls/127.0.0.1:{free_port()}"
        generate(str(secrets), "run", connect=endpoint, listen=endpoint, shared_actor=False, edges={"b": ["actor-0"]},
                 edge_listen=edge_endpoint)
        home_flags = ["--secure", "--secrets", str(secrets)]
        joiner_flags = ["--secure", "--secrets", str(secrets / "edge-b"), "--listen", edge_endpoint]
        status_flags = ["--zenoh-config", str(secrets / "launcher.json5")]
    home_log, joiner_log = str(tmp_path / "home.log"), str(tmp_path / "joiner.log")
    home = start(["launcher", "--listen", endpoint, "--run-dir", str(tmp_path / "run"),
                  "--roles", "replay,learner,evaluator,recorder", *home_flags, *TINY], home_log)
    joiner = start(["launcher", join.split()[0], endpoint, "--roles", "actor", "--actors", "1", "--run", "run",
                    "--run-dir", str(tmp_path / "actors"), *joiner_flags], joiner_log)
    ended = {}
    try:
        wait_for(lambda: (tmp_path / "actors" / "logs" / "actor-0.log").exists(), 240, what="the joined launcher's actor")
        status = subprocess.run([sys.executable, "-m", "launcher.status", "--run", "run", "--connect", endpoint,
                                 "--seconds", "3", *status_flags], capture_output=True, text=True, timeout=90, cwd=ROOT)
        assert status.returncode == 0, status.stderr
        # Both launchers' lines: the home's, and the joined one's under its host and pid.
        for expected in ("replay:", "launcher: ", f"launcher/{socket.gethostname()}-{joiner.pid}: "):
            assert expected in status.stdout, status.stdout

        def both_ended():
            for name, proc in (("home", home), ("joiner", joiner)):
                if name not in ended and proc.poll() is not None:
                    ended[name] = time.monotonic()
            return len(ended) == 2

        wait_for(both_ended, 420, interval=0.5, what="both launchers to end with the run")
    finally:
        codes = stop(joiner), stop(home)  # SIGINT (each stops its own services), SIGKILL after 20 s
    assert codes == (0, 0), (tail(joiner_log), tail(home_log))
    assert abs(ended["joiner"] - ended["home"]) < 30, ended  # the joined one heard the end on the bus
    home_summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    joiner_summary = json.loads((tmp_path / "actors" / "summary.json").read_text())
    assert home_summary["actors"] == [] and home_summary["hub"] and home_summary["failed"] is None
    assert home_summary["hosts_not_confirming_the_stop"] == []  # the joined launcher said it ended
    assert "did not confirm" not in open(joiner_log).read()  # and it read that the home heard it
    assert home_summary["final_evaluation"]["epoch"] == 3 and (tmp_path / "run" / "final_test.json").exists()
    assert not list((tmp_path / "run" / "logs").glob("actor-*.log"))
    assert joiner_summary["actors"] == ["actor-0"] and joiner_summary["roles"] == ["actor"]
    assert joiner_summary["hub"] == ("--router-link" in join) and joiner_summary["run_unreachable"] == []
    assert joiner_summary["failed"] is None and not joiner_summary["run_stopped_before_its_end"]
    assert joiner_summary["config"] == home_summary["config"]  # the run's, from the bus
    assert joiner_summary["restarts"] == [] and joiner_summary["final_stats"]["actor/actor-0"]["steps"] > 0
    # its logs, its summary and its actors' episode spool (on the host they run on) only
    assert sorted(os.listdir(tmp_path / "actors")) == ["logs", "spool", "summary.json"]
    assert os.listdir(tmp_path / "actors" / "spool") == ["actor-actor-0"]
    assert "the run ended: final test epoch 3" in tail(joiner_log)
