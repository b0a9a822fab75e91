"""python -m launcher (what `make run` runs): a whole training run on one machine.

Starts the embedded Zenoh hub, then the replay server, the learner, the
evaluator and N actors, each its own process (started fresh with subprocess, never forked
from a process with a Zenoh session). Shows a progress bar (environment steps, learner
updates, weight version, exploration, SR and OR of the last test epoch, restarts) and ends
when the final test epoch is in, or on Ctrl-C: actors stop first, then the evaluator, the
learner (which saves a checkpoint) and the replay server (which saves a snapshot), then the
hub. Every child's output goes to <run-dir>/logs/.

The hub listens, by default, on a Unix socket in a fresh directory only this user can enter
(mode 0700; its endpoint is in <run-dir>/endpoint, which `make status` reads): other users
of the machine cannot reach the run. --listen tcp/0.0.0.0:7447 opens it to other machines
(with --secure: TLS, a password per role and access rules; without, anyone who reaches the
port can read and steer the run).

A service that dies or hangs is restarted (launcher/supervisor.py); the run gives up only
when one role fails repeatedly within a short window. Restarts are in the progress line,
in `make status`, in summary.json and in logs/launcher.log.

With --connect ENDPOINT the services join a router elsewhere instead of the embedded hub;
if that router cannot be reached within --connect-timeout seconds the launcher says so and
ends.

--roles: the roles this launcher supervises (default all of them, as above), so that a run can
span hosts: one launcher per host, each with its share. The launcher without --connect starts
the hub, as above; the others --connect to it. The launcher of replay is the run's home: its
flags are the run's configuration, and replay serves it on the bus; any other launcher takes it
from there as a remote actor does (`common.service.config_from_bus`), writes only its logs and
summary.json into its own run directory, and gives its actors ids from --first-actor on. The
launcher of the evaluator ends the run as above; the others end when they hear the run's stop
on the bus (the evaluator's, after its final test, or the one a launcher sends as it stops the
run). Ctrl-C on a host stops the whole run, unless that host runs only actors: actors join and
leave a run freely. The launcher that stops the run keeps its router up, sending the stop
again, until every other launcher has said it ended (up to --hosts-stop-wait seconds), so
that a host cut off when the stop went out hears it once its link is back.

--router-link ENDPOINT: a launcher that joins starts a hub of its own, linked to the router at
ENDPOINT (a router mesh: docs/ARCHITECTURE.md), and its services attach to that local hub
instead of crossing the network one session each. While the run's home (its replay server) is
not heard on this host for 5 s (``launcher.monitor.RUN_UNREACHABLE_S``; a cut link), the progress line says
`run=unreachable` and the outage goes into summary.json (`run_unreachable`) when it ends. Unheard
for --run-lost-timeout seconds (180), the run is taken as lost (it may have ended while this
host was cut off past the home's --hosts-stop-wait): the launcher stops its services and exits 1.

--secure: the bus takes TLS only, a password per role and per actor, and access rules that
let each role do only its own part, and each actor publish under its own id only
(docs/SECURITY.md). Its certificates, passwords and Zenoh configs are
generated into <run-dir>/secrets (owner-only) unless --secrets names a directory made by
`python -m launcher.security`.
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time

from tqdm import tqdm

from common.bus import UNIX_SOCKET, Bus, ZenohConfigError, open_bus
from common.cli import program_name
from common.config import TrainConfig, add_config_arguments, config_from_args, config_given
from common.service import (PARENT_ENV, StatsPublisher, add_zenoh_config_argument, config_from_bus, container_id,
                            kill_showing_stacks, make_run_dir, set_on_signals)
from common.results import (best_evaluation, describe_best, describe_test_epoch, final_test_done, paper_sr,
                            read_evaluations, read_final_test, test_table)
from common import roles
from common.wire import WireError, check_name
from launcher.curves import TrainingCurves
from launcher.endpoint import private_endpoint, remove_endpoint, write_endpoint
from launcher.monitor import Monitor, RunReach
from launcher.supervisor import Supervisor

STOP_ORDER = (*sorted(roles.SUPERVISED, key=lambda name: roles.BY_NAME[name].stop_rank), "hub")
# The live view outlasts the services: their last stats are drawn, then the curves close.
LAST_TO_STOP = ("web",)
# How long a joined launcher keeps its router up at its end for the run's home to confirm that
# it heard this launcher's last heartbeat (``heard_ended``).
HOME_CONFIRM_WAIT_S = 5.0
# Such a launcher re-sends its last heartbeat every 0.5 s until it reads it was heard: one quiet
# for this long has read it (or is gone), and the home may let its router go.
CONFIRMED_QUIET_S = 0.75
# A joined launcher with a router of its own (--router-link) that has not heard the run for this
# long restarts that router: a fresh link. After a router's restart under load, Zenoh's routing
# between routers did not always recover (the link up, nothing routed for minutes: the mesh
# test; upstream eclipse-zenoh/zenoh#1886). During a real cut it costs a second of the local bus.
RELINK_AFTER_S = 45.0
# The roles a launcher can supervise (--roles), in the order they start (the roster's). The hub
# is none of them: the launcher without --connect starts it.
ROLES = roles.SUPERVISED


def _check_web(args) -> None:
    """--web, before anything is written: a viewer of its own, and both its ports free."""
    if args.web is None:
        return
    if args.rerun_connect:
        raise SystemExit("error: --web and --rerun-connect each stream the curves to a viewer of their own; give one")
    for port in (args.web, args.web + 1):
        with socket.socket() as probe:
            try:
                probe.bind(("127.0.0.1", port))
            except OSError as error:
                raise SystemExit(f"error: --web {args.web}: port {port} on 127.0.0.1 is taken ({error.strerror}); "
                                 f"give another, e.g. --web {args.web + 10}") from None


def _port(text: str) -> int:
    """--web: a TCP port for the page, with room for the proxy's on the next one."""
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 1 <= port <= 65534:
        raise argparse.ArgumentTypeError(f"a port from 1 to 65534 (the proxy takes the next one), got {port}")
    return port


