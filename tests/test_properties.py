"""Property-based tests (Hypothesis): generated inputs for the codec, the data contract, the
n-step adder, the replay buffer and the episode readers (issue 31).

Each property is checked on a modest number of generated cases, derandomized so that CI is
reproducible (``SETTINGS``); a failure prints the smallest input Hypothesis found.
"""
from __future__ import annotations

import json
import math
import os

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, precondition, rule

from actors.adder import NStepAdder
from common import wire
from common.contract import STACKING_ACTIONS, DataContract
from common.episode_buffer import EpisodeBuffer, expand_frames
from common.environment_loop import Step
from recorder.episode_files import McapEpisodeWriter, append_index, read_episodes, read_index
from replay.buffer import OrphanChunk, ReplayBuffer
from replay.priorities import MIN_PRIORITY

SETTINGS = settings(max_examples=120, deadline=None, derandomize=True, database=None, print_blob=False,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much])

# -- the codec ----------------------------------------------------------------------------------
EPISODE = {"return": 1.5, "length": 3, "success": True, "OR": 0.5, "reason": "success", "target": "t0",
           "epsilon": 0.1, "weight_version": 2}
EVALUATION = dict(epoch=1, env_steps=10, SR=0.5, SR_paper=0.6, OR=None, episodes=3, weight_version=2, best_epoch=1,
                  best_SR=0.5, best_OR=None)


def _u1(*shape, value=1):
    return np.full(shape, value, np.uint8)


def valid_messages() -> dict[str, dict]:
    """One valid message of every kind (the fields ``wire.encode`` takes)."""
    tensors = {"w": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.zeros(3, np.float32)}
    return {
        "transitions": dict(source="actor-0", contract="c", episode=0, chunk=0, frame_start=0, frames=_u1(3, 4, 4),
                            goal=_u1(4, 4, value=9), obs_index=np.array([0, 1], np.int32),
                            next_index=np.array([1, 2], np.int32), actions=np.array([2, 0], np.uint8),
                            rewards=np.array([0.5, 1.0], np.float32), discounts=np.array([0.9, 0.0], np.float32),
                            last=True, hindsight_goals=np.zeros((0, 4, 4), np.uint8),
                            goal_ref=np.array([-1, -1], np.int32), priorities=np.array([0.25, -1.0], np.float32)),
        "sample_request": dict(batch_size=32),
        "batch": dict(obs=_u1(2, 4, 4), next_obs=_u1(2, 4, 4), goals=_u1(1, 4, 4), goal_index=np.zeros(2, np.int64),
                      actions=np.array([0, 1], np.uint8), rewards=np.array([0.0, 1.0], np.float32),
                      discounts=np.array([0.9, 0.0], np.float32), ids=np.array([5, 6], np.int64),
                      weights=np.ones(2, np.float32)),
        "priorities": dict(ids=np.array([1, 2], np.int64), priorities=np.array([0.5, 0.0], np.float32)),
        "refused": dict(reason="min_size", size=3),
        "flow": dict(inserts=10, env_steps=8, credit=4, actors=2),
        "weights": dict(incarnation=1, version=3, updates=10, arch="mlp", checksum=wire.checksum(tensors), sent_at=1.5,
                        tensors=tensors),
        "episode": dict(role="actor", source="actor-0", episode=4, fields=EPISODE),
        "episode_log": dict(role="actor", source="actor-0", episode=4, fields=EPISODE, frames=_u1(3, 4, 4),
                            goal=_u1(4, 4), frame_scale=4, actions=np.array([0, 2], np.uint8),
                            rewards=np.array([0.0, 1.0], np.float32), q=np.zeros((2, 3), np.float32),
                            step_times=np.arange(3, dtype=np.int64)),
        "stats": dict(role="learner", source="learner", fields=dict(updates=1, version=1, incarnation=1, loss=None,
                                                                    q_mean=0.5, updates_per_s=2.0, device="cpu",
                                                                    wait_s=0.0, dropped={})),
        "evaluation": dict(fields=EVALUATION),
        "control": dict(command="stop"),
        "spool_ask": dict(start=1798150464527292509, first=3, last=9),
        "config": dict(json="{}"),
    }


VALID = {kind: wire.encode(kind, **fields) for kind, fields in valid_messages().items()}


def test_every_kind_has_a_valid_example():
    assert set(VALID) == set(wire.SCHEMAS)


def decode_or_refuse(payload: bytes):
    """``wire.decode`` must give a message or a WireError, nothing else."""
    try:
        return wire.decode(payload)
    except wire.WireError as error:
        assert error.reason and isinstance(error.reason, str)
        return None
    except Exception as error:  # noqa: BLE001 - what the property is about
        raise AssertionError(f"wire.decode raised {type(error).__name__}: {error} on {payload[:200]!r}") from error


@SETTINGS
@given(st.binary(max_size=4096))
def test_decode_of_arbitrary_bytes_gives_a_message_or_a_wire_error(payload):
    decode_or_refuse(payload)


# msgpack values, nested: what a sender with a msgpack library can put on the bus
_SCALARS = st.one_of(st.none(), st.booleans(), st.integers(-(2**63), 2**64 - 1), st.floats(allow_nan=True),
                     st.text(max_size=12), st.binary(max_size=24))
_VALUES = st.recursive(_SCALARS, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                         st.dictionaries(st.text(max_size=6), inner, max_size=4)),
                       max_leaves=12)
_SHAPES = st.lists(st.one_of(st.integers(0, 6), st.integers(0, 2**31 - 1)), max_size=4)
_ARRAYS = st.builds(lambda code, shape, data: {"nd": [code, shape, data]},
                    st.one_of(st.sampled_from(["u1", "i4", "i8", "f4", "f8", "O"]), _SCALARS), _SHAPES,
                    st.binary(max_size=64))


@st.composite
def message_like(draw):
    """A map that gets past the version check: a known kind (mostly), each of its fields kept,
    dropped or replaced by another value, an array of any dtype, shape and bytes."""
    kind = draw(st.one_of(st.sampled_from(sorted(wire.SCHEMAS)), _SCALARS))
    fields = dict(valid_messages().get(kind, {})) if isinstance(kind, str) else {}
    message = {"v": wire.SCHEMA_VERSION, "kind": kind}
    for name, value in fields.items():
        action = draw(st.sampled_from(["keep", "keep", "drop", "value", "array"]))
        if action == "keep":
            message[name] = value
        elif action == "value":
            message[name] = draw(_VALUES)
        elif action == "array":
            message[name] = draw(_ARRAYS)
    return msgpack.packb(message, default=wire._default, use_bin_type=True)


