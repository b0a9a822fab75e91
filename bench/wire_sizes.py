"""Bytes on the wire for sizing a deployment: per environment step and per weights broadcast.

    python -m bench.wire_sizes [--chunks 400]

For the default run (make run: 2 blocks, GDQN, MLP 2 x 128) and the paper preset (MLP 2 x 64),
the encoded size of what crosses the bus, measured on the project's own encoder:

* ``transitions``: real 2-block episodes of a random policy through the actors' n-step adder
  (frames pooled on the wire as the actors send them), bytes per environment step;
* ``weights``: one broadcast of the learner's network (``export_weights``, the same message the
  learner puts), and how many environment steps lie between two broadcasts
  (``publish_every`` updates at ``samples_per_insert / batch_size`` updates per step); the
  router sends one copy to every actor and to the evaluator;
* ``episode_log`` (episode logs on): an episode's frames at the scene's cell resolution, per step.

So an actor host's link carries about ``transitions + episode_log`` bytes per step of its
actors upwards, and ``weights / steps between broadcasts x its actors`` per step of the run
downwards. The figures are message payloads; Zenoh's framing and TCP add a little.
"""
from __future__ import annotations

import argparse

import numpy as np

from bench.common import machine, realistic_chunks
from common import wire
from common.config import TrainConfig


def weights_message(config: TrainConfig) -> bytes:
    from common.networks import build_network, export_weights

    env = config.make_env()
    obs, _ = env.reset(seed=0)
    env.close()
    net = build_network(config, obs["observation"].shape, 3)
    tensors = export_weights(net)
    return wire.encode("weights", incarnation=0, version=1, updates=0, arch=net.arch, checksum=wire.checksum(tensors),
                       sent_at=0.0, tensors=tensors)


def episode_log_bytes_per_step(config: TrainConfig, episodes: int = 20) -> float:
    """Bytes of the ``episode_log`` messages of a random policy's episodes, per step, built as
    ``common.episode_spool.EpisodeSender`` builds them."""
    from types import SimpleNamespace

    from common.environment_loop import EpisodeResult
    from common.episode_buffer import EpisodeBuffer, pixels_per_cell

    env = config.make_env()
    rng = np.random.default_rng(0)
    total = steps = 0
    for e in range(episodes):
        obs, _ = env.reset(seed=e)
        buffer = EpisodeBuffer(pixels_per_cell(env))
        buffer.begin(obs)
        done, length, info = False, 0, {}
        while not done:
            action = int(rng.integers(3))
            obs, reward, terminated, truncated, info = env.step(action)
            buffer.step(SimpleNamespace(next_obs=obs, action=action, reward=float(reward), q=np.zeros(3, np.float32)))
            done, length = terminated or truncated, length + 1
        result = EpisodeResult(number=e, return_=0.0, length=length, success=bool(info.get("success")), OR=None,
                               reason=str(info.get("reason", "")), target=str(info.get("target", "")), epsilon=1.0,
                               weight_version=0, source_start=0)
        total += len(wire.encode("episode_log", role="actor", source="actor-0", episode=e, fields=result.fields(),
                                 **buffer.message_fields()))
        steps += length
    env.close()
    return total / max(1, steps)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--chunks", type=int, default=400, help="transitions chunks to encode")
    args = parser.parse_args(argv)
    chunks = realistic_chunks(args.chunks)
    steps = sum(len(wire.decode(c, "transitions")["actions"]) for c in chunks)
    per_step = sum(len(c) for c in chunks) / steps
    print(f"machine: {machine()}")
    print(f"transitions: {per_step:.0f} bytes per environment step ({len(chunks)} chunks, {steps} steps, 2 blocks)")
    default = TrainConfig(task="stacking-2").resolve()
    logs = episode_log_bytes_per_step(default)
    print(f"episode logs (on by default): {logs:.0f} bytes per environment step")
    for name, config in (("default (make run)", default),
                         ("paper preset", TrainConfig(task="stacking-2", preset="paper").resolve())):
        size = len(weights_message(config))
        every = config.publish_every * config.batch_size / config.samples_per_insert
        print(f"weights, {name}: {size / 1e6:.3f} MB a broadcast (MLP {' x '.join(map(str, config.hidden))}), one every "
              f"{every:,.0f} environment steps: {size / every:.0f} bytes per step of the run to each actor and the evaluator")


if __name__ == "__main__":
    main()
