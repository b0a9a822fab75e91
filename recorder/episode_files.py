"""Episode log files: MCAP per source, one Rerun recording per episode, and their readers.

Layout under ``<run-dir>/episodes/``:

* ``<source>/episodes-<start>.mcap``: the episodes of one actor (or of the evaluator), zstd
  chunks, flushed at each episode end; a new file every 10,000 episodes (a writer keeps an
  index entry per episode in memory until its file is finished). Topics: ``/scene`` (``foxglove.RawImage``, mono8, one
  per step, step 0 being the first observation), ``/goal`` (``foxglove.RawImage``, once per
  episode), ``/step`` (JSON: episode, step, action, action name, reward, Q-values), and
  ``/episode`` (JSON: run, source, task, target, weight version, epsilon, how it ended, OR,
  success, return, length). Foxglove shows the images; ``rerun mcap convert`` turns them into
  Rerun images.
* ``<source>/rrd/ep<N>.rrd``: the episode as a Rerun recording (id ``<run>-<source>-ep<N>``:
  the source keeps ids of different actors apart) on a ``step`` timeline: scene and target
  images (raw grey images; Rerun compresses the file), reward and Q-values (one series per action), actions as a text log,
  the episode's metadata as a document. ``episode.rbl`` is the blueprint that lays these out
  (scene and target, reward and Q plots, action log); ``tools.view`` opens both.
* ``index.jsonl``: a line per episode (source, episode, result, file paths) for listing.

A writer killed with SIGKILL loses at most the episode in progress: ``read_episodes`` reads
such a file with a non-seeking reader that stops at the cut.
"""
from __future__ import annotations

import json
import os
import time

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap.reader import NonSeekingReader
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

STEP_SCHEMA = {
    "title": "Step", "type": "object",
    "properties": {
        "episode": {"type": "integer"}, "step": {"type": "integer"}, "action": {"type": "integer"},
        "action_name": {"type": "string"}, "reward": {"type": "number"},
        "q": {"type": "array", "items": {"type": "number"}},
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
    },
}


class McapEpisodeWriter:
    """Appends episodes of one source to an MCAP file; flushes after each one."""

    def __init__(self, path: str, source: str):
        os.makedirs(os.path.dirname(path), exist_ok=True)
        self.path, self.source = path, source
        self.episodes = 0
        self._file = open(path, "wb")
        self.writer = Writer(self._file, compression=CompressionType.ZSTD)
        self.writer.start(profile="", library="target-stacking")
        image_schema = self.writer.register_schema(
            name=RawImage.DESCRIPTOR.full_name, encoding="protobuf",
            data=build_file_descriptor_set(RawImage).SerializeToString(),
        )
        step_schema = self.writer.register_schema("Step", "jsonschema", json.dumps(STEP_SCHEMA).encode())
        episode_schema = self.writer.register_schema("Episode", "jsonschema", json.dumps(EPISODE_SCHEMA).encode())
        self.scene = self.writer.register_channel("/scene", "protobuf", image_schema)
        self.goal = self.writer.register_channel("/goal", "protobuf", image_schema)
        self.step = self.writer.register_channel("/step", "json", step_schema)
        self.episode = self.writer.register_channel("/episode", "json", episode_schema)

    def _image_bytes(self, image: np.ndarray, t_ns: int) -> bytes:
        # A new message per image: protobuf (upb) keeps every value ever assigned to a reused
        # message in that message's arena, so one RawImage reused for all frames grew the
        # recorder by the size of every frame it wrote (~0.17 MB an episode, ~0.3 GB a minute).
        raw = RawImage(encoding="mono8", frame_id=self.source, height=image.shape[0], width=image.shape[1],
                       step=image.shape[1], data=image.tobytes())
        raw.timestamp.FromNanoseconds(int(t_ns))
        return raw.SerializeToString()

    def write(self, meta: dict, log: dict, action_names) -> None:
        times = log["step_times"]
        self.writer.add_message(self.goal, log_time=int(times[0]), publish_time=int(times[0]),
                                data=self._image_bytes(log["goal"], times[0]))
        for t, frame in enumerate(log["frames"]):
            self.writer.add_message(self.scene, log_time=int(times[t]), publish_time=int(times[t]),
                                    data=self._image_bytes(frame, times[t]))
        for t, action in enumerate(log["actions"]):
            step = {"episode": meta["episode"], "step": t + 1, "action": int(action), "action_name": action_names[int(action)],
                    "reward": float(log["rewards"][t]), "q": [round(float(v), 5) for v in log["q"][t]]}
            self.writer.add_message(self.step, log_time=int(times[t + 1]), publish_time=int(times[t + 1]),
                                    data=json.dumps(step).encode())
        self.writer.add_message(self.episode, log_time=int(times[-1]), publish_time=int(times[-1]),
                                data=json.dumps(meta).encode())
        self.writer.flush()  # a finished episode survives a SIGKILL from here on
        self._file.flush()
        self.episodes += 1

    def close(self) -> None:
        if self._file is not None:
            self.writer.finish()
            self._file.close()
            self._file = None


