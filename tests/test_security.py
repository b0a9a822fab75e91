"""The secure profile against a real hub on loopback: TLS, passwords per role and per actor,
access rules.

Also: a default (non-secure) local run listens on no network port, only on a Unix socket that
no other user can reach; and every receiver takes a message's sender from its key, never from
its payload (a payload that names another sender is dropped and counted).
"""
import json
import os
import shutil
import stat
import subprocess
import sys
import threading
import time

import numpy as np
import psutil
import pytest
import zenoh

from common.bus import RX_MESSAGE_LIMIT, Bus, Unreachable, ZenohConfigError, make_config, open_bus
from common.config import TrainConfig
from common.contract import DataContract
from launcher.endpoint import ENDPOINT_FILE
from launcher.security import PERMISSIONS, ROLES, generate
from tests.helpers import ROOT, free_port, running_hub, wait_for

RUN = "sec"
ACTORS = ["actor-0", "actor-1"]  # identities of their own in the test hub's profile, beside the shared one


@pytest.fixture(scope="module")
def secure_hub(tmp_path_factory):
    """A hub with the secure profile of run RUN, and the directory of its secrets."""
    secrets = str(tmp_path_factory.mktemp("sec") / "secrets")
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    generate(secrets, RUN, connect=endpoint, listen=endpoint, actors=ACTORS, shared_actor=True)
    hub = subprocess.Popen([sys.executable, "-m", "launcher.hub", "--zenoh-config", f"{secrets}/router.json5"],
                           cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        line = hub.stdout.readline()
        assert "hub listening" in line, line + hub.stdout.read()
        yield secrets, endpoint
    finally:
        hub.terminate()
        hub.wait(timeout=10)


def session(secrets: str, role: str) -> Bus:
    return Bus(RUN, zenoh_config=f"{secrets}/{role}.json5")


def client_config(endpoint: str, **settings) -> zenoh.Config:
    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    for key, value in settings.items():
        config.insert_json5(key, json.dumps(value))
    return config


def answers_once_heard(bus, key: str, genuine: bytes, patience: float = 10.0) -> list[bytes]:
    """The answers to a query on ``key``, asked until ``genuine`` is among them (the positive
    control: every queryable declared before its answerer has had as long to be heard)."""
    deadline = time.monotonic() + patience
    while True:
        answers = [r.ok.payload.to_bytes() for r in bus.session.get(key, timeout=2.0) if r.ok]
        if genuine in answers or time.monotonic() > deadline:
            return answers
        time.sleep(0.2)


def received(subscriber, wait: float = 0.6) -> list[bytes]:
    time.sleep(wait)
    return [sample.payload.to_bytes() for sample in iter(subscriber.try_recv, None)]


def test_secrets_are_owner_only_and_never_printed(tmp_path):
    out = tmp_path / "secrets"
    result = subprocess.run([sys.executable, "-m", "launcher.security", "--out", str(out), "--run", RUN],
                            cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert stat.S_IMODE(os.stat(out).st_mode) == 0o700
    for path in out.iterdir():
        assert stat.S_IMODE(os.stat(path).st_mode) == 0o600, path
    passwords = dict(line.split(":", 1) for line in (out / "passwords.txt").read_text().split())
    assert sorted(passwords) == sorted(ROLES) and len(set(passwords.values())) == len(ROLES)
    for password in passwords.values():
        assert len(password) >= 24 and password not in result.stdout + result.stderr
    actor = json.loads((out / "actor.json5").read_text())
    assert actor["transport"]["auth"]["usrpwd"] == {"user": "actor", "password": passwords["actor"]}
    # A second generation into the same place is refused: nothing is overwritten.
    again = subprocess.run([sys.executable, "-m", "launcher.security", "--out", str(out), "--run", RUN],
                           cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert again.returncode == 2 and "already holds" in again.stderr
    assert dict(line.split(":", 1) for line in (out / "passwords.txt").read_text().split()) == passwords


def test_each_actor_id_given_gets_an_identity_of_its_own_and_bad_ids_are_refused(tmp_path):
    out = tmp_path / "secrets"
    result = subprocess.run([sys.executable, "-m", "launcher.security", "--out", str(out), "--run", RUN,
                             "--actors", "2", "--actor", "remote-0"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    users = ["actor-0", "actor-1", "remote-0"]
    passwords = dict(line.split(":", 1) for line in (out / "passwords.txt").read_text().split())
    assert sorted(passwords) == sorted([r for r in ROLES if r != "actor"] + users)  # no shared actor unless asked
    assert not (out / "actor.json5").exists() and len(set(passwords.values())) == len(passwords)
    for user in users:
        assert json.loads((out / f"{user}.json5").read_text())["transport"]["auth"]["usrpwd"]["user"] == user
        assert stat.S_IMODE(os.stat(out / f"{user}.json5").st_mode) == 0o600
    for bad in ("evaluator", "learner-2", "actor", "a:b", "a/b", "*"):
        refused = subprocess.run([sys.executable, "-m", "launcher.security", "--out", str(tmp_path / "x"), "--run", RUN,
                                  "--actor", bad], cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert refused.returncode == 2 and "actor id" in refused.stderr, (bad, refused.stderr)


def test_an_edge_router_links_with_a_credential_of_its_own_and_its_hosts_identities_do_only_their_part(tmp_path):
    """A main router and an edge router of one profile (``--edge b:actor-2``), linked on
    loopback. Positive controls first: actor-2, attached to the edge, publishes its own keys to
    replay and the operator at the main router and gets the learner's weights back. Then: under
    actor-0's keys or a role's, nothing arrives (the edge's own rules); the edge's link
    credential, used as a client of the main router, may do only what actor-2 and the edge's
    launcher do; actor-2's password opens nothing at the main router, whose dictionary holds
    no identity of the edge's host."""
    secrets = tmp_path / "secrets"
    main, edge = f"tls/127.0.0.1:{free_port()}", f"tls/127.0.0.1:{free_port()}"
    generate(str(secrets), RUN, connect=main, listen=main, actors=["actor-0"], edges={"b": ["actor-2"]}, edge_listen=edge)
    for bad, said in ((["--edge", "b"], "NAME:MEMBER"), (["--edge", "b:actor-0", "--actors", "1"], "given twice"),
                      (["--edge", "b:x", "--edge", "b:y"], "given twice"), (["--edge", "b/c:x"], "edge router name"),
                      (["--edge", "b:launcher"], "cannot be moved")):
        refused = subprocess.run([sys.executable, "-m", "launcher.security", "--out", str(tmp_path / "x"), "--run", RUN, *bad],
                                 cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert refused.returncode == 2 and said in refused.stderr, (bad, refused.stderr)
    moved = generate(str(tmp_path / "moved"), RUN, edges={"gpu": ["learner"]})  # a role behind an edge
    assert not os.path.exists(f"{moved}/learner.json5") and os.path.exists(f"{moved}/edge-gpu/learner.json5")
    edge_dir = secrets / "edge-b"
    assert stat.S_IMODE(os.stat(edge_dir).st_mode) == 0o700
    assert all(stat.S_IMODE(os.stat(path).st_mode) == 0o600 for path in edge_dir.iterdir())
    main_users = [line.split(":", 1)[0] for line in (secrets / "passwords.txt").read_text().split()]
    edge_users = [line.split(":", 1)[0] for line in (edge_dir / "passwords.txt").read_text().split()]
    assert "router-b" in main_users and "actor-2" not in main_users and "launcher-b" not in main_users
    assert sorted(edge_users) == ["actor-2", "launcher-b"] and sorted(os.listdir(edge_dir)) == [
        "actor-2.json5", "launcher.json5", "passwords.txt", "router.json5"]
    hubs = [subprocess.Popen([sys.executable, "-m", "launcher.hub", "--zenoh-config", str(secrets / "router.json5")],
                             cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)]
    buses = {}
    try:
        assert "hub listening" in hubs[0].stdout.readline()
        # From another directory: the edge's dictionary is found beside its file.
        hubs.append(subprocess.Popen([sys.executable, "-m", "launcher.hub", "--zenoh-config", str(edge_dir / "router.json5")],
                                     cwd=str(tmp_path), env=dict(os.environ, PYTHONPATH=ROOT),
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True))
        assert "linked to " + main in hubs[1].stdout.readline()  # the file's link, said
        buses = {user: Bus(RUN, zenoh_config=str(secrets / f"{user}.json5")) for user in ("replay", "launcher", "learner")}
        buses["actor-2"] = Bus(RUN, zenoh_config=str(edge_dir / "actor-2.json5"))
        link = json.loads((edge_dir / "router.json5").read_text())["transport"]["auth"]["usrpwd"]
        buses["router-b"] = Bus(RUN, zenoh_config=str(_client_file(tmp_path, secrets, main, link["user"], link["password"])))
        keys = buses["replay"].keys
        watchers = [buses["replay"].session.declare_subscriber(keys.transitions + "/*", zenoh.handlers.FifoChannel(64)),
                    buses["launcher"].session.declare_subscriber(keys.stats + "/**", zenoh.handlers.FifoChannel(64))]
        weights = buses["actor-2"].session.declare_subscriber(keys.weights, zenoh.handlers.FifoChannel(64))

        def arrived(user: str, key: str, patience: float = 0.0) -> bool:
            """Whether a put of ``user`` on ``key`` reaches a watcher, putting again for up to
            ``patience`` seconds (the positive controls: the edge's link and its declarations
            take a moment)."""
            deadline = time.monotonic() + patience
            while True:
                buses[user].put(key, b"x")
                time.sleep(0.3)
                got = [sample for watcher in watchers for sample in iter(watcher.try_recv, None)]
                if got or time.monotonic() > deadline:
                    return bool(got)

        assert arrived("actor-2", keys.transitions_of("actor-2"), 5) and arrived("actor-2", keys.stats_of("actor", "actor-2"), 5)
        assert wait_for(lambda: (buses["learner"].put(keys.weights, b"w"), weights.try_recv())[1] is not None, 10,
                        what="the learner's weights at the edge's actor")
        assert arrived("router-b", keys.transitions_of("actor-2"), 5)  # the link's credential: what its host may do
        assert not arrived("actor-2", keys.transitions_of("actor-0"))
        assert not arrived("actor-2", keys.stats_of("learner", "0"))
        assert not arrived("router-b", keys.transitions_of("actor-0"))
        assert not arrived("router-b", keys.stats_of("replay", "0"))
        with pytest.raises(Unreachable):
            password = json.loads((edge_dir / "actor-2.json5").read_text())["transport"]["auth"]["usrpwd"]["password"]
            Bus(RUN, zenoh_config=str(_client_file(tmp_path, secrets, main, "actor-2", password)))
    finally:
        for bus in buses.values():
            bus.close()
        for hub in hubs:
            hub.terminate()
            hub.wait(timeout=10)


def _client_file(tmp_path, secrets, endpoint: str, user: str, password: str):
    path = tmp_path / f"as-{user}.json5"
    path.write_text(json.dumps({"mode": "client", "connect": {"endpoints": [endpoint]},
                                "transport": {"link": {"tls": {"root_ca_certificate": str(secrets / "ca.pem")}},
                                              "auth": {"usrpwd": {"user": user, "password": password}}}}))
    return path


def test_no_credentials_wrong_password_or_plain_tcp_cannot_open_a_session(secure_hub):
    secrets, endpoint = secure_hub
    ca = f"{secrets}/ca.pem"
    refused = {
        "no credentials": client_config(endpoint, **{"transport/link/tls/root_ca_certificate": ca}),
        "wrong password": client_config(endpoint, **{"transport/link/tls/root_ca_certificate": ca,
                                                      "transport/auth/usrpwd/user": "learner",
                                                      "transport/auth/usrpwd/password": "not-the-password"}),
        "another role's password": client_config(endpoint, **{
            "transport/link/tls/root_ca_certificate": ca, "transport/auth/usrpwd/user": "learner",
            "transport/auth/usrpwd/password": json.loads(open(f"{secrets}/actor.json5").read())
            ["transport"]["auth"]["usrpwd"]["password"]}),
        "no CA to check the router": client_config(endpoint, **{"transport/auth/usrpwd/user": "learner",
                                                                 "transport/auth/usrpwd/password": "x"}),
        "plain TCP": client_config("tcp/" + endpoint.split("/", 1)[1]),
    }
    for what, config in refused.items():
        with pytest.raises(zenoh.ZError):
            zenoh.open(config).close()
            pytest.fail(f"{what}: the session opened")
    # Bus says so by name: a client that cannot open raises Unreachable, and open_bus gives
    # up after its timeout with a message naming the endpoint.
    bad = os.path.join(os.path.dirname(secrets), "bad.json5")
    with open(bad, "w") as f:
        json.dump({"mode": "client", "connect": {"endpoints": [endpoint]},
                   "transport": {"link": {"tls": {"root_ca_certificate": ca}},
                                 "auth": {"usrpwd": {"user": "actor", "password": "wrong"}}}}, f)
    with pytest.raises(Unreachable):
        Bus(RUN, zenoh_config=bad)
    with pytest.raises(SystemExit, match=endpoint.replace(".", r"\.") + ".*credentials"):
        open_bus(RUN, threading.Event(), zenoh_config=bad, timeout=1.0)


def test_each_role_may_do_only_its_own_part(secure_hub):
    secrets, _ = secure_hub
    buses = {role: session(secrets, role) for role in ("launcher", "replay", "learner", "evaluator", "actor")}
    try:
        keys = buses["actor"].keys
        # Weights: the learner's arrive at the actors and evaluator; an actor's do not.
        actor_inbox = buses["actor"].session.declare_subscriber(keys.weights, zenoh.handlers.FifoChannel(16))
        evaluator_inbox = buses["evaluator"].session.declare_subscriber(keys.weights, zenoh.handlers.FifoChannel(16))
        time.sleep(0.5)
        buses["actor"].put(keys.weights, b"forged by an actor")
        buses["launcher"].put(keys.weights, b"forged by the operator")
        buses["learner"].put(keys.weights, b"genuine")
        assert received(evaluator_inbox) == [b"genuine"]
        assert b"genuine" in received(actor_inbox, 0)  # (a session always sees its own puts)
        # Control: the launcher's stop arrives; an actor's does not.
        replay_control = buses["replay"].session.declare_subscriber(keys.control, zenoh.handlers.FifoChannel(16))
        time.sleep(0.5)
        buses["actor"].put(keys.control, b"stop from an actor")
        buses["launcher"].put(keys.control, b"stop from the operator")
        assert received(replay_control) == [b"stop from the operator"]
        # Sample queries: the replay server's answer is heard (the positive control), and an
        # actor's, declared before it, never is.
        impostor = buses["actor"].session.declare_queryable(keys.sample, lambda query: query.reply(keys.sample, b"fake batch"))
        genuine = buses["replay"].session.declare_queryable(keys.sample, lambda query: query.reply(keys.sample, b"batch"))
        assert answers_once_heard(buses["learner"], keys.sample, b"batch") == [b"batch"]
        # ... and only the learner may ask: an actor's query reaches nobody (but itself).
        replies = [r.ok.payload.to_bytes() for r in buses["actor"].session.get(keys.sample, timeout=1.0) if r.ok]
        assert b"batch" not in replies
        # The learner answers weights/latest (the positive control); an actor that tries to is not heard.
        impostor_latest = buses["actor"].session.declare_queryable(keys.weights_latest,
                                                                   lambda query: query.reply(keys.weights_latest, b"fake"))
        genuine_latest = buses["learner"].session.declare_queryable(keys.weights_latest,
                                                                    lambda query: query.reply(keys.weights_latest, b"real"))
        assert answers_once_heard(buses["evaluator"], keys.weights_latest, b"real") == [b"real"]
        # Transitions: only actors insert them.
        replay_inbox = buses["replay"].session.declare_subscriber(keys.transitions + "/*", zenoh.handlers.FifoChannel(16))
        time.sleep(0.5)
        buses["learner"].put(keys.transitions_of("actor-0"), b"from the learner")
        buses["actor"].put(keys.transitions_of("actor-0"), b"from an actor")
        assert received(replay_inbox) == [b"from an actor"]
        # Reading: an actor cannot take the model's stats or other actors' episodes.
        spy = buses["actor"].session.declare_subscriber(keys.prefix + "/**", zenoh.handlers.FifoChannel(64))
        time.sleep(0.5)
        buses["learner"].put(keys.stats_of("learner", "0"), b"learner stats")
        buses["evaluator"].put(keys.evaluation, b"an evaluation")
        buses["learner"].put(keys.weights, b"weights for the actors")  # the positive control: it may read these
        assert received(spy) == [b"weights for the actors"]
        for entity in (impostor, genuine, impostor_latest, genuine_latest):
            entity.undeclare()
    finally:
        for bus in buses.values():
            bus.close()


def test_the_recorder_may_ask_an_actors_cache_by_number_and_an_actor_may_not(secure_hub):
    """The recorder's repair of a gap (``Inbox.ask_cached``) under the secure profile's rules:
    its query reaches the actor's cache; the same query from another actor is not answered."""
    secrets, _ = secure_hub
    buses = {role: session(secrets, role) for role in ("recorder", "actor-0", "actor-1")}
    try:
        keys = buses["recorder"].keys
        key = keys.episode_logs_of("actor", "actor-0")
        for i in range(5):
            buses["actor-0"].send_cached(key, "flow", 16, inserts=i, env_steps=i, credit=1, actors=1)
        inboxes = {role: buses[role].subscribe(keys.episode_logs + "/**", "flow", history=16) for role in ("recorder", "actor-1")}
        time.sleep(1.0)
        for inbox in inboxes.values():
            list(inbox.poll())  # the history each was given, if any
        got = {}
        for role, inbox in inboxes.items():
            inbox.ask_cached(keys.episode_logs_of("actor", "actor-0"), 1, 3)
        time.sleep(1.5)
        for role, inbox in inboxes.items():
            got[role] = [m["inserts"] for _, m in inbox.poll()]
        assert got["recorder"] == [1, 2, 3]  # the positive control
        assert got["actor-1"] == [], got
    finally:
        for bus in buses.values():
            bus.close()


def test_the_recorder_may_ask_an_actors_spool_and_an_actor_may_not(secure_hub, tmp_path):
    """A restarted actor's answers for its predecessor's spooled episodes
    (``Inbox.ask_spool``, common/episode_spool.py) under the secure profile's rules: the
    recorder's ask is answered on the actor's own key; another actor's goes unanswered."""
    from common.episode_spool import EpisodeSender
    from tests.test_episode_spool import send_grid_episodes

    secrets, _ = secure_hub
    buses = {role: session(secrets, role) for role in ("recorder", "actor-0", "actor-1")}
    try:
        keys = buses["recorder"].keys
        dead = session(secrets, "actor-0")  # the predecessor, its own process (its cache goes with it)
        predecessor = EpisodeSender(dead, "actor", "actor-0", 16, str(tmp_path), start=1)
        send_grid_episodes(predecessor, 1, range(3))
        predecessor.close()
        dead.close()
        successor = EpisodeSender(buses["actor-0"], "actor", "actor-0", 16, str(tmp_path), start=2)
        inboxes = {role: buses[role].subscribe(keys.episode_logs + "/**", "episode_log") for role in ("recorder", "actor-1")}
        time.sleep(1.0)
        for inbox in inboxes.values():
            inbox.ask_spool(keys.episode_logs_of("actor", "actor-0"), 1, 0, 2)
        got = {role: [] for role in inboxes}
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline:
            successor.answer()
            for role, inbox in inboxes.items():
                got[role] += [(m["fields"]["source_start"], m["episode"]) for _, m in inbox.poll()]
            time.sleep(0.05)
        assert got["recorder"] == [(1, 0), (1, 1), (1, 2)]  # the positive control
        assert got["actor-1"] == [], got
    finally:
        for bus in buses.values():
            bus.close()

@pytest.mark.live
def test_an_actor_with_an_identity_of_its_own_publishes_under_its_own_id_only(secure_hub):
    """actor-0's credentials: its own keys arrive (the positive control, key by key); the same
    messages under actor-1's keys, or under another role's, never do, and it cannot hold
    actor-1's liveliness token. The shared actor identity may still speak for any actor id
    (compose replicas), never for another role."""
    secrets, _ = secure_hub
    buses = {user: session(secrets, user) for user in ("launcher", "replay", "recorder", "actor-0", "actor")}
    keys = buses["launcher"].keys
    try:
        watchers = [  # who acts on each kind of key: replay, the recorder, the operator
            buses["replay"].session.declare_subscriber(keys.transitions + "/*", zenoh.handlers.FifoChannel(64)),
            buses["recorder"].session.declare_subscriber(keys.episode_logs + "/**", zenoh.handlers.FifoChannel(64)),
            buses["launcher"].session.declare_subscriber(keys.stats + "/**", zenoh.handlers.FifoChannel(64)),
            buses["launcher"].session.declare_subscriber(keys.episodes + "/**", zenoh.handlers.FifoChannel(64)),
        ]
        time.sleep(0.5)

        def arrived(user: str, key: str) -> bool:
            buses[user].put(key, f"{user} on {key}".encode())
            time.sleep(0.4)
            got = [sample for watcher in watchers for sample in iter(watcher.try_recv, None)]
            assert all(str(sample.key_expr) == key for sample in got)
            return bool(got)

        def sender_keys(role: str, ident: str) -> list[str]:
            return ([keys.transitions_of(ident)] if role == "actor" else []) + [
                keys.stats_of(role, ident), keys.episodes_of(role, ident), keys.episode_logs_of(role, ident)]

        own, other = sender_keys("actor", "actor-0"), sender_keys("actor", "actor-1")
        roles = sender_keys("learner", "0") + sender_keys("evaluator", "evaluator")
        assert [arrived("actor-0", key) for key in own] == [True] * 4  # positive control
        assert [arrived("actor-0", key) for key in other + roles] == [False] * (4 + 6)
        assert [arrived("actor", key) for key in other] == [True] * 4  # the shared identity: any actor
        assert [arrived("actor", key) for key in roles] == [False] * 6  # ... and no other role
        # Liveliness: actor-0 may hold its own token only.
        tokens = [buses["actor-0"].session.liveliness().declare_token(keys.alive_of("actor", ident))
                  for ident in ("actor-0", "actor-1")]
        time.sleep(0.5)
        alive = set(buses["launcher"].alive(timeout=1.0))
        assert "actor/actor-0" in alive and "actor/actor-1" not in alive, alive
        for token in tokens:
            token.undeclare()
    finally:
        for bus in buses.values():
            bus.close()


def test_an_actor_whose_id_is_not_its_credentials_is_refused_at_start(secure_hub, tmp_path):
    secrets, _ = secure_hub
    base = [sys.executable, "-m", "actors", "--run", RUN, "--run-dir", str(tmp_path / "run"),
            "--zenoh-config", f"{secrets}/actor-0.json5"]
    result = subprocess.run([*base, "--id", "actor-1"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert result.returncode == 78 and "credentials" in result.stderr and "--id actor-0" in result.stderr, result.stderr
    result = subprocess.run([*base[:-2], "--id", "evaluator"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert result.returncode != 0 and "takes the name of the evaluator role" in result.stderr, result.stderr


def test_permissions_cover_every_role_and_name_real_keys():
    from common.bus import Keys

    keys = Keys(RUN)
    assert set(PERMISSIONS) == set(ROLES)
    for role, granted in PERMISSIONS.items():
        for kind, names in granted.items():
            for name in names:
                assert hasattr(keys, name.split("/")[0]), f"{role} {kind}: {name} names no key of common.bus.Keys"


def test_zenoh_config_file_is_merged_and_bad_ones_are_named(tmp_path):
    path = tmp_path / "mine.json5"
    path.write_text('{ // json5, as zenohd takes it\n  transport: { link: { tx: { batch_size: 8192 } } },\n'
                    '  connect: { endpoints: ["tcp/10.1.2.3:7447"] } }')
    config, mode = make_config(zenoh_config=str(path))
    assert mode == "client"  # a router on another machine: everything through it
    assert json.loads(config.get_json("transport/link/tx/batch_size")) == 8192
    assert json.loads(config.get_json("transport/link/tx/lease")) == 3000  # ours, kept beside the file's
    config, _ = make_config(connect=["tcp/127.0.0.1:9"], zenoh_config=str(path))
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:9"]  # the flag wins
    path.write_text("{ transport: { link: { tx: { no_such_setting: 1 } } } }")
    with pytest.raises(ZenohConfigError, match="mine.json5.*no_such_setting"):
        make_config(zenoh_config=str(path))
    path.write_text("{ not json5 ")
    with pytest.raises(ZenohConfigError, match="mine.json5.*not valid json5"):
        make_config(zenoh_config=str(path))
    with pytest.raises(ZenohConfigError, match="cannot read"):
        make_config(zenoh_config=str(tmp_path / "missing.json5"))


def listeners(pids: set[int]) -> list[tuple[int, str, int]]:
    found = []
    for connection in psutil.net_connections(kind="inet"):
        if connection.status == psutil.CONN_LISTEN and connection.pid in pids:
            found.append((connection.pid, connection.laddr.ip, connection.laddr.port))
    return found


def run_and_watch_listeners(tmp_path, *flags, while_running=None) -> tuple[int, list, str, int]:
    """A short launcher run; every listening socket of its process tree while it trains.
    ``while_running(run_dir)`` is called once, when the run's bus endpoint is written."""
    run_dir = tmp_path / "run"
    log = open(tmp_path / "launcher.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "launcher", "--run-dir", str(run_dir), "--task", "stacking-2",
                             # Long enough for both actors to act: the rate limiter's slack lets
                             # the first one alone run ~2,000 steps ahead of the learner.
                             "--total-steps", "12000", "--epoch-steps", "4000", "--test-steps", "200",
                             "--min-replay", "300", *flags], cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
                            env=dict(os.environ, HOME=str(tmp_path)))
    seen, services = set(), set()
    try:
        deadline = time.monotonic() + 240
        while proc.poll() is None and time.monotonic() < deadline:
            try:
                tree = {proc.pid} | {c.pid for c in psutil.Process(proc.pid).children(recursive=True)}
            except psutil.NoSuchProcess:
                break
            services |= tree
            seen |= set(listeners(tree))
            if while_running is not None and (run_dir / ENDPOINT_FILE).exists():
                while_running(run_dir)
                while_running = None
            time.sleep(0.5)
        code = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        log.close()
    return code, sorted(seen), (tmp_path / "launcher.log").read_text()[-3000:], len(services)


# Connects to a Unix socket and says whether it could; with the system's Python (the test's
# venv may lie where another user cannot go).
PROBE = ("import socket, sys\ns = socket.socket(socket.AF_UNIX)\ntry:\n    s.connect(sys.argv[1])\n    print('connected')\n"
         "except OSError as e:\n    print(type(e).__name__)\n")


@pytest.mark.live
def test_a_default_run_is_reachable_by_its_own_user_only(tmp_path):
    """No network listener at all; the hub's Unix socket lies in an owner-only directory: this
    user's processes connect (the positive control), another user's cannot."""
    system_python, other_user = shutil.which("python3", path="/usr/bin:/bin"), shutil.which("runuser")
    probes = {}

    def probe(run_dir):
        endpoint = (run_dir / ENDPOINT_FILE).read_text().strip()
        assert endpoint.startswith("unixsock-stream/"), endpoint
        path = endpoint[len("unixsock-stream/"):]
        probes["endpoint"], probes["modes"] = endpoint, (stat.S_IMODE(os.stat(os.path.dirname(path)).st_mode),
                                                         stat.S_IMODE(os.stat(run_dir).st_mode),
                                                         stat.S_IMODE(os.stat(run_dir / ENDPOINT_FILE).st_mode))
        probes["owner"] = subprocess.run([sys.executable, "-c", PROBE, path], capture_output=True, text=True).stdout.strip()
        status = subprocess.run([sys.executable, "-m", "launcher.status", "--run", str(run_dir), "--seconds", "1"],
                                cwd=ROOT, capture_output=True, text=True, timeout=60)
        probes["status"] = status.stdout + status.stderr
        if os.getuid() == 0 and system_python and other_user:
            probes["nobody"] = subprocess.run([other_user, "-u", "nobody", "--", system_python, "-c", PROBE, path],
                                              capture_output=True, text=True, timeout=30).stdout.strip()

    code, seen, log, processes = run_and_watch_listeners(tmp_path, while_running=probe)
    assert code == 0, log
    assert processes >= 6  # launcher, hub, replay, learner, evaluator, recorder, actors were all watched
    assert seen == [], seen  # not even loopback: services are clients of the hub, which listens on the socket
    assert probes["modes"] == (0o700, 0o700, 0o600), probes
    assert probes["owner"] == "connected" and "replay/0" in probes["status"], probes
    if "nobody" not in probes:
        pytest.skip("no second user to try (needs root, runuser and /usr/bin/python3)")
    assert probes["nobody"] == "PermissionError", probes
    # The socket's directory and the endpoint file go with the run.
    assert not os.path.exists(os.path.dirname(probes["endpoint"][len("unixsock-stream/"):]))
    assert not (tmp_path / "run" / ENDPOINT_FILE).exists()


@pytest.mark.live
def test_a_secure_run_trains_and_ends_cleanly_over_tls_only(tmp_path):
    port = free_port()
    code, seen, log, _ = run_and_watch_listeners(tmp_path, "--secure", "--listen", f"tcp/127.0.0.1:{port}")
    assert code == 0, log
    assert "final test epoch 3" in log and "secure profile" in log
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["env_steps"] >= 12000 and summary["restarts"] == [] and summary["failed"] is None
    assert os.path.exists(tmp_path / "run" / "best.pt")
    # The only listener is the hub's TLS port.
    assert {(ip, p) for _, ip, p in seen} == {("127.0.0.1", port)}, seen
    episodes = os.listdir(tmp_path / "run" / "episodes")
    assert {"actor-0", "actor-1", "evaluator"} <= set(episodes), episodes  # the recorder got them all
    assert stat.S_IMODE(os.stat(tmp_path / "run" / "secrets").st_mode) == 0o700
    # each actor on an identity of its own, which the hub lets publish under its own id only
    profile = set(os.listdir(tmp_path / "run" / "secrets"))
    assert {"actor-0.json5", "actor-1.json5"} <= profile and "actor.json5" not in profile, profile
    # No password in any output of the run: the launcher's whole output and every service's log.
    passwords = [line.split(":", 1)[1] for line in open(tmp_path / "run" / "secrets" / "passwords.txt").read().split()]
    outputs = {"launcher.log": (tmp_path / "launcher.log").read_text()}
    outputs.update({p.name: p.read_text(errors="replace") for p in (tmp_path / "run" / "logs").glob("*.log")})
    assert len(passwords) >= 6 and len(outputs) >= 6, (len(passwords), sorted(outputs))
    assert not [name for name, text in outputs.items() if any(p in text for p in passwords)]


@pytest.mark.live
def test_an_actor_added_to_a_running_secure_run_plays_under_the_identity_made_for_it(tmp_path):
    """The router's users and rules are fixed when it starts, so an actor added later gets an
    identity made beforehand (`launcher.security --actor ID`): started once the run trains,
    with that one file, it joins, takes the run's configuration, its episodes reach the
    recorder under its id, and it ends with the run (docs/SECURITY.md, "Actors on another
    machine")."""
    from tests.helpers import stop

    port = free_port()
    secrets = tmp_path / "secrets"
    generate(str(secrets), "run", connect=f"tls/127.0.0.1:{port}", listen=f"tls/127.0.0.1:{port}",
             actors=["actor-0", "remote-7"])
    added = {}

    def add_actor(run_dir):
        deadline = time.monotonic() + 120
        while not (run_dir / "episodes" / "actor-0").exists():  # the run trains without it
            assert time.monotonic() < deadline, "the run's own actor made no episode"
            time.sleep(0.5)
        added["log"] = open(tmp_path / "remote-7.log", "w")
        added["proc"] = subprocess.Popen([sys.executable, "-m", "actors", "--run", "run",
                                          "--zenoh-config", str(secrets / "remote-7.json5")], cwd=ROOT,
                                         stdout=added["log"], stderr=subprocess.STDOUT, env=dict(os.environ, HOME=str(tmp_path)))

    try:
        # A budget that outlasts the added actor's start (~10 s: pybullet, the configuration,
        # replay's flow): it must join while the run trains, not after.
        code, _, log, _ = run_and_watch_listeners(tmp_path, "--secure", "--secrets", str(secrets), "--actors", "1",
                                                  "--listen", f"tls/127.0.0.1:{port}", "--total-steps", "100000",
                                                  "--epoch-steps", "25000", while_running=add_actor)
        assert code == 0, log
        assert "proc" in added, "the run's endpoint was never written"
        remote_code = added["proc"].wait(timeout=60)
    finally:
        if "proc" in added:
            stop(added["proc"], timeout=20)
            added["log"].close()
    remote_log = (tmp_path / "remote-7.log").read_text(errors="replace")
    assert remote_code == 0, remote_log[-3000:]
    sources = {json.loads(line)["source"] for line in open(tmp_path / "run" / "episodes" / "index.jsonl")}
    assert {"actor-0", "remote-7", "evaluator"} <= sources, sources
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["final_stats"]["actor/remote-7"]["steps"] > 0 and summary["restarts"] == []


def test_the_hub_drops_a_message_larger_than_the_wire_carries_as_it_arrives(tmp_path):
    """Zenoh's receive limit (common/bus.py) drops an oversized put at the hub once its
    fragments pass the limit; the same sender's next message still arrives (the positive
    control). The hub holds at most about one limit's worth (under Zenoh's default of 1 GiB, a
    300 MiB put would be reassembled whole)."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    hub = subprocess.Popen([sys.executable, "-m", "launcher.hub", "--listen", endpoint], cwd=ROOT,
                           stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    sender = receiver = None
    try:
        sender = open_bus("limits", connect=[endpoint], timeout=30)
        receiver = open_bus("limits", connect=[endpoint], timeout=30)
        got = []
        subscriber = receiver.session.declare_subscriber("tgs/limits/big", lambda s: got.append(len(s.payload.to_bytes())))
        time.sleep(0.5)
        rss_before = psutil.Process(hub.pid).memory_info().rss
        sender.put("tgs/limits/big", b"x" * 1000)
        sender.put("tgs/limits/big", b"x" * (300 << 20))
        sender.put("tgs/limits/big", b"y" * 1000)
        deadline = time.monotonic() + 10
        while len(got) < 2 and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(1.0)  # room for the big one to arrive, were it let through
        grown = psutil.Process(hub.pid).memory_info().rss - rss_before
        subscriber.undeclare()
        assert got == [1000, 1000], got
        assert grown < RX_MESSAGE_LIMIT + (30 << 20), f"the hub grew by {grown >> 20} MiB"
    finally:
        for bus in (sender, receiver):
            if bus is not None:
                bus.close()
        hub.terminate()
        hub.wait(timeout=30)


# -- identity from the key, never from the payload (every run, secure or not) ------------------------


@pytest.fixture
def local_bus():
    bus = Bus("identity")  # no endpoints: every put is delivered to this process's own subscribers
    yield bus
    bus.close()


ACTOR_STATS = dict(steps=1, episodes=1, weight_version=1, weight_load_latency_ms=None, epsilon=0.5, throttled_s=0.0, flow_age_s=None,
                   dropped={})
LEARNER_STATS = dict(updates=7, version=3, incarnation=1, loss=0.1, q_mean=0.2, updates_per_s=10.0, device="cpu", wait_s=0.0,
                     dropped={})


def test_stats_are_keyed_by_the_key_and_a_forged_role_is_dropped_and_counted(local_bus):
    """An actor's stats claiming role learner (the measured attack: 'learner/forged' in
    summary.json; a forged 'learner/0' could hide a hung learner) never reach the monitor
    or `make status`; the same payload from the learner's key does."""
    from launcher.monitor import Monitor
    from launcher.status import collect

    bus, keys = local_bus, local_bus.keys
    monitor = Monitor(bus, total_steps=1000)
    forged = dict(role="learner", source="0", fields=LEARNER_STATS)
    bus.send(keys.stats_of("learner", "0"), "stats", **forged)  # positive control: the right key
    bus.send(keys.stats_of("actor", "actor-0"), "stats", role="actor", source="actor-0", fields=ACTOR_STATS)
    monitor.poll()
    assert set(monitor.stats) == {"learner/0", "actor/actor-0"} and bus.dropped["sender_mismatch"] == 0
    monitor.stats.clear(), monitor.seen_at.clear()
    bus.send(keys.stats_of("actor", "actor-0"), "stats", **forged)
    bus.send(keys.stats_of("actor", "actor-0"), "stats", **dict(forged, source="forged"))
    bus.send(keys.stats_of("actor", "actor-0"), "stats", role="actor", source="actor-1", fields=ACTOR_STATS)
    monitor.poll()
    assert monitor.stats == {} and monitor.seen_at == {} and bus.dropped["sender_mismatch"] == 3
    # launcher.status listens the same way (its own inbox: a second subscriber of stats/**)
    def send_both():
        time.sleep(0.3)
        bus.send(keys.stats_of("actor", "actor-0"), "stats", **forged)
        bus.send(keys.stats_of("learner", "0"), "stats", **forged)

    sender = threading.Thread(target=send_both)
    sender.start()
    seen = collect(bus, 1.0)
    sender.join()
    assert set(seen) == {"learner/0"}, seen


def episode_log_message(source: str, role: str = "actor", target: str = "t") -> dict:
    from common.environment_loop import Step
    from common.episode_buffer import EpisodeBuffer

    log = EpisodeBuffer()
    log.begin({"observation": np.zeros((64, 64), np.uint8), "desired_goal": np.zeros((64, 64), np.uint8)})
    log.step(Step(2, 0.0, {"observation": np.ones((64, 64), np.uint8)}, True, False, {}, np.zeros(3, np.float32)))
    fields = {"return": 0.0, "length": 1, "success": False, "OR": None, "reason": "r", "target": target, "epsilon": 0.1,
              "weight_version": 0}
    return dict(role=role, source=source, episode=0, fields=fields, **log.message_fields())


def test_an_episode_log_is_written_under_its_keys_source_and_a_forged_source_is_dropped(local_bus, tmp_path):
    """An actor's episode claiming source evaluator (the measured attack: written under
    episodes/evaluator/) is dropped and counted; the same episode on its own key is written."""
    from recorder.episode_files import read_index
    from recorder.service import Recorder

    bus, keys = local_bus, local_bus.keys
    recorder = Recorder(TrainConfig(task="stacking-2").resolve(), bus, "identity", str(tmp_path))

    def deliver():
        for _, message in recorder.inbox.poll():
            recorder.write_or_drop(message)

    bus.send(keys.episode_logs_of("actor", "actor-0"), "episode_log", **episode_log_message("actor-0", target="own"))
    bus.send(keys.episode_logs_of("evaluator", "evaluator"), "episode_log",
             **episode_log_message("evaluator", role="evaluator", target="evaluator's"))
    deliver()
    index = tmp_path / "episodes" / "index.jsonl"
    assert [(e["role"], e["source"], e["target"]) for e in read_index(str(index))] == [
        ("actor", "actor-0", "own"), ("evaluator", "evaluator", "evaluator's")]  # positive controls
    for key, message in [
        (keys.episode_logs_of("actor", "actor-0"), episode_log_message("evaluator", target="forged")),
        (keys.episode_logs_of("actor", "actor-0"), episode_log_message("evaluator", role="evaluator", target="forged")),
        (keys.episode_logs_of("actor", "actor-0"), episode_log_message("actor-1", target="forged")),
        # a key of its own that takes another role's name: the recorder's directories are by source
        (keys.episode_logs_of("actor", "evaluator"), episode_log_message("evaluator", target="forged")),
        (keys.episode_logs_of("actor", "evaluator-heldout"), episode_log_message("evaluator-heldout", target="forged")),
    ]:
        bus.send(key, "episode_log", **message)
    deliver()
    recorder.close()
    assert bus.dropped["sender_mismatch"] == 5 and recorder.episodes == 2
    assert [e["target"] for e in read_index(str(index))] == ["own", "evaluator's"]
    assert sorted(os.listdir(tmp_path / "episodes")) == ["actor-0", "episode.rbl", "evaluator", "index.jsonl"]


def test_transitions_forged_for_another_actor_are_dropped_and_its_own_chunks_still_go_in(local_bus):
    """Replay tracks each source's open episode: chunks claiming source actor-0 on another
    actor's key (the measured attack) made replay drop actor-0's own next chunks as orphans.
    Now they are dropped and counted, actor-0's episode goes on; the same forged chunk under
    its true sender's key is taken (the positive control)."""
    from replay.server import ReplayServer

    bus, keys = local_bus, local_bus.keys
    config = TrainConfig(task="stacking-2").resolve()
    server = ReplayServer(config, bus)
    tag = DataContract.from_config(config).tag
    side = DataContract.from_config(config).frame_shape[0]

    def chunk(source, episode, index):
        frames = np.zeros((3 if index == 0 else 2, side, side), np.uint8)
        start = 0 if index == 0 else 3 + 2 * (index - 1)
        first = max(start - 1, 0)
        return dict(source=source, contract=tag, episode=episode, chunk=index, frame_start=start, frames=frames,
                    goal=frames[0] if index == 0 else None, obs_index=np.array([first, first + 1], np.int32),
                    next_index=np.array([first + 1, first + 2], np.int32), actions=np.array([1, 2], np.uint8),
                    rewards=np.zeros(2, np.float32), discounts=np.full(2, 0.9, np.float32), last=False,
                    hindsight_goals=np.zeros((0, side, side), np.uint8), goal_ref=np.array([-1, -1], np.int32),
                    priorities=np.array([-1, -1], np.float32))

    def deliver():
        for _, message in server.inbox.poll():
            server.insert(message)

    bus.send(keys.transitions_of("actor-0"), "transitions", **chunk("actor-0", 5, 0))
    bus.send(keys.transitions_of("actor-1"), "transitions", **chunk("actor-1", 9, 0))  # the positive control
    deliver()
    assert server.limiter.inserts == 4 and not bus.dropped
    bus.send(keys.transitions_of("actor-1"), "transitions", **chunk("actor-0", 9, 0))  # forged: a new episode of actor-0
    deliver()
    assert bus.dropped["sender_mismatch"] == 1 and server.limiter.inserts == 4
    for index in (1, 2):  # actor-0's episode 5 goes on: no orphan
        bus.send(keys.transitions_of("actor-0"), "transitions", **chunk("actor-0", 5, index))
    deliver()
    assert server.limiter.inserts == 8 and bus.dropped["orphan_chunk"] == 0, dict(bus.dropped)
    # A put on a wildcard reaches every subscriber of its keys (Zenoh delivers it with the
    # wildcard as its key), and names no sender.
    for wildcard in ("*", "**"):
        bus.send(keys.transitions_of(wildcard), "transitions", **chunk(wildcard, 5, 3))
    deliver()
    assert bus.dropped["bad_name"] == 2 and server.limiter.inserts == 8


def test_a_profile_without_an_identity_for_every_actor_is_refused_before_the_run_starts(tmp_path):
    secrets = tmp_path / "secrets"
    generate(str(secrets), "run", actors=["actor-0"])
    started = time.monotonic()
    result = subprocess.run([sys.executable, "-m", "launcher", "--secure", "--secrets", str(secrets), "--actors", "2",
                             "--listen", f"tcp/127.0.0.1:{free_port()}", "--run-dir", str(tmp_path / "run")],
                            cwd=ROOT, capture_output=True, text=True, timeout=120, env=dict(os.environ, HOME=str(tmp_path)))
    assert result.returncode != 0 and "no identity for actor-1" in result.stderr, result.stderr[-2000:]
    assert time.monotonic() - started < 60 and not (tmp_path / "run" / "summary.json").exists()


def test_a_flood_of_idle_sessions_and_bare_sockets_does_not_lock_a_service_out(tmp_path):
    """Hundreds of idle Zenoh sessions (Zenoh's default settings, as anyone's client has) and
    bare TCP connections that never finish a handshake: a service still opens its session
    within seconds, and its messages arrive (once ~350 such sessions locked every newcomer out,
    and 200 bare sockets made the hub refuse new sessions at once)."""
    import socket

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    flood, sockets, buses = [], [], []
    with running_hub(tmp_path, endpoint):
        try:
            deadline = time.monotonic() + 30
            while True:
                try:
                    sockets.append(socket.create_connection(("127.0.0.1", port), timeout=1))
                    break
                except OSError:
                    assert time.monotonic() < deadline, (tmp_path / "hub.log").read_text()
                    time.sleep(0.2)
            for _ in range(450):
                flood.append(zenoh.open(client_config(endpoint)))
            sockets += [socket.create_connection(("127.0.0.1", port), timeout=5) for _ in range(300)]
            started = time.monotonic()
            buses = [open_bus(RUN, threading.Event(), connect=[endpoint], timeout=20) for _ in range(2)]
            assert time.monotonic() - started < 10
            inbox = buses[1].subscribe(buses[1].keys.control, "control")
            time.sleep(0.5)
            buses[0].send(buses[0].keys.control, "control", command="stop")
            message = inbox.wait(5)
            assert message is not None and message["command"] == "stop"  # the service's session works
        finally:
            for closable in (*buses, *flood, *sockets):
                closable.close()
