"""Blocks: orientations, sizes in grid units, and a block's grid pose.

The geometry is described at the top of ``envs/targets.py``. Its own module so that physics
(which places blocks) and targets (which are made of them) both build on it without
importing each other.
"""
from __future__ import annotations

import dataclasses

LYING = "lying"
STANDING = "standing"
ORIENTATIONS = (LYING, STANDING)
BLOCK_LENGTH = 5  # grid units; the block's height is 1 and its depth 2
BLOCK_DEPTH = 2


def block_extent(orientation: str) -> tuple[int, int]:
    """Width and height in grid units of a block seen from the front."""
    if orientation == LYING:
        return BLOCK_LENGTH, 1
    if orientation == STANDING:
        return 1, BLOCK_LENGTH
    raise ValueError(f"unknown block orientation {orientation!r}; allowed: {ORIENTATIONS}")


@dataclasses.dataclass(frozen=True)
class Block:
    """One block at a grid pose: left column ``x`` and bottom row ``z``."""

    orientation: str
    x: int
    z: int

    @property
    def width(self) -> int:
        return block_extent(self.orientation)[0]

    @property
    def height(self) -> int:
        return block_extent(self.orientation)[1]
