"""Files damaged on disk (issue 31, "corrupt files survived"): learner checkpoints, saved
agents, replay snapshots and episode files cut short, overwritten with random bytes or with
bits flipped. Each is either read exactly as written or refused with a message that names
the file; never a traceback, never a different content read as if it were the file.
"""
from __future__ import annotations

import json
import os
import shutil
import struct
import subprocess
import sys
import tempfile

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common import checkpoint
from common.config import TrainConfig
from common.contract import STACKING_ACTIONS, DataContract
from common.service import CONFIG_ERROR_EXIT_CODE
from recorder.episode_files import McapEpisodeWriter, append_index, read_episodes
from replay import snapshot
from replay.buffer import ReplayBuffer
from tests.helpers import ROOT
from tests.test_replay import episode_chunks

SETTINGS = settings(max_examples=30, deadline=None, derandomize=True, database=None, print_blob=False,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


@st.composite
def damage(draw, size: int):
    """How a file of ``size`` bytes is damaged: (kind, arguments)."""
    kind = draw(st.sampled_from(["truncate", "flip", "flip", "overwrite", "random", "empty"]))
    if kind == "truncate":
        return kind, draw(st.integers(0, size - 1))
    if kind == "flip":
        return kind, (draw(st.integers(0, size - 1)), draw(st.integers(0, 7)))
    if kind == "overwrite":
        at = draw(st.integers(0, size - 1))
        return kind, (at, draw(st.binary(min_size=1, max_size=64)))
    if kind == "random":
        return kind, draw(st.binary(min_size=1, max_size=2048))
    return kind, None


def damaged(raw: bytes, how) -> bytes:
    kind, arg = how
    if kind == "truncate":
        return raw[:arg]
    if kind == "flip":
        data = bytearray(raw)
        data[arg[0]] ^= 1 << arg[1]
        return bytes(data)
    if kind == "overwrite":
        at, junk = arg
        return raw[:at] + junk + raw[at + len(junk):]
    if kind == "random":
        return arg
    return b""


class Warnings:
    """A logger that keeps what it was told."""

    def __init__(self):
        self.lines: list[str] = []

    def warning(self, message, *args):
        self.lines.append(message % args)


# -- learner checkpoints ------------------------------------------------------------------------
def _learner_state(updates: int) -> dict:
    generator = torch.Generator().manual_seed(updates)
    online = {"layer.weight": torch.randn(16, 8, generator=generator), "layer.bias": torch.randn(16, generator=generator)}
    return {"online": online, "target": {k: v.clone() for k, v in online.items()}, "updates": updates,
            "optimizer": {"state": {0: {"step": torch.tensor(float(updates))}}, "param_groups": [{"lr": 1e-3}]},
            "config": json.dumps({"task": "stacking-2"})}


def _same_state(a, b) -> bool:
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and set(a) == set(b) and all(_same_state(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(_same_state(x, y) for x, y in zip(a, b))
    return a == b and type(a) is type(b)


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    directory = str(tmp_path_factory.mktemp("checkpoints"))
    for updates in (100, 200, 300):
        checkpoint.save_checkpoint(directory, updates, _learner_state(updates))
    return directory


@SETTINGS
@given(data=st.data())
def test_a_damaged_newest_checkpoint_is_passed_over_for_the_one_before_and_named(checkpoints, data):
    with tempfile.TemporaryDirectory() as directory:
        for path in checkpoint.list_checkpoints(checkpoints):
            shutil.copy(path, directory)
        paths = checkpoint.list_checkpoints(directory)
        newest, before = paths[-1], paths[-2]
        raw = open(newest, "rb").read()
        how = data.draw(damage(len(raw)))
        with open(newest, "wb") as f:
            f.write(damaged(raw, how))
        log = Warnings()
        path, state, unreadable = checkpoint.newest_readable(directory, log=log)
        if path == newest:  # bytes that mean nothing to the file (a zip header's timestamp): read as written
            assert how[0] in ("flip", "overwrite") and _same_state(state, _learner_state(300)), how
            assert unreadable == [] and log.lines == []
        else:
            assert (path, unreadable) == (before, [newest]), how
            assert _same_state(state, _learner_state(200))
            assert len(log.lines) == 1 and newest in log.lines[0] and "unreadable" in log.lines[0]


def test_a_flipped_bit_in_a_checkpoints_tensor_is_caught_by_its_checksum(checkpoints, tmp_path):
    """torch.load checks no CRC: before, this loaded as another weight, silently."""
    newest = checkpoint.list_checkpoints(checkpoints)[-1]
    raw = bytearray(open(newest, "rb").read())
    original = _learner_state(300)["online"]["layer.weight"].numpy().tobytes()
    at = bytes(raw).index(original[:64]) + 17  # inside the weight's bytes
    raw[at] ^= 0x10
    damaged_path = tmp_path / "learner-000000300.pt"
    damaged_path.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match=r"learner-000000300.pt is damaged: its record .* does not match its checksum"):
        checkpoint.load(str(damaged_path))



# -- the atomic writes under all of them -------------------------------------------------------
def test_a_write_that_fails_midway_leaves_the_previous_file_and_no_temporary_one(tmp_path):
    from common.files import atomic_write

    path = tmp_path / "report.json"
    with atomic_write(str(path), "w") as f:
        f.write("first")
    mode = os.stat(path).st_mode
    with pytest.raises(RuntimeError), atomic_write(str(path)) as f:
        f.write(b"second, cut short")
        raise RuntimeError("the writer failed")
    assert path.read_text() == "first" and os.stat(path).st_mode == mode
    assert [p.name for p in tmp_path.iterdir()] == ["report.json"]

# -- saved agents (the evaluator's loader) ------------------------------------------------------
@pytest.fixture(scope="module")
def saved_agent(tmp_path_factory):
    from common.policy import Policy

    path = str(tmp_path_factory.mktemp("agent") / "best.pt")
    config = TrainConfig(task="stacking-2").resolve()
    policy = Policy(config, bus=None)
    checkpoint.save_agent(path, checkpoint.SavedAgent(online=policy.net.state_dict(), arch=policy.net.arch,
                                                      config=config.to_json(), version=7, epoch=3, SR=0.0, OR=0.0))
    return path


@pytest.mark.parametrize("content", [b"", b"PK\x03\x04", bytes(range(256)) * 40,
                                     np.random.default_rng(0).bytes(5000)], ids=["empty", "zip-magic", "bytes", "random"])
def test_random_bytes_given_to_the_evaluator_are_not_a_saved_agent(tmp_path, content):
    from evaluator.evaluate import load_agent

    path = tmp_path / "agent.pt"
    path.write_bytes(content)
    with pytest.raises(SystemExit) as refused:
        load_agent(str(path), targets_given=False)
    message = str(refused.value.code)
    assert message.startswith("error: ") and str(path) in message and "is not a saved agent" in message
    assert "weights_only" not in message


@settings(SETTINGS, max_examples=15)
@given(data=st.data())
def test_a_damaged_saved_agent_is_refused_by_the_evaluator_naming_the_file(saved_agent, tmp_path, data):
    from evaluator.evaluate import load_agent

    raw = open(saved_agent, "rb").read()
    how = data.draw(damage(len(raw)))
    path = tmp_path / "best-damaged.pt"
    path.write_bytes(damaged(raw, how))
    try:
        _, _, _, policy = load_agent(str(path), targets_given=False)
    except SystemExit as refused:
        message = str(refused.code)
        assert message.startswith("error: ") and str(path) in message, message
        assert "is not a saved agent" in message or "is damaged" in message, message
        return
    # read: then exactly the agent that was saved
    assert how[0] in ("flip", "overwrite")
    assert _same_state(policy.net.state_dict(), checkpoint.load(saved_agent)["online"])


# -- replay snapshots ---------------------------------------------------------------------------
CONTRACT = "frames4x4-test"


def _snapshot_buffer() -> ReplayBuffer:
    buffer = ReplayBuffer(20, frame_capacity=30, prioritized=True)
    for episode in range(4):
        for chunk in episode_chunks(f"actor-{episode % 2}", episode, 5 + episode, value=episode):
            buffer.insert_chunk(chunk)
    buffer.update_priorities(np.arange(buffer.tail, buffer.head), np.linspace(0.1, 3, len(buffer)).astype(np.float32))
    return buffer


@pytest.fixture(scope="module")
def snapshot_file(tmp_path_factory):
    buffer = _snapshot_buffer()
    path = str(tmp_path_factory.mktemp("snapshot") / snapshot.FILE)
    arrays = dict(buffer.state(), limiter_inserts=np.int64(40), limiter_samples=np.int64(8))
    snapshot.save(path, arrays, CONTRACT)
    return path, {k: np.copy(v) for k, v in arrays.items()}


def restore(path: str) -> tuple[ReplayBuffer, dict]:
    """What the replay server does with a snapshot at start (replay/server.py, ``_restore``):
    load it, restore the buffer, read the limiter's counters."""
    arrays = snapshot.load(path, CONTRACT)
    buffer = ReplayBuffer(20, frame_capacity=30, prioritized=True)
    buffer.restore(arrays)
    return buffer, {"inserts": int(arrays["limiter_inserts"]), "samples": int(arrays["limiter_samples"])}


@settings(SETTINGS, max_examples=80)
@given(data=st.data())
def test_a_damaged_replay_snapshot_is_refused_naming_the_file_or_reads_exactly(snapshot_file, data):
    path, arrays = snapshot_file
    raw = open(path, "rb").read()
    how = data.draw(st.one_of(damage(len(raw)), st.tuples(st.just("flip"), st.tuples(
        st.integers(len(raw) - 200, len(raw) - 1), st.integers(0, 7)))))  # the zip's directory: at the end
    with tempfile.TemporaryDirectory() as directory:
        copy = os.path.join(directory, snapshot.FILE)
        with open(copy, "wb") as f:
            f.write(damaged(raw, how))
        try:
            buffer, limiter = restore(copy)
        except ValueError as error:  # what the server refuses with exit 78
            assert copy in str(error), f"{how}: {error}"
            return
    assert how[0] in ("flip", "overwrite"), how
    state = buffer.state()
    for name, value in arrays.items():
        if name in state and name not in ("head", "tail"):  # ids move on at a restore
            assert np.array_equal(state[name], value), f"{how}: {name} differs"
    assert limiter == {"inserts": 40, "samples": 8} and len(buffer) == int(arrays["head"] - arrays["tail"])


def _zip_field(raw: bytes, signature: bytes, offset: int, xor: int) -> bytes:
    """The snapshot with a byte of its first zip record of ``signature`` changed."""
    at = raw.index(signature) + offset
    data = bytearray(raw)
    data[at] ^= xor
    return bytes(data)


def _drop_last_entry(raw: bytes) -> bytes:
    """The snapshot whose zip directory lost its last entry (as flipped bits in the end
    record's size and count can make it): zipfile reads the rest without a complaint."""
    end, last = raw.rindex(b"PK\x05\x06"), raw.rindex(b"PK\x01\x02")
    disk, disk_cd, n_disk, n_total, size_cd, offset_cd = struct.unpack("<HHHHII", raw[end + 4 : end + 20])
    record = struct.pack("<HHHHII", disk, disk_cd, n_disk - 1, n_total - 1, size_cd - (end - last), offset_cd)
    return raw[:last] + raw[end : end + 4] + record + raw[end + 20 :]


# Damage that used to escape as another exception than ValueError (a crash of the replay server
# with a traceback, again at every restart, instead of its exit 78 with a message).
ZIP_DAMAGE = {
    "encrypted flag": lambda raw: _zip_field(raw, b"PK\x01\x02", 8, 0x01),  # RuntimeError: password required
    "compression method": lambda raw: _zip_field(raw, b"PK\x01\x02", 10, 0x40),  # NotImplementedError
    "the directory's last entry lost": _drop_last_entry,  # KeyError: the limiter's counters gone
    "cut short": lambda raw: raw[: len(raw) // 2],
}


@pytest.mark.parametrize("case", sorted(ZIP_DAMAGE))
def test_the_replay_server_refuses_a_damaged_snapshot_with_exit_78(tmp_path, case):
    from common.bus import Bus
    from replay.server import ReplayServer

    config = TrainConfig(task="grid-5", min_replay=5).resolve()
    tag = DataContract.from_config(config).tag
    with tempfile.TemporaryDirectory() as directory:  # a valid snapshot under this config's contract, then damaged
        buffer = ReplayBuffer(config.replay_capacity, prioritized=config.prioritized)
        snapshot.save(os.path.join(directory, "x.npz"), dict(buffer.state(), limiter_inserts=np.int64(0),
                                                             limiter_samples=np.int64(0)), tag)
        raw = open(os.path.join(directory, "x.npz"), "rb").read()
    (tmp_path / snapshot.FILE).write_bytes(ZIP_DAMAGE[case](raw))
    bus = Bus("corruption-test")  # no endpoints: only the server's snapshot code runs
    try:
        with pytest.raises(SystemExit) as refused:
            ReplayServer(config, bus, run_dir=str(tmp_path))
    finally:
        bus.close()
    assert refused.value.code == CONFIG_ERROR_EXIT_CODE


def test_a_snapshot_of_the_format_before_its_list_of_arrays_still_restores(tmp_path):
    buffer = _snapshot_buffer()
    path = str(tmp_path / snapshot.FILE)
    arrays = dict(buffer.state(), limiter_inserts=np.int64(40), limiter_samples=np.int64(8))
    np.savez(path, format=np.int64(1), contract=np.array(CONTRACT), **arrays)  # as format 1 wrote them
    restored, limiter = restore(path)
    assert len(restored) == len(buffer) and limiter == {"inserts": 40, "samples": 8}
    del arrays["frames"]
    np.savez(path, format=np.int64(1), contract=np.array(CONTRACT), **arrays)
    with pytest.raises(ValueError, match="lacks frames"):
        restore(path)


# -- episode files and tools/view.py ------------------------------------------------------------
@pytest.fixture(scope="module")
def logged_run(tmp_path_factory):
    """A run directory with three episodes of actor-0 in MCAP and their index lines."""
    run = tmp_path_factory.mktemp("run")
    root = run / "episodes"
    path = root / "actor-0" / "episodes-0.mcap"
    writer = McapEpisodeWriter(str(path), "actor-0")
    rng = np.random.default_rng(0)
    for episode in range(3):
        T = 3 + episode
        log = dict(frames=rng.integers(0, 255, (T + 1, 16, 16)).astype(np.uint8), goal=np.zeros((16, 16), np.uint8),
                   frame_scale=1, actions=rng.integers(0, 3, T).astype(np.uint8), rewards=np.zeros(T, np.float32),
                   q=rng.random((T, 3)).astype(np.float32), step_times=np.arange(T + 1, dtype=np.int64))
        meta = {"run": "r", "source": "actor-0", "role": "actor", "episode": episode, "target": "t", "reason": "step_limit",
                "length": T, "OR": 0.5, "weight_version": 1, "epsilon": 0.1, "success": False, "return": 0.0,
                "frame_scale": 1}
        writer.write(meta, log, STACKING_ACTIONS)
        append_index(str(root / "index.jsonl"), dict(meta, mcap="actor-0/episodes-0.mcap"))
    writer.close()
    return run, path.read_bytes()


@settings(SETTINGS, max_examples=25)
@given(data=st.data())
def test_view_of_an_mcap_cut_short_says_so_without_a_traceback(logged_run, data):
    from tools import view

    run, raw = logged_run
    cut = data.draw(st.integers(0, len(raw) - 1))
    with tempfile.TemporaryDirectory() as directory:
        shutil.copytree(run, directory, dirs_exist_ok=True)
        mcap = os.path.join(directory, "episodes", "actor-0", "episodes-0.mcap")
        with open(mcap, "r+b") as f:
            f.truncate(cut)
        readable = len(read_episodes(mcap))
        missing = readable if readable < 3 else 99
        with pytest.raises(SystemExit) as refused:
            view.main([directory, "--source", "actor-0", "--episode", str(missing), "--save", os.path.join(directory, "x.rrd")])
        message = str(refused.value.code)
        assert message.startswith(f"error: episode {missing} of 'actor-0' is not in"), message
        assert f"{mcap} ends early" in message and f"holds {readable} whole episode" in message, message


def test_make_view_on_a_truncated_mcap_prints_a_message_not_a_traceback(logged_run, tmp_path):
    run, raw = logged_run
    shutil.copytree(run, tmp_path / "run")
    mcap = tmp_path / "run" / "episodes" / "actor-0" / "episodes-0.mcap"
    mcap.write_bytes(raw[: len(raw) // 3])
    index = tmp_path / "run" / "episodes" / "index.jsonl"
    index.write_bytes(index.read_bytes()[:-40])  # the index cut mid-line too
    env = dict(os.environ, HOME=os.environ.get("TGS_TEST_HOME", "/tmp"))
    listing = subprocess.run([sys.executable, "-m", "tools.view", str(tmp_path / "run"), "--source", "actor-0"],
                             capture_output=True, text=True, cwd=ROOT, env=env, timeout=120)
    assert listing.returncode == 0 and "2 episodes from actor-0" in listing.stdout, listing.stderr
    shown = subprocess.run([sys.executable, "-m", "tools.view", str(tmp_path / "run"), "--source", "actor-0",
                            "--episode", "2", "--save", str(tmp_path / "ep2.rrd")],
                           capture_output=True, text=True, cwd=ROOT, env=env, timeout=120)
    assert shown.returncode != 0 and "Traceback" not in shown.stderr, shown.stderr
    assert "episode 2 of 'actor-0' is not in" in shown.stderr and "ends early" in shown.stderr, shown.stderr


@pytest.fixture(scope="module")
def episode_rrd(tmp_path_factory):
    """An episode .rrd as the recorder writes it (six episodes, flushed after each), and how
    many chunks Rerun's own reader finds in it whole."""
    from recorder.episode_files import RerunEpisodeWriter

    path = str(tmp_path_factory.mktemp("rrd") / "episodes-0.rrd")
    writer = RerunEpisodeWriter(path, "r-actor-0-from-ep0", STACKING_ACTIONS, (16, 16))
    rng = np.random.default_rng(0)
    for episode in range(6):
        T = 4 + episode
        writer.write({"episode": episode, "source": "actor-0"},
                     dict(frames=rng.integers(0, 255, (T + 1, 16, 16)).astype(np.uint8), goal=np.zeros((16, 16), np.uint8),
                          actions=rng.integers(0, 3, T).astype(np.uint8), rewards=np.zeros(T, np.float32),
                          q=rng.random((T, 3)).astype(np.float32)))
        writer.flush()
    writer.close()
    with open(path, "rb") as f:
        raw = f.read()
    return raw, rrd_chunks(path)


def rrd_chunks(path: str) -> int:
    """Chunks the Rerun CLI reads from ``path`` (what its viewer would load); fails on an error."""
    rerun = os.path.join(os.path.dirname(sys.executable), "rerun")
    env = dict(os.environ, HOME=os.environ.get("TGS_TEST_HOME", tempfile.gettempdir()))
    shown = subprocess.run([rerun, "rrd", "print", path], capture_output=True, text=True, timeout=60, env=env)
    assert shown.returncode == 0 and "panicked" not in shown.stderr, (path, shown.returncode, shown.stderr[-2000:])
    return shown.stdout.count("Chunk")


@settings(SETTINGS, max_examples=20)
@given(data=st.data())
def test_an_episode_rrd_cut_at_any_byte_still_opens_with_what_came_before_the_cut(episode_rrd, data):
    """A recorder killed mid-write leaves an .rrd cut anywhere: Rerun reads it up to the cut
    (what a SIGKILL costs is the unflushed tail, docs/RELIABILITY.md), never an error."""
    raw, whole = episode_rrd
    assert whole >= 6 * 3  # positive control: each episode's scene, target, reward, ... chunks
    cut = data.draw(st.integers(0, len(raw) - 1))
    with tempfile.TemporaryDirectory() as directory:
        path = os.path.join(directory, "cut.rrd")
        with open(path, "wb") as f:
            f.write(raw[:cut])
        read = rrd_chunks(path)
        assert read <= whole
        if cut >= len(raw) // 2:  # the episodes of the file's first half are still there
            assert read >= whole // 3, (cut, read, whole)


def test_a_run_directory_that_cannot_be_made_is_an_error_naming_it(tmp_path):
    """(Root may write anywhere, so the place is made impossible: below a file.)"""
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    run_dir = blocker / "run"
    env = dict(os.environ, HOME=os.environ.get("TGS_TEST_HOME", tempfile.gettempdir()))
    started = subprocess.run([sys.executable, "-m", "launcher", "--run-dir", str(run_dir), "--total-steps", "1000"],
                             capture_output=True, text=True, cwd=ROOT, env=env, timeout=120)
    assert started.returncode != 0 and "Traceback" not in started.stderr, started.stderr[-2000:]
    assert f"cannot create the run directory {run_dir}" in started.stderr and "Not a directory" in started.stderr, \
        started.stderr[-2000:]
    assert not run_dir.exists()
