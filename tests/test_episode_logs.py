"""Episode logs of a short run read back: MCAP, Rerun, crash safety, `rerun mcap convert`."""
import glob

import os
import signal
import subprocess
import sys

import numpy as np
import pytest
from rerun.chunk import RrdReader

from common.config import TrainConfig
from common.episode_buffer import expand_frames
from recorder.episode_files import read_episodes, read_index
from recorder.service import EPISODES_PER_RRD
from tests.helpers import ROOT, free_port, tail, wait_for

RERUN = os.path.join(os.path.dirname(sys.executable), "rerun")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("logged")
    env = dict(os.environ, HOME=str(tmp / "home"), PYTHONUNBUFFERED="1")
    run = tmp / "run"
    with open(tmp / "launcher.log", "wb") as log:
        code = subprocess.call(
            [sys.executable, "-m", "launcher", "--listen", f"tcp/127.0.0.1:{free_port()}", "--run-dir", str(run),
             "--task", "stacking-2", "--reward", "overlap", "--actors", "1", "--total-steps", "2000",
             "--epoch-steps", "1000", "--test-steps", "200", "--min-replay", "300"],
            cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, env=env, timeout=240)
    assert code == 0, tail(str(tmp / "launcher.log"))
    return run


def rrd_env():
    return dict(os.environ, HOME=os.environ.get("TGS_TEST_HOME", "/tmp"))


def test_mcap_holds_every_episode_with_the_frames_the_environment_produced(run_dir):
    root = run_dir / "episodes"
    index = read_index(str(root / "index.jsonl"))
    (path,) = glob.glob(str(root / "actor-0" / "*.mcap"))
    episodes = read_episodes(path)
    assert len(episodes) == sum(1 for e in index if e["source"] == "actor-0") > 5
    assert [e["meta"]["episode"] for e in episodes] == list(range(len(episodes)))
    evaluator = read_episodes(glob.glob(str(root / "evaluator" / "*.mcap"))[0])
    assert evaluator and all(e["meta"]["role"] == "evaluator" for e in evaluator)
    # Replay the recorded actions in a fresh environment seeded like actor 0: same frames.
    config = TrainConfig(task="stacking-2", reward="overlap").resolve()
    env = config.make_env()
    obs, _ = env.reset(seed=config.actor_seed(0))
    for episode in episodes[:5]:
        meta, frames, steps = episode["meta"], episode["frames"], episode["steps"]
        assert len(frames) == len(steps) + 1 == meta["length"] + 1
        np.testing.assert_array_equal(episode["goal"], obs["desired_goal"])
        np.testing.assert_array_equal(frames[0], obs["observation"])
        total = 0.0
        for step, frame in zip(steps, frames[1:]):
            obs, reward, terminated, truncated, info = env.step(step["action"])
            np.testing.assert_array_equal(frame, obs["observation"])
            assert reward == step["reward"] and len(step["q"]) == 3
            total += reward
        assert terminated or truncated
        assert info["reason"] == meta["reason"] and meta["return"] == pytest.approx(total)
        for key in ("run", "source", "task", "target", "weight_version", "epsilon", "OR", "success"):
            assert key in meta
        obs, _ = env.reset()


def rerun_frames(path: str) -> dict[int, list[tuple[int, int, np.ndarray]]]:
    """Scene frames of a Rerun episode file by episode: (step, episode_step, frame) in order."""
    found: dict[int, list] = {}
    for chunk in RrdReader(path).store().stream():
        batch = chunk.to_record_batch()
        if chunk.entity_path == "/scene" and "Image:buffer" in batch.schema.names:
            rows = zip(batch.column("episode").to_pylist(), batch.column("step").to_pylist(),
                       batch.column("episode_step").to_pylist(), batch.column("Image:buffer").to_pylist())
            for episode, step, within, buffer in rows:
                found.setdefault(episode, []).append((step, within, np.frombuffer(bytes(buffer[0]), np.uint8)))
    return {e: sorted(frames, key=lambda f: f[0]) for e, frames in found.items()}


