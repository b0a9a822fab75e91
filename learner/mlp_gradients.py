"""The GDQN loss and its gradient for the plain MLP, by hand in numpy: the CPU's fast path.

For the networks this project trains on a CPU (an MLP of 2 x 64 or 2 x 128 ReLU units on
16 x 16 frames, batches of 32-128) torch spends most of an update dispatching ~100 small
operations through autograd, not computing: an update of the paper preset costs ~1.2 ms in
torch and ~0.45 ms with the forward and backward pass written out here (``bench.learner_update``,
docs/BENCHMARKS.md). The arithmetic is the one of ``QLearner.loss`` in learner/gdqn.py,
which stays the reference (and the path for the CNN, the egocentric view, the remaining goal
and CUDA); tests/test_learner.py checks that both give the same loss, TD errors and gradients.

What it computes, for a batch of n transitions with inputs x = [s, g] / 255 (flattened; s
alone for DQN):

    Q(x) = W_L relu(... relu(W_1 x + b_1) ...) + b_L
    y    = R + γ_n · Q(x', θ⁻)[a*],  a* = argmax Q(x', θ) (double DQN) or argmax Q(x', θ⁻)
    δ    = Q(x)[a] - y,  loss = Σ_i w_i huber(δ_i) / n,  ∂loss/∂Q(x)[a] = w_i clip(δ_i, -1, 1) / n

The first layer's product W_1 x splits into the frame's columns and the goal's,
W_s s + W_g g. A batch holds few distinct goals (the task's targets; hindsight relabelling
can add one per transition), so W_g g + b_1 is computed once per distinct goal and gathered
per transition, and W_g's gradient is the distinct goals weighted by their transitions'
summed gradients: at the fast preset (batch 128, 2 x 128) that was 38% of the update's multiplications.

It back-propagates ∂loss/∂Q through the layers into the torch parameters' ``.grad`` (numpy
views of their storage, so torch's optimizer steps on them as after ``loss.backward()``), then
clips the gradient's global norm as ``torch.nn.utils.clip_grad_norm_`` does.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

from common.networks import QNetwork


def _rows_summed(values: np.ndarray, index: np.ndarray, groups: int) -> np.ndarray:
    """(groups, k): the rows of ``values`` (n, k) summed by ``index`` (n,), through a 0/1
    matrix: one small product, where ``np.add.at`` loops in Python's stead."""
    membership = np.zeros((groups, len(index)), values.dtype)
    membership[index, np.arange(len(index))] = 1.0
    return membership @ values


def supports(net: QNetwork, device: torch.device) -> bool:
    """Whether ``net`` can train on this path: the plain MLP on the CPU (no egocentric view,
    no remaining goal: their input preparation lives in torch only)."""
    return net.kind == "mlp" and not net.egocentric and not net.remaining_goal and device.type == "cpu"


