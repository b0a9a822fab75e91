"""Episode log files: MCAP per source, Rerun recordings per source, and their readers.

Layout under ``<run-dir>/episodes/``:

* ``<source>/episodes-<start>.mcap``: the episodes of one actor (or of the evaluator), zstd
  chunks, flushed at each episode end; a new file every 10,000 episodes (a writer keeps an
  index entry per episode in memory until its file is finished). Written with the Foxglove
  SDK, read back with the ``mcap`` library. Topics: ``/scene`` (``foxglove.RawImage``, mono8, one
  per step, step 0 being the first observation), ``/goal`` (``foxglove.RawImage``, once per
  episode), ``/steps`` (JSON, once per episode, in columns: actions, action names, rewards,
  Q-values per step; Foxglove's Plot panel draws ``/steps.rewards[:]`` against the index), and
  ``/episode`` (JSON: run, source, task, target, weight version, epsilon, how it ended, OR,
  success, return, length, frame_scale). Foxglove shows the images; ``rerun mcap convert`` turns them into
  Rerun images.
* ``<source>/rrd/episodes-<N>.rrd``: the source's episodes from episode N on (up to 500 a
  file) as one Rerun recording (id ``<run>-<source>-from-ep<N>``), on three timelines:
  ``step`` (frames since the file's first episode: the episodes play one after another),
  ``episode`` and ``episode_step``. Scene and target images (raw grey; Rerun compresses the
  file), reward and Q-values (one series per action), actions as a text log, each episode's
  metadata as a document. ``episode.rbl`` is the blueprint that lays these out (scene and
  target, reward and Q plots, action log); ``tools.view`` opens both, or writes any one
  episode as a recording of its own.
* ``index.jsonl``: a line per episode (source, episode, result, file paths, and
  ``rrd_step``: where the episode starts on its Rerun file's ``step`` timeline).

Images are stored as they travel: at the scene's cell resolution when the environment draws
scaled-up cells (16 x 16 for the 64 x 64 stacking frames; the episode's ``frame_scale`` in
its metadata, 1 = full size). That is exact and 16x smaller; ``read_episodes`` expands them
back to the environment's images, and the Rerun viewer draws images with nearest-pixel
magnification, so a 16 x 16 frame looks the same as the 64 x 64 one.

An MCAP writer killed with SIGKILL loses at most the episode in progress: ``read_episodes``
reads such a file with a non-seeking reader that stops at the cut. A Rerun file loses what
was buffered since its last flush (about a second of episodes; MCAP holds them).
"""
from __future__ import annotations

import json
import os
import time

import foxglove
import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from foxglove.channels import RawImageChannel
from foxglove.messages import RawImage as FoxgloveRawImage
from foxglove.messages import Timestamp
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap.reader import NonSeekingReader

from common.episode_buffer import expand_frames
from envs.spec import STACKING_ACTIONS

# One record per episode: a message per step was half of the writer's calls into the SDK.
STEPS_SCHEMA = {
    "title": "Steps", "type": "object",
    "properties": {
        "episode": {"type": "integer"},
        "action_names": {"type": "array", "items": {"type": "string"}, "description": "the name of each action number"},
        "actions": {"type": "array", "items": {"type": "integer"}, "description": "step t's action (t = 1..length)"},
        "rewards": {"type": "array", "items": {"type": "number"}},
        "q": {"type": "array", "items": {"type": "array", "items": {"type": "number"}},
              "description": "step t's Q-values, one per action, rounded to 5 decimals"},
    },
}
EPISODE_SCHEMA = {
    "title": "Episode", "type": "object",
    "properties": {
        "run": {"type": "string"}, "source": {"type": "string"}, "episode": {"type": "integer"},
        "task": {"type": "string"}, "target": {"type": "string"}, "weight_version": {"type": "integer"},
        "epsilon": {"type": "number"}, "reason": {"type": "string"}, "OR": {"type": ["number", "null"]},
        "success": {"type": "boolean"}, "return": {"type": "number"}, "length": {"type": "integer"},
        "source_start": {"type": ["integer", "null"], "description": "start of the source's process, ns since the epoch"},
        "frame_scale": {"type": "integer", "description": "images are the environment's every k-th pixel both ways (exact)"},
    },
}


