"""The GDQN (and DQN) update, top to bottom in one place.

Q(s, g, a; θ) is trained on replayed n-step transitions (s, g, a, R, γ_n, s') where the actors'
adder has already summed R = Σ_{i<k} γ^i r_{t+i} and set γ_n = γ^k, or 0 when the episode
terminated within the k steps (a truncated episode still bootstraps). The loss is the paper's

    L = E[(R + γ_n max_a' Q(s', g, a'; θ⁻) - Q(s, g, a; θ))²]

with the Huber loss in place of the square (as DQN does) and, with ``double_dqn``, the
bootstrap action chosen by the online network and valued by the target network. The target
network θ⁻ is a copy of θ taken every ``target_update_every`` updates. DQN is the same with
the goal input removed (the network ignores it).

With prioritized replay each transition's loss is weighed by its importance weight w_i (the
batch's ``weights``, all 1 with uniform sampling: then this is the plain mean), and the
update's |δ_i| = |y_i - Q(s_i, g_i, a_i)| are the transitions' new priorities
(replay/priorities.py).

With ``mirror`` (stacking) each sampled transition is, with probability 1/2, replaced by its
mirror image before the loss: s, g and s' flipped left to right and the actions ``left`` and
``right`` swapped (``mirror_transitions``). The reward and discount stay: the environment is
symmetric, so the mirrored transition is one it could have produced.

``loss`` below is the update as torch computes it. For the plain MLP on a CPU the same loss
and its gradient are computed by hand in numpy (learner/mlp_gradients.py, a third of the time;
tested to agree): ``update`` takes that path where ``mlp_gradients.supports`` says so.
"""
from __future__ import annotations

import copy

import numpy as np
import torch
from torch.nn import functional as F

from common.networks import QNetwork
from envs.spec import LEFT, RIGHT
from learner import mlp_gradients


def batch_arrays(batch: dict) -> dict[str, np.ndarray]:
    """A decoded ``batch`` message as the update's named arrays: each transition's goal
    expanded from its index (``goal``), and also the distinct goals with that index (``goals``,
    ``goal_index``: the hand-written update computes a goal's part of the first layer once)."""
    return {"obs": batch["obs"], "next_obs": batch["next_obs"], "goal": batch["goals"][batch["goal_index"]],
            "goals": batch["goals"], "goal_index": batch["goal_index"],
            "action": batch["actions"].astype(np.int64), "reward": batch["rewards"],
            "discount": batch["discounts"], "weight": batch["weights"]}


def to_tensors(b: dict[str, np.ndarray], device: torch.device) -> dict[str, torch.Tensor]:
    # a copy each: wire arrays are read-only
    return {name: torch.from_numpy(np.array(value)).to(device) for name, value in b.items()}


def batch_to_tensors(batch: dict, device: torch.device) -> dict[str, torch.Tensor]:
    """A decoded ``batch`` message as tensors (``batch_arrays`` on ``device``)."""
    return to_tensors(batch_arrays(batch), device)


def mirror_transitions(b: dict[str, np.ndarray], mask: np.ndarray) -> dict[str, np.ndarray]:
    """The transitions where ``mask`` is True mirrored left to right: their images (..., H, W)
    flipped along W, ``left`` and ``right`` swapped; the others unchanged."""
    flip = lambda images: np.where(mask.reshape(-1, *[1] * (images.ndim - 1)), images[..., ::-1], images)  # noqa: E731
    action = b["action"]
    swapped = np.where(action == LEFT, RIGHT, np.where(action == RIGHT, LEFT, action))
    mirrored = {**b, "obs": flip(b["obs"]), "next_obs": flip(b["next_obs"]), "goal": flip(b["goal"]),
                "action": np.where(mask, swapped, action)}
    if "goals" in b:  # the distinct goals and their mirror images; a mirrored row points at its goal's
        mirrored["goals"] = np.concatenate([b["goals"], b["goals"][..., ::-1]])
        mirrored["goal_index"] = b["goal_index"] + mask * len(b["goals"])
    return mirrored