def _image_from(raw: RawImage) -> np.ndarray:
    return np.frombuffer(raw.data, np.uint8).reshape(raw.height, raw.width)


def read_episodes(path: str, complete_only: bool = True) -> list[dict]:
    """Every episode in an MCAP episode file, also one whose writer was killed.

    Each episode: ``meta`` (the /episode record), ``goal``, ``frames`` (T+1 images),
    ``steps`` (the /step records). Episodes without their /episode record (cut off by a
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
                elif channel.topic == "/step":
                    current["steps"].append(json.loads(message.data))
                elif channel.topic == "/episode":
                    current["meta"] = json.loads(message.data)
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


def rerun_blueprint(action_names=("left", "right", "down")) -> rrb.Blueprint:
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


def write_rrd(path: str, recording_id: str, meta: dict, frames: np.ndarray, goal: np.ndarray,
              actions: np.ndarray, rewards: np.ndarray, q: np.ndarray, action_names) -> None:
    """One episode as its own Rerun recording, written with a handful of columnar sends.

    Frames go in raw (grey, 8 bits): Rerun compresses the file itself, so they come out as
    small as PNGs without an encoding per frame. The recording is built in memory and written
    in one piece: cheaper than Rerun's file sink, which starts a writer thread per file.
    """
    os.makedirs(os.path.dirname(path), exist_ok=True)
    rec = rr.RecordingStream(APP_ID, recording_id=recording_id)
    stream = rec.binary_stream()
    frames = np.ascontiguousarray(frames, np.uint8)
    n, height, width = frames.shape
    rec.log("target", rr.Image(np.ascontiguousarray(goal, np.uint8), color_model="L"), static=True)
    rec.log("episode", rr.TextDocument(json.dumps(meta, indent=1), media_type="text/markdown"), static=True)
    rec.log("scene", rr.Image.from_fields(format=rr.components.ImageFormat(
        width=width, height=height, color_model="L", channel_datatype="U8")), static=True)
    rec.send_columns("scene", indexes=[rr.TimeColumn("step", sequence=np.arange(n))],
                     columns=rr.Image.columns(buffer=frames.reshape(n, -1)))
    if len(actions):
        later = [rr.TimeColumn("step", sequence=np.arange(1, n))]
        rec.send_columns("reward", indexes=later, columns=rr.Scalars.columns(scalars=rewards.astype(np.float64)))
        rec.log("q", rr.SeriesLines(names=list(action_names)), static=True)  # the legend names the actions
        rec.send_columns("q", indexes=later, columns=rr.Scalars.columns(scalars=q.astype(np.float64)))
        texts = [f"{action_names[int(a)]}  reward {r:+.0f}" for a, r in zip(actions, rewards)]
        rec.send_columns("actions", indexes=later, columns=rr.TextLog.columns(text=texts))
    data = stream.read(flush=True)
    rec.disconnect()
    del rec, stream
    _release_orphaned_recordings()
    with open(path, "wb") as f:
        f.write(data)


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
