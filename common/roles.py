"""The roster: every role of a run, in one table.

A role is one kind of process on the bus: the launcher (the operator: it starts, watches and
stops the run) or a service, started as ``python -m <module>``. What the rest of the project
needs to know of a role is written here once, and read from here:

* ``common.wire`` types each role's heartbeat (``stats``: the fields its ``stats()`` returns;
  ``dropped`` is added by its heartbeat) and knows the role names;
* ``launcher.security`` grants each role's identity what it does on the bus (``permissions``);
* the launcher starts the roles it supervises (those with a ``module``) in the table's
  order, waits for those ``before_actors`` before it starts actors, and stops them by
  ``stop_rank``; the monitor and ``make status`` find a single role's stats under its
  ``only`` id; tests check the compose files and the Kubernetes manifests against the table.

A new role is its package, one row here, and its service in the compose files.

Permissions: ``"NAME[/REST]"`` is the key ``Keys(run).NAME`` (common/bus.py) followed by REST,
e.g. ``"stats/replay/*"`` is ``Keys(run).stats + "/replay/*"``. publish: put; subscribe:
receive puts; answer: a queryable; ask: query one; token: hold a liveliness token; watch: see
tokens. ``"episode_logs/..."`` go through Zenoh advanced publishers, whose caches and presence
live under ``"<key>/@adv/..."`` (``launcher.security.ADVANCED``). ``"{id}"`` is the actor's own
id for an actor with an identity of its own (its username), ``"*"`` for the shared actor
identity. Every key a receiver takes a sender from names it (common/bus.py ``SENDER_KEYS``), so
these rules are what makes the key the truth.

This module imports nothing: every part of the project may read it.
"""
from __future__ import annotations

import dataclasses

FLOAT_OR_NONE = (float, None)


@dataclasses.dataclass(frozen=True)
class Role:
    """One row of the roster.

    ``name``: the role on the bus (``stats/<name>/<id>``, ``alive/<name>/<id>``) and its
    identity's user name in the secure profile. ``module``: its entry point, ``python -m
    <module>``; None for the launcher, which is not supervised. ``stats``: its heartbeat's
    fields and their types (``common.wire.Record`` types: ``int``, ``float``, ``str``,
    ``bool``, ``dict``, ``list``, or ``(T, None)`` for a value that may be null).
    ``permissions``: what its identity may do on the bus, by kind (above). ``single``: one
    instance per run, whose id is ``0``; else many (actors: ``actor-K``, or their container's
    or pod's name). ``before_actors``: the launcher starts actors once this role holds its
    liveliness token (here or on another host), so that no early test epoch goes by before
    the evaluator can see it. ``stop_rank``: the launcher stops the roles it supervises in
    increasing rank (the actors first, replay last), and its router after them."""

    name: str
    module: str | None
    stats: dict
    permissions: dict
    single: bool = True
    before_actors: bool = False
    stop_rank: int = 0

    @property
    def only(self) -> str:
        """``role/id`` of its one instance (its stats and token)."""
        if not self.single:
            raise ValueError(f"the {self.name} role has many instances, not one")
        return f"{self.name}/0"