class MLPGradients:
    """Loss and gradients of ``online`` (with ``target`` for the bootstrap), written into
    ``online``'s parameters' ``.grad``. Both networks are read through numpy views of their
    weights, so optimizer steps and target syncs (in-place copies) are seen at once."""

    def __init__(self, online: QNetwork, target: QNetwork, double_dqn: bool, grad_clip: float):
        self.double_dqn, self.grad_clip = double_dqn, grad_clip
        self.input_shape, self.goal_conditioned = tuple(online.input_shape), online.goal_conditioned
        self.image_shape, self.pool = tuple(online.image_shape), online.pool
        layers = [m for m in online.body if isinstance(m, nn.Linear)]
        self.online = [(m.weight.detach().numpy(), m.bias.detach().numpy()) for m in layers]
        self.target = [(m.weight.detach().numpy(), m.bias.detach().numpy())
                       for m in target.body if isinstance(m, nn.Linear)]
        self.grads = []
        for m in layers:
            for p in (m.weight, m.bias):
                p.grad = torch.zeros_like(p)
                self.grads.append(p.grad.numpy())
        self.parameters = [p for m in layers for p in (m.weight, m.bias)]

    def _rebind_grads(self) -> None:
        """``optimizer.zero_grad(set_to_none=True)`` elsewhere drops the ``.grad`` tensors."""
        for i, p in enumerate(self.parameters):
            if p.grad is None:
                p.grad = torch.zeros_like(p)
                self.grads[i] = p.grad.numpy()

    def _scaled(self, images: np.ndarray) -> np.ndarray:
        """Images (n, H, W) as the network's flat input part, pooled and in [0, 1]."""
        return self._pooled(images) * np.float32(1 / 255)

    def goals_of(self, batch: dict) -> tuple[np.ndarray | None, np.ndarray | None]:
        """(goals, index): the goal part of the input, and for each transition the row of
        ``goals`` that is its goal (None: one row per transition). A batch has few distinct
        goals (the task's targets, unless hindsight adds more): each one's part of the first
        layer is then computed once, not once per transition. (None, None) without goals (DQN)."""
        if not self.goal_conditioned:
            return None, None
        if "goals" in batch and 4 * len(batch["goals"]) <= len(batch["obs"]):
            return self._scaled(batch["goals"]), batch["goal_index"]
        return self._scaled(batch["goal"]), None

    def _pooled(self, images: np.ndarray) -> np.ndarray:
        n, shape = len(images), tuple(images.shape[1:])
        if shape == self.input_shape:
            return images.reshape(n, -1).astype(np.float32)
        if shape == self.image_shape:
            (h, w), k = self.input_shape, self.pool
            return images.reshape(n, h, k, w, k).mean((2, 4), dtype=np.float32).reshape(n, -1)
        raise ValueError(f"images of {shape}: this network takes {self.image_shape} or, pooled, {self.input_shape}")

    @staticmethod
    def goal_term(layers, frame_inputs: int, goals: np.ndarray | None, index: np.ndarray | None) -> np.ndarray:
        """The first layer's goal part plus its bias, per transition (or the bias alone: DQN)."""
        weight, bias = layers[0]
        if goals is None:
            return bias
        term = goals @ weight[:, frame_inputs:].T + bias
        return term if index is None else term[index]

    @staticmethod
    def forward(layers, frames: np.ndarray, goal_term: np.ndarray, keep: list | None = None) -> np.ndarray:
        """Q-values of inputs [frames, goals] (the goals' part of the first layer given as
        ``goal_term``); ``keep`` collects each layer's input (the first's: ``frames``) for the
        backward pass."""
        last = len(layers) - 1
        x = frames
        for i, (weight, bias) in enumerate(layers):
            if keep is not None:
                keep.append(x)
            x = x @ weight[:, :frames.shape[1]].T + goal_term if i == 0 else x @ weight.T + bias
            if i < last:
                np.maximum(x, 0.0, out=x)
        return x

    def compute(self, batch: dict) -> dict:
        """Gradients of the batch's loss into ``.grad``; returns the loss, Q(s, g, a), |δ| and
        the gradient norm before clipping (numpy and floats)."""
        self._rebind_grads()
        frames, frames_next = self._scaled(batch["obs"]), self._scaled(batch["next_obs"])
        goals, index = self.goals_of(batch)
        inputs = frames.shape[1]
        online_goal = self.goal_term(self.online, inputs, goals, index)  # the same for s and s'
        n, rows = len(frames), np.arange(len(frames))
        action = batch["action"]
        layer_inputs: list = []
        q_all = self.forward(self.online, frames, online_goal, layer_inputs)
        q = q_all[rows, action]
        next_target = self.forward(self.target, frames_next, self.goal_term(self.target, inputs, goals, index))
        if self.double_dqn:
            next_value = next_target[rows, self.forward(self.online, frames_next, online_goal).argmax(1)]
        else:
            next_value = next_target.max(1)
        y = batch["reward"] + batch["discount"] * next_value
        delta = q - y
        abs_delta = np.abs(delta)
        weight = batch["weight"]
        huber = np.where(abs_delta < 1.0, 0.5 * delta * delta, abs_delta - 0.5)
        loss = float(huber @ weight) / n
        grad = np.zeros_like(q_all)
        grad[rows, action] = np.clip(delta, -1.0, 1.0) * weight / np.float32(n)
        for i in range(len(self.online) - 1, -1, -1):
            below = layer_inputs[i]
            if i == 0 and goals is not None:
                # The first layer's weights: the frames' columns from each transition, the
                # goals' columns from each distinct goal with its transitions' gradients summed.
                weight_grad = self.grads[0]
                weight_grad[:, :inputs] = grad.T @ below
                per_goal = grad if index is None else _rows_summed(grad, index, len(goals))
                weight_grad[:, inputs:] = per_goal.T @ goals
            else:
                np.matmul(grad.T, below, out=self.grads[2 * i])
            np.sum(grad, axis=0, out=self.grads[2 * i + 1])
            if i:
                grad = grad @ self.online[i][0]
                grad *= below > 0  # the ReLU that made this layer's input
        norm = float(np.sqrt(sum(float(np.vdot(g, g)) for g in self.grads)))
        scale = min(1.0, self.grad_clip / (norm + 1e-6))  # as clip_grad_norm_ clamps it
        if scale < 1.0:
            for g in self.grads:
                g *= np.float32(scale)
        return {"loss": loss, "q": q, "td_abs": abs_delta, "grad_norm": norm}


def fused_adam_step(optimizer: torch.optim.Adam) -> None:
    """``optimizer.step()`` of a fused Adam (one parameter group, no AMSGrad, no weight decay,
    as QLearner makes it), as the two kernels that step runs and without the Python around
    them (hooks, grouping by device, argument checks: over half of its cost for this MLP).
    The optimizer's own state is what it updates, so its state_dict and checkpoints stay as
    they are. The first step goes through ``optimizer.step()``, which creates that state."""
    group = optimizer.param_groups[0]
    params = group["params"]
    if len(optimizer.state) < len(params):
        optimizer.step()
        return
    states = [optimizer.state[p] for p in params]
    steps = [s["step"] for s in states]
    torch._foreach_add_(steps, 1)
    beta1, beta2 = group["betas"]
    torch._fused_adam_(params, [p.grad for p in params], [s["exp_avg"] for s in states],
                       [s["exp_avg_sq"] for s in states], [], steps, amsgrad=False, lr=group["lr"], beta1=beta1,
                       beta2=beta2, weight_decay=0.0, eps=group["eps"], maximize=False, grad_scale=None, found_inf=None)


def check_fusable(optimizer: torch.optim.Optimizer) -> None:
    """``fused_adam_step`` applies to this optimizer, or ValueError."""
    groups = optimizer.param_groups
    options = groups[0] if len(groups) == 1 else {}
    if not (isinstance(optimizer, torch.optim.Adam) and options.get("fused") and not options.get("amsgrad")
            and not options.get("weight_decay") and not options.get("maximize") and not options.get("differentiable")
            and not options.get("decoupled_weight_decay")):
        raise ValueError("fused_adam_step is for a fused Adam of one group without AMSGrad, weight decay or maximize")