class QLearner:
    """The Q-learning update of GDQN and of DQN alike (DQN's network ignores the goal): online
    and target networks, the optimizer, and ``update`` on one sampled batch."""

    def __init__(self, online: QNetwork, config, device: torch.device):
        self.config, self.device = config, device
        self.online = online.to(device)
        self.target = copy.deepcopy(self.online).requires_grad_(False)
        # The fused Adam is one kernel for all parameters: half the optimizer's cost for this
        # small MLP on a CPU (bench.learner_update).
        self.optimizer = torch.optim.Adam(self.online.parameters(), lr=config.lr,
                                          fused=device.type in ("cpu", "cuda"))
        self.updates = 0
        self.mirror_random = torch.Generator().manual_seed(config.seed)
        # The plain MLP on a CPU trains through hand-written numpy gradients (the same loss,
        # a third of the time: learner/mlp_gradients.py); everything else through autograd.
        self.gradients = (mlp_gradients.MLPGradients(self.online, self.target, config.double_dqn, config.grad_clip)
                          if config.hand_gradients and mlp_gradients.supports(self.online, device) else None)
        if self.gradients is not None:
            mlp_gradients.check_fusable(self.optimizer)

    def set_learning_rate(self, lr: float) -> None:
        for group in self.optimizer.param_groups:
            group["lr"] = lr

    @torch.no_grad()
    def td_target(self, x_next: torch.Tensor, reward: torch.Tensor, discount: torch.Tensor) -> torch.Tensor:
        """y = R + γ_n · Q(s', g, a*; θ⁻), with a* = argmax_a Q(s', g, a; θ) under double DQN,
        else argmax_a Q(s', g, a; θ⁻). ``x_next`` is the prepared input of (s', g)."""
        next_target = self.target.body(x_next)
        if self.config.double_dqn:
            best = self.online.body(x_next).argmax(1, keepdim=True)
            next_value = next_target.gather(1, best).squeeze(1)
        else:
            next_value = next_target.max(1).values
        return reward + discount * next_value

    def loss(self, b: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(importance-weighted mean Huber loss, Q(s, g, a), |δ|)."""
        # Inputs are prepared (scaled, pooled) once and shared by both networks: pooling
        # 64x64 images is a good part of an update's cost on a CPU.
        x, x_next = self.online.prepare(b["obs"], b["goal"]), self.online.prepare(b["next_obs"], b["goal"])
        q = self.online.body(x).gather(1, b["action"].unsqueeze(1)).squeeze(1)
        y = self.td_target(x_next, b["reward"], b["discount"])
        loss = (F.smooth_l1_loss(q, y, reduction="none") * b["weight"]).mean()
        return loss, q, (y - q).detach().abs()

    def update(self, batch: dict) -> dict:
        """One gradient step on a decoded batch; returns metrics, and with prioritized replay
        ``td_abs`` (numpy, per transition: the new priorities)."""
        b = batch_arrays(batch)
        if self.config.mirror:
            b = mirror_transitions(b, torch.rand(len(b["action"]), generator=self.mirror_random).numpy() < 0.5)
        if self.gradients is not None:
            out = self.gradients.compute(b)
            loss, q_mean, td_abs, grad_norm = out["loss"], float(out["q"].mean()), out["td_abs"], out["grad_norm"]
            mlp_gradients.fused_adam_step(self.optimizer)
        else:
            loss, q, td = self.loss(to_tensors(b, self.device))
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = float(torch.nn.utils.clip_grad_norm_(self.online.parameters(), self.config.grad_clip))
            loss, q_mean, td_abs = loss.item(), q.mean().item(), td
            self.optimizer.step()
        self.updates += 1
        if self.updates % self.config.target_update_every == 0:
            self.target.load_state_dict(self.online.state_dict())
        metrics = {"loss": loss, "q_mean": q_mean, "grad_norm": grad_norm}
        if self.config.prioritized:
            metrics["td_abs"] = td_abs.cpu().numpy() if isinstance(td_abs, torch.Tensor) else td_abs
        return metrics

    # -- checkpoints ------------------------------------------------------------------------------
    def state(self) -> dict:
        return {
            "online": self.online.state_dict(),
            "target": self.target.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "updates": self.updates,
        }

    def load_state(self, state: dict) -> None:
        self.online.load_state_dict(state["online"])
        self.target.load_state_dict(state["target"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.updates = int(state["updates"])
