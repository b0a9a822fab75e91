"""What writing an episode costs the recorder: MCAP, and Rerun one recording per episode
against the recorder's one recording per source; frames at full size (64 x 64) against the
cell resolution the actors now send and the recorder stores (16 x 16, exact).

    python -m bench.episode_logs [--episodes 300]

Real 2-block episodes (random policy), written with the recorder's own writers into a temp
directory. These are the costs that keep episode writing out of the actors.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np

from bench.common import machine
from common.config import TrainConfig
from common.environment_loop import Step
from common.episode_buffer import EpisodeBuffer, expand_frames, pixels_per_cell
from recorder.episode_files import McapEpisodeWriter, RerunEpisodeWriter, write_rrd

NAMES = ("left", "right", "down")


def episodes(n: int) -> list[dict]:
    config = TrainConfig(task="stacking-2", reward="overlap").resolve()
    env = config.make_env()
    rng = np.random.default_rng(0)
    out, buf = [], EpisodeBuffer(pixels_per_cell(env))
    obs, _ = env.reset(seed=0)
    buf.begin(obs)
    while len(out) < n:
        a = int(rng.integers(3))
        obs, r, terminated, truncated, info = env.step(a)
        buf.step(Step(a, r, obs, terminated, truncated, info, rng.random(3).astype(np.float32)))
        if terminated or truncated:
            out.append(dict(buf.message_fields(), meta={"episode": len(out), "reason": info["reason"], "length": len(buf.actions)}))
            obs, _ = env.reset()
            buf.begin(obs)
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=300)
    args = parser.parse_args(argv)
    eps = episodes(args.episodes)
    steps = sum(len(e["actions"]) for e in eps)
    print(machine())
    k = eps[0]["frame_scale"]
    full = [dict(e, frames=expand_frames(e["frames"], k), goal=expand_frames(e["goal"], k), frame_scale=1) for e in eps]
    print(f"{len(eps)} episodes, {steps} steps ({steps / len(eps):.1f} a episode)")
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        for i, e in enumerate(full):
            write_rrd(os.path.join(tmp, f"ep{i}.rrd"), f"bench-ep{i}", e["meta"], e["frames"], e["goal"], e["actions"],
                      e["rewards"], e["q"], NAMES)
        own_s = time.perf_counter() - start
        own_bytes = sum(os.path.getsize(os.path.join(tmp, f"ep{i}.rrd")) for i in range(len(eps)))
        print(f"| Rerun, a recording of its own per episode (tools.view), 64 x 64 | {own_s / steps * 1e6:.1f} us/step | "
              f"{own_s / len(eps) * 1e3:.2f} ms/episode | {own_bytes / len(eps) / 1024:.1f} KiB/episode |")
        cells = f"{64 // k} x {64 // k} cells"
        for i, (label, batch) in enumerate((("64 x 64", full), (cells, eps)) * 2):  # interleaved, twice
            path = os.path.join(tmp, f"writers-{i}")
            writer = McapEpisodeWriter(path + ".mcap", "actor-0")
            start = time.perf_counter()
            for e in batch:
                writer.write(e["meta"], e, NAMES)
            mcap_s = time.perf_counter() - start
            writer.close()
            start = time.perf_counter()
            shared = RerunEpisodeWriter(path + ".rrd", "bench-shared", NAMES, batch[0]["frames"].shape[1:])
            for i, e in enumerate(batch):
                shared.write(e["meta"], e)
                if i % 16 == 15:  # what the recorder sends in about a second of a make run
                    shared.flush()
            shared.close()
            shared_s = time.perf_counter() - start
            for name, seconds, size in ((f"MCAP (zstd, flushed per episode), {label}", mcap_s, os.path.getsize(path + ".mcap")),
                                        (f"Rerun, the source's episodes in one recording, sent 16 at a time (the recorder), {label}",
                                         shared_s, os.path.getsize(path + ".rrd"))):
                print(f"| {name} | {seconds / steps * 1e6:.1f} us/step | {seconds / len(eps) * 1e3:.2f} ms/episode | "
                      f"{size / len(eps) / 1024:.1f} KiB/episode |", flush=True)

if __name__ == "__main__":
    main()