ROSTER: tuple[Role, ...] = (
    Role("launcher", None,
         # ended: its last beat, sent as it ends (the run's home waits for joined hosts to say
         # so); run_complete: the run's final test epoch is in, as this launcher knows (a host
         # cut off when it went by learns it from the home's last beat, sent again with the
         # stop); heard_ended: from the launcher that stops the run, the stats ids of the
         # launchers it has heard say ``ended`` (a joined host keeps its router up until it is
         # named there).
         stats=dict(restarts=int, recent_restarts=list, children=int, ended=bool, run_complete=bool, heard_ended=list),
         permissions={
             "publish": ["control", "stats/launcher/*"],
             "subscribe": ["control", "stats/**", "evaluation", "episodes/**", "flow",
                           "episode_logs/evaluator/*"],  # the test episodes, for --web
             "ask": ["config"],
             "watch": ["alive/**"],
         }),
    Role("replay", "replay", before_actors=True, stop_rank=4,
         stats=dict(size=int, capacity=int, inserts=int, env_steps=int, samples=int, insert_rate=float,
                    sample_rate=float, credit=int, actors=int, memory_mb=float, refused=dict, snapshot=dict),
         permissions={
             "publish": ["flow", "stats/replay/*"],
             "subscribe": ["transitions/*", "priorities", "control"],
             "answer": ["sample", "config"],
             "token": ["alive/replay/*"],
             "watch": ["alive/replay/*"],  # its container's healthcheck
         }),
    Role("learner", "learner", before_actors=True, stop_rank=3,
         stats=dict(updates=int, version=int, incarnation=int, loss=FLOAT_OR_NONE, q_mean=FLOAT_OR_NONE,
                    updates_per_s=float, device=str, wait_s=float),
         permissions={
             "publish": ["weights", "priorities", "stats/learner/*"],
             "subscribe": ["control", "flow"],  # flow: the environment-step clock of the lr schedule
             "answer": ["weights_latest"],
             "ask": ["sample", "config"],
             "token": ["alive/learner/*"],
             "watch": ["alive/learner/*"],  # its container's healthcheck
         }),
    Role("evaluator", "evaluator", before_actors=True, stop_rank=1,
         stats=dict(epochs=int, best=(dict, None), last=(dict, None), weight_version=int),
         permissions={
             "publish": ["evaluation", "control", "episodes/evaluator/*", "episode_logs/evaluator/*",
                         "stats/evaluator/*"],
             "subscribe": ["weights", "flow", "control"],
             "ask": ["weights_latest", "config"],
             "token": ["alive/evaluator/*"],
             "watch": ["alive/evaluator/*"],  # its container's healthcheck
             "advanced_publish": ["episode_logs/evaluator/*"],
         }),
    # (Not started with --no-episode-logs; a launcher that starts it waits for it before its
    # actors, so that their first episode logs are not only in their caches.)
    Role("recorder", "recorder", stop_rank=2,
         stats=dict(episodes=int, steps=int, open_files=int, repeats_skipped=int, history_asks=int, episodes_lost=int),
         permissions={
             "publish": ["stats/recorder/*"],
             "subscribe": ["episode_logs/**", "control"],
             "ask": ["config"],
             "token": ["alive/recorder/*"],
             "watch": ["alive/recorder/*"],  # its container's healthcheck
             "advanced_subscribe": ["episode_logs/**"],
         }),
    # flow_age_s: seconds since its newest flow message (None before the first): an actor that
    # hears nothing from replay while its launcher does is deaf, and is restarted.
    Role("actor", "actors", single=False, stop_rank=0,
         stats=dict(steps=int, episodes=int, weight_version=int, weight_load_latency_ms=FLOAT_OR_NONE, epsilon=float,
                    throttled_s=float, flow_age_s=FLOAT_OR_NONE),
         permissions={
             "publish": ["transitions/{id}", "episodes/actor/{id}", "episode_logs/actor/{id}", "stats/actor/{id}"],
             "subscribe": ["weights", "flow", "control"],
             "ask": ["weights_latest", "config"],
             "token": ["alive/actor/{id}"],
             "watch": ["alive/actor/{id}"],  # its container's healthcheck
             "advanced_publish": ["episode_logs/actor/{id}"],
         }),
)

BY_NAME: dict[str, Role] = {role.name: role for role in ROSTER}
NAMES: tuple[str, ...] = tuple(BY_NAME)
# The roles a launcher can supervise (--roles), in the order it starts them.
SUPERVISED: tuple[str, ...] = tuple(role.name for role in ROSTER if role.module)
# The one instance of each single role: where its stats and token are.
REPLAY, LEARNER, EVALUATOR, RECORDER = (BY_NAME[name].only for name in ("replay", "learner", "evaluator", "recorder"))