def test_every_episode_is_in_its_sources_rerun_recording_with_the_same_frames(run_dir):
    root = run_dir / "episodes"
    episodes = read_episodes(glob.glob(str(root / "actor-0" / "*.mcap"))[0])
    # Short episodes can pass EPISODES_PER_RRD even in a short run: then the source has more files.
    frames, file_of = {}, {}
    for rrd in sorted(glob.glob(str(root / "actor-0" / "rrd" / "*.rrd"))):
        (entry,) = RrdReader(rrd).recordings()
        name = os.path.basename(rrd)[len("episodes-"):-len(".rrd")]  # "000500", or "000000-2" after a restart
        first_text, dash, restart = name.partition("-")
        first = int(first_text)
        assert entry.recording_id == f"{run_dir.name}-actor-0-from-ep{first}{dash}{restart}"
        in_file = rerun_frames(rrd)
        assert min(in_file) == first and len(in_file) <= EPISODES_PER_RRD
        frames.update(in_file)
        file_of.update(dict.fromkeys(in_file, rrd))
        steps = [step for n in sorted(in_file) for step, _, _ in in_file[n]]
        assert steps == list(range(len(steps)))  # a file's episodes follow one another on its step timeline
    assert sorted(frames) == [e["meta"]["episode"] for e in episodes]
    index = {e["episode"]: e for e in read_index(str(root / "index.jsonl")) if e["source"] == "actor-0"}
    for episode in episodes:
        n = episode["meta"]["episode"]
        got = frames[n]
        assert [within for _, within, _ in got] == list(range(len(episode["frames"])))
        assert got[0][0] == index[n]["rrd_step"] and index[n]["rrd"] == os.path.relpath(file_of[n], root)
        k = episode["meta"]["frame_scale"]  # stored at cell resolution, exactly
        assert k == 4
        for (_, _, frame), want in zip(got, episode["frames"]):
            np.testing.assert_array_equal(expand_frames(frame.reshape(want.shape[0] // k, -1), k), want)
    rrds = sorted(glob.glob(str(root / "*" / "rrd" / "*.rrd")))
    result = subprocess.run([RERUN, "rrd", "verify", *rrds, str(root / "episode.rbl"), str(run_dir / "training.rrd")],
                            capture_output=True, text=True, env=rrd_env(), timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]


def test_rerun_mcap_convert_yields_images(run_dir, tmp_path):
    (path,) = glob.glob(str(run_dir / "episodes" / "actor-0" / "*.mcap"))
    out = tmp_path / "converted.rrd"
    result = subprocess.run([RERUN, "mcap", "convert", path, "-o", str(out)], capture_output=True, text=True,
                            env=rrd_env(), timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]
    summary = str(RrdReader(str(out)).store().summary())
    image_rows = [line for line in summary.splitlines() if line.startswith("/scene") and "Image:buffer" in line]
    assert image_rows


WRITER = """
import sys, time, numpy as np
sys.path.insert(0, {root!r})
from recorder.episode_files import McapEpisodeWriter
writer = McapEpisodeWriter({path!r}, "actor-9")
for n in range(4):
    T = 5 + n
    log = dict(frames=np.full((T + 1, 8, 8), n, np.uint8), goal=np.zeros((8, 8), np.uint8),
               actions=np.zeros(T, np.uint8), rewards=np.zeros(T, np.float32), q=np.zeros((T, 3), np.float32),
               step_times=np.arange(T + 1, dtype=np.int64) + 1000 * n)
    meta = dict(episode=n, length=T)
    if n < 3:
        writer.write(meta, log, ("left", "right", "down"))
    else:  # the episode in progress: logged, not yet flushed
        writer.goal.log(writer._image(np.zeros((8, 8), np.uint8), 1), log_time=1)
        writer.scene.log(writer._image(np.zeros((8, 8), np.uint8), 1), log_time=1)
open({marker!r}, "w").close()
time.sleep(60)
"""


def test_sigkilled_writer_keeps_every_finished_episode(tmp_path):
    path, marker = tmp_path / "killed.mcap", tmp_path / "ready"
    proc = subprocess.Popen([sys.executable, "-c", WRITER.format(root=ROOT, path=str(path), marker=str(marker))])
    try:
        wait_for(marker.exists, 60, what="the writer to finish three episodes")
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    episodes = read_episodes(str(path))
    assert [e["meta"]["episode"] for e in episodes] == [0, 1, 2]
    assert [len(e["frames"]) for e in episodes] == [6, 7, 8]
    assert all((e["frames"][0] == i).all() for i, e in enumerate(episodes))


def test_view_lists_and_saves_an_episode(run_dir, tmp_path):
    env = rrd_env()
    listing = subprocess.run([sys.executable, "-m", "tools.view", str(run_dir), "--source", "actor-0"],
                             capture_output=True, text=True, cwd=ROOT, env=env, timeout=60)
    assert listing.returncode == 0 and "actor-0" in listing.stdout
    out, png = tmp_path / "ep1.rrd", tmp_path / "ep1.png"
    saved = subprocess.run([sys.executable, "-m", "tools.view", str(run_dir), "--source", "actor-0", "--episode", "1",
                            "--save", str(out), "--frames", str(png)], capture_output=True, text=True, cwd=ROOT, env=env, timeout=60)
    assert saved.returncode == 0, saved.stderr
    assert RrdReader(str(out)).recordings()[0].recording_id.endswith("actor-0-ep1") and png.stat().st_size > 1000
    missing = subprocess.run([sys.executable, "-m", "tools.view", str(run_dir), "--source", "actor-0", "--episode", "99999"],
                             capture_output=True, text=True, cwd=ROOT, env=env, timeout=60)
    assert missing.returncode != 0 and "99999" in missing.stderr


def test_a_restarted_source_does_not_overwrite_earlier_episode_files(tmp_path):
    """Episode numbers restart at 0 when an actor restarts; both recordings must survive."""
    from common.environment_loop import Step
    from common.episode_buffer import EpisodeBuffer
    from recorder.service import Recorder

    from common.bus import Bus

    bus = Bus("restart-test")  # no endpoints: nothing to reach, nothing needed
    recorder = Recorder(TrainConfig(task="stacking-2").resolve(), bus, "r", str(tmp_path))
    for value in (10, 20):  # the same source and episode number twice
        log = EpisodeBuffer()
        log.begin({"observation": np.full((64, 64), value, np.uint8), "desired_goal": np.zeros((64, 64), np.uint8)})
        log.step(Step(2, 0.0, {"observation": np.full((64, 64), value + 1, np.uint8)}, True, False, {}, np.zeros(3, np.float32)))
        # a restarted actor: same id and episode number, another process (source_start)
        recorder.write(dict(role="actor", source="actor-0", episode=0, fields={"return": 0.0, "source_start": value},
                            **log.message_fields()))
    # the same episode again (history a restarted recorder asks for) is not written twice
    recorder.write(dict(role="actor", source="actor-0", episode=0, fields={"return": 0.0, "source_start": 20},
                        **log.message_fields()))
    assert recorder.repeats == 1
    recorder.close()
    bus.close()
    entries = read_index(str(tmp_path / "episodes" / "index.jsonl"))
    assert [e["rrd"] for e in entries] == ["actor-0/rrd/episodes-000000.rrd", "actor-0/rrd/episodes-000000-2.rrd"]
    ids = [RrdReader(str(tmp_path / "episodes" / e["rrd"])).recordings()[0].recording_id for e in entries]
    assert ids == ["r-actor-0-from-ep0", "r-actor-0-from-ep0-2"]
    values = [rerun_frames(str(tmp_path / "episodes" / e["rrd"]))[0][0][2][0] for e in entries]
    assert values == [10, 20]  # each file holds its own run of the source


def test_writing_many_episodes_keeps_neither_threads_nor_memory(tmp_path, monkeypatch):
    """The recorder's whole write path (MCAP, Rerun, index) run 300 times, Rerun files rotated.
    Two leaks were found here: each episode's Rerun recording was kept (two native threads and
    ~0.45 MiB), and one protobuf image reused for every frame kept each frame in its arena
    (~0.17 MiB an episode). Together the recorder grew by ~0.3-0.5 GB a minute."""
    import psutil

    from common import wire
    from common.bus import Bus
    from recorder import service
    from recorder.service import Recorder

    fields = {"return": 0.0, "length": 35, "success": False, "OR": 0.1, "reason": "x", "target": "t", "epsilon": 0.1,
              "weight_version": 0, "source_start": 1}
    log = dict(role="actor", source="actor-0", fields=fields, frames=np.zeros((36, 64, 64), np.uint8),
               goal=np.zeros((64, 64), np.uint8), frame_scale=1, actions=np.zeros(35, np.uint8), rewards=np.zeros(35, np.float32),
               q=np.zeros((35, 3), np.float32), step_times=np.arange(36, dtype=np.int64))
    bus = Bus("memory-test")  # no endpoints: only the recorder's write path is used
    recorder = Recorder(TrainConfig(task="stacking-2").resolve(), bus, "r", str(tmp_path))
    monkeypatch.setattr(service, "EPISODES_PER_RRD", 50)  # a new Rerun recording every 50 episodes: 8 files
    me = psutil.Process()
    try:
        for i in range(100):  # warm up: the first calls start Rerun's shared threads and fill buffers (~15 MiB)
            recorder.write(wire.decode(wire.encode("episode_log", episode=i, **log)))
            if i % 10 == 0:
                recorder.flush_rrd()
        threads, rss = me.num_threads(), me.memory_info().rss
        for i in range(100, 400):
            recorder.write(wire.decode(wire.encode("episode_log", episode=i, **log)))
            if i % 10 == 0:
                recorder.flush_rrd()
        assert me.num_threads() <= threads + 1, (threads, me.num_threads())
        grown = me.memory_info().rss - rss
        assert grown < 25 * 2**20, f"{grown / 2**20:.0f} MiB for 300 episodes"  # was ~190 MiB
        assert recorder.episodes == 400
    finally:
        recorder.close()
        bus.close()
    assert len(glob.glob(str(tmp_path / "episodes" / "actor-0" / "rrd" / "*.rrd"))) == 8


def test_the_recorder_starts_a_new_mcap_file_every_so_many_episodes(tmp_path, monkeypatch):
    from common import wire
    from common.bus import Bus
    from recorder import service

    monkeypatch.setattr(service, "EPISODES_PER_FILE", 2)
    fields = {"return": 0.0, "length": 1, "success": False, "OR": 0.1, "reason": "x", "target": "t", "epsilon": 0.1,
              "weight_version": 0, "source_start": 1}
    log = dict(role="actor", source="actor-0", fields=fields, frames=np.zeros((2, 64, 64), np.uint8),
               goal=np.zeros((64, 64), np.uint8), frame_scale=1, actions=np.zeros(1, np.uint8), rewards=np.zeros(1, np.float32),
               q=np.zeros((1, 3), np.float32), step_times=np.arange(2, dtype=np.int64))
    bus = Bus("rotation-test")
    recorder = service.Recorder(TrainConfig(task="stacking-2").resolve(), bus, "r", str(tmp_path))
    try:
        for i in range(5):
            recorder.write(wire.decode(wire.encode("episode_log", episode=i, **log)))
    finally:
        recorder.close()
        bus.close()
    entries = read_index(str(tmp_path / "episodes" / "index.jsonl"))
    files = [e["mcap"] for e in entries]
    assert len(set(files)) == 3 and files[0] == files[1] != files[2] == files[3] != files[4]
    episodes = [m["meta"]["episode"] for f in dict.fromkeys(files) for m in read_episodes(str(tmp_path / "episodes" / f))]
    assert episodes == [0, 1, 2, 3, 4]


def test_the_index_tail_is_read_from_the_end(tmp_path):
    from recorder.episode_files import append_index

    path = str(tmp_path / "index.jsonl")
    for i in range(3000):
        append_index(path, {"episode": i, "source": "actor-0", "pad": "x" * 200})
    tail_entries = read_index(path, last=10)
    assert [e["episode"] for e in tail_entries] == list(range(2990, 3000))
    assert len(read_index(path)) == 3000


def test_stacking_frames_travel_at_cell_resolution_and_come_back_exactly():
    from common.environment_loop import Step
    from common.episode_buffer import EpisodeBuffer, expand_frames, pixels_per_cell
    from envs.stacking import TargetStackingEnv

    rng = np.random.default_rng(0)
    cells = rng.choice(np.array([0, 128, 255], np.uint8), (5, 16, 16))
    frames = expand_frames(cells, 4)
    assert frames.shape == (5, 64, 64) and (frames[:, 4 * 3 + 2, 4 * 7 + 1] == cells[:, 3, 7]).all()
    # Only a size that is a whole number of pixels per cell draws scaled-up cells.
    assert [TargetStackingEnv(image_size=n).pixels_per_cell for n in (64, 128, 48, 16, 40)] == [4, 8, 3, 1, 1]
    config = TrainConfig(task="stacking-3").resolve()
    env = config.make_env()
    k = pixels_per_cell(env)
    buffer = EpisodeBuffer(k)
    obs, _ = env.reset(seed=3)
    buffer.begin(obs)
    full, goal = [obs["observation"]], obs["desired_goal"]
    for _ in range(60):
        obs, reward, terminated, truncated, info = env.step(int(rng.integers(3)))
        buffer.step(Step(0, reward, obs, terminated, truncated, info, np.zeros(3, np.float32)))
        full.append(obs["observation"])
        if terminated or truncated:
            break
    fields = buffer.message_fields()
    assert k == 4 and fields["frame_scale"] == 4 and fields["frames"].shape == (len(full), 16, 16)
    np.testing.assert_array_equal(expand_frames(fields["frames"], 4), np.stack(full))
    np.testing.assert_array_equal(expand_frames(fields["goal"], 4), goal)
    # The grid world's frames are its cells already.
    assert pixels_per_cell(TrainConfig(task="grid-5").resolve().make_env()) == 1


def test_an_episodes_steps_are_one_record_that_reads_back_per_step():
    import json
    from recorder.episode_files import _steps_of, steps_record

    rng = np.random.default_rng(1)
    names = ("left", "right", "down")
    actions, rewards = rng.integers(0, 3, 50).astype(np.uint8), rng.normal(size=50).astype(np.float32)
    q = (rng.normal(size=(50, 3)) * 10.0 ** rng.integers(-8, 4, (50, 1))).astype(np.float32)
    q[5, 1] = np.nan  # a diverged network's Q-values still give a record json can read
    steps = _steps_of(json.loads(steps_record(7, actions, rewards, q, names)))
    rounded = np.round(q.astype(np.float64), 5)
    assert [s["step"] for s in steps] == list(range(1, 51)) and {s["episode"] for s in steps} == {7}
    assert [s["action"] for s in steps] == actions.tolist() and [s["action_name"] for s in steps] == [names[a] for a in actions]
    assert [s["reward"] for s in steps] == rewards.astype(np.float64).tolist()
    assert np.isnan(steps[5]["q"][1]) and steps[5]["q"][0] == rounded[5, 0] and steps[6]["q"] == rounded[6].tolist()


def test_a_gif_shows_the_agent_on_each_target_it_was_tested_on(run_dir, tmp_path):
    from PIL import Image

    from tools.agent_gif import FRAME_MS, HOLD_FRAMES, pick_episodes

    assert (run_dir / "agent.gif").exists()  # the launcher wrote one as the run ended
    chosen = pick_episodes(str(run_dir / "episodes"))
    index = read_index(str(run_dir / "episodes" / "index.jsonl"))
    assert set(chosen) == {e["target"] for e in index if e["source"] == "evaluator"}
    for target, e in chosen.items():  # the newest weights that played this target
        assert e["meta"]["weight_version"] == max(i["weight_version"] for i in index
                                                  if i["source"] == "evaluator" and i["target"] == target)
    out = tmp_path / "agent.gif"
    assert subprocess.run([sys.executable, "-m", "tools.view", str(run_dir), "--gif", str(out)], cwd=ROOT,
                          capture_output=True, text=True, timeout=120).returncode == 0
    gif, shown_ms = Image.open(out), 0
    for i in range(gif.n_frames):  # Pillow merges identical frames into one of a longer duration
        gif.seek(i)
        shown_ms += gif.info["duration"]
    assert shown_ms == (max(len(e["frames"]) for e in chosen.values()) + HOLD_FRAMES) * FRAME_MS  # the longest, then held
