"""Argument checks shared by both environments."""
from __future__ import annotations

from typing import Sequence

import numpy as np


def check_step(done: bool, action, names: Sequence[str]) -> None:
    """The checks both environments make on ``step``: a running episode, a valid action."""
    if done:
        raise RuntimeError("step() called on a finished episode; call reset() first")
    if not isinstance(action, (int, np.integer)) or not 0 <= action < len(names):
        raise ValueError(f"invalid action {action!r}; allowed: 0..{len(names) - 1} ({', '.join(names)})")
