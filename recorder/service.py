"""The recorder: every episode of every actor and of the evaluator, to MCAP and Rerun.

Why a service of its own and not the actors: writing an episode costs ~30 us a step for
MCAP (protobuf images, zstd) and ~2-5 ms an episode for a Rerun recording (measured in
docs/BENCHMARKS.md), several times the 10% of an actor's step budget that logging may take.
Actors instead publish each finished episode once (``episode_log``, one message per episode)
and this process writes the files; a slow recorder throttles the actors through Zenoh's
blocking congestion control rather than losing episodes. Files are described in
``recorder/episode_files.py``.
"""
from __future__ import annotations

import logging
import os
import time

from common.bus import Bus
from common.config import TrainConfig
from recorder.episode_files import McapEpisodeWriter, append_index, new_mcap_path, save_blueprint, unused_path, write_rrd

log = logging.getLogger(__name__)
STACKING_ACTIONS = ("left", "right", "down")
GRID_ACTIONS = ("left", "right", "up", "down")


class Recorder:
    def __init__(self, config: TrainConfig, bus: Bus, run: str, run_dir: str, rrd_every: int = 1):
        if rrd_every < 1:
            raise ValueError(f"rrd_every must be >= 1, got {rrd_every}")
        self.config, self.bus, self.run_name, self.rrd_every = config, bus, run, rrd_every
        self.root = os.path.join(run_dir, "episodes")
        os.makedirs(self.root, exist_ok=True)
        self.index_path = os.path.join(self.root, "index.jsonl")
        self.inbox = bus.subscribe(bus.keys.episode_logs + "/**", "episode_log", capacity=256)
        self.writers: dict[str, McapEpisodeWriter] = {}
        self.action_names = GRID_ACTIONS if config.is_grid else STACKING_ACTIONS
        save_blueprint(os.path.join(self.root, "episode.rbl"), self.action_names)
        self.episodes = 0
        self.steps = 0

    def write(self, message: dict) -> None:
        source = message["actor"]
        if not source or any(c in source for c in "/\\."):
            self.bus.dropped["bad_source"] += 1
            return
        n = len(message["actions"])
        if len(message["frames"]) != n + 1 or len(message["rewards"]) != n or len(message["q"]) != n or len(message["step_times"]) != n + 1:
            self.bus.dropped["bad_episode_log"] += 1
            return
        directory = os.path.join(self.root, source)
        writer = self.writers.get(source)
        if writer is None:
            writer = self.writers[source] = McapEpisodeWriter(new_mcap_path(directory), source)
        f = message["fields"]
        meta = {"run": self.run_name, "source": source, "role": message["role"], "episode": message["episode"],
                "task": self.config.task, "target": f.get("target", ""), "weight_version": f.get("weight_version", 0),
                "epsilon": f.get("epsilon", 0.0), "reason": f.get("reason", ""), "OR": f.get("OR"),
                "success": bool(f.get("success")), "return": float(f.get("return", 0.0)), "length": n}
        if "epoch" in f:
            meta["epoch"] = f["epoch"]
        writer.write(meta, message, self.action_names)
        rrd = None
        if message["episode"] % self.rrd_every == 0:
            # A restarted actor or evaluator numbers its episodes from 0 again: never overwrite.
            name = f"ep{message['episode']:06d}"
            rrd = unused_path(os.path.join(directory, "rrd", f"{name}.rrd"))
            renamed = os.path.splitext(os.path.basename(rrd))[0][len(name):]  # "" or "-2", "-3", ...
            write_rrd(rrd, f"{self.run_name}-{source}-ep{message['episode']}{renamed}", meta, message["frames"], message["goal"],
                      message["actions"], message["rewards"], message["q"], self.action_names)
        append_index(self.index_path, dict(meta, mcap=os.path.relpath(writer.path, self.root),
                                           rrd=os.path.relpath(rrd, self.root) if rrd else None))
        self.episodes += 1
        self.steps += n

    def run(self, stop, check_control=lambda: False) -> None:
        last_stats = 0.0
        try:
            while not stop.is_set() and not check_control():
                busy = False
                for _, message in self.inbox.poll(16):
                    self.write(message)
                    busy = True
                if time.monotonic() - last_stats > 1.0:
                    self.bus.send(self.bus.keys.stats_of("recorder", "0"), "stats", role="recorder", id="0",
                                  fields={"episodes": self.episodes, "steps": self.steps, "dropped": dict(self.bus.dropped)})
                    last_stats = time.monotonic()
                if not busy:
                    time.sleep(0.005)
            for _, message in self.inbox.poll():  # what already arrived is written, not lost
                self.write(message)
        finally:
            for writer in self.writers.values():
                writer.close()