class McapEpisodeWriter:
    """Appends episodes of one source to an MCAP file; flushes after each one.

    Written with the Foxglove SDK, whose writer (Rust) encodes and compresses the records:
    ~2.3x cheaper per step than the pure-Python ``mcap`` writer (docs/BENCHMARKS.md).
    Each writer has its own SDK context, so that its channels reach only its own file.
    """

    def __init__(self, path: str, source: str):
        os.makedirs(os.path.dirname(path), exist_ok=True)
        self.path, self.source = path, source
        self.episodes = 0
        # Kept: once the Python context is gone, its channels no longer reach the file.
        self.context = context = foxglove.Context()
        self.writer = foxglove.open_mcap(path, context=context, writer_options=foxglove.mcap.MCAPWriteOptions(
            compression=foxglove.mcap.MCAPCompression.Zstd, compression_threads=0, profile=""))
        self.scene = RawImageChannel("/scene", context=context)
        self.goal = RawImageChannel("/goal", context=context)
        self.steps = foxglove.Channel("/steps", schema=STEPS_SCHEMA, context=context)
        self.episode = foxglove.Channel("/episode", schema=EPISODE_SCHEMA, context=context)

    def _image(self, image: np.ndarray, t_ns: int) -> FoxgloveRawImage:
        return FoxgloveRawImage(timestamp=Timestamp(sec=t_ns // 10**9, nsec=t_ns % 10**9), frame_id=self.source,
                                encoding="mono8", height=image.shape[0], width=image.shape[1], step=image.shape[1],
                                data=image.tobytes())

    def write(self, meta: dict, log: dict, action_names) -> None:
        times = np.asarray(log["step_times"], np.int64).tolist()
        self.goal.log(self._image(np.asarray(log["goal"]), times[0]), log_time=times[0])
        for t, frame in zip(times, log["frames"]):
            self.scene.log(self._image(frame, t), log_time=t)
        self.steps.log(steps_record(meta["episode"], log["actions"], log["rewards"], log["q"], action_names), log_time=times[-1])
        self.episode.log(json.dumps(meta).encode(), log_time=times[-1])
        self.writer.flush()  # the chunk is on disk: a finished episode survives a SIGKILL from here on
        self.episodes += 1

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


def steps_record(episode: int, actions, rewards, q, action_names) -> bytes:
    """The ``/steps`` JSON record of an episode (non-finite Q-values of a diverged network are
    written as JSON's NaN and Infinity, which Python's json reads back)."""
    return json.dumps({"episode": episode, "action_names": list(action_names), "actions": np.asarray(actions).tolist(),
                       "rewards": np.asarray(rewards, np.float64).tolist(),
                       "q": np.round(np.asarray(q, np.float64), 5).tolist()}).encode()


def _steps_of(record: dict) -> list[dict]:
    """A ``/steps`` record as one dict per step, as the readers take them."""
    names = record["action_names"]
    return [{"episode": record["episode"], "step": t + 1, "action": a, "action_name": names[a], "reward": r, "q": q}
            for t, (a, r, q) in enumerate(zip(record["actions"], record["rewards"], record["q"]))]


def _image_from(raw: RawImage) -> np.ndarray:
    return np.frombuffer(raw.data, np.uint8).reshape(raw.height, raw.width)


def read_episodes(path: str, complete_only: bool = True) -> list[dict]:
    """Every episode in an MCAP episode file, also one whose writer was killed.

    Each episode: ``meta`` (the /episode record), ``goal``, ``frames`` (T+1 images),
    ``steps`` (one dict per step, from the /steps record). Episodes without their /episode record (cut off by a
    crash) are left out unless ``complete_only`` is False.
    """
    episodes: dict[int, dict] = {}
    order: list[int] = []
    current: dict | None = None
    with open(path, "rb") as f:
        try:
            for _, channel, message in NonSeekingReader(f).iter_messages(log_time_order=False):
                if channel.topic == "/goal":
                    current = {"goal": None, "frames": [], "steps": [], "meta": None}
                    raw = RawImage()
                    raw.ParseFromString(message.data)
                    current["goal"] = _image_from(raw)
                elif current is None:
                    continue
                elif channel.topic == "/scene":
                    raw = RawImage()
                    raw.ParseFromString(message.data)
                    current["frames"].append(_image_from(raw))
                elif channel.topic == "/steps":
                    current["steps"] = _steps_of(json.loads(message.data))
                elif channel.topic == "/step":  # files written before /steps: a record per step
                    current["steps"].append(json.loads(message.data))
                elif channel.topic == "/episode":
                    current["meta"] = meta = json.loads(message.data)
                    k = meta.get("frame_scale") or 1
                    if k > 1 and current["frames"]:  # stored at cell resolution: the environment's images again
                        current["goal"] = expand_frames(current["goal"], k)
                        current["frames"] = list(expand_frames(np.stack(current["frames"]), k))
                    key = len(order)
                    episodes[key] = current
                    order.append(key)
                    current = None
        except Exception:  # the file ends mid-record: everything before the cut is kept
            pass
    found = [episodes[k] for k in order]
    if not complete_only and current is not None:
        found.append(current)
    return found


APP_ID = "target-stacking-episode"


def save_blueprint(path: str, action_names) -> None:
    """The episode layout, saved once as a .rbl next to the recordings.

    Kept out of each .rrd: embedded, it tripled the size of a file and the time to write it.
    The viewer applies it to every recording of the same application id.
    """
    rerun_blueprint(action_names).save(APP_ID, path)


def rerun_blueprint(action_names=STACKING_ACTIONS) -> rrb.Blueprint:
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(rrb.Spatial2DView(origin="scene", name="Scene"), rrb.Spatial2DView(origin="target", name="Target")),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="reward", name="Reward"),
                rrb.TimeSeriesView(origin="q", name="Q-values (" + ", ".join(action_names) + ")"),
                rrb.TextLogView(origin="actions", name="Actions"),
            ),
            column_shares=[1, 2],
        ),
        collapse_panels=True,
    )


