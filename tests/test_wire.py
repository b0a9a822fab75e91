import msgpack
import numpy as np
import pytest

from common import wire


V = wire.SCHEMA_VERSION
EVALUATION = dict(epoch=1, env_steps=10, SR=0.5, SR_paper=0.6, OR=None, episodes=3, weight_version=2, best_epoch=1, best_SR=0.5, best_OR=None)


def _chunk(**overrides):
    fields = dict(
        source="a", contract="frames8x8-a3-gamma0.99-n1", episode=0, chunk=0, frame_start=0, frames=np.zeros((3, 8, 8), np.uint8),
        goal=np.ones((8, 8), np.uint8), obs_index=np.array([0, 1], np.int32), next_index=np.array([1, 2], np.int32),
        actions=np.array([2, 0], np.uint8), rewards=np.array([0.5, 1.0], np.float32),
        discounts=np.array([0.99, 0.0], np.float32), last=True,
        hindsight_goals=np.zeros((0, 8, 8), np.uint8), goal_ref=np.array([-1, -1], np.int32),
        priorities=np.array([0.25, -1.0], np.float32),
    )
    fields.update(overrides)
    return fields


def test_round_trip_keeps_arrays_and_values():
    payload = wire.encode("transitions", **_chunk())
    message = wire.decode(payload, "transitions")
    assert message["kind"] == "transitions" and message["v"] == wire.SCHEMA_VERSION
    assert message["frames"].shape == (3, 8, 8) and message["frames"].dtype == np.uint8
    np.testing.assert_array_equal(message["goal"], np.ones((8, 8)))
    np.testing.assert_array_equal(message["rewards"], [0.5, 1.0])
    assert message["last"] is True
    assert wire.decode(wire.encode("transitions", **_chunk(goal=None)))["goal"] is None


def test_weights_round_trip_and_checksum():
    tensors = {"w": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.zeros(3, np.float32)}
    payload = wire.encode("weights", incarnation=1, version=3, updates=10, arch="x", checksum=wire.checksum(tensors), sent_at=1.5, tensors=tensors)
    message = wire.decode(payload, "weights")
    assert wire.checksum(message["tensors"]) == message["checksum"]
    np.testing.assert_array_equal(message["tensors"]["w"], tensors["w"])


@pytest.mark.parametrize(
    "payload, reason",
    [
        (b"\xc1\xff\x00garbage", "garbage"),
        (msgpack.packb([1, 2, 3]), "garbage"),
        (msgpack.packb({"v": 99, "kind": "flow", "inserts": 1, "env_steps": 1, "credit": 1, "actors": 1}), "wrong_version"),
        (msgpack.packb({"v": V, "kind": "nope"}), "unknown_kind"),
        (msgpack.packb({"v": V, "kind": "flow", "inserts": 1}), "missing_field"),
        (msgpack.packb({"v": V, "kind": "flow", "inserts": "1", "env_steps": 1, "credit": 1, "actors": 1}), "bad_field"),
        (msgpack.packb({"v": V, "kind": "evaluation", "fields": {"epoch": 1}}), "missing_field"),
        (msgpack.packb({"v": V, "kind": "evaluation", "fields": dict(EVALUATION, SR="high")}), "bad_field"),
        (msgpack.packb({"v": V, "kind": "evaluation", "fields": dict(EVALUATION, SR=float("nan"))}), "bad_field"),
        (msgpack.packb({"v": V, "kind": "evaluation", "fields": dict(EVALUATION, epoch=True)}), "bad_field"),
        (msgpack.packb({"v": V, "kind": "episode", "role": "actor", "source": "a", "episode": 0, "fields": [1]}), "bad_field"),
        (b"\x00" * (wire.MAX_MESSAGE_BYTES + 1), "oversized"),
    ],
)
def test_bad_messages_are_rejected_with_a_reason(payload, reason):
    with pytest.raises(wire.WireError) as info:
        wire.decode(payload)
    assert info.value.reason == reason


