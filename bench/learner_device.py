"""When a GPU pays for the learner: updates per second on each device, as the learner runs them.

    python -m bench.learner_device [--rounds 3] [--seconds 2] [--devices auto|cpu,cuda]

The learner's own update (``QLearner.update``: a decoded batch in, the tensors made on the
device, the gradient step; on a CPU the MLP's numpy gradients, as in a run) on random
grid-aligned frames of the default task (2 blocks, 64x64 pooled to the wire's 16x16), for
each network and batch size below, on each device torch can use here. The CPU is measured as
the learner runs in a service (one torch thread) and with every core; a CUDA device counts
the time until its work is done (synchronised), so that queued kernels are not taken for
speed. Rounds interleave the rows; each cell is the median of the rounds. With no CUDA device
the CUDA rows are left out and the script says so (``--devices cuda`` fails instead): run it
where a GPU is lent, and put the table in docs/BENCHMARKS.md.

Networks: the default MLP (2 x 128 on the pooled frame), a larger MLP (2 x 1024), and the
Nature-DQN CNN on the same 16x16 frames; batches of 128 (the default) and 512.
"""
from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import threadpoolctl
import torch

from bench.common import machine
from common.config import TrainConfig
from common.contract import DataContract
from common.networks import build_network
from learner.gdqn import QLearner

NETWORKS = {"MLP 2x128 (default)": {"network": "mlp", "hidden": (128, 128)},
            "MLP 2x1024": {"network": "mlp", "hidden": (1024, 1024)},
            "CNN (Nature DQN)": {"network": "cnn"}}
BATCHES = (128, 512)


def random_batch(n: int, frame_shape: tuple[int, int], n_actions: int, rng: np.random.Generator) -> dict:
    """A decoded ``batch`` message of ``n`` transitions: frames of 4x4-pixel cells, pooled."""
    cells = rng.integers(0, 2, (n, frame_shape[0] // 4 or 1, frame_shape[1] // 4 or 1), dtype=np.uint8) * 255
    obs = np.kron(cells, np.ones((4, 4), np.uint8))[:, :frame_shape[0], :frame_shape[1]]
    return {"obs": obs, "next_obs": np.roll(obs, 1, axis=2), "goals": obs[:4].copy(),
            "goal_index": rng.integers(0, 4, n), "actions": rng.integers(0, n_actions, n).astype(np.uint8),
            "rewards": rng.normal(size=n).astype(np.float32), "discounts": np.full(n, 0.97, np.float32),
            "ids": np.arange(n), "weights": np.ones(n, np.float32)}


def updates_per_second(learner: QLearner, batch: dict, seconds: float) -> float:
    """Updates in about ``seconds`` (after a warm-up), the device's queue drained at both ends."""
    sync = torch.cuda.synchronize if learner.device.type == "cuda" else (lambda: None)
    for _ in range(5):
        learner.update(batch)
    sync()
    n, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < seconds or n < 3:
        learner.update(batch)
        n += 1
        if n % 10 == 0:
            sync()
    sync()
    return n / (time.perf_counter() - start)


def devices_to_measure(asked: str) -> list[tuple[str, torch.device, int]]:
    """(label, device, torch threads) for each device asked (``auto``: the CPU, and CUDA if
    torch sees a device)."""
    names = ["cpu"] + (["cuda"] if torch.cuda.is_available() else []) if asked == "auto" else asked.split(",")
    rows = []
    for name in names:
        if name == "cpu":
            rows.append(("cpu, 1 thread (as in a run)", torch.device("cpu"), 1))
            rows.append((f"cpu, {torch.get_num_threads()} threads", torch.device("cpu"), torch.get_num_threads()))
        elif name == "cuda":
            if not torch.cuda.is_available():
                raise SystemExit(f"--devices {asked}: this torch ({torch.__version__}) sees no CUDA device")
            rows.append((f"cuda ({torch.cuda.get_device_name(0)})", torch.device("cuda"), 1))
        else:
            raise SystemExit(f"--devices {asked}: unknown device {name!r} (auto, or a list of cpu, cuda)")
    return rows


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--seconds", type=float, default=2.0, help="timed seconds per cell and round")
    parser.add_argument("--devices", default="auto", help="auto (the CPU, and CUDA if there), or a list of cpu, cuda")
    args = parser.parse_args(argv)
    if args.rounds < 1 or args.seconds <= 0:
        parser.error(f"--rounds {args.rounds} and --seconds {args.seconds} must be positive")
    devices = devices_to_measure(args.devices)
    print(machine())
    if not any(device.type == "cuda" for _, device, _ in devices):
        print("no CUDA device here: CPU rows only (run this where a GPU is lent for the CUDA rows)")
    rng = np.random.default_rng(0)
    cells = {}
    for net_name, overrides in NETWORKS.items():
        config = TrainConfig(task="stacking-2", **overrides).resolve()
        contract = DataContract.from_config(config)
        for batch_size in BATCHES:
            batch = random_batch(batch_size, contract.frame_shape, contract.n_actions, rng)
            for label, device, threads in devices:
                learner = QLearner(build_network(config, contract.observation_shape, contract.n_actions), config, device)
                cells[net_name, batch_size, label] = (learner, batch, threads, [])
    for _ in range(args.rounds):
        for learner, batch, threads, rates in cells.values():
            torch.set_num_threads(threads)
            with threadpoolctl.threadpool_limits(threads, user_api="blas"):
                rates.append(updates_per_second(learner, batch, args.seconds))
    labels = [label for label, _, _ in devices]
    print("\n| network | batch | " + " | ".join(f"{label} updates/s" for label in labels) + " | transitions/s, best |")
    print("|---|---|" + "---|" * (len(labels) + 1))
    for net_name in NETWORKS:
        for batch_size in BATCHES:
            rates = [statistics.median(cells[net_name, batch_size, label][3]) for label in labels]
            print(f"| {net_name} | {batch_size} | " + " | ".join(f"{r:,.0f}" for r in rates)
                  + f" | {max(rates) * batch_size:,.0f} |")


if __name__ == "__main__":
    main()
