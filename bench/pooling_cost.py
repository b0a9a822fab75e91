"""What pooling a frame costs the acting loop: averaging against the strided copy, in turn.

    python -m bench.pooling_cost [--blocks 60] [--block-seconds 0.4]

A stacking run's frames have every pool x pool square one grid cell's value (the
configuration requires it), so pooling them is a strided copy (``common.networks.
pool_cell_frames``) instead of the general average (``pool_frames``). This times both: the
pooling alone (one frame, as the policy pools each observation, and a stack of 33, as the
adder pools a chunk's frames), and the acting loop of ``bench.ceiling`` (Q-values of the
fast preset's MLP, then the environment's step; the scripted builder's actions) with a
q-function of each kind, in blocks of ``--block-seconds`` taken in turn so that the
machine's swings of speed fall on both alike. CPU time of this process, median per block.
"""
from __future__ import annotations

import argparse
import statistics
import time
import timeit

import numpy as np

from bench.common import machine
from common.config import TrainConfig
from common.networks import build_network, pool_cell_frames, pool_frames, q_function
from envs.builder import builder_action


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--blocks", type=int, default=60, help="blocks in all, half with each pooling")
    parser.add_argument("--block-seconds", type=float, default=0.4)
    args = parser.parse_args(argv)
    config = TrainConfig(preset="fast", task="stacking-2").resolve()
    print(machine())
    env = config.make_env()
    try:
        obs, _ = env.reset(seed=0)
        frame, stack = obs["observation"], np.stack([obs["observation"]] * 33)
        for name, pool in (("averaging", pool_frames), ("strided copy", pool_cell_frames)):
            one = min(timeit.repeat(lambda: pool(frame, config.pool), number=5000, repeat=3)) / 5000
            many = min(timeit.repeat(lambda: pool(stack, config.pool), number=500, repeat=3)) / 500
            print(f"| {name} | {one * 1e6:.2f} us a frame | {many * 1e6:.1f} us for 33 frames |")
        net = build_network(config, (config.image_size, config.image_size), 3)
        qs = {}
        for aligned in (False, True):
            net.cell_aligned = aligned
            qs[aligned] = q_function(net)
        rng = np.random.default_rng(0)
        per_step = {False: [], True: []}
        for block in range(args.blocks):
            aligned = block % 2 == 1
            q, spent, steps = qs[aligned], 0.0, 0
            end = time.perf_counter() + args.block_seconds
            while time.perf_counter() < end:
                action = int(rng.integers(3)) if rng.random() < 0.1 else builder_action(env)
                tick = time.process_time()
                q(obs["observation"], obs["desired_goal"])
                obs, _, terminated, truncated, _ = env.step(action)
                if terminated or truncated:
                    obs, _ = env.reset()
                spent += time.process_time() - tick
                steps += 1
            per_step[aligned].append(spent / steps)
        averaging, strided = (statistics.median(per_step[a]) * 1e6 for a in (False, True))
        print(f"| acting step (Q-values + environment step), us of CPU | averaging {averaging:.1f} | strided copy "
              f"{strided:.1f} | saved {averaging - strided:.1f} us ({(averaging - strided) / averaging:.0%}) |")
    finally:
        env.close()


if __name__ == "__main__":
    main()
