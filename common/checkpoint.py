"""Checkpoints: written atomically, read back without unpickling code.

A checkpoint is a dict of tensors, plain numbers and strings saved with ``torch.save`` to a
temporary file that is then renamed over the target, so a crash never leaves half a file.
They are loaded with ``torch.load(weights_only=True)``, which refuses anything but tensors
and plain containers.
"""
from __future__ import annotations

import glob
import os
import re

import torch

PATTERN = "learner-{:09d}.pt"


def save_atomic(path: str, state: dict) -> None:
    tmp = f"{path}.tmp-{os.getpid()}"
    torch.save(state, tmp)
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)


def load(path: str, device="cpu") -> dict:
    return torch.load(path, map_location=device, weights_only=True)


def save_checkpoint(directory: str, updates: int, state: dict, keep: int = 3) -> str:
    os.makedirs(directory, exist_ok=True)
    path = os.path.join(directory, PATTERN.format(updates))
    save_atomic(path, state)
    for old in list_checkpoints(directory)[:-keep]:
        os.remove(old)
    return path


def list_checkpoints(directory: str) -> list[str]:
    paths = glob.glob(os.path.join(directory, "learner-*.pt"))
    return sorted(p for p in paths if re.fullmatch(r"learner-\d{9}\.pt", os.path.basename(p)))


def newest_checkpoint(directory: str) -> str | None:
    paths = list_checkpoints(directory)
    return paths[-1] if paths else None