@settings(SETTINGS, max_examples=40)
@given(message_like())
def test_decode_of_message_like_maps_gives_a_message_or_a_wire_error(payload):
    decode_or_refuse(payload)


@st.composite
def mutated(draw):
    """A valid message of some kind, with bytes flipped, cut short, or extended."""
    kind = draw(st.sampled_from(sorted(VALID)))
    data = bytearray(VALID[kind])
    for _ in range(draw(st.integers(1, 4))):
        how = draw(st.sampled_from(["flip", "flip", "xor", "truncate", "extend", "insert", "delete"]))
        if how == "flip" and data:
            data[draw(st.integers(0, len(data) - 1))] ^= 1 << draw(st.integers(0, 7))
        elif how == "xor" and data:
            data[draw(st.integers(0, len(data) - 1))] ^= draw(st.integers(1, 255))
        elif how == "truncate":
            del data[draw(st.integers(0, len(data))):]
        elif how == "extend":
            data += draw(st.binary(min_size=1, max_size=32))
        elif how == "insert":
            at = draw(st.integers(0, len(data)))
            data[at:at] = draw(st.binary(min_size=1, max_size=8))
        elif how == "delete" and data:
            at = draw(st.integers(0, len(data) - 1))
            del data[at : at + draw(st.integers(1, 8))]
    return kind, bytes(data)


@settings(SETTINGS, max_examples=150)
@given(mutated())
def test_decode_of_mutated_valid_messages_gives_a_message_or_a_wire_error(case):
    kind, payload = case
    message = decode_or_refuse(payload)
    if message is not None:
        assert message["kind"] in wire.SCHEMAS


def _same(a, b) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape \
            and np.array_equal(a, b, equal_nan=True)
    if isinstance(a, dict):
        return isinstance(b, dict) and set(a) == set(b) and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, float) and math.isnan(a):
        return isinstance(b, float) and math.isnan(b)
    return a == b and type(a) is type(b)


@pytest.mark.parametrize("kind", sorted(wire.SCHEMAS))
def test_a_valid_message_of_every_kind_round_trips(kind):
    fields = valid_messages()[kind]
    message = wire.decode(wire.encode(kind, **fields), kind)
    assert message.pop("v") == wire.SCHEMA_VERSION and message.pop("kind") == kind
    assert _same(message, fields)


# What property testing found in the codec (each let a TypeError or ValueError out, which
# crashed the receiving service instead of being counted); now each is a WireError.
def _raw(**message):
    return msgpack.packb({"v": wire.SCHEMA_VERSION, **message}, use_bin_type=True)


WIRE_DEFECTS = {
    "kind is a list": _raw(kind=["transitions"]),
    "kind is a map": _raw(kind={"a": 1}),
    "dtype code is a list": _raw(kind="priorities", ids={"nd": [["i8"], [0], b""]},
                                 priorities={"nd": ["f4", [0], b""]}),
    "empty array, 2**62 x 2**62": _raw(kind="weights", incarnation=0, version=1, updates=0, arch="a", checksum="c",
                                       sent_at=0.0, tensors={"w": {"nd": ["f4", [0, 2**62, 2**62], b""]}}),
    "empty array, a dimension of 2**63": _raw(kind="weights", incarnation=0, version=1, updates=0, arch="a",
                                              checksum="c", sent_at=0.0, tensors={"w": {"nd": ["f4", [0, 2**63], b""]}}),
    "empty array of 70 dimensions": _raw(kind="weights", incarnation=0, version=1, updates=0, arch="a", checksum="c",
                                         sent_at=0.0, tensors={"w": {"nd": ["f4", [0] * 70, b""]}}),
}


@pytest.mark.parametrize("case", sorted(WIRE_DEFECTS))
def test_known_codec_defect_is_a_wire_error(case):
    with pytest.raises(wire.WireError):
        wire.decode(WIRE_DEFECTS[case])


# -- the data contract --------------------------------------------------------------------------
FRAME = (4, 4)


@st.composite
def contracts(draw):
    return DataContract(observation_shape=(16, 16), frame_shape=FRAME, action_names=STACKING_ACTIONS,
                        gamma=draw(st.sampled_from([1.0, 0.99, 0.9, 0.5, 0.1])), n_step=draw(st.integers(1, 5)),
                        reward=draw(st.sampled_from(["sparse", "overlap", "distance"])))


def _inside(low: float, high: float):
    """Float32 values strictly inside [low, high]."""
    return st.floats(float(np.nextafter(np.float32(low), np.float32(np.inf))),
                     float(np.nextafter(np.float32(high), np.float32(-np.inf))), width=32)


def _images(draw, n):
    return np.frombuffer(draw(st.binary(min_size=n * 16, max_size=n * 16)), np.uint8).reshape(n, *FRAME).copy()


@st.composite
def chunks(draw, contract: DataContract):
    """A valid first chunk of an episode under ``contract``: frames, transitions that point into
    them, some relabelled under hindsight goals, values inside the contract's bounds."""
    n = draw(st.integers(1, 8))
    hindsight = draw(st.integers(0, min(2, n - 1)))
    goal_ref = np.array([-1] * (n - hindsight) + [draw(st.integers(-1, hindsight - 1)) for _ in range(hindsight)],
                        np.int32)
    steps = int((goal_ref == -1).sum())
    frames = draw(st.integers(1, steps + contract.n_step + 1))
    index = st.integers(0, frames - 1)
    low, high = contract.return_bounds
    return dict(
        source=draw(st.sampled_from(["actor-0", "actor-17", "evaluator"])), contract=contract.tag, episode=draw(st.integers(0, 99)),
        chunk=0, frame_start=0, frames=_images(draw, frames), goal=_images(draw, 1)[0],
        obs_index=np.array([draw(index) for _ in range(n)], np.int32),
        next_index=np.array([draw(index) for _ in range(n)], np.int32),
        actions=np.array([draw(st.integers(0, contract.n_actions - 1)) for _ in range(n)], np.uint8),
        rewards=np.array([draw(_inside(low, high)) for _ in range(n)], np.float32),
        discounts=np.array([draw(st.floats(0, 1, width=32)) for _ in range(n)], np.float32),
        last=draw(st.booleans()), hindsight_goals=_images(draw, hindsight), goal_ref=goal_ref,
        priorities=np.array([draw(st.one_of(st.just(-1.0), st.floats(0, 1e6, width=32))) for _ in range(n)], np.float32),
    )