def _roles(text: str) -> tuple[str, ...]:
    """--roles: comma-separated role names, each one of ``ROLES``."""
    given = [r.strip() for r in text.split(",") if r.strip()]
    for role in given:
        if role not in ROLES:
            raise argparse.ArgumentTypeError(f"unknown role {role!r} (allowed: {', '.join(ROLES)})")
    if not given:
        raise argparse.ArgumentTypeError(f"name at least one role (allowed: {', '.join(ROLES)})")
    return tuple(role for role in ROLES if role in given)


def parse(argv):
    parser = argparse.ArgumentParser(prog=program_name(), description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run-dir", default=None,
                        help="run directory (default runs/<time>-<task>-<agent>, or runs/<run> with --run)")
    parser.add_argument("--run", default=None, metavar="NAME",
                        help="the run's name on the bus (default: the run directory's name); a launcher without replay "
                             "joins the run of this name")
    parser.add_argument("--roles", type=_roles, default=ROLES, metavar="ROLE[,ROLE...]",
                        help=f"the roles this launcher supervises, of {', '.join(ROLES)} (default: all); the others run "
                             "on other hosts, each under a launcher of its own (see above)")
    parser.add_argument("--first-actor", type=int, default=0, metavar="K",
                        help="this launcher's actors are actor-K ... actor-(K+N-1) for --actors N: on several hosts, "
                             "give each its own range (their ids and seeds follow it)")
    parser.add_argument("--listen", default=None,
                        help="endpoint of the embedded hub (default: a Unix socket only this user can reach; "
                             "tcp/0.0.0.0:7447 lets other machines join, with --secure best)")
    parser.add_argument("--connect", default=None, help="join the router at this endpoint instead of starting a hub")
    parser.add_argument("--router-link", default=None, metavar="ENDPOINT",
                        help="a launcher that joins a run: start a hub of its own linked to the router at ENDPOINT "
                             "(a router mesh) and attach this host's services to it")
    parser.add_argument("--secure", action="store_true",
                        help="TLS, a password per role and access control on the bus (secrets in <run-dir>/secrets)")
    parser.add_argument("--secrets", default=None, metavar="DIR",
                        help="with --secure: use this directory made by `python -m launcher.security` (generated if absent)")
    add_zenoh_config_argument(parser)
    parser.add_argument("--no-episode-logs", action="store_true", help="no MCAP/Rerun episode logs (no recorder)")
    parser.add_argument("--rrd-every", type=int, default=1, help="a Rerun .rrd for every K-th episode of each actor (MCAP gets every one)")
    parser.add_argument("--rerun-connect", default=None, help="stream training curves to a Rerun viewer (e.g. rerun+http://127.0.0.1:9876/proxy)")
    parser.add_argument("--web", type=_port, nargs="?", const=9090, default=None, metavar="PORT",
                        help="a live view in the browser: Rerun's web viewer on http://127.0.0.1:PORT (default 9090; "
                             "its gRPC proxy on PORT+1) with the curves and the newest test episode while the run trains")
    parser.add_argument("--stop-timeout", type=float, default=30.0, help="seconds a service gets to stop before it is killed")
    parser.add_argument("--connect-timeout", type=float, default=60.0,
                        help="seconds to wait for the router (--connect) before giving up")
    parser.add_argument("--run-lost-timeout", type=float, default=180.0,
                        help="a launcher that joined a run gives up (exit 1) when the run's home has not been heard "
                             "this long: the run ended unheard, or this host's link is down")
    parser.add_argument("--hosts-stop-wait", type=float, default=20.0,
                        help="at the run's end, the launcher that stops the run keeps its router up and sends the stop "
                             "again for up to this long, until every other launcher heard lately has said it ended "
                             "(a host cut off when the stop went out hears it once its link is back)")
    parser.add_argument("--hang-timeout", type=float, default=60.0,
                        help="a service whose stats or liveliness token are missing this long is killed and restarted")
    parser.add_argument("--max-failures", type=int, default=5,
                        help="give up when one role fails this many times within --failure-window seconds")
    parser.add_argument("--failure-window", type=float, default=300.0, help="see --max-failures")
    add_config_arguments(parser)
    args = parser.parse_args(argv)
    if args.rrd_every < 1:
        parser.error(f"--rrd-every must be >= 1, got {args.rrd_every}")
    for name in ("stop_timeout", "connect_timeout", "run_lost_timeout", "hosts_stop_wait", "hang_timeout", "failure_window"):
        if getattr(args, name) <= 0:
            parser.error(f"--{name.replace('_', '-')} must be > 0, got {getattr(args, name)}")
    if args.max_failures < 1:
        parser.error(f"--max-failures must be >= 1, got {args.max_failures}")
    if args.first_actor < 0:
        parser.error(f"--first-actor must be >= 0, got {args.first_actor}")
    if args.run is not None:
        try:
            check_name(args.run, "run name")  # a chunk of every key of the run
        except WireError as error:
            parser.error(f"--run: {error}")
    if args.router_link is not None:
        if args.connect:
            parser.error("--router-link starts a hub of this host's own; --connect joins a router without one: give one of them")
        if "replay" in args.roles:
            parser.error("--router-link is for a launcher that joins a run (without replay); the run's home runs the main "
                         "router (--listen) that the others link to")
        if args.secure and not args.secrets:
            parser.error("--router-link with --secure runs this host's edge router of the run's secure profile: give its "
                         "directory, --secrets DIR (`python -m launcher.security --edge NAME:ACTOR-IDS` writes "
                         "edge-NAME/; docs/SECURITY.md)")
        if not args.router_link.startswith(("tls/",) if args.secure else ("tcp/", "tls/")):
            parser.error(f"--router-link {args.router_link!r}: a router on another host is reached at "
                         + ("tls/HOST:PORT with --secure" if args.secure else "tcp/HOST:PORT"))
    if "replay" not in args.roles:  # joining a run: its configuration is the bus's
        if args.run is None and args.run_dir is None:
            parser.error("a launcher without replay joins a run: name it with --run NAME")
        if config_given(argparse.Namespace(**dict(vars(args), actors=None))):
            parser.error("a launcher without replay takes the run's configuration from the bus (its replay serves it); "
                         "give run flags, --actors aside, to the launcher of replay")
        if args.secure and args.router_link is None:
            parser.error("--secure with a launcher that joins a run needs a router of its own here (--router-link "
                         "tls/HOST:PORT and --secrets with this host's edge directory), or join with "
                         "`python -m actors --zenoh-config <its identity>` (docs/SECURITY.md)")
    if args.secrets and not args.secure:
        parser.error("--secrets goes with --secure")
    if args.secure and args.zenoh_config:
        parser.error("--secure writes one Zenoh config per role; give your own with --secrets DIR, not --zenoh-config")
    if args.secure and args.listen is None:
        args.listen = "tls/127.0.0.1:7447"
    if args.secure and args.listen.startswith("tcp/"):
        args.listen = "tls/" + args.listen[4:]
    if args.secure and args.listen.startswith(UNIX_SOCKET):
        parser.error("--secure is TLS between machines; a Unix socket (the default without --listen) needs none")
    return args


