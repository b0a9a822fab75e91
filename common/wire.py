"""The wire protocol: every message that crosses the bus, and its codec.

A message is a msgpack map ``{"v": SCHEMA_VERSION, "kind": KIND, ...fields}``. Arrays travel
as ``{"nd": [dtype, shape, raw bytes]}``; nothing is ever pickled. ``decode`` checks the
size, the version, the kind and every field's type (arrays: dtype, rank, byte length), and
raises ``WireError`` with a reason on anything else. Receivers drop such a message, count the
reason, and go on.

Kinds and their fields (``A[dtype, rank]`` is an array):

transitions  actor -> replay. One chunk of an episode's n-step transitions, stamped with the
             run's data contract (``common.contract``). Frames (the observations) travel once: ``frames`` are the episode's frames numbered from
             ``frame_start``; ``obs_index``/``next_index`` point at episode frame numbers.
             The goal image travels once per episode, in chunk 0. Frames and goals are
             of the contract's ``frame_shape`` (pooled by the actor for the MLP; 16x16 by
             default).
             source str, contract str, episode int, chunk int, frame_start int, frames A[u1,3],
             goal A[u1,2] | None, obs_index A[i4,1], next_index A[i4,1], actions A[u1,1],
             rewards A[f4,1], discounts A[f4,1] (gamma^k, 0 after a terminal step), last bool,
             hindsight_goals A[u1,3] (relabelled goals, often none), goal_ref A[i4,1] (per
             transition: -1 = the episode's goal, i = hindsight_goals[i]), priorities A[f4,1]
             (per transition: |TD error| under the actor's Q-values, -1 = not known)
sample_request learner -> replay (query payload). batch_size int
batch        replay -> learner (reply). obs A[u1,3], next_obs A[u1,3], goals A[u1,3] (distinct
             goals of the batch), goal_index A[i8,1], actions A[u1,1], rewards A[f4,1],
             discounts A[f4,1], ids A[i8,1] (the transitions' global ids), weights A[f4,1]
             (importance-sampling weights in (0, 1]; all 1 when sampling is uniform)
priorities   learner -> replay, with prioritized replay. ids A[i8,1], priorities A[f4,1] (>= 0,
             the learner's |TD errors| of those transitions), a few updates' worth at a time
refused      replay -> learner (reply). reason str ("min_size" | "rate_limited"), size int
flow         replay -> actors, evaluator. The rate limiter's insert allowance and the run's
             clock: inserts int (transitions inserted so far, relabelled ones included),
             env_steps int (environment steps behind them: what budget, epochs and epsilon
             count), credit int (more inserts allowed now), actors int (actors seen recently)
weights      learner -> actors, evaluator. incarnation int (the learner process's start, ns:
             a restarted learner's weights win over older ones), version int (per
             incarnation), updates int, arch str, checksum str
             (sha256 of the tensors' bytes in name order), sent_at float (publisher's clock,
             for latency measurements), tensors map name -> A[f4,any]
episode      actors, evaluator -> anyone. An episode's result: role str, source str, episode
             int, fields EPISODE_FIELDS (return, length, success, OR, reason, target,
             epsilon, weight_version; more keys may follow)
episode_log  actors, evaluator -> recorder. The whole episode for the logs: the episode's
             fields plus frames A[u1,3] (T+1 observations), goal A[u1,2], frame_scale int
             (frames and goal at cell resolution: the observations' every k-th pixel both
             ways, exact where the environment draws cells as k x k squares; the episode
             files keep them so and their readers expand them; 1 = full size), actions A[u1,1],
             rewards A[f4,1], q A[f4,2] (Q-values at each step), step_times A[i8,1] (ns)
stats        any service -> status/launcher. role str, source str, fields STATS_FIELDS[role]
             (a typed record for each of the project's roles; more keys may follow)
evaluation   evaluator -> anyone. fields EVALUATION_FIELDS (epoch, env_steps, SR, SR_paper, OR,
             episodes, weight_version, best_epoch, best_SR, best_OR; more keys may follow:
             heldout, a map of the held-out set's SR, SR_paper, OR, episodes, targets)
control      launcher -> every service. command str ("stop")
config       replay -> anyone (reply to a query on ``config``). The run's whole TrainConfig:
             json str. An actor started with no run flags takes its configuration from here.
"""
from __future__ import annotations

