"""What writing an episode costs the recorder: MCAP per step, Rerun per episode.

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
from common.episode_buffer import EpisodeBuffer
from recorder.episode_files import McapEpisodeWriter, write_rrd

NAMES = ("left", "right", "down")


def episodes(n: int) -> list[dict]:
    config = TrainConfig(task="stacking-2", reward="overlap").resolve()
    env = config.make_env()
    rng = np.random.default_rng(0)
    out, buf = [], EpisodeBuffer()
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
    with tempfile.TemporaryDirectory() as tmp:
        writer = McapEpisodeWriter(os.path.join(tmp, "a.mcap"), "actor-0")
        start = time.perf_counter()
        for e in eps:
            writer.write(e["meta"], e, NAMES)
        mcap_s = time.perf_counter() - start
        writer.close()
        mcap_bytes = os.path.getsize(os.path.join(tmp, "a.mcap"))
        start = time.perf_counter()
        for i, e in enumerate(eps):
            write_rrd(os.path.join(tmp, f"ep{i}.rrd"), f"bench-ep{i}", e["meta"], e["frames"], e["goal"], e["actions"],
                      e["rewards"], e["q"], NAMES)
        rrd_s = time.perf_counter() - start
        rrd_bytes = sum(os.path.getsize(os.path.join(tmp, f"ep{i}.rrd")) for i in range(len(eps)))
    print(f"{len(eps)} episodes, {steps} steps ({steps / len(eps):.1f} a episode)")
    print(f"| MCAP (zstd, flushed per episode) | {mcap_s / steps * 1e6:.1f} us/step | {mcap_s / len(eps) * 1e3:.2f} ms/episode | {mcap_bytes / steps:.0f} bytes/step |")
    print(f"| Rerun .rrd per episode (raw frames, built in memory) | {rrd_s / steps * 1e6:.1f} us/step | {rrd_s / len(eps) * 1e3:.2f} ms/episode | {rrd_bytes / len(eps) / 1024:.1f} KiB/episode |")


if __name__ == "__main__":
    main()