def _host_port(endpoint: str) -> tuple[str, int]:
    address = endpoint.split("/", 1)[1]
    host, _, port = address.rpartition(":")
    if not port.isdigit():
        raise SystemExit(f"error: endpoint {endpoint!r} must look like tcp/HOST:PORT")
    return host.strip("[]"), int(port)


ANY_HOST = ("0.0.0.0", "", "::")


def _reachable(host: str) -> str:
    """Where this machine reaches a listener on ``host`` (one on every interface: loopback)."""
    return "127.0.0.1" if host in ANY_HOST else host


def _reachable_endpoint(listen: str) -> str:
    """Where this machine's services reach a hub listening on ``listen``."""
    if listen.startswith(UNIX_SOCKET):
        return listen
    host, port = _host_port(listen)
    return f"{listen.split('/')[0]}/{_reachable(host)}:{port}"


def _wait_for_hub(endpoint: str, timeout: float, proc) -> None:
    if endpoint.startswith(UNIX_SOCKET):
        family, address, where = socket.AF_UNIX, endpoint[len(UNIX_SOCKET):], endpoint[len(UNIX_SOCKET):]
    else:
        host, port = _host_port(endpoint)
        family, address, where = socket.AF_INET6 if ":" in host else socket.AF_INET, (host, port), f"{host}:{port}"
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"error: the hub exited at start (is {where} already in use?); see its log")
        try:
            with socket.socket(family, socket.SOCK_STREAM) as probe:
                probe.settimeout(0.5)
                probe.connect(address)
                return
        except OSError:
            time.sleep(0.1)
    raise SystemExit(f"error: the hub did not start listening on {where} within {timeout:.0f} s")