import hashlib
import math
from typing import Any

import msgpack
import numpy as np

from common.roles import ROSTER

SCHEMA_VERSION = 4
MAX_MESSAGE_BYTES = 64 * 1024 * 1024
_DTYPES = {"u1": np.uint8, "i4": np.int32, "i8": np.int64, "f4": np.float32}


class WireError(ValueError):
    """A message that cannot be accepted; ``reason`` is a short counter key."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


class Array:
    """Schema of an array field: dtype code and rank (None = any rank)."""

    def __init__(self, dtype: str, rank: int | None, optional: bool = False):
        self.dtype, self.rank, self.optional = dtype, rank, optional


class Record:
    """Schema of a map field: required keys and their types; other keys may follow.

    Types: ``int``, ``float`` (an int is accepted), ``str``, ``bool``, ``dict``, ``list``, and
    ``(T, None)`` for a value of type T that may be null.
    """

    def __init__(self, **types):
        self.types = types


EPISODE_FIELDS = Record(**{"return": float, "length": int, "success": bool, "OR": (float, None), "reason": str,
                           "target": str, "epsilon": float, "weight_version": int})
EVALUATION_FIELDS = Record(epoch=int, env_steps=int, SR=float, SR_paper=float, OR=(float, None), episodes=int,
                           weight_version=int,
                           best_epoch=(int, None), best_SR=(float, None), best_OR=(float, None))
# A service's stats, by role (what each service's ``stats()`` returns, from the roster;
# ``dropped`` is added by its heartbeat). Stats of other roles are free-form maps.
STATS_FIELDS = {role.name: Record(**role.stats, dropped=dict) for role in ROSTER}

A = Array
SCHEMAS: dict[str, dict[str, Any]] = {
    "transitions": {
        "source": str, "contract": str, "episode": int, "chunk": int, "frame_start": int,
        "frames": A("u1", 3), "goal": A("u1", 2, optional=True),
        "obs_index": A("i4", 1), "next_index": A("i4", 1), "actions": A("u1", 1),
        "rewards": A("f4", 1), "discounts": A("f4", 1), "last": bool,
        "hindsight_goals": A("u1", 3), "goal_ref": A("i4", 1), "priorities": A("f4", 1),
    },
    "sample_request": {"batch_size": int},
    "batch": {
        "obs": A("u1", 3), "next_obs": A("u1", 3), "goals": A("u1", 3), "goal_index": A("i8", 1),
        "actions": A("u1", 1), "rewards": A("f4", 1), "discounts": A("f4", 1),
        "ids": A("i8", 1), "weights": A("f4", 1),
    },
    "priorities": {"ids": A("i8", 1), "priorities": A("f4", 1)},
    "refused": {"reason": str, "size": int},
    "flow": {"inserts": int, "env_steps": int, "credit": int, "actors": int},
    "weights": {"incarnation": int, "version": int, "updates": int, "arch": str, "checksum": str, "sent_at": float, "tensors": dict},
    "episode": {"role": str, "source": str, "episode": int, "fields": EPISODE_FIELDS},
    "episode_log": {
        "role": str, "source": str, "episode": int, "fields": EPISODE_FIELDS, "frames": A("u1", 3), "goal": A("u1", 2),
        "frame_scale": int, "actions": A("u1", 1), "rewards": A("f4", 1), "q": A("f4", 2), "step_times": A("i8", 1),
    },
    "stats": {"role": str, "source": str, "fields": dict},  # fields: checked by role below
    "evaluation": {"fields": EVALUATION_FIELDS},
    "control": {"command": str},
    # the recorder to a source: episodes first..last of its earlier process ``start``, from its spool
    "spool_ask": {"start": int, "first": int, "last": int},
    "config": {"json": str},
}
# The batch's fields with one entry per sampled transition (``goals`` is a table they index).
BATCH_ROWS = ("obs", "next_obs", "goal_index", "actions", "rewards", "discounts", "ids", "weights")


def _pack_array(array: np.ndarray) -> dict:
    array = np.ascontiguousarray(array)
    code = next((k for k, v in _DTYPES.items() if np.dtype(v) == array.dtype), None)
    if code is None:
        raise TypeError(f"dtype {array.dtype} cannot cross the bus; allowed: {list(_DTYPES)}")
    data = memoryview(array).cast("B") if array.size else b""  # no copy for the big ones
    return {"nd": [code, list(array.shape), data]}


def _default(value):
    if isinstance(value, np.ndarray):
        return _pack_array(value)
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"cannot encode {type(value).__name__} on the bus")


def encode(kind: str, **fields) -> bytes:
    """Encode a message of ``kind``; the fields are checked against its schema first."""
    if kind not in SCHEMAS:
        raise ValueError(f"unknown message kind {kind!r}; allowed: {sorted(SCHEMAS)}")
    missing = set(SCHEMAS[kind]) - set(fields)
    if missing:
        raise ValueError(f"{kind} message lacks fields {sorted(missing)}")
    return msgpack.packb({"v": SCHEMA_VERSION, "kind": kind, **fields}, default=_default, use_bin_type=True)


MAX_RANK = 8  # no array on the wire has more dimensions


def _unpack_array(value: Any, name: str, schema: Array | None) -> np.ndarray:
    if not (isinstance(value, dict) and list(value) == ["nd"] and isinstance(value["nd"], list) and len(value["nd"]) == 3):
        raise WireError("bad_field", f"{name} is not an array")
    code, shape, data = value["nd"]
    # (A list as the code is unhashable; a huge or very long shape makes numpy raise: both
    # were errors other than WireError, which crash a receiver instead of being counted.)
    if (type(code) is not str or code not in _DTYPES or type(shape) is not list or len(shape) > MAX_RANK
            or any(type(s) is not int or s < 0 for s in shape)
            or math.prod(max(s, 1) for s in shape) > MAX_MESSAGE_BYTES):  # (an empty array's other sides too)
        raise WireError("bad_field", f"{name} has a bad dtype or shape")
    if not isinstance(data, bytes):
        raise WireError("bad_field", f"{name} data is not bytes")
    dtype = np.dtype(_DTYPES[code])
    if schema is not None and (code != schema.dtype or (schema.rank is not None and len(shape) != schema.rank)):
        raise WireError("bad_field", f"{name} is {code} rank {len(shape)}, expected {schema.dtype} rank {schema.rank}")
    if math.prod(shape) * dtype.itemsize != len(data):
        raise WireError("bad_field", f"{name}: {len(data)} bytes do not fill shape {shape}")
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def decode(payload: bytes, expect: str | tuple[str, ...] | None = None) -> dict[str, Any]:
    """Decode and validate a message; raise ``WireError`` on anything unexpected."""
    if len(payload) > MAX_MESSAGE_BYTES:
        raise WireError("oversized", f"{len(payload)} bytes > {MAX_MESSAGE_BYTES}")
    try:
        message = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as error:  # msgpack raises several types for garbage and truncation
        raise WireError("garbage", type(error).__name__) from None
    if not isinstance(message, dict):
        raise WireError("garbage", "not a map")
    if message.get("v") != SCHEMA_VERSION:
        raise WireError("wrong_version", f"schema {message.get('v')!r}, expected {SCHEMA_VERSION}")
    kind = message.get("kind")
    if type(kind) is not str or kind not in SCHEMAS:
        raise WireError("unknown_kind", repr(kind)[:80])
    if expect is not None and kind not in ((expect,) if isinstance(expect, str) else expect):
        raise WireError("unexpected_kind", f"{kind}, expected {expect}")
    for name, schema in SCHEMAS[kind].items():
        if name not in message:
            raise WireError("missing_field", name)
        value = message[name]
        if isinstance(schema, Array):
            if value is None and schema.optional:
                continue
            message[name] = _unpack_array(value, name, schema)
        elif isinstance(schema, Record):
            _check_record(value, schema, name)
        else:
            _check_scalar(value, schema, name)
    if kind == "weights":
        message["tensors"] = {k: _unpack_array(v, f"tensors.{k}", Array("f4", None)) for k, v in message["tensors"].items()}
    if kind == "stats":
        if not isinstance(message["fields"], dict):
            raise WireError("bad_field", "fields is not a map")
        if message["role"] in STATS_FIELDS:
            _check_record(message["fields"], STATS_FIELDS[message["role"]], f"{message['role']} stats")
    check = _VALUE_CHECKS.get(kind)
    if check is not None and not check(message):
        raise WireError("bad_value", f"a {kind} message whose values make no sense")
    return message


MAX_BATCH = 4096
MAX_PRIORITY_UPDATES = 64 * MAX_BATCH
# Well-typed messages that still make no sense; receivers would otherwise act on them.
_VALUE_CHECKS = {
    "flow": lambda m: min(m["inserts"], m["env_steps"], m["credit"]) >= 0 and m["actors"] >= 1,
    "weights": lambda m: m["incarnation"] >= 0 and m["version"] >= 1 and m["updates"] >= 0,
    "sample_request": lambda m: 1 <= m["batch_size"] <= MAX_BATCH,
    "control": lambda m: m["command"] == "stop",
    "episode_log": lambda m: 1 <= m["frame_scale"] <= 64,
    "refused": lambda m: m["size"] >= 0,
    "priorities": lambda m: (len(m["ids"]) == len(m["priorities"]) <= MAX_PRIORITY_UPDATES
                             and bool(np.isfinite(m["priorities"]).all() and (m["priorities"] >= 0).all())),
}


def _check_record(value: Any, schema: Record, name: str) -> None:
    if not isinstance(value, dict):
        raise WireError("bad_field", f"{name} is not a map")
    for key, expected in schema.types.items():
        if key not in value:
            raise WireError("missing_field", f"{name}.{key}")
        _check_scalar(value[key], expected, f"{name}.{key}")


def _check_scalar(value: Any, expected, name: str) -> None:
    if isinstance(expected, tuple):  # (float, None): a number or null
        if value is None:
            return
        expected = expected[0]
    if expected is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif expected is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    else:
        ok = isinstance(value, expected)
    if not ok:
        raise WireError("bad_field", f"{name} is not {'a finite number' if expected is float else expected.__name__}")


MAX_NAME = 128  # a sender's id (an actor's, a test set's) in a key and in the files named after it


def check_name(name: str, what: str = "sender id") -> None:
    """A sender id that can be one key chunk and one file name: non-empty, at most
    ``MAX_NAME`` characters, no ``/ \\ * $ ? #`` or NUL, not starting with a dot."""
    if not isinstance(name, str) or not name or len(name) > MAX_NAME or any(c in name for c in "/\\*$?#\0") \
            or name.startswith("."):
        raise WireError("bad_name", f"{what} {str(name)[:40]!r}")


def checksum(tensors: dict[str, np.ndarray]) -> str:
    digest = hashlib.sha256()
    for name in sorted(tensors):
        digest.update(name.encode())
        digest.update(np.ascontiguousarray(tensors[name]).tobytes())
    return digest.hexdigest()[:16]
