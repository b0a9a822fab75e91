"""Q networks: DQN's Q(s, a) and the paper's goal-parameterised GDQN Q(s, g, a).

GDQN is the same network family with the goal image as a second input: the MLP concatenates
the flattened goal to the flattened state; the CNN stacks it as a second channel. Inputs are
uint8 images (B, H, W); they are scaled to [0, 1] inside the network.

Replay holds frames at the network's input resolution (``pool_frames``: the MLP's pooling done
once by the actor, before the wire): the learner's batches are 16x smaller, and the stacking
frames are grid-aligned, so pooling before or inside the network gives the same input.

The egocentric view (``egocentric``, MLP only) re-centres every input on the moving block
before the first layer: ``egocentric_view``. With ``remaining_goal`` (GDQN's MLP) a third image
joins state and goal: the goal's cells that hold no placed block yet (``remaining_goal``).
"""
from __future__ import annotations

import functools

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from common import wire
from envs.spec import MOVING as MOVING_BLOCK
from envs.spec import STRUCTURE as PLACED_BLOCK


class QNetwork(nn.Module):
    """Q-values for every action from an image state and, for GDQN, a goal image.

    kind: ``mlp`` (hidden layers of ReLU units) or ``cnn`` (the Nature DQN torso).
    pool: the MLP first averages pool x pool pixel squares (a 64x64 view at pool 4 becomes
        16x16, one input per grid cell), which keeps the first layer small.
    egocentric: the MLP sees its (pooled) images shifted sideways so that the moving block's
        left column is always the same input column (``egocentric_view``).
    remaining_goal: the MLP also sees what is left to build (``remaining_goal``), in the same
        view as state and goal.
    """

    def __init__(self, image_shape, n_actions: int, goal_conditioned: bool, kind: str = "mlp",
                 hidden=(64, 64), pool: int = 1, egocentric: bool = False, remaining_goal: bool = False):
        super().__init__()
        height, width = image_shape
        if egocentric and kind != "mlp":
            raise ValueError(f"the egocentric view is for the MLP, not the {kind}")
        if remaining_goal and (kind != "mlp" or not goal_conditioned):
            raise ValueError(f"the remaining goal is for GDQN's MLP, not a {'GDQN' if goal_conditioned else 'DQN'} {kind}")
        self.goal_conditioned, self.kind, self.pool, self.egocentric = goal_conditioned, kind, pool, egocentric
        self.remaining_goal = remaining_goal
        self.arch = (
            f"{kind}-{'x'.join(map(str, hidden))}-pool{pool}"
            f"{'-ego' if egocentric else ''}{'-rem' if remaining_goal else ''}"
            f"-{'gdqn' if goal_conditioned else 'dqn'}-{height}x{width}-a{n_actions}"
        )
        channels = (3 if remaining_goal else 2) if goal_conditioned else 1
        # What prepare() feeds the body, per image: pooled for the MLP.
        self.image_shape = (height, width)
        self.input_shape = (height // pool, width // pool) if kind == "mlp" else (height, width)
        if kind == "mlp":
            if height % pool or width % pool:
                raise ValueError(f"image {height}x{width} is not a multiple of pool {pool}")
            layers, size = [], channels * (height // pool) * (width // pool) * (2 if egocentric else 1)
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
        """The network's input from uint8 images: pooled (MLP), scaled, goal stacked.

        Takes full-size images (the environment's, when acting) or images already pooled by
        ``pool_frames`` (replay's, when learning). Parameter-free, so one prepared input
        serves the online and the target network.
        """
        images = [obs]
        if self.goal_conditioned:
            if goal is None:
                raise ValueError("GDQN needs a goal image")
            images.append(goal)
        pooled = [self._pooled(i.float()) for i in images]
        if self.remaining_goal:
            pooled.append(remaining_goal(pooled[0].round(), pooled[1]))  # rounded as pool_frames rounds
        if self.egocentric:
            shift = moving_block_column(pooled[0].round())  # as pool_frames rounds the actors' frames
            pooled = [egocentric_view(image, shift, WALL if i == 0 else 0.0) for i, image in enumerate(pooled)]
        x = torch.stack(pooled, dim=1) / 255.0
        return x.flatten(1) if self.kind == "mlp" else x

    def _pooled(self, images: torch.Tensor) -> torch.Tensor:
        shape = tuple(images.shape[1:])
        if shape == self.input_shape:  # pooled already (replay's frames), or nothing to pool
            return images
        if shape == self.image_shape:
            return F.avg_pool2d(images.unsqueeze(1), self.pool).squeeze(1)
        raise ValueError(f"images of {shape}: this network takes {self.image_shape} or, pooled, {self.input_shape}")

    def forward(self, obs: torch.Tensor, goal: torch.Tensor | None = None) -> torch.Tensor:
        return self.body(self.prepare(obs, goal))


WALL = 64.0  # what the egocentric view shows outside the scene, in the observation


def moving_block_column(obs):
    """Left column of the moving block in each pooled observation (..., H, W): the first
    column holding a ``MOVING_BLOCK`` cell; the middle column when there is none (a final
    observation, or the grid world). Torch or numpy, as given."""
    width = obs.shape[-1]
    column = (obs == MOVING_BLOCK).any(-2)
    if isinstance(obs, torch.Tensor):
        found = column.any(-1)
        return torch.where(found, column.float().argmax(-1), torch.full_like(found, width // 2, dtype=torch.long))
    return int(column.argmax()) if column.any() else width // 2


def remaining_goal(obs, goal):
    """The goal's cells not yet built: ``goal`` where ``obs`` (pooled, same shape) holds no
    placed block, 0 elsewhere. Torch or numpy, as given.

    Why: with state and goal side by side the first layer has to learn "goal and not state"
    for every input cell on its own; this image hands it what is left to do, the thing a
    policy for "put the block where the goal still has a gap" acts on.
    """
    placed = obs == PLACED_BLOCK
    if isinstance(obs, torch.Tensor):
        return torch.where(placed, torch.zeros_like(goal), goal)
    return np.where(placed, 0, goal).astype(np.float32)


def egocentric_view(images, shift, pad: float):
    """Images (B, H, W) (torch, with one shift per image) or (H, W) (numpy, one int) moved
    sideways onto a canvas twice as wide, so that column ``shift`` lands on column W; the
    canvas outside the image holds ``pad``.

    Why: a policy for "move left until the block is over its place in the goal, then down"
    is then the same weights at every column, and the walls (``WALL`` in the observation)
    stay visible where they are relative to the block. A plain MLP has to learn it again
    for each column, and does not carry it to targets it never trained on.
    """
    width = images.shape[-1]
    if isinstance(images, torch.Tensor):
        # Canvas column c shows image column c - W + shift, i.e. column c + shift of the image
        # padded by W on both sides: one window of 2W columns per image, picked by its shift.
        padded = F.pad(images, (width, width), value=pad)  # (B, H, 3W)
        windows = padded.unfold(2, 2 * width, 1)  # (B, H, W + 1, 2W), a view
        return windows[torch.arange(images.shape[0], device=images.device), :, shift]
    canvas = np.full(images.shape[:-1] + (2 * width,), pad, np.float32)
    canvas[..., width - shift:2 * width - shift] = images
    return canvas


def pool_frames(images: np.ndarray, pool: int) -> np.ndarray:
    """uint8 images (..., H, W) averaged over pool x pool squares, rounded back to uint8.

    Exact for grid-aligned frames (every square one value), which the stacking frames are;
    otherwise within half a grey level. Two small matrix products: numpy's strided
    reductions over the same squares are ~5x slower.
    """
    if pool == 1:
        return images
    *_, height, width = images.shape
    if height % pool or width % pool:
        raise ValueError(f"image {height}x{width} is not a multiple of pool {pool}")
    sums = _summing_matrix(height, pool).T @ images.astype(np.float32) @ _summing_matrix(width, pool)
    return np.rint(sums / (pool * pool)).astype(np.uint8)


def pool_cell_frames(images: np.ndarray, pool: int) -> np.ndarray:
    """``pool_frames`` of frames whose every pool x pool square is one value, as a stacking
    run's frames are (the configuration checks that each square lies in one grid cell:
    common/config.py): the square's value is its first pixel's, so a strided copy gives the
    same array ~15x faster (the actors pool every frame twice: to act, and for the wire)."""
    if pool == 1:
        return images
    *_, height, width = images.shape
    if height % pool or width % pool:
        raise ValueError(f"image {height}x{width} is not a multiple of pool {pool}")
    return np.ascontiguousarray(images[..., ::pool, ::pool])


def frame_pooling(cell_aligned: bool):
    """The pooling for a run's frames: ``pool_cell_frames`` where every pool x pool square
    is known to be one value (``cell_aligned``), else ``pool_frames``."""
    return pool_cell_frames if cell_aligned else pool_frames


@functools.lru_cache(maxsize=8)
def _summing_matrix(size: int, pool: int) -> np.ndarray:
    """(size, size // pool): column j sums the pixels pool * j .. pool * j + pool - 1."""
    return np.kron(np.eye(size // pool, dtype=np.float32), np.ones((pool, 1), np.float32))


def build_network(config, image_shape, n_actions: int) -> QNetwork:
    net = QNetwork(image_shape, n_actions, config.goal_conditioned, config.network, config.hidden, config.pool,
                   config.egocentric, config.remaining_goal)
    net.cell_aligned = config.frames_cell_aligned  # how q_function may pool (not part of the architecture)
    return net


def export_weights(net: nn.Module) -> dict[str, np.ndarray]:
    """Plain float32 arrays of the state dict, ready for the wire."""
    return {k: v.detach().to("cpu", torch.float32).numpy() for k, v in net.state_dict().items()}


def load_weights(net: QNetwork, message: dict) -> None:
    """Load a decoded ``weights`` message; raise ValueError when it does not fit ``net``."""
    if message["arch"] != net.arch:
        raise ValueError(f"weights are for {message['arch']}, this network is {net.arch}")
    tensors, own = message["tensors"], net.state_dict()
    if set(tensors) != set(own):
        raise ValueError(f"weights hold tensors {sorted(tensors)[:6]}, the network {sorted(own)[:6]}")
    for name, value in tensors.items():
        if tuple(value.shape) != tuple(own[name].shape):
            raise ValueError(f"tensor {name} is {tuple(value.shape)}, the network's {tuple(own[name].shape)}")
        if not np.isfinite(value).all():
            raise ValueError(f"tensor {name} holds NaN or inf")
    if wire.checksum(tensors) != message["checksum"]:
        raise ValueError("weights checksum mismatch")
    net.load_state_dict({k: torch.from_numpy(np.array(v)) for k, v in tensors.items()})


def q_function(net: QNetwork):
    """Q-values of one state for acting, ``q(obs, goal) -> (n_actions,)``, numpy in and out.

    Uses ``net``'s weights as they are now: take a new one after loading weights. The MLP
    runs as numpy matrix products on a copy of its weights (for a single state torch's
    per-call overhead is many times the arithmetic); the CNN runs in torch.
    """
    if net.kind != "mlp":
        def torch_q(obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
            with torch.inference_mode():
                o = torch.from_numpy(obs).unsqueeze(0)
                g = torch.from_numpy(goal).unsqueeze(0) if net.goal_conditioned else None
                return net(o, g)[0].numpy()
        return torch_q
    layers = [(m.weight.detach().cpu().numpy().T.copy(), m.bias.detach().cpu().numpy().copy())
              for m in net.body if isinstance(m, nn.Linear)]
    # The first layer splits into an observation part and a goal part. The goal stays the same
    # for a whole episode, so its part (goal weights times the pooled goal, plus the bias) is
    # computed once per goal: each step then pools and multiplies only the observation.
    # With the egocentric view the goal's part depends on the block's column too: one term per
    # column, kept for the current goal. The remaining goal changes with every placement: its
    # part is multiplied each step.
    pool = frame_pooling(getattr(net, "cell_aligned", False))
    (first_weight, first_bias), rest = layers[0], layers[1:]
    obs_inputs = int(np.prod(net.input_shape)) * (2 if net.egocentric else 1)
    obs_weight, goal_weight = first_weight[:obs_inputs], first_weight[obs_inputs:2 * obs_inputs]
    remaining_weight = first_weight[2 * obs_inputs:] if net.remaining_goal else None
    goal_cache: list = [None, {}, None]  # [the goal image, {block column: its first-layer part}, pooled goal]
    if net.egocentric:
        # The observation fills W of the canvas's 2W columns; the rest is wall. So per block
        # column: the weights of the W columns it lands on (contiguous, for one H*W product)
        # and the wall's constant part, instead of a 2W-wide canvas every step.
        height, width = net.input_shape
        canvas_weight = obs_weight.reshape(height, 2 * width, -1)
        window = [canvas_weight[:, width - s:2 * width - s] for s in range(width)]
        obs_weights = [w.reshape(height * width, -1).copy() for w in window]
        wall_terms = [(canvas_weight.sum((0, 1)) - w.sum((0, 1))) * (WALL / 255.0) for w in window]

    def goal_term(goal: np.ndarray, shift: int) -> np.ndarray:
        if not net.goal_conditioned:
            return first_bias
        if goal_cache[0] is None or not np.array_equal(goal_cache[0], goal):
            goal_cache[:] = [np.array(goal), {}, pool(goal, net.pool).astype(np.float32)]
        terms = goal_cache[1]
        if shift not in terms:
            pooled = goal_cache[2]
            if net.egocentric:
                pooled = egocentric_view(pooled, shift, 0.0)
            terms[shift] = pooled.reshape(-1) / 255.0 @ goal_weight + first_bias
        return terms[shift]

    def mlp_q(obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        pooled = pool(obs, net.pool)
        x = pooled.reshape(-1).astype(np.float32) / 255.0
        if net.egocentric:
            shift = moving_block_column(pooled)
            x = x @ obs_weights[shift] + wall_terms[shift] + goal_term(goal, shift)
        else:
            x = x @ obs_weight + goal_term(goal, 0)
        if remaining_weight is not None:  # goal_term above has pooled this goal
            remaining = remaining_goal(pooled, goal_cache[2])
            if net.egocentric:
                remaining = egocentric_view(remaining, shift, 0.0)
            x = x + remaining.reshape(-1) / 255.0 @ remaining_weight
        for weight, bias in rest:
            x = np.maximum(x, 0.0) @ weight + bias
        return x
    return mlp_q