class Launcher:
    def __init__(self, args):
        self.args = args
        self.roles = args.roles
        # The launcher of replay is the run's home: its flags are the run's configuration (replay
        # serves it on the bus), its run directory holds config.json. Any other takes the
        # configuration from the bus once it is connected (start).
        self.home = "replay" in self.roles
        self.config = config_from_args(args) if self.home else None
        if args.run_dir or args.run:
            self.run_dir = os.path.abspath(args.run_dir or os.path.join("runs", args.run))
        else:
            c, stamp = self.config, datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
            self.run_dir = os.path.abspath(os.path.join("runs", f"{stamp}-{c.task.replace(':', '-')}-{c.agent}-{c.reward}"))
        self.run = args.run or os.path.basename(self.run_dir)
        config_path = os.path.join(self.run_dir, "config.json")
        self.continued = self.home and os.path.exists(config_path)
        if not self.home and os.path.exists(config_path):
            # On the home's machine, the home's directory: this launcher's summary and log would mix with its.
            raise SystemExit(f"error: {self.run_dir} is a run's own directory (it holds config.json): give this "
                             "launcher a --run-dir of its own")
        if self.home and self.config.init_weights and not self.continued:
            _check_initial_weights(self.config)
        make_run_dir(os.path.join(self.run_dir, "logs"))
        os.chmod(self.run_dir, 0o700)  # checkpoints, logs and secrets are the owner's alone
        if self.continued:
            self.config = _keep_replay_capacity(config_path, self.config, given=args.replay_capacity is not None)
            self.changed = _changed_fields(config_path, json.loads(self.config.to_json()))
        if self.home:
            with open(config_path, "w") as f:
                json.dump(json.loads(self.config.to_json()), f, indent=1, sort_keys=True)
        # launcher/0 is the home's stats (make status, the tests); any other launcher's are its host's and pid's.
        self.stats_id = "0" if self.home else container_id()
        # Stopping this launcher stops the run for every host, unless all it runs are actors:
        # those join and leave a run freely, as `python -m actors` on another machine does.
        self.joined = bool(args.connect or args.router_link)  # the run's main router is elsewhere
        self.stops_run = self.roles != ("actor",) or not self.joined
        self.control = None  # without the evaluator: where the run's stop is heard (start)
        self.stop_heard_at: float | None = None  # when the run's stop first came (heard_stop)
        self.supervisor = Supervisor(self._spawn, hang_timeout=args.hang_timeout, max_failures=args.max_failures,
                                     failure_window=args.failure_window, report=self.say)
        self.bus: Bus | None = None
        self.stopping = threading.Event()  # Ctrl-C / SIGTERM
        self.interrupts = 0  # how many: one more cuts the wait for joined hosts short
        self._relinked_at = 0.0  # the outage's length at this host's last fresh router link
        self.failed: str | None = None
        self.unconfirmed_hosts: list[str] = []  # launchers that never said they heard the run's stop
        self.connect = ""
        self.socket_dir: str | None = None  # the private endpoint's directory, removed at the end
        self.secrets = os.path.abspath(args.secrets or os.path.join(self.run_dir, "secrets")) if args.secure else None

    @property
    def interrupted(self) -> bool:
        return self.stopping.is_set()

    def zenoh_config(self, role: str, ident: str | None = None) -> str | None:
        """The Zenoh config file a role's session gets: its secure-profile file (an actor's
        own, ``<id>.json5``, where the profile has one, else the shared ``actor.json5``), or
        the operator's --zenoh-config, or none."""
        if self.secrets:
            own = os.path.join(self.secrets, f"{ident}.json5") if ident else None
            return own if own and os.path.exists(own) else os.path.join(self.secrets, f"{role}.json5")
        return self.args.zenoh_config

    def say(self, line: str) -> None:
        """A line for the user (above the progress bar) and for logs/launcher.log."""
        tqdm.write(line, file=sys.stderr)
        with open(os.path.join(self.run_dir, "logs", "launcher.log"), "a") as f:
            f.write(f"{datetime.datetime.now().isoformat(timespec='seconds')} {line}\n")

    def _spawn(self, name: str, argv: list[str]) -> subprocess.Popen:
        log = open(os.path.join(self.run_dir, "logs", f"{name}.log"), "ab")
        env = dict(os.environ, PYTHONUNBUFFERED="1", **{PARENT_ENV: str(os.getpid())})
        # Its own session: the terminal's Ctrl-C reaches only the launcher, which then stops
        # the services in order (actors first, hub last).
        proc = subprocess.Popen([sys.executable, "-m", *argv], stdout=log, stderr=subprocess.STDOUT,
                                env=env, start_new_session=True, cwd=os.getcwd())
        log.close()
        return proc

    def remove_endpoint(self) -> None:
        """The run's endpoint file and the private socket's directory go with the hub."""
        if self.connect:
            remove_endpoint(self.run_dir)
        if self.socket_dir:
            shutil.rmtree(self.socket_dir, ignore_errors=True)

    def service_argv(self, role: str, extra=(), ident: str | None = None) -> list[str]:
        """The command line (after ``python -m``) of a service of ``role`` (an actor's: ``ident``)."""
        argv = [roles.BY_NAME[role].module, "--connect", self.connect, "--run", self.run, "--run-dir", self.run_dir,
                "--config-json", self.config.to_json(), *extra]
        zenoh_config = self.zenoh_config(role, ident)
        if zenoh_config:
            argv += ["--zenoh-config", zenoh_config]
        if self.args.no_episode_logs and role in ("actor", "evaluator"):
            argv.append("--no-episode-logs")
        return argv

    def actor_ids(self) -> list[str]:
        """This launcher's actors: --actors of them (on a host that joins, the run's count unless
        given), numbered from --first-actor on."""
        count = self.config.actors if self.args.actors is None else self.args.actors
        return [f"actor-{i}" for i in range(self.args.first_actor, self.args.first_actor + count)]

    def prepare_secrets(self) -> None:
        """A profile with an identity of its own for every actor (the hub lets actor-K publish
        under actor-K's keys only); one made before (a continued run, --secrets, an edge
        router's directory on a host that joins) must have one for each actor, or the shared
        actor identity."""
        if os.path.exists(os.path.join(self.secrets, "router.json5")):
            if self.config is not None and "actor" in self.roles:  # (on a host that joins: once it came, in start)
                self.check_actor_identities()
            return
        if self.args.secrets:
            raise SystemExit(f"error: --secrets {self.secrets} holds no secure profile (router.json5); "
                             "make one with `python -m launcher.security`"
                             + (" --edge NAME:ACTOR-IDS and give this host its edge-NAME/ directory" if self.joined else ""))
        from launcher.security import generate

        host, port = _host_port(self.args.connect or self.args.listen)
        generate(self.secrets, self.run, hosts=[] if host in ANY_HOST else [host],
                 connect=f"tls/{_reachable(host)}:{port}", listen=self.args.listen, actors=self.actor_ids())
        self.say(f"secure profile: TLS, a password per role and per actor, and access control; secrets in {self.secrets} "
                 "(owner-only)")

    def check_actor_identities(self) -> None:
        """Refuse, naming them, actors of this launcher that its secure profile has no identity for."""
        missing = [a for a in self.actor_ids() if not os.path.exists(os.path.join(self.secrets, f"{a}.json5"))]
        if missing and not os.path.exists(os.path.join(self.secrets, "actor.json5")):
            remedy = (f"generate the profile with `--edge NAME:{','.join(self.actor_ids())}` for this host" if self.joined
                      else f"make a new one with `python -m launcher.security --actors {self.config.actors}`")
            raise SystemExit(f"error: the secure profile in {self.secrets} has no identity for {', '.join(missing)} "
                             f"(nor the shared actor.json5): {remedy} (docs/SECURITY.md: rotating secrets), or run "
                             "fewer actors")

    def start(self) -> Bus | None:
        """Hub, bus, then the services; actors once the others are up. None if interrupted."""
        if self.secrets:
            self.prepare_secrets()
        if self.args.connect:
            self.connect = self.args.connect
        else:
            listen = self.args.listen
            if listen is None:
                listen, self.socket_dir = private_endpoint()
            hub_argv = ["launcher.hub", "--listen", listen]
            if self.args.router_link:
                hub_argv += ["--connect", self.args.router_link]
            if self.zenoh_config("router"):
                hub_argv += ["--zenoh-config", self.zenoh_config("router")]
            hub = self.supervisor.add("hub", "hub", hub_argv, None)
            self.connect = _reachable_endpoint(listen)
            _wait_for_hub(self.connect, 15, hub.proc)
        write_endpoint(self.run_dir, self.connect)
        try:
            bus = self.bus = open_bus(self.run, self.stopping, connect=[self.connect],
                                      zenoh_config=self.zenoh_config("launcher"),
                                      timeout=self.args.connect_timeout, say=self.say)
        except ZenohConfigError as error:
            raise SystemExit(f"error: {error}") from None
        if bus is None:
            return None
        self.alive = bus.watch_alive()
        if "evaluator" not in self.roles:
            self.control = bus.subscribe(bus.keys.control, "control", drop_oldest=True)
        if self.config is None:
            self.say(f"joining run {self.run} at {self.connect}: waiting for its configuration (its replay server serves it)")
            self.config = config_from_bus(bus, self.stopping)  # as a remote actor takes it
            if self.config is None:
                return None
            if self.secrets and "actor" in self.roles:  # now that the run's actor count is known
                self.check_actor_identities()
        needed = {role.only for role in roles.ROSTER if role.before_actors}  # here or on other hosts
        for role in roles.ROSTER:
            if role.single and role.name in self.roles and not (role.name == "recorder" and self.args.no_episode_logs):
                extra = ["--rrd-every", str(self.args.rrd_every)] if role.name == "recorder" else []
                self.supervisor.add(role.name, role.name, self.service_argv(role.name, extra), role.only)
                needed.add(role.only)
        if "actor" not in self.roles:
            return bus
        # Actors start once the others are up (here or on other hosts), so that no early epoch
        # boundary goes by before the evaluator can see it.
        deadline = time.monotonic() + 120
        while not needed <= self.alive.poll():
            if self.interrupted or self.supervise({}):
                return None
            if time.monotonic() > deadline:
                missing = sorted(needed - self.alive.poll())
                elsewhere = "" if all(m.split("/")[0] in self.roles for m in missing) else " (or on the hosts that run them)"
                raise SystemExit(f"error: {missing} did not come up within 120 s; see {self.run_dir}/logs{elsewhere}")
            time.sleep(0.2)
        for index, ident in enumerate(self.actor_ids(), start=self.args.first_actor):
            self.supervisor.add("actor", ident, self.service_argv("actor", ["--index", str(index)], ident), f"actor/{ident}")
        return bus

    def supervise(self, seen_at: dict[str, float], budget_done: bool = False, deaf: dict[str, float] | None = None) -> bool:
        """One supervision round; True when the run must stop (a role failed too often)."""
        finished = {"actor"} if budget_done else set()
        failure = self.supervisor.check(self.alive.poll() if self.bus else set(), seen_at, finished,
                                        bus_up=self.bus is None or self.bus.connected(), deaf=deaf)
        if failure:
            self.failed = failure
        return failure is not None

    def final_epoch_in(self, monitor: Monitor) -> bool:
        """The final test epoch is in: seen on the bus, or in evaluations.jsonl (the
        evaluator writes it before it publishes it, so a lost message does not matter), or
        said by another launcher's heartbeat (``run_complete``: the home's, for a host that
        was cut off when the epoch went by)."""
        if self.final_epoch_heard_at(monitor) is not None:
            return True
        evaluator = next((c for c in self.supervisor.children if c.role == "evaluator"), None)
        if evaluator is not None and evaluator.proc.poll() is not None:
            results = read_evaluations(os.path.join(self.run_dir, "evaluations.jsonl"))
            return any(r["epoch"] >= self.config.final_epoch for r in results)
        return False

    def run_over(self, monitor: Monitor) -> bool:
        """The final test epoch is in, and the final test after it (when the run has one): on
        disk where this launcher runs the evaluator; elsewhere, the evaluator's stop after it."""
        if not self.final_epoch_in(monitor):
            return False
        if "evaluator" not in self.roles:
            # Its stop, or its token gone once the final epoch is in: the end does not hang on one message.
            return self.heard_stop() or roles.EVALUATOR not in self.alive.poll()
        return self.config.final_test_episodes == 0 or final_test_done(self.run_dir, self.config.final_epoch)

    def heard_stop(self) -> bool:
        """Without the evaluator: whether the run's stop has come on the bus (the evaluator's at
        the run's end, or a launcher's as it stops the run). The evaluator's launcher does not
        listen: it ends the run itself, and a stray stop only makes its services exit early, to
        be restarted (docs/RELIABILITY.md)."""
        if self.control is not None and self.stop_heard_at is None:
            if any(m["command"] == "stop" for _, m in self.control.poll()):
                self.stop_heard_at = time.monotonic()
        return self.stop_heard

    @property
    def stop_heard(self) -> bool:
        return self.stop_heard_at is not None

    def final_epoch_heard_at(self, monitor: Monitor) -> float | None:
        """When the newest message saying the final test epoch is in came over the bus: the
        epoch's summary, the evaluator's stats (for a launcher that joined after it went by), or
        another launcher's heartbeat (``run_complete``: the home's, for a host that was cut off
        when the epoch went by); None before any did."""
        final = self.config.final_epoch
        times = [monitor.seen_at[key] for key, fields in other_launchers(monitor, self.stats_id).items()
                 if fields.get("run_complete")]
        last = monitor.stats.get(roles.EVALUATOR, {}).get("last") or {}
        if isinstance(last.get("epoch"), int) and last["epoch"] >= final:
            times.append(monitor.seen_at[roles.EVALUATOR])
        if monitor.newest_epoch >= final and monitor.evaluation_heard_at is not None:
            times.append(monitor.evaluation_heard_at)
        return max(times, default=None)

    def end_heard_at(self, monitor: Monitor) -> float | None:
        """When word that the run is over last reached this launcher over the bus: its stop or
        that the final epoch is in (the home sends its stop and its last heartbeat together).
        After an outage began, it means the link was back: the run can end here on either,
        whichever comes first (``RunReach.close``)."""
        return max((t for t in (self.final_epoch_heard_at(monitor), self.stop_heard_at) if t is not None), default=None)

    def start_web(self) -> str:
        """The live view (launcher/web.py) as a supervised child: restarted if it dies, stopped
        with the run. Returns the URL the curves stream to."""
        from launcher.web import grpc_url, page_url

        port = self.args.web
        self.supervisor.add("web", "web", ["launcher.web", "--web-port", str(port), "--grpc-port", str(port + 1),
                                           "--state-dir", os.path.join(self.run_dir, "web")], None,
                            essential=False)
        print(f"live view:      {page_url(port, port + 1)} (open it in a browser on this machine; logs/web.log)",
              flush=True)
        return grpc_url(port + 1)

    def stop_all(self, bus: Bus | None, order: tuple[str, ...] = STOP_ORDER) -> None:
        """Stop the children of the roles in ``order``, in turn (with ``bus``: after a control
        stop to the whole run, where this launcher is the run's home)."""
        if bus is not None and self.stops_run:
            try:
                bus.send(bus.keys.control, "control", command="stop")
            except Exception:
                pass
        for role in order:
            group = [c for c in self.supervisor.running() if c.role == role]
            for child in group:
                child.proc.send_signal(signal.SIGINT)
            deadline = time.monotonic() + self.args.stop_timeout
            for child in group:
                try:
                    child.proc.wait(timeout=max(0.1, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    print(f"{child.name} did not stop within {self.args.stop_timeout:.0f} s: killed (where its "
                          f"threads were: the end of logs/{child.name}.log)", file=sys.stderr)
                    kill_showing_stacks(child.proc)

    def wait_for_joined_hosts(self, monitor: Monitor, bus: Bus, last_beat) -> None:
        """Before this launcher's router goes: wait (up to ``--hosts-stop-wait``) until every
        other launcher heard within ``--run-lost-timeout`` has said it ended (its heartbeat's
        ``ended``), sending ``last_beat()`` (this launcher's last heartbeat: whether the run
        is complete) and then the run's stop again every 2 s. The stop is one message: a host
        whose link was down when it went out would otherwise never hear it, and give up on
        the run only after its run-lost timeout, with exit 1. Then, while a launcher that said
        it ended still repeats its last beat (it has not read that it was heard), this one's
        last beat again, up to ``HOME_CONFIRM_WAIT_S``."""
        if not self.stops_run:
            return
        started, said, resend_at, interrupts = time.monotonic(), False, 0.0, self.interrupts
        confirmed = None
        while True:
            monitor.poll()
            now = time.monotonic()
            launchers = other_launchers(monitor, self.stats_id)
            waiting = sorted(key for key, fields in launchers.items()
                             if not fields.get("ended") and now - monitor.seen_at[key] < self.args.run_lost_timeout)
            ended = heard_ended(self, monitor)
            if ended != confirmed:  # at once: each of them keeps its router up until it reads that it was heard
                last_beat()
                confirmed = ended
            if not waiting or now - started >= self.args.hosts_stop_wait or self.interrupts > interrupts:
                break
            if now - started > 2.0 and not said:
                self.say(f"the run's stop is not yet confirmed by {', '.join(waiting)} (cut off?): keeping this "
                         f"router up and sending the stop again for up to {self.args.hosts_stop_wait:.0f} s "
                         "(Ctrl-C: stop waiting)")
                said = True
            if now >= resend_at:
                last_beat()  # first: a host that hears the stop knows then how the run ended
                try:
                    bus.send(bus.keys.control, "control", command="stop")
                except Exception:
                    pass
                resend_at = now + 2.0
            time.sleep(0.1)
        if waiting:
            self.say(f"gave up waiting for {', '.join(waiting)} to hear the run's stop "
                     + ("(Ctrl-C)" if self.interrupts > interrupts else f"(--hosts-stop-wait {self.args.hosts_stop_wait:g} s)"))
        elif said:
            self.say(f"every host has heard the run's stop ({time.monotonic() - started:.0f} s)")
        self.unconfirmed_hosts = waiting
        # The beat naming the hosts that ended may be the last before this router goes, and lost
        # with it (seen once: a joined host waited its whole HOME_CONFIRM_WAIT_S for it). So while
        # any of them still repeats its last beat, it has not read this one: send it again.
        deadline = time.monotonic() + HOME_CONFIRM_WAIT_S
        while time.monotonic() < deadline and self.interrupts == interrupts:
            monitor.poll()
            now = time.monotonic()
            if not any(now - monitor.seen_at[key] < CONFIRMED_QUIET_S
                       for key, fields in other_launchers(monitor, self.stats_id).items() if fields.get("ended")):
                break
            last_beat()
            time.sleep(0.2)

    def wait_for_the_home_to_hear_the_end(self, monitor: Monitor, last_beat) -> bool:
        """On a launcher that does not stop the run: before its router goes (with its last
        heartbeat still queued in it), wait up to ``HOME_CONFIRM_WAIT_S`` until the run's home
        names it in ``heard_ended``, sending ``last_beat()`` again every 0.5 s. True when it did.
        (The home once missed both joined hosts' last beats this way and waited for them its
        whole ``--hosts-stop-wait``.)"""
        if self.stops_run:
            return True
        deadline, resend_at, interrupts = time.monotonic() + HOME_CONFIRM_WAIT_S, time.monotonic() + 0.5, self.interrupts
        while time.monotonic() < deadline and self.interrupts == interrupts:
            monitor.poll()
            if any(self.stats_id in (fields.get("heard_ended") or ())
                   for fields in other_launchers(monitor, self.stats_id).values()):
                return True
            if time.monotonic() >= resend_at:
                last_beat()
                resend_at = time.monotonic() + 0.5
            time.sleep(0.05)
        self.say(f"the run's home did not confirm that it heard this launcher end (waited {HOME_CONFIRM_WAIT_S:.0f} s): "
                 "it may wait for this host until its --hosts-stop-wait")
        return False

    def relink_if_unheard(self, reach: RunReach) -> None:
        """Restart this host's own router (``--router-link``) once the run has been unheard for
        ``RELINK_AFTER_S`` seconds, and again each ``RELINK_AFTER_S`` it stays so."""
        unheard = reach.unheard_for()
        if unheard < self._relinked_at:  # another outage
            self._relinked_at = 0.0
        if not self.args.router_link or unheard < RELINK_AFTER_S or unheard - self._relinked_at < RELINK_AFTER_S:
            return
        self._relinked_at = unheard
        self.supervisor.restart("hub", f"the run unheard for {unheard:.0f} s: a fresh link to {self.args.router_link}")

    def tail(self, name: str, lines: int = 15) -> str:
        path = os.path.join(self.run_dir, "logs", f"{name}.log")
        try:
            with open(path, errors="replace") as f:
                return "".join(f.readlines()[-lines:])
        except OSError:
            return ""


def _check_initial_weights(config) -> None:
    """Refuse a run whose ``init_weights`` the learner could not start from, before anything starts."""
    from common.checkpoint import load_initial_weights
    from common.contract import DataContract
    from common.networks import build_network

    contract = DataContract.from_config(config)
    try:
        load_initial_weights(config.init_weights, build_network(config, contract.observation_shape, contract.n_actions))
    except ValueError as error:
        raise SystemExit(f"error: {error}") from None


def main(argv=None) -> int:
    args = parse(argv)
    _check_web(args)
    launcher = Launcher(args)
    if launcher.home:  # elsewhere, once the configuration has come from the bus
        _print_header(launcher)
    if launcher.continued:
        print("continuing the run in this directory: its learner checkpoint, replay snapshot and test epochs are picked up"
              + (f" (changed since: {', '.join(launcher.changed)})" if launcher.changed else ""), flush=True)

    def count_interrupt():
        launcher.interrupts += 1

    set_on_signals(launcher.stopping, count_interrupt)
    curves = monitor = bar = reach = heartbeat = None
    try:
        live_url = launcher.start_web() if args.web and launcher.home else None
        bus = launcher.start()
        if bus is not None:
            c = launcher.config
            if not launcher.home:
                _print_header(launcher)
            # Subscribed before the curves open (tensorboardX imports torch: seconds), so that no
            # early test epoch goes by unseen. The run's curves are its home's; a launcher that
            # joins writes only its logs and summary.
            monitor = Monitor(bus, c.total_steps)
            if live_url:
                monitor.watch_test_episodes()
            curves = monitor.curves = TrainingCurves(launcher.run_dir, launcher.run, live_url or args.rerun_connect,
                                                     live_episodes=bool(live_url)) if launcher.home else None
            heartbeat = StatsPublisher(bus, "launcher", launcher.stats_id)
            reach = RunReach(launcher.say) if launcher.joined and not launcher.home else None
            # A continued run starts where its replay snapshot is: wait briefly for replay's
            # first stats so the bar's rate counts only this session's steps.
            deadline = time.monotonic() + 10
            while launcher.continued and roles.REPLAY not in monitor.stats and time.monotonic() < deadline:
                monitor.poll()
                time.sleep(0.1)
            # On a terminal the bar redraws in place; in a log file, a line every 15 s.
            bar = tqdm(total=c.total_steps, initial=min(monitor.env_steps, c.total_steps), unit="step", dynamic_ncols=True,
                       smoothing=0.05, mininterval=0.5 if sys.stderr.isatty() else 15.0)
            while not launcher.interrupted:
                monitor.poll()
                if launcher.run_over(monitor) or launcher.heard_stop():
                    break
                if launcher.supervise(monitor.seen_at, budget_done=monitor.env_steps >= c.total_steps,
                                      deaf=monitor.deaf_actors()):
                    break
                restarts = launcher.supervisor.summary()
                heartbeat.beat(lambda: launcher_stats(launcher, monitor, ended=False))
                bar.n = min(monitor.env_steps, c.total_steps)
                postfix = monitor.postfix()
                if launcher.final_epoch_in(monitor):
                    postfix["final_test"] = "running"
                if restarts:
                    postfix["restarts"] = len(restarts)
                if not bus.connected():
                    postfix["bus"] = "down"
                if reach is not None and reach.update(monitor.seen_at):
                    postfix["run"] = "unreachable"
                    launcher.relink_if_unheard(reach)
                    if reach.unheard_for() > args.run_lost_timeout:
                        launcher.failed = (f"run lost: its home (replay) not heard for {reach.unheard_for():.0f} s "
                                           f"(--run-lost-timeout {args.run_lost_timeout:g}): it ended unheard here, "
                                           "or this host's link to it is down; this host's services are stopped")
                        break
                bar.set_postfix(postfix, refresh=False)
                bar.update(0)
                time.sleep(0.25)
            monitor.poll()
            bar.n = min(monitor.env_steps, c.total_steps)
            bar.set_postfix(monitor.postfix(), refresh=False)
            bar.refresh()
    finally:
        if reach is not None:
            reach.close(end_heard_at=launcher.end_heard_at(monitor) if monitor is not None else None)
        if bar is not None:
            bar.close()
        def last_beat():
            """This launcher's heartbeat saying it ended; never raises: the stop must go on."""
            if heartbeat is None:
                return
            try:
                heartbeat.beat(lambda: launcher_stats(launcher, monitor, ended=True), force=True)
            except Exception as error:  # the bus gone: nothing to tell
                print(f"could not say this launcher ended: {error}", file=sys.stderr)

        last_beat()  # at once: the run's home may be waiting for it
        if launcher.interrupted:
            print("interrupted: stopping every service ...", flush=True)
        launcher.stop_all(launcher.bus, STOP_ORDER[:-1])
        if monitor is not None:  # each service's last stats, sent as it stopped
            monitor.poll()
            last_beat()  # once more, its services stopped
            launcher.wait_for_joined_hosts(monitor, launcher.bus, last_beat)
            launcher.wait_for_the_home_to_hear_the_end(monitor, last_beat)
        launcher.stop_all(None, STOP_ORDER[-1:])  # the hub last: joined hosts reach the run through it
        if curves is not None:
            curves.close()
        launcher.stop_all(None, LAST_TO_STOP)
        if launcher.bus is not None:
            launcher.bus.close()
        launcher.remove_endpoint()
    c = launcher.config  # None: a launcher that joined was stopped before the run's configuration came
    evaluator_here = "evaluator" in launcher.roles
    # The test epochs: the evaluator's file where it runs, else those heard on the bus (a launcher
    # that joined late heard fewer; of those it keeps the best and the newest).
    if evaluator_here:
        evaluations = read_evaluations(os.path.join(launcher.run_dir, "evaluations.jsonl"))
        epochs = [e["epoch"] for e in evaluations]
    else:
        evaluations = monitor.kept_evaluations() if monitor else []
        epochs = list(monitor.epochs_heard) if monitor else []
    ended_early = launcher.stop_heard and not (monitor is not None and launcher.final_epoch_in(monitor))
    restarts = launcher.supervisor.summary()
    summary = {
        "run": launcher.run, "run_dir": launcher.run_dir, "interrupted": launcher.interrupted,
        "roles": list(launcher.roles), "hub": not args.connect, "router_link": args.router_link,
        "run_unreachable": reach.outages if reach else [],
        "actors": launcher.actor_ids() if c is not None and "actor" in launcher.roles else [],  # this launcher's own
        "failed": launcher.failed, "run_stopped_before_its_end": ended_early, "env_steps": monitor.env_steps if monitor else 0,
        "config": json.loads(c.to_json()) if c else None, "final_evaluation": evaluations[-1] if evaluations else None,
        "evaluations": len(epochs), "epochs": epochs,
        "skipped_epochs": (sorted(set(range(1, c.final_epoch + 1)) - set(epochs))
                           if evaluator_here else None),
        "restarts": restarts, "token_losses": launcher.supervisor.token_losses,
        "hosts_not_confirming_the_stop": launcher.unconfirmed_hosts,
        "dropped": {k: v["dropped"] for k, v in (monitor.stats if monitor else {}).items() if v.get("dropped")},
        "final_stats": dict(monitor.stats) if monitor else {},  # each service's last stats message
    }
    with open(os.path.join(launcher.run_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1)
    if launcher.failed:
        tail = launcher.tail(launcher.failed.split()[0])  # a service's failure: the end of its log
        print(f"error: {launcher.failed}" + (f"; the end of its log:\n{tail}" if tail else ""), file=sys.stderr)
        return 1
    if ended_early:
        print(f"the run was stopped before its final test epoch (a stop on the bus); this launcher's logs and summary: "
              f"{launcher.run_dir}", file=sys.stderr)
        return 1
    if evaluator_here:
        _print_summary(launcher, evaluations)
    elif c is not None:
        _print_joined_summary(launcher, evaluations)
    if restarts:
        print(f"restarts:       {len(restarts)} (" + ", ".join(f"{r['name']}: {r['reason']}" for r in restarts[:5])
              + (", ..." if len(restarts) > 5 else "") + "; see summary.json)")
    return 130 if launcher.interrupted else 0


def other_launchers(monitor: Monitor, stats_id: str) -> dict[str, dict]:
    """The newest heartbeat of every launcher of the run but the one of ``stats_id``, by stats key."""
    own = f"launcher/{stats_id}"
    return {key: fields for key, fields in monitor.stats.items() if key.startswith("launcher/") and key != own}


def launcher_stats(launcher: Launcher, monitor: Monitor, ended: bool) -> dict:
    """A launcher's heartbeat (wire.STATS_FIELDS["launcher"])."""
    restarts = launcher.supervisor.summary()
    return {"restarts": len(restarts), "recent_restarts": restarts[-5:], "children": len(launcher.supervisor.running()),
            "ended": ended, "run_complete": launcher.final_epoch_in(monitor),
            "heard_ended": heard_ended(launcher, monitor) if launcher.stops_run else []}


def heard_ended(launcher: Launcher, monitor: Monitor) -> list[str]:
    """The stats ids of the other launchers whose heartbeat has said they ended."""
    return sorted(key.split("/", 1)[1] for key, fields in other_launchers(monitor, launcher.stats_id).items()
                  if fields.get("ended"))


def _keep_replay_capacity(path: str, config: TrainConfig, given: bool) -> TrainConfig:
    """A continued run keeps the replay capacity it had (which followed its first budget),
    unless ``--replay-capacity`` is given: training longer then carries its replay over, where
    a capacity following the new budget would make replay refuse its own snapshot."""
    try:
        with open(path) as f:
            kept = json.load(f).get("replay_capacity")
    except (OSError, json.JSONDecodeError, AttributeError):
        return config
    if given or not isinstance(kept, int) or kept == config.replay_capacity or kept < config.min_replay:
        return config
    return dataclasses.replace(config, replay_capacity=kept).resolve()


def _changed_fields(path: str, new: dict) -> list[str]:
    try:
        with open(path) as f:
            old = json.load(f)
    except (OSError, json.JSONDecodeError):
        return []
    return sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))


def _agent_gif(run_dir: str) -> str:
    """The run's agent.gif (tools/agent_gif.py), or why there is none: a GIF never fails a run."""
    from tools.agent_gif import write_gif

    try:
        return write_gif(run_dir) + " (the newest tested agent on each target)"
    except (SystemExit, OSError, ValueError, KeyError) as error:
        return f"no GIF ({error})"


def _print_header(launcher: Launcher) -> None:
    c = launcher.config
    practice = f" (actors also practise on {', '.join(c.practice_sets)})" if c.practice_sets else ""
    actors = f"{c.actors} actors, " if launcher.roles == ROLES else ""  # else: this launcher's own, below
    print(f"run {launcher.run}: {c.task}{practice}, {c.agent}, reward {c.reward}, preset {c.preset}, {actors}"
          f"{c.total_steps:,} steps\nrun directory {launcher.run_dir}", flush=True)
    if launcher.roles != ROLES:
        actors = f" ({', '.join(launcher.actor_ids())})" if "actor" in launcher.roles else ""
        hub = (f", joined at {launcher.args.connect}" if launcher.args.connect
               else f", and a hub linked to {launcher.args.router_link}" if launcher.args.router_link else ", and the hub")
        print(f"this launcher: {', '.join(launcher.roles)}{actors}{hub}", flush=True)


def _print_joined_summary(launcher: Launcher, evaluations: list[dict]) -> None:
    """A launcher without the evaluator: the run's end as heard on the bus, and where this host's files are."""
    last = evaluations[-1] if evaluations else None
    if launcher.interrupted:
        pass  # said above; the run goes on without this launcher's actors, or stops with its other roles
    elif last:
        print(f"the run ended: {describe_test_epoch(last, 'final test epoch')}")
    else:
        print("the run ended (its final test epoch went by before this launcher heard it)")
    print(f"this launcher ran {', '.join(launcher.roles)}; its logs and summary: {launcher.run_dir}; the run's results "
          "(evaluations, best agent, final test) are in the run directory of its evaluator's host")


def _print_summary(launcher: Launcher, evaluations: list[dict]) -> None:
    d = launcher.run_dir
    last = evaluations[-1] if evaluations else None
    if last:
        print(describe_test_epoch(last, "final test epoch", weights=True))
        print(describe_best(best_evaluation(evaluations)))
        last3 = evaluations[-3:]

        def mean(value) -> float:
            return sum(value(e) for e in last3) / len(last3)

        line = f"last {len(last3)} test epochs: mean SR {mean(lambda e: e['SR']):.3f} (paper's SR {mean(paper_sr):.3f})"
        if all(isinstance(e.get("heldout"), dict) for e in last3):
            line += f", held-out {last3[-1]['heldout']['targets']} SR {mean(lambda e: e['heldout']['SR']):.3f}"
        print(line)
    else:
        print("no test epoch finished")
    report = read_final_test(d) if final_test_done(d, launcher.config.final_epoch) else None
    if report:
        print(f"final test ({os.path.join(d, 'final_test.json')}): strict SR counts step-limit episodes as failures, the paper's SR leaves them out")
        rows = [(f"{agent.get('label', name)} (epoch {agent['epoch']})", targets, t) for name, agent in report["agents"].items()
                for targets, t in agent["tests"].items()]
        print("\n".join(test_table(rows)))
    print(f"checkpoints:    {os.path.join(d, 'checkpoints')} (best agent: {os.path.join(d, 'best.pt')}, "
          f"final: {os.path.join(d, 'final.pt')}; python -m evaluator.evaluate {d} tests them again)")
    print(f"evaluations:    {os.path.join(d, 'evaluations.jsonl')}")
    print(f"episode logs:   {os.path.join(d, 'episodes')} (make view RUN={d})")
    if not launcher.args.no_episode_logs and evaluations:
        print(f"the agent:      {_agent_gif(d)}")
    print(f"curves:         {os.path.join(d, 'training.rrd')} (rerun {os.path.join(d, 'training.rrd')})")


if __name__ == "__main__":
    sys.exit(main())