def test_truncated_and_tampered_arrays_are_rejected():
    payload = wire.encode("transitions", **_chunk())
    for cut in (1, len(payload) // 2, len(payload) - 1):
        with pytest.raises(wire.WireError):
            wire.decode(payload[:cut])
    message = msgpack.unpackb(payload)
    message["frames"]["nd"][1] = [4, 8, 8]  # claims more bytes than it carries
    with pytest.raises(wire.WireError, match="do not fill"):
        wire.decode(msgpack.packb(message))
    message = msgpack.unpackb(payload)
    message["actions"]["nd"][0] = "f4"
    with pytest.raises(wire.WireError, match="expected u1"):
        wire.decode(msgpack.packb(message))


def test_unexpected_kind_and_unencodable_values():
    with pytest.raises(wire.WireError) as info:
        wire.decode(wire.encode("control", command="stop"), "flow")
    assert info.value.reason == "unexpected_kind"
    with pytest.raises(TypeError, match="cannot cross the bus"):
        wire.encode("control", command=np.zeros(2, np.float16))
    with pytest.raises(ValueError, match="lacks fields"):
        wire.encode("flow", inserts=1)


def test_typed_records_accept_what_the_services_send():
    message = wire.decode(wire.encode("evaluation", fields=dict(EVALUATION, extra={"a": 1})), "evaluation")
    assert message["fields"]["SR"] == 0.5 and message["fields"]["extra"] == {"a": 1}
    episode = {"return": 1, "length": 3, "success": True, "OR": 0.5, "reason": "complete", "target": "t",
               "epsilon": 0.1, "weight_version": 0}
    assert wire.decode(wire.encode("episode", role="actor", source="a", episode=0, fields=episode))["fields"]["return"] == 1


def test_stats_are_typed_by_role_and_free_form_otherwise():
    replay = dict(size=1, capacity=10, inserts=1, env_steps=1, samples=0, insert_rate=0.5, sample_rate=0.0, credit=5,
                  actors=1, memory_mb=0.1, refused={}, snapshot={}, dropped={})
    assert wire.decode(wire.encode("stats", role="replay", source="0", fields=replay))["fields"]["size"] == 1
    for bad in (dict(replay, env_steps="many"), dict(replay, size=[1]), {k: v for k, v in replay.items() if k != "size"}):
        with pytest.raises(wire.WireError):
            wire.decode(wire.encode("stats", role="replay", source="0", fields=bad))
    assert wire.decode(wire.encode("stats", role="listener", source="0", fields={"anything": [1]}))["fields"]


def test_a_flood_on_its_own_keys_never_freezes_a_process_that_publishes_there():
    """Zenoh delivers a local put in the putting thread. The launcher drains its stats inbox
    and puts its own heartbeat on stats/** from one loop: with a holding (FIFO) inbox a flood
    that filled it froze that put, and the launcher, for good. Its inboxes drop their oldest;
    the same put then returns, the newest message is kept, and the flood is what was lost."""
    import threading

    from common.bus import Bus
    from launcher.monitor import Monitor

    bus = Bus("flood-test")  # no endpoints: every put is a local delivery
    try:
        monitor = Monitor(bus, total_steps=1000)
        junk = wire.encode("stats", role="actor", source="9", fields={"steps": 1})  # malformed: dropped, counted

        def flood():
            for _ in range(9000):  # more than the monitor's inbox holds
                bus.put(bus.keys.stats_of("actor", "9"), junk)

        flooder = threading.Thread(target=flood, daemon=True)
        flooder.start()
        flooder.join(timeout=30)
        assert not flooder.is_alive(), "a put into the process's own full inbox held its thread"
        bus.send(bus.keys.stats_of("launcher", "0"), "stats", role="launcher", source="0",
                 fields={"restarts": 0, "recent_restarts": [], "children": 3, "ended": False, "run_complete": False,
                         "heard_ended": [], "dropped": {}})
        monitor.poll()
        assert monitor.stats["launcher/0"]["children"] == 3  # the newest message is kept
    finally:
        bus.close()


def test_a_holding_inbox_does_hold_a_local_put_when_full():
    """The control for the test above: the FIFO kind does hold the putting thread."""
    import threading

    from common.bus import Bus

    bus = Bus("hold-test")
    try:
        bus.subscribe(bus.keys.stats + "/**", "stats", capacity=4)
        message = wire.encode("stats", role="actor", source="9", fields={"steps": 1, "dropped": {}})
        putter = threading.Thread(target=lambda: [bus.put(bus.keys.stats_of("actor", "9"), message) for _ in range(50)],
                                  daemon=True)
        putter.start()
        putter.join(timeout=3)
        assert putter.is_alive()  # held: nobody drains the inbox
    finally:
        pass  # the held daemon thread keeps the session; the process ends it


def test_batch_rows_are_the_batch_fields_but_its_goals_table():
    assert set(wire.BATCH_ROWS) == set(wire.SCHEMAS["batch"]) - {"goals"}