class RerunEpisodeWriter:
    """Appends episodes of one source to one Rerun recording (an ``.rrd`` file).

    A Rerun recording costs ~2-3 ms to open and close whatever it holds, several times what
    one episode's data costs, so a source's episodes share one: on the ``step`` timeline
    (steps since the file's first episode) the episodes play one after another; ``episode``
    and ``episode_step`` (0 = the first observation) locate a frame within its episode.
    Episodes are sent in columns, a batch at a time: ``write`` buffers, ``flush`` sends the
    buffer (the recorder calls it about every second and at stop); after a flush the file is
    complete up to there. ``tools.view`` writes a one-episode file of any episode from MCAP.
    """

    def __init__(self, path: str, recording_id: str, action_names, image_shape: tuple[int, int],
                 source_start: int | None = None):
        os.makedirs(os.path.dirname(path), exist_ok=True)
        self.path, self.episodes, self.steps = path, 0, 0
        self.image_shape = tuple(image_shape)
        self.last_episode: int | None = None
        self.source_start = source_start  # which process of the source this file holds (it restarts from episode 0)
        self._pending: list[tuple[int, dict, dict]] = []
        self.rec = rr.RecordingStream(APP_ID, recording_id=recording_id)
        self.rec.save(path)
        height, width = image_shape
        image_format = rr.components.ImageFormat(width=width, height=height, color_model="L", channel_datatype="U8")
        for entity in ("scene", "target"):
            self.rec.log(entity, rr.Image.from_fields(format=image_format), static=True)
        self.rec.log("q", rr.SeriesLines(names=list(action_names)), static=True)  # the legend names the actions
        self.action_names = action_names

    def write(self, meta: dict, log: dict) -> int:
        """Queue one episode (``meta`` as in MCAP, ``log`` the ``episode_log`` arrays);
        returns its first frame on this file's ``step`` timeline."""
        first = self.steps
        self._pending.append((first, meta, log))
        self.steps += len(log["frames"])
        self.episodes += 1
        self.last_episode = meta["episode"]
        return first

    def flush(self) -> None:
        if not self._pending:
            return
        batch, self._pending = self._pending, []
        frames = np.concatenate([log["frames"] for _, _, log in batch]).astype(np.uint8, copy=False)
        at_frames = _timelines(batch, offset=0)
        self.rec.send_columns("scene", indexes=at_frames, columns=rr.Image.columns(buffer=frames.reshape(len(frames), -1)))
        starts = [rr.TimeColumn("step", sequence=[first for first, _, _ in batch]),
                  rr.TimeColumn("episode", sequence=[meta["episode"] for _, meta, _ in batch]),
                  rr.TimeColumn("episode_step", sequence=np.zeros(len(batch), np.int64))]
        goals = np.stack([np.asarray(log["goal"], np.uint8) for _, _, log in batch])
        self.rec.send_columns("target", indexes=starts, columns=rr.Image.columns(buffer=goals.reshape(len(batch), -1)))
        self.rec.send_columns("episode", indexes=starts, columns=rr.TextDocument.columns(
            text=[episode_document(meta) for _, meta, _ in batch], media_type=["text/markdown"] * len(batch)))
        if sum(len(log["actions"]) for _, _, log in batch):
            at_steps = _timelines(batch, offset=1)
            actions = np.concatenate([log["actions"] for _, _, log in batch])
            rewards = np.concatenate([log["rewards"] for _, _, log in batch]).astype(np.float64)
            q = np.concatenate([np.asarray(log["q"], np.float64).reshape(len(log["actions"]), -1) for _, _, log in batch])
            self.rec.send_columns("reward", indexes=at_steps, columns=rr.Scalars.columns(scalars=rewards))
            self.rec.send_columns("q", indexes=at_steps, columns=rr.Scalars.columns(scalars=q))
            texts = [f"{self.action_names[int(a)]}  reward {r:+.0f}" for a, r in zip(actions, rewards)]
            self.rec.send_columns("actions", indexes=at_steps, columns=rr.TextLog.columns(text=texts))
        self.rec.flush()

    def close(self) -> None:
        if self.rec is not None:
            self.flush()
            self.rec.disconnect()
            self.rec = None
            _release_orphaned_recordings()


