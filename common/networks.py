"""Q networks: DQN's Q(s, a) and the paper's goal-parameterised GDQN Q(s, g, a).

GDQN is the same network family with the goal image as a second input: the MLP concatenates
the flattened goal to the flattened state; the CNN stacks it as a second channel. Inputs are
uint8 images (B, H, W); they are scaled to [0, 1] inside the network.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from common import wire


class QNetwork(nn.Module):
    """Q-values for every action from an image state and, for GDQN, a goal image.

    kind: ``mlp`` (hidden layers of ReLU units) or ``cnn`` (the Nature DQN torso).
    pool: the MLP first averages pool x pool pixel squares (a 64x64 view at pool 4 becomes
        16x16, one input per grid cell), which keeps the first layer small.
    """

    def __init__(self, image_shape, n_actions: int, goal_conditioned: bool, kind: str = "mlp",
                 hidden=(64, 64), pool: int = 1):
        super().__init__()
        height, width = image_shape
        self.goal_conditioned, self.kind, self.pool = goal_conditioned, kind, pool
        self.arch = (
            f"{kind}-{'x'.join(map(str, hidden))}-pool{pool}-{'gdqn' if goal_conditioned else 'dqn'}"
            f"-{height}x{width}-a{n_actions}"
        )
        channels = 2 if goal_conditioned else 1
        if kind == "mlp":
            if height % pool or width % pool:
                raise ValueError(f"image {height}x{width} is not a multiple of pool {pool}")
            layers, size = [], channels * (height // pool) * (width // pool)
            for h in hidden:
                layers += [nn.Linear(size, h), nn.ReLU()]
                size = h
            layers.append(nn.Linear(size, n_actions))
            self.body = nn.Sequential(*layers)
        elif kind == "cnn":
            if min(height, width) < 36:
                raise ValueError(f"the Nature CNN needs images of at least 36x36, got {height}x{width}")
            torso = nn.Sequential(
                nn.Conv2d(channels, 32, 8, stride=4), nn.ReLU(),
                nn.Conv2d(32, 64, 4, stride=2), nn.ReLU(),
                nn.Conv2d(64, 64, 3, stride=1), nn.ReLU(), nn.Flatten(),
            )
            with torch.no_grad():
                size = torso(torch.zeros(1, channels, height, width)).shape[1]
            self.body = nn.Sequential(torso, nn.Linear(size, 512), nn.ReLU(), nn.Linear(512, n_actions))
        else:
            raise ValueError(f"unknown network kind {kind!r}; allowed: mlp, cnn")

    def prepare(self, obs: torch.Tensor, goal: torch.Tensor | None = None) -> torch.Tensor:
        """The network's input from uint8 images: scaled, goal stacked, pooled (MLP).

        Parameter-free, so one prepared input serves the online and the target network.
        """
        x = obs.float().unsqueeze(1) / 255.0
        if self.goal_conditioned:
            if goal is None:
                raise ValueError("GDQN needs a goal image")
            x = torch.cat([x, goal.float().unsqueeze(1) / 255.0], dim=1)
        if self.kind == "mlp":
            if self.pool > 1:
                x = F.avg_pool2d(x, self.pool)
            x = x.flatten(1)
        return x

    def forward(self, obs: torch.Tensor, goal: torch.Tensor | None = None) -> torch.Tensor:
        return self.body(self.prepare(obs, goal))


def build_network(config, image_shape, n_actions: int) -> QNetwork:
    return QNetwork(image_shape, n_actions, config.goal_conditioned, config.network, config.hidden, config.pool)


def network_for_env(config, env) -> QNetwork:
    shape = env.observation_space["observation"].shape
    return build_network(config, shape, env.action_space.n)


def export_weights(net: nn.Module) -> dict[str, np.ndarray]:
    """Plain float32 arrays of the state dict, ready for the wire."""
    return {k: v.detach().to("cpu", torch.float32).numpy() for k, v in net.state_dict().items()}


def load_weights(net: QNetwork, message: dict) -> None:
    """Load a decoded ``weights`` message; raise ValueError when it does not fit ``net``."""
    if message["arch"] != net.arch:
        raise ValueError(f"weights are for {message['arch']}, this network is {net.arch}")
    if wire.checksum(message["tensors"]) != message["checksum"]:
        raise ValueError("weights checksum mismatch")
    state = {k: torch.from_numpy(np.array(v)) for k, v in message["tensors"].items()}
    net.load_state_dict(state)


def greedy_q(net: QNetwork, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Q-values of one state (numpy in, numpy out), for acting."""
    with torch.inference_mode():
        o = torch.from_numpy(obs).unsqueeze(0)
        g = torch.from_numpy(goal).unsqueeze(0) if net.goal_conditioned else None
        return net(o, g)[0].numpy()