def _set(name, value):
    return lambda c, f: dict(f, **{name: value(c, f)})


def _one(name, value):
    """Replace one entry of an array field."""
    def corrupt(contract, fields):
        array = fields[name].copy()
        array[len(array) // 2] = value(contract, fields)
        return dict(fields, **{name: array})
    return corrupt


N_FRAMES = lambda f: len(f["frames"])  # noqa: E731
# Single corruptions of a valid chunk, each refused: by the codec (dtype, rank) or the contract
# (WireError), or by the buffer (ValueError: frame references, lengths, gaps; replay counts it as
# "bad_chunk").
CHUNK_CORRUPTIONS = {
    "frames: int32": ("wire", _set("frames", lambda c, f: f["frames"].astype(np.int32))),
    "frames: 5 x 4": ("wire", _set("frames", lambda c, f: np.zeros((N_FRAMES(f), 5, 4), np.uint8))),
    "frames: rank 2": ("wire", _set("frames", lambda c, f: f["frames"].reshape(N_FRAMES(f), 16))),
    "goal: 4 x 5": ("wire", _set("goal", lambda c, f: np.zeros((4, 5), np.uint8))),
    "hindsight goals: 3 x 3": ("wire", _set("hindsight_goals", lambda c, f: np.zeros((1, 3, 3), np.uint8))),
    "actions: int32": ("wire", _set("actions", lambda c, f: f["actions"].astype(np.int32))),
    "actions: out of range": ("wire", _one("actions", lambda c, f: c.n_actions)),
    "actions: 255": ("wire", _one("actions", lambda c, f: 255)),
    "rewards: NaN": ("wire", _one("rewards", lambda c, f: np.nan)),
    "rewards: inf": ("wire", _one("rewards", lambda c, f: -np.inf)),
    "rewards: above the bound": ("wire", _one("rewards", lambda c, f: c.return_bounds[1] + 0.01)),
    "rewards: below the bound": ("wire", _one("rewards", lambda c, f: c.return_bounds[0] - 0.01)),
    "rewards: float64": ("wire", _set("rewards", lambda c, f: f["rewards"].astype(np.float64))),
    "discounts: NaN": ("wire", _one("discounts", lambda c, f: np.nan)),
    "discounts: negative": ("wire", _one("discounts", lambda c, f: -0.25)),
    "discounts: above 1": ("wire", _one("discounts", lambda c, f: 1.5)),
    "priorities: NaN": ("wire", _one("priorities", lambda c, f: np.nan)),
    "priorities: -0.5": ("wire", _one("priorities", lambda c, f: -0.5)),
    "priorities: inf": ("wire", _one("priorities", lambda c, f: np.inf)),
    "contract: another run's": ("wire", _set("contract", lambda c, f: c.tag + "x")),
    "source: a path": ("wire", _set("source", lambda c, f: "../etc")),
    "source: empty": ("wire", _set("source", lambda c, f: "")),
    "episode: negative": ("wire", _set("episode", lambda c, f: -1)),
    "frames: more than the steps make": ("wire", _set("frames", lambda c, f: np.zeros(
        (int((f["goal_ref"] == -1).sum()) + c.n_step + 2, *FRAME), np.uint8))),
    "hindsight goals: more than transitions": ("wire", _set("hindsight_goals", lambda c, f: np.zeros(
        (len(f["actions"]) + 1, *FRAME), np.uint8))),
    "obs_index: past the frames": ("buffer", _one("obs_index", lambda c, f: N_FRAMES(f))),
    "obs_index: negative": ("buffer", _one("obs_index", lambda c, f: -1)),
    "next_index: past the frames": ("buffer", _one("next_index", lambda c, f: N_FRAMES(f) + 7)),
    "next_index: int32 max": ("buffer", _one("next_index", lambda c, f: 2**31 - 1)),
    "goal_ref: past the hindsight goals": ("buffer", _one("goal_ref", lambda c, f: len(f["hindsight_goals"]))),
    "goal_ref: -2": ("buffer", _one("goal_ref", lambda c, f: -2)),
    "rewards: one short": ("buffer", _set("rewards", lambda c, f: f["rewards"][:-1])),
    "goal_ref: one more": ("buffer", _set("goal_ref", lambda c, f: np.append(f["goal_ref"], -1).astype(np.int32))),
    "goal: missing in chunk 0": ("buffer", _set("goal", lambda c, f: None)),
    "frame_start: a gap": ("buffer", _set("frame_start", lambda c, f: 1)),
    "chunk: continues an unseen episode": ("buffer", _set("chunk", lambda c, f: 1)),
}


def _buffer_state(buffer: ReplayBuffer):
    return {name: np.copy(value) for name, value in buffer.state().items()}, buffer.open_episodes


def ingest(contract: DataContract, buffer: ReplayBuffer, fields: dict) -> int:
    """What replay does with a chunk on the wire: decode, the contract, the buffer."""
    try:
        payload = wire.encode("transitions", **fields)
    except TypeError as error:  # a dtype that cannot even be encoded (float64): refused at the sender
        raise wire.WireError("unencodable", str(error)) from None
    message = wire.decode(payload, "transitions")
    contract.check_transitions(message)
    return buffer.insert_chunk(message)


@settings(SETTINGS, max_examples=60)
@given(st.data())
def test_a_valid_chunk_passes_the_contract_and_goes_into_the_buffer(data):
    contract = data.draw(contracts())
    fields = data.draw(chunks(contract))
    buffer = ReplayBuffer(64, frame_capacity=256)
    assert ingest(contract, buffer, fields) == len(fields["actions"]) == len(buffer)
    # and it round-trips through the codec unchanged
    message = wire.decode(wire.encode("transitions", **fields), "transitions")
    assert _same({k: message[k] for k in fields}, fields)


@settings(SETTINGS, max_examples=80)
@given(st.data(), st.sampled_from(sorted(CHUNK_CORRUPTIONS)))
def test_a_single_corruption_of_a_chunk_is_refused_and_inserts_nothing(data, corruption):
    contract = data.draw(contracts())
    fields = data.draw(chunks(contract))
    where, corrupt = CHUNK_CORRUPTIONS[corruption]
    bad = corrupt(contract, fields)
    buffer = ReplayBuffer(64, frame_capacity=256)
    ingest(contract, buffer, dict(data.draw(chunks(contract)), source="another-actor"))  # something stored already
    before = _buffer_state(buffer)
    with pytest.raises(ValueError) as refused:  # WireError is a ValueError; anything else is a crash
        ingest(contract, buffer, bad)
    if where == "wire":
        assert isinstance(refused.value, wire.WireError), f"{corruption}: {refused.value!r}"
    if corruption == "chunk: continues an unseen episode":
        assert isinstance(refused.value, OrphanChunk)
    after = _buffer_state(buffer)
    assert after[1] == before[1] and set(after[0]) == set(before[0])
    assert all(np.array_equal(after[0][k], before[0][k]) for k in before[0]), f"{corruption} changed the buffer"


@st.composite
def batches(draw, contract: DataContract):
    n = draw(st.integers(1, 6))
    goals = draw(st.integers(1, n))
    low, high = contract.return_bounds
    return dict(obs=_images(draw, n), next_obs=_images(draw, n), goals=_images(draw, goals),
                goal_index=np.array([draw(st.integers(0, goals - 1)) for _ in range(n)], np.int64),
                actions=np.array([draw(st.integers(0, contract.n_actions - 1)) for _ in range(n)], np.uint8),
                rewards=np.array([draw(_inside(low, high)) for _ in range(n)], np.float32),
                discounts=np.array([draw(st.floats(0, 1, width=32)) for _ in range(n)], np.float32),
                ids=np.arange(n, dtype=np.int64),
                weights=np.array([draw(_inside(0, 1).map(lambda w: max(w, 1e-6))) for _ in range(n)], np.float32))


BATCH_CORRUPTIONS = {
    "obs: one row short": _set("obs", lambda c, f: f["obs"][:-1]),
    "next_obs: 4 x 5": _set("next_obs", lambda c, f: np.zeros((len(f["actions"]), 4, 5), np.uint8)),
    "goals: 5 x 4": _set("goals", lambda c, f: np.zeros((len(f["goals"]), 5, 4), np.uint8)),
    "goals: int32": _set("goals", lambda c, f: f["goals"].astype(np.int32)),
    "goal_index: past the goals": _one("goal_index", lambda c, f: len(f["goals"])),
    "goal_index: negative": _one("goal_index", lambda c, f: -1),
    "actions: out of range": _one("actions", lambda c, f: c.n_actions),
    "rewards: NaN": _one("rewards", lambda c, f: np.nan),
    "rewards: above the bound": _one("rewards", lambda c, f: c.return_bounds[1] + 1),
    "discounts: inf": _one("discounts", lambda c, f: np.inf),
    "discounts: negative": _one("discounts", lambda c, f: -1e-3),
    "weights: 0": _one("weights", lambda c, f: 0.0),
    "weights: above 1": _one("weights", lambda c, f: 1.01),
    "weights: NaN": _one("weights", lambda c, f: np.nan),
    "ids: one row more": _set("ids", lambda c, f: np.append(f["ids"], 9)),
    "ids: float32": _set("ids", lambda c, f: f["ids"].astype(np.float32)),
}


@settings(SETTINGS, max_examples=50)
@given(st.data(), st.sampled_from([None, *sorted(BATCH_CORRUPTIONS)]))
def test_the_contract_passes_valid_batches_and_refuses_any_single_corruption(data, corruption):
    contract = data.draw(contracts())
    fields = data.draw(batches(contract))
    if corruption is not None:
        fields = BATCH_CORRUPTIONS[corruption](contract, fields)

    def check():
        batch = wire.decode(wire.encode("batch", **fields), "batch")
        contract.check_batch(batch)

    if corruption is None:
        check()
    else:
        with pytest.raises(wire.WireError):
            check()


@st.composite
def episode_logs(draw, contract: DataContract):
    """A valid ``episode_log`` under ``contract`` (its 16 x 16 observations at a frame scale
    that divides them), of 0 to 8 steps."""
    n = draw(st.integers(0, 8))
    k = draw(st.sampled_from([1, 2, 4]))
    side = contract.observation_shape[0] // k
    cells = lambda m: np.frombuffer(draw(st.binary(min_size=m * side * side, max_size=m * side * side)),  # noqa: E731
                                    np.uint8).reshape(m, side, side).copy()
    return dict(role="actor", source=draw(st.sampled_from(["actor-0", "actor-12", "evaluator-heldout"])), episode=n,
                fields=EPISODE, frames=cells(n + 1), goal=cells(1)[0], frame_scale=k,
                actions=np.array([draw(st.integers(0, contract.n_actions - 1)) for _ in range(n)], np.uint8),
                rewards=np.array([draw(st.floats(-10, 10, width=32)) for _ in range(n)], np.float32),
                q=np.array([[draw(st.floats(-5, 5, width=32)) for _ in range(contract.n_actions)] for _ in range(n)],
                           np.float32).reshape(n, contract.n_actions),
                step_times=np.arange(n + 1, dtype=np.int64) * 1000)


# Each corruption of one field of a valid episode log, the reason it must be refused with and
# a word its message must hold (so the recorder's log says what was wrong).
EPISODE_LOG_CORRUPTIONS = {
    "frames: one fewer": (_set("frames", lambda c, f: f["frames"][:-1]), "bad_episode_log", "frames"),
    "rewards: one more": (_set("rewards", lambda c, f: np.append(f["rewards"], np.float32(0))),
                          "bad_episode_log", "rewards"),
    "step_times: one fewer": (_set("step_times", lambda c, f: f["step_times"][:-1]), "bad_episode_log", "step_times"),
    "q: a row short": (_set("q", lambda c, f: np.zeros((max(len(f["actions"]) - 1, 0) if len(f["actions"]) else 1,
                                                            c.n_actions), np.float32)), "bad_episode_log", "q"),
    "frame_scale: 3": (_set("frame_scale", lambda c, f: 3), "wrong_shape", "frame_scale"),
    "frames: the wrong size": (_set("frames", lambda c, f: np.zeros((len(f["frames"]), 5, 5), np.uint8)),
                               "wrong_shape", "frames"),
    "goal: the wrong size": (_set("goal", lambda c, f: np.zeros((5, 5), np.uint8)), "wrong_shape", "goal"),
    "source: not a name": (_set("source", lambda c, f: "actor 0/../x"), "bad_name", "actor 0"),
}
EPISODE_LOG_STEP_CORRUPTIONS = {  # need at least one step
    "q: a Q-value too many per step": (_set("q", lambda c, f: np.zeros((len(f["actions"]), c.n_actions + 1),
                                                                          np.float32)), "bad_episode_log", "Q-values"),
    "actions: out of range": (_set("actions", lambda c, f: np.full(len(f["actions"]), c.n_actions, np.uint8)),
                              "bad_action", "action"),
    "rewards: NaN": (_set("rewards", lambda c, f: np.full(len(f["rewards"]), np.nan, np.float32)),
                     "not_finite", "rewards"),
}


@settings(SETTINGS, max_examples=60)
@given(st.data(), st.sampled_from([None, *sorted(EPISODE_LOG_CORRUPTIONS), *sorted(EPISODE_LOG_STEP_CORRUPTIONS)]))
def test_the_contract_passes_valid_episode_logs_and_refuses_each_bad_field_by_name(data, corruption):
    contract = data.draw(contracts())
    fields = data.draw(episode_logs(contract))
    if corruption in EPISODE_LOG_STEP_CORRUPTIONS and not len(fields["actions"]):
        fields = dict(data.draw(episode_logs(contract).filter(lambda f: len(f["actions"]))))
    cases = {**EPISODE_LOG_CORRUPTIONS, **EPISODE_LOG_STEP_CORRUPTIONS}

    def check(fields):
        try:
            contract.check_episode_log(wire.decode(wire.encode("episode_log", **fields), "episode_log"))
        except wire.WireError as error:
            return error
        return None

    if corruption is None:
        assert check(fields) is None
        message = wire.decode(wire.encode("episode_log", **fields), "episode_log")  # and it round-trips
        assert _same({k: message[k] for k in fields}, fields)
        return
    corrupt, reason, word = cases[corruption]
    refused = check(corrupt(contract, fields))
    assert refused is not None, f"{corruption} passed"
    assert refused.reason == reason and word in str(refused), (corruption, refused.reason, str(refused))


# -- the n-step adder ---------------------------------------------------------------------------
def reference_transitions(rewards, n, gamma, terminated):
    """Step t: k = min(n, T - t), R = sum_i gamma^i r_(t+i), discount gamma^k, 0 when the
    episode terminated at t + k (a truncated episode bootstraps)."""
    T = len(rewards)
    out = []
    for t in range(T):
        k = min(n, T - t)
        ret = sum(gamma**i * rewards[t + i] for i in range(k))
        out.append((t, t + k, ret, 0.0 if terminated and t + k == T else gamma**k))
    return out


@settings(SETTINGS, max_examples=60)
@given(n=st.integers(1, 5), gamma=st.floats(0.01, 1.0).filter(lambda g: g > 0),
       rewards=st.lists(st.floats(-2, 2, width=32), min_size=1, max_size=30), terminated=st.booleans(),
       send=st.lists(st.booleans(), min_size=30, max_size=30), with_q=st.booleans(), seed=st.integers(0, 99))
def test_the_adders_returns_and_discounts_are_the_n_step_definitions(n, gamma, rewards, terminated, send, with_q, seed):
    rng = np.random.default_rng(seed)
    adder = NStepAdder(n, gamma)
    frame = lambda t: np.full((2, 2), t % 256, np.uint8)  # noqa: E731
    adder.reset(frame(0), np.full((2, 2), 200, np.uint8))
    actions = rng.integers(0, 3, len(rewards))
    q = rng.normal(size=(len(rewards) + 1, 3)).astype(np.float32)
    got, frames = [], []
    for t, r in enumerate(rewards):
        last = t == len(rewards) - 1
        adder.add(int(actions[t]), r, frame(t + 1), terminated and last, not terminated and last,
                  q=q[t] if with_q else None)
        if send[t] or last:
            c = adder.chunk("actor-0")
            assert c["frame_start"] == len(frames) and (c["goal"] is not None) == (c["chunk"] == 0)
            frames.extend(c["frames"])
            assert (c["goal_ref"] == -1).all() and c["last"] == last
            got.extend(zip(c["obs_index"].tolist(), c["next_index"].tolist(), c["actions"].tolist(),
                           c["rewards"].tolist(), c["discounts"].tolist(), c["priorities"].tolist()))
    assert len(frames) == len(rewards) + 1 and all((f == frame(t)).all() for t, f in enumerate(frames))
    expected = reference_transitions([float(np.float32(r)) for r in rewards], n, gamma, terminated)
    assert [(t, end) for t, end, *_ in got] == [(t, end) for t, end, *_ in expected]
    for (t, end, action, ret, discount, priority), (_, _, ret_ref, discount_ref) in zip(got, expected):
        assert action == actions[t]
        assert ret == pytest.approx(ret_ref, rel=1e-5, abs=1e-5)
        assert discount == pytest.approx(discount_ref, rel=1e-5, abs=1e-30)
        if not with_q:
            assert priority == -1
        elif priority != -1:  # known: |R + discount max Q(s_end) - Q(s_t, a_t)| under the actor's Q-values
            bootstrap = discount_ref * q[end].max() if discount_ref > 0 else 0.0
            assert priority == pytest.approx(abs(ret_ref + bootstrap - q[t][action]), rel=1e-4, abs=1e-4)
        if with_q and discount_ref == 0:
            assert priority != -1  # a terminal transition's priority needs no later Q-values


def _toy_relabel(achieved, goals, infos):
    """A compute_reward stand-in: 1 where the structure is the goal, else -0.1 per cell that
    differs, plus the step's own ``bonus`` (so that the infos reach it in order)."""
    differ = ((achieved > 0) != (goals > 0)).reshape(len(achieved), -1).sum(axis=1)
    return np.where(differ == 0, 1.0, -0.1 * differ) + np.array([i["bonus"] for i in infos])


def reference_hindsight(achieved, goal, infos, n, gamma, her_goals):
    """HER's "future" transitions by brute force: for each step p that placed a block (the
    structure grew) and did not complete the real goal, the structure after it is a goal; step
    t <= p is stored under it with rewards recomputed up to p, p terminal. Every later goal of
    a step when there are at most ``her_goals`` of them. Returns {(t, goal cells): (end, R, discount)}."""
    built = [(a > 0).sum() for a in achieved]
    placements = [p for p in range(len(infos)) if built[p + 1] > built[p]
                  and not np.array_equal(achieved[p + 1] > 0, goal > 0)]
    out = {}
    for p in placements:
        g = achieved[p + 1]
        rewards = _toy_relabel(np.stack(achieved[1 : p + 2]), np.broadcast_to(g, (p + 1, *g.shape)), infos[: p + 1])
        for t in range(p + 1):
            if sum(q >= t for q in placements) > her_goals:
                continue  # drawn at random among more than her_goals: checked by count only
            end = min(t + n, p + 1)
            ret = sum(gamma**i * float(rewards[t + i]) for i in range(end - t))
            out[(t, (g > 0).tobytes())] = (end, ret, 0.0 if end == p + 1 else gamma ** (end - t))
    return out, placements


@settings(SETTINGS, max_examples=60)
@given(n=st.integers(1, 4), gamma=st.floats(0.5, 1.0), steps=st.integers(1, 14), her_goals=st.integers(1, 6),
       terminated=st.booleans(), seed=st.integers(0, 999))
def test_the_adders_hindsight_transitions_are_her_future_goals_by_brute_force(n, gamma, steps, her_goals, terminated,
                                                                              seed):
    rng = np.random.default_rng(seed)
    cells = rng.permutation(9)  # the order blocks are placed in, on a 3 x 3 grid
    goal = np.zeros((3, 3), np.uint8)
    goal.flat[rng.choice(9, int(rng.integers(1, 5)), replace=False)] = 1
    achieved = [np.zeros((3, 3), np.uint8)]
    placed, infos = 0, []
    adder = NStepAdder(n, gamma, relabel=_toy_relabel, her_goals=her_goals, rng=np.random.default_rng(seed))
    adder.reset(np.zeros((3, 3), np.uint8), goal * 255, achieved[0])
    chunks = []
    for t in range(steps):
        if placed < 9 and rng.random() < 0.6:  # this step placed a block
            placed += 1
        now = np.zeros((3, 3), np.uint8)
        now.flat[cells[:placed]] = 1
        achieved.append(now)
        infos.append({"bonus": float(rng.integers(0, 3))})
        last = t == steps - 1
        adder.add(int(rng.integers(0, 3)), 0.0, now * 255, terminated and last, not terminated and last,
                  achieved_goal=now, info=infos[-1])
        if rng.random() < 0.3 or last:
            chunks.append(adder.chunk("actor-0"))
    expected, placements = reference_hindsight(achieved, goal, infos, n, gamma, her_goals)
    got, per_step = {}, {}
    for c in chunks:
        relabelled = c["goal_ref"] != -1
        assert len(c["hindsight_goals"]) == (relabelled.any() and len(set(c["goal_ref"][relabelled].tolist())))
        for t, end, ret, discount, ref in zip(c["obs_index"][relabelled], c["next_index"][relabelled],
                                              c["rewards"][relabelled], c["discounts"][relabelled],
                                              c["goal_ref"][relabelled]):
            g = c["hindsight_goals"][ref]
            key = (int(t), (g > 0).tobytes())
            assert key not in got, f"step {t} twice under one goal"
            got[key] = (int(end), float(ret), float(discount))
            per_step[int(t)] = per_step.get(int(t), 0) + 1
        assert (c["priorities"][relabelled] == -1).all()  # replay gives relabelled ones its largest
    for t in range(steps):  # every step under min(her_goals, its later placements) goals
        assert per_step.get(t, 0) == min(her_goals, sum(p >= t for p in placements)), (t, per_step, placements)
    for key, (end, ret, discount) in expected.items():
        assert key in got, f"missing: step {key[0]} under a later structure"
        got_end, got_ret, got_discount = got[key]
        assert got_end == end and got_ret == pytest.approx(ret, rel=1e-5, abs=1e-5)
        assert got_discount == pytest.approx(discount, rel=1e-5, abs=1e-30)


# -- the replay buffer --------------------------------------------------------------------------
def _serial_image(serial: int) -> np.ndarray:
    """A 2 x 2 frame that names the image it is: serial in two pixels."""
    return np.array([[serial & 255, (serial >> 8) & 255], [(serial >> 16) & 255, 7]], np.uint8)


def _serial(image: np.ndarray) -> int:
    return int(image[0, 0]) | int(image[0, 1]) << 8 | int(image[1, 0]) << 16


class BufferMachine(RuleBasedStateMachine):
    """Actors interleave chunks of episodes (some long, some relabelled) into a small buffer;
    the learner samples and updates priorities; replay snapshots and restores. A model keeps,
    for every transition ever inserted, the images and values it must come back with."""

    prioritized = False

    @initialize(capacity=st.integers(1, 24), frames=st.integers(4, 40))
    def setup(self, capacity, frames):
        self.kwargs = dict(capacity=capacity, frame_capacity=frames, max_open_episodes=2,
                           prioritized=self.prioritized, priority_limit=50.0)
        self.buffer = ReplayBuffer(**self.kwargs)
        self.serials = 0
        self.expected: dict[int, tuple] = {}  # global id -> (obs, next, goal serial, action, reward, discount)
        self.open: dict[str, dict] = {}  # actor -> its episode as this model knows it
        self.episodes = {a: 0 for a in ("a", "b", "c")}
        self.rng = np.random.default_rng(0)

    def _images(self, k: int):
        serials = list(range(self.serials, self.serials + k))
        self.serials += k
        return serials, np.stack([_serial_image(s) for s in serials]) if k else np.zeros((0, 2, 2), np.uint8)

    @rule(actor=st.sampled_from(["a", "b", "c"]), new_frames=st.integers(0, 5), n=st.integers(0, 5),
          hindsight=st.integers(0, 2), last=st.booleans(), data=st.data())
    def send_chunk(self, actor, new_frames, n, hindsight, last, data):
        episode = self.open.get(actor)
        first = episode is None or data.draw(st.integers(0, 9)) == 0  # sometimes a restarted actor's new episode
        if first:
            self.episodes[actor] += 1
            goal_serials, goal = self._images(1)
            episode = {"episode": self.episodes[actor], "chunk": 0, "goal": goal_serials[0], "frames": []}
            new_frames = max(new_frames, 1)
        frame_serials, frames = self._images(new_frames)
        known = episode["frames"] + frame_serials
        hindsight = min(hindsight, n)
        hindsight_serials, hindsight_images = self._images(hindsight)
        index = st.integers(0, len(known) - 1)
        obs = [data.draw(index) for _ in range(n)] if known else []
        n = len(obs)
        nxt = [data.draw(index) for _ in range(n)]
        refs = [data.draw(st.integers(-1, hindsight - 1)) for _ in range(n)]
        actions = [data.draw(st.integers(0, 2)) for _ in range(n)]
        priorities = [data.draw(st.one_of(st.just(-1.0), st.floats(0, 100, width=32))) for _ in range(n)]
        chunk = dict(source=actor, episode=episode["episode"], chunk=episode["chunk"], frame_start=len(episode["frames"]),
                     frames=frames, goal=goal[0] if first else None, obs_index=np.array(obs, np.int32),
                     next_index=np.array(nxt, np.int32), actions=np.array(actions, np.uint8),
                     rewards=np.arange(n, dtype=np.float32) + self.serials, discounts=np.full(n, 0.5, np.float32),
                     last=last, hindsight_goals=hindsight_images if hindsight else np.zeros((0, 2, 2), np.uint8),
                     goal_ref=np.array(refs, np.int32), priorities=np.array(priorities, np.float32))
        head = self.buffer.head
        try:
            inserted = self.buffer.insert_chunk(chunk)
        except OrphanChunk:  # its open episode was forgotten (max_open_episodes) or lost with a restore
            assert not first
            self.open.pop(actor, None)
            return
        assert inserted == n and self.buffer.head == head + n
        goals = [episode["goal"], *hindsight_serials]
        for i in range(n):
            self.expected[head + i] = (known[obs[i]], known[nxt[i]], goals[refs[i] + 1], actions[i],
                                       float(chunk["rewards"][i]), 0.5)
        episode["frames"] = known
        episode["chunk"] += 1
        if last:
            self.open.pop(actor, None)
        else:
            self.open[actor] = episode

    @precondition(lambda self: len(self.buffer) > 0)
    @rule(batch_size=st.integers(1, 40), seed=st.integers(0, 2**16))
    def sample(self, batch_size, seed):
        batch = self.buffer.sample(batch_size, np.random.default_rng(seed))
        ids = batch["ids"]
        assert ((ids >= self.buffer.tail) & (ids < self.buffer.head)).all(), "a sample of an evicted transition"
        assert batch["weights"].dtype == np.float32 and ((batch["weights"] > 0) & (batch["weights"] <= 1)).all()
        for row, i in enumerate(ids.tolist()):
            obs, nxt, goal, action, reward, discount = self.expected[i]
            got = (_serial(batch["obs"][row]), _serial(batch["next_obs"][row]),
                   _serial(batch["goals"][batch["goal_index"][row]]))
            assert got == (obs, nxt, goal), f"transition {i}: frames {got}, inserted with {(obs, nxt, goal)}"
            assert (batch["actions"][row], batch["rewards"][row], batch["discounts"][row]) == (action, reward, discount)

    @rule(ids=st.lists(st.integers(-5, 200), max_size=8), data=st.data())
    def update_priorities(self, ids, data):
        shifted = [self.buffer.tail + i for i in ids]
        values = [data.draw(st.floats(0, 1e4, width=32)) for _ in ids]
        self.buffer.update_priorities(np.array(shifted, np.int64), np.array(values, np.float32))

    @rule()
    def snapshot_and_restore(self):
        state = {k: np.copy(v) for k, v in self.buffer.state().items()}
        restored = ReplayBuffer(**self.kwargs)
        restored.restore(state)
        jump = restored.tail - self.buffer.tail
        assert jump > 0 and jump % self.buffer.capacity == 0 and restored.head - self.buffer.head == jump
        for name in ("frames_written", "episodes_completed", "env_steps"):
            assert getattr(restored, name) == getattr(self.buffer, name)
        live = np.arange(self.buffer.tail, self.buffer.head) % self.buffer.capacity
        for name in ReplayBuffer.ROWS:
            assert np.array_equal(getattr(restored, name)[live], getattr(self.buffer, name)[live])
        if self.buffer.tree is not None:
            np.testing.assert_allclose(restored.tree.values(live), self.buffer.tree.values(live), rtol=1e-9)
        self.expected = {i + jump: row for i, row in self.expected.items() if i >= self.buffer.tail}
        self.buffer = restored
        # open episodes are not in a snapshot: their next chunks are orphans, as after a restart

    @invariant()
    def stored_transitions_keep_their_frames_and_priorities(self):
        if not hasattr(self, "buffer"):
            return
        b = self.buffer
        assert 0 <= len(b) <= b.capacity and b.tail <= b.head
        live_ids = list(range(b.tail, b.head))
        slots = np.array(live_ids, np.int64) % b.capacity
        oldest_live_frame = b.frames_written - b.frame_capacity
        for i, slot in zip(live_ids, slots.tolist()):
            ids = (b._obs[slot], b._next[slot], b._goal[slot])
            assert all(oldest_live_frame <= f < b.frames_written for f in ids), \
                f"transition {i} needs frames {ids}, the ring holds {oldest_live_frame}..{b.frames_written - 1}"
            images = tuple(_serial(b.frames[f % b.frame_capacity]) for f in ids)
            assert images == self.expected[i][:3], f"transition {i}: frames {images}, inserted with {self.expected[i][:3]}"
        priorities = b._priority[slots]
        assert np.isfinite(priorities).all() and (priorities >= MIN_PRIORITY).all() and (priorities <= 50.0).all()
        if b.tree is not None:
            values = b.tree.values(np.arange(b.capacity))
            stored = np.zeros(b.capacity, bool)
            stored[slots] = True
            assert (values[~stored] == 0).all(), "an evicted slot can still be drawn"
            np.testing.assert_allclose(values[stored], b._priority[stored].astype(np.float64) ** b.priority_exponent,
                                       rtol=1e-6)
            assert b.tree.total == pytest.approx(values.sum(), rel=1e-9, abs=1e-12)


def test_an_open_episodes_chunk_whose_goal_frame_was_overwritten_is_not_sampled_with_another_goal():
    """What the machine above found (replay/buffer.py kept such rows): actor a's episode stays
    open while b's episodes turn the frame ring over; a's next chunk still points at its goal,
    whose slot now holds one of b's frames. Eviction only looked at the oldest row."""
    def chunk(source, episode, index, start, frames, value, goal=None, last=False):
        return dict(source=source, episode=episode, chunk=index, frame_start=start,
                    frames=np.full((frames, 2, 2), value, np.uint8), goal=goal,
                    obs_index=np.array([start + frames - 2], np.int32), next_index=np.array([start + frames - 1], np.int32),
                    actions=np.zeros(1, np.uint8),
                    rewards=np.zeros(1, np.float32), discounts=np.ones(1, np.float32), last=last,
                    hindsight_goals=np.zeros((0, 2, 2), np.uint8), goal_ref=np.full(1, -1, np.int32),
                    priorities=np.full(1, -1.0, np.float32))

    buffer = ReplayBuffer(capacity=100, frame_capacity=8)
    buffer.insert_chunk(chunk("a", 0, 0, 0, 2, 1, goal=np.full((2, 2), 77, np.uint8)))
    for episode in range(3):
        buffer.insert_chunk(chunk("b", episode, 0, 0, 3, 100 + episode, goal=np.full((2, 2), 200, np.uint8), last=True))
    buffer.insert_chunk(chunk("a", 0, 1, 2, 1, 3, last=True))  # frames 1 -> 2 of its episode
    assert len(buffer) == 0  # a's transition went, and (first in, first out) every one inserted before it
    buffer.insert_chunk(chunk("b", 3, 0, 0, 3, 103, goal=np.full((2, 2), 200, np.uint8), last=True))
    batch = buffer.sample(200, np.random.default_rng(0))
    goals = batch["goals"][batch["goal_index"]]
    assert set(np.unique(goals).tolist()) <= {77, 200}, "a transition sampled with a goal it was never given"


class PrioritizedBufferMachine(BufferMachine):
    prioritized = True


_MACHINE_SETTINGS = settings(SETTINGS, max_examples=40, stateful_step_count=25)
TestReplayBuffer = BufferMachine.TestCase
TestReplayBuffer.settings = _MACHINE_SETTINGS
TestPrioritizedReplayBuffer = PrioritizedBufferMachine.TestCase
TestPrioritizedReplayBuffer.settings = _MACHINE_SETTINGS


# -- the episode readers ------------------------------------------------------------------------
@pytest.fixture(scope="module")
def episode_files(tmp_path_factory):
    """A real MCAP written with the recorder's writer (episodes built as bench/episode_logs.py
    builds them, through ``EpisodeBuffer``, at cell resolution), its index, and the file size
    after each episode's flush."""
    root = tmp_path_factory.mktemp("episodes")
    path, index = str(root / "actor-0" / "episodes-0.mcap"), str(root / "index.jsonl")
    writer = McapEpisodeWriter(path, "actor-0")
    rng = np.random.default_rng(0)
    sizes, logs = [], []
    for episode in range(5):
        buffer = EpisodeBuffer(4)
        cells = lambda: rng.integers(0, 3, (4, 4)).astype(np.uint8) * 100  # noqa: E731
        buffer.begin({"observation": expand_frames(cells(), 4), "desired_goal": expand_frames(cells(), 4)})
        for t in range(1 + episode * 2):
            obs = {"observation": expand_frames(cells(), 4)}
            buffer.step(Step(int(rng.integers(3)), float(t), obs, False, False, {}, rng.random(3).astype(np.float32)))
        log = buffer.message_fields()
        meta = {"run": "r", "source": "actor-0", "role": "actor", "episode": episode, "target": "t",
                "reason": "step_limit", "length": len(log["actions"]), "OR": 0.5, "weight_version": 1,
                "epsilon": 0.1, "success": False, "return": float(log["rewards"].sum()), "frame_scale": 4}
        writer.write(meta, log, STACKING_ACTIONS)
        sizes.append(os.path.getsize(path))
        append_index(index, dict(meta, mcap="actor-0/episodes-0.mcap", episode_note="é ✓"))
        logs.append(log)
    writer.close()
    return path, index, sizes, logs


def test_the_mcap_reads_back_whole(episode_files):
    path, _, _, logs = episode_files
    episodes = read_episodes(path)
    assert [e["meta"]["episode"] for e in episodes] == list(range(len(logs)))
    for e, log in zip(episodes, logs):
        assert np.array_equal(np.stack(e["frames"]), expand_frames(log["frames"], 4))
        assert [s["action"] for s in e["steps"]] == log["actions"].tolist()


@settings(SETTINGS, max_examples=60)
@given(st.data())
def test_an_mcap_cut_anywhere_reads_as_the_episodes_before_the_cut(episode_files, tmp_path_factory, data):
    path, _, sizes, _ = episode_files
    raw = open(path, "rb").read()
    cut = data.draw(st.one_of(st.integers(0, len(raw)), st.sampled_from(sizes), st.sampled_from([s - 1 for s in sizes])))
    full = read_episodes(path)
    out = str(tmp_path_factory.getbasetemp() / "cut.mcap")
    with open(out, "wb") as f:
        f.write(raw[:cut])
    episodes = read_episodes(out)  # never raises
    k = len(episodes)
    assert k >= sum(1 for s in sizes if s <= cut), "an episode flushed before the cut is missing"
    for got, want in zip(episodes, full):
        assert got["meta"] == want["meta"] and got["steps"] == want["steps"]
        assert np.array_equal(np.stack(got["frames"]), np.stack(want["frames"])) and np.array_equal(got["goal"], want["goal"])
    partial = read_episodes(out, complete_only=False)
    assert [e["meta"] for e in partial[:k]] == [e["meta"] for e in episodes] and len(partial) <= k + 1


@settings(SETTINGS, max_examples=80)
@given(st.data())
def test_an_index_cut_anywhere_reads_as_its_whole_lines_before_the_cut(episode_files, tmp_path_factory, data):
    _, index, _, _ = episode_files
    raw = open(index, "rb").read()
    cut = data.draw(st.integers(0, len(raw)))
    out = str(tmp_path_factory.getbasetemp() / "cut-index.jsonl")
    with open(out, "wb") as f:
        f.write(raw[:cut])
    lines = raw.split(b"\n")
    ends = np.cumsum([len(line) + 1 for line in lines]) - 1  # where each line's text ends (its newline)
    whole = [json.loads(line) for line, end in zip(lines, ends) if line and end <= cut]
    assert read_index(out) == whole
    last = data.draw(st.integers(1, 6))
    tail = read_index(out, last=last)
    assert len(tail) <= last and tail == whole[len(whole) - len(tail):]


def test_an_mcap_and_an_index_cut_at_every_offset_read_as_what_came_before_the_cut(episode_files, tmp_path_factory):
    """Not a sample of offsets: every one, through the MCAP's first three episodes (its header,
    channels and three episodes' records; the rest repeats them) and through the whole index."""
    path, index, sizes, _ = episode_files
    full = [e["meta"] for e in read_episodes(path)]
    out = str(tmp_path_factory.getbasetemp() / "every-cut")
    raw = open(path, "rb").read()
    for cut in range(sizes[2] + 1):
        with open(out, "wb") as f:
            f.write(raw[:cut])
        metas = [e["meta"] for e in read_episodes(out)]
        assert metas == full[: len(metas)] and len(metas) >= sum(1 for s in sizes if s <= cut), cut
    raw = open(index, "rb").read()
    lines = raw.split(b"\n")
    ends = np.cumsum([len(line) + 1 for line in lines]) - 1
    for cut in range(len(raw) + 1):
        with open(out, "wb") as f:
            f.write(raw[:cut])
        assert read_index(out) == [json.loads(line) for line, end in zip(lines, ends) if line and end <= cut], cut