def episode_document(meta: dict) -> str:
    """An episode's metadata as the markdown list the viewer shows beside it."""
    return "\n".join(f"- **{key}**: {value}" for key, value in meta.items())


def _timelines(batch, offset: int) -> list:
    """The three timelines for each episode's frames (offset 0) or steps (offset 1: a step's
    reward and Q-values belong to the frame it led to)."""
    steps, episodes, within = [], [], []
    for first, meta, log in batch:
        n = len(log["frames"]) - offset
        steps.append(np.arange(first + offset, first + offset + n))
        episodes.append(np.full(n, meta["episode"], np.int64))
        within.append(np.arange(offset, offset + n))
    return [rr.TimeColumn("step", sequence=np.concatenate(steps)), rr.TimeColumn("episode", sequence=np.concatenate(episodes)),
            rr.TimeColumn("episode_step", sequence=np.concatenate(within))]


def write_rrd(path: str, recording_id: str, meta: dict, frames: np.ndarray, goal: np.ndarray,
              actions: np.ndarray, rewards: np.ndarray, q: np.ndarray, action_names) -> None:
    """One episode as a Rerun recording of its own (``tools.view``)."""
    frames = np.asarray(frames, np.uint8)
    writer = RerunEpisodeWriter(path, recording_id, action_names, frames.shape[1:])
    writer.write(meta, {"frames": frames, "goal": goal, "actions": actions, "rewards": rewards, "q": q})
    writer.close()


def _release_orphaned_recordings() -> None:
    """Free the native side of recordings nobody references any more.

    Rerun 0.41 does not free a dropped ``RecordingStream`` by itself: each one keeps two
    threads and ~0.45 MiB (a recorder writing an .rrd per episode grew by ~0.5 GB a minute).
    Its own ``__del__`` only disconnects orphans; this binding also cleans them up, after
    which threads and memory stay flat (tests/test_episode_logs.py).
    """
    release = getattr(rr.bindings, "flush_and_cleanup_orphaned_recordings", None)
    if release is not None:
        release()


def append_index(path: str, entry: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(entry) + "\n")


def read_index(path: str, last: int | None = None) -> list[dict]:
    """The entries of ``index.jsonl``; with ``last``, only (about) the last that many, read
    from the end of the file (a long run's index holds a line per episode)."""
    entries = []
    if os.path.exists(path):
        with open(path, "rb") as f:
            if last is not None:
                f.seek(max(0, os.path.getsize(path) - last * 1024))  # entries are ~0.3-0.6 KB
                if f.tell():
                    f.readline()  # most likely the middle of a line
            for line in f:
                try:
                    entries.append(json.loads(line))
                except (json.JSONDecodeError, UnicodeDecodeError):
                    continue  # a line cut short by a crash
    return entries[-last:] if last is not None else entries


def unused_path(path: str) -> str:
    """``path``, or ``<stem>-2<ext>``, ``-3``, ... if it is taken."""
    stem, ext = os.path.splitext(path)
    k = 1
    while os.path.exists(path):
        k += 1
        path = f"{stem}-{k}{ext}"
    return path


def new_mcap_path(directory: str) -> str:
    return os.path.join(directory, f"episodes-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}.mcap")
