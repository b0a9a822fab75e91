"""Target structures: the paper's three groups and a seeded generator of random ones.

Geometry. The scene is a vertical plane seen from the front, measured in grid units. A block
is 5 x 2 x 1 units (length : width : height = 5:2:1, the paper's ratio). Its 2-unit width
points at the camera, so the front view shows a *lying* block as 5 wide x 1 tall and a
*standing* block (turned 90 degrees in the image plane) as 1 wide x 5 tall. A block's grid
pose is ``(orientation, x, z)``: the column of its left face and the row of its bottom face,
both integers; row 0 is the ground.

A target is an ordered list of block poses. The order is the build order the agent must
follow: blocks spawn in this order with these orientations, and each block, dropped straight
down in its column onto what is already built, lands exactly at its pose. Every built-in
target is stable after each placement in physics; the tests prove it with the scripted
builder.

Random targets. ``random_targets(n, ...)`` drops blocks of random orientation at random
columns, keeps the structures that stay up in the same physics check the environment runs
after each placement, and removes duplicates. The held-out split is fixed by the structure
itself, not by the order it was generated in: a target is held out when the CRC32 of its
occupancy grid is divisible by 5 (about 20% of targets). Named sets ``random-N`` (training)
and ``random-N-heldout`` come from a fixed pool (seed 0) so that every process agrees on them.
``random-N-more`` is a larger training set: every structure that is not held out from a
second pool of ``MORE_POOL_ATTEMPTS`` attempts (4-5x the targets of ``random-N``; it shares
no target with any held-out set, since the split is by structure). Building it runs the
physics check on each (about 2 s for 2 blocks, 5-10 s for 3, once per process).

New shapes. The held-out split is by occupancy, so a held-out target may be a training target
moved sideways (``translations_of``), which the egocentric view meets as an input it trained on.
``random-N-novel`` holds only shapes that no training set of that size has: drawn (after every
choice of the project's recipes was frozen) from a third pool of ``NOVEL_POOL_ATTEMPTS``
attempts, kept when its shape (``shape``: the structure with its leftmost column moved to 0)
is in neither ``random-N`` nor any attempt of the ``random-N-more`` pool, one target per shape,
at most ``NOVEL_SET_SIZE``. The 2-block scene has only ~100 shapes and the training sets
hold nearly all of them, so ``random-2-novel`` is small (a handful of targets).
"""
from __future__ import annotations

import dataclasses
import functools
import zlib
from typing import Iterable

import numpy as np

from envs.blocks import (  # noqa: F401  (re-exported: the geometry is part of what a target is)
    BLOCK_LENGTH,
    LYING,
    ORIENTATIONS,
    STANDING,
    Block,
    block_extent,
)
from envs.spec import (  # noqa: F401  (re-exported: the scene's grid and the sets' names)
    GRID_HEIGHT,
    GRID_WIDTH,
    PAPER_BLOCK_COUNTS,
    RANDOM_BLOCK_COUNTS,
    target_set_names,
)


@dataclasses.dataclass(frozen=True)
class Target:
    """A named target structure: blocks in build order."""

    name: str
    blocks: tuple[Block, ...]

    @property
    def orientations(self) -> tuple[str, ...]:
        return tuple(b.orientation for b in self.blocks)

    def occupancy(self, width: int = GRID_WIDTH, height: int = GRID_HEIGHT) -> np.ndarray:
        """Boolean grid (rows = z upwards, columns = x) of the cells the target fills."""
        grid = np.zeros((height, width), dtype=bool)
        for block in self.blocks:
            paint(grid, block)
        return grid


def paint(grid: np.ndarray, block: Block, value=True) -> None:
    grid[block.z : block.z + block.height, block.x : block.x + block.width] = value


def fits(grid: np.ndarray, block: Block) -> bool:
    """True when the block lies inside the grid and overlaps nothing already there."""
    height, width = grid.shape
    if block.x < 0 or block.z < 0 or block.x + block.width > width or block.z + block.height > height:
        return False
    return not grid[block.z : block.z + block.height, block.x : block.x + block.width].any()


def drop_row(grid: np.ndarray, orientation: str, x: int) -> int | None:
    """Row where a block of this orientation dropped from the top in column ``x`` comes to rest."""
    width, height = block_extent(orientation)
    top = grid.shape[0] - height
    if not fits(grid, Block(orientation, x, top)):
        return None
    z = top
    while z > 0 and fits(grid, Block(orientation, x, z - 1)):
        z -= 1
    return z


def check_buildable(target: Target, width: int = GRID_WIDTH, height: int = GRID_HEIGHT) -> None:
    """Raise ``ValueError`` unless each block, dropped in order, lands exactly on its pose.

    Stability is physics' business and is checked separately (``verify_stable``).
    """
    grid = np.zeros((height, width), dtype=bool)
    for i, block in enumerate(target.blocks):
        block_extent(block.orientation)
        if not fits(grid, block):
            raise ValueError(
                f"target {target.name!r}: block {i} {block} is outside the {width}x{height} grid "
                "or overlaps an earlier block"
            )
        landing = drop_row(grid, block.orientation, block.x)
        if landing != block.z:
            raise ValueError(
                f"target {target.name!r}: block {i} {block} cannot be placed by dropping it in its "
                f"column (it would come to rest at row {landing}); reorder the blocks"
            )
        paint(grid, block)


def _t(name: str, *blocks: tuple[str, int, int]) -> Target:
    return Target(name, tuple(Block({"L": LYING, "S": STANDING}[o], x, z) for o, x, z in blocks))


# The paper shows its targets only as pictures; these follow the same idea: towers, rows,
# a T on a standing block, arches whose bridge needs both pillars first, pyramids.
PAPER_TARGETS: dict[int, tuple[Target, ...]] = {
    2: (
        _t("2-tower", ("L", 5, 0), ("L", 5, 1)),
        _t("2-row", ("L", 3, 0), ("L", 8, 0)),
        _t("2-tee", ("S", 7, 0), ("L", 5, 5)),
        _t("2-pillars", ("S", 5, 0), ("S", 10, 0)),
        _t("2-flag", ("L", 5, 0), ("S", 7, 1)),
    ),
    3: (
        _t("3-arch", ("S", 5, 0), ("S", 9, 0), ("L", 5, 5)),
        _t("3-tower", ("L", 5, 0), ("L", 5, 1), ("L", 5, 2)),
        _t("3-pyramid", ("L", 3, 0), ("L", 8, 0), ("L", 5, 1)),
        _t("3-tee-flag", ("S", 7, 0), ("L", 5, 5), ("S", 7, 6)),
        _t("3-stairs", ("L", 4, 0), ("L", 5, 1), ("L", 6, 2)),
    ),
    4: (
        _t("4-arch-flag", ("S", 5, 0), ("S", 9, 0), ("L", 5, 5), ("S", 7, 6)),
        _t("4-tower", ("L", 5, 0), ("L", 5, 1), ("L", 5, 2), ("L", 5, 3)),
        _t("4-pyramid", ("L", 3, 0), ("L", 8, 0), ("L", 5, 1), ("L", 5, 2)),
        _t("4-two-tees", ("S", 4, 0), ("S", 10, 0), ("L", 2, 5), ("L", 8, 5)),
        _t("4-table", ("S", 5, 0), ("S", 9, 0), ("L", 5, 5), ("L", 5, 6)),
    ),
}

assert tuple(PAPER_TARGETS) == PAPER_BLOCK_COUNTS, "envs.spec names the paper's target groups"

RANDOM_POOL_SEED = 0
RANDOM_POOL_ATTEMPTS = 400
MORE_POOL_SEED = RANDOM_POOL_SEED + 100  # plus N
MORE_POOL_ATTEMPTS = 2000
NOVEL_POOL_SEED = 200  # plus N; a pool no set drew from before the recipes were frozen
NOVEL_POOL_ATTEMPTS = 4000
NOVEL_SET_SIZE = 40


def is_held_out(target: Target, width: int = GRID_WIDTH, height: int = GRID_HEIGHT) -> bool:
    """The fixed generalisation split: CRC32 of the occupancy grid divisible by 5."""
    return zlib.crc32(np.packbits(target.occupancy(width, height)).tobytes()) % 5 == 0


def shape(target: Target) -> tuple:
    """The target with its leftmost column moved to 0: two targets of one shape are sideways
    translations of each other (the egocentric view sees them as the same input)."""
    left = min(b.x for b in target.blocks)
    return tuple((b.orientation, b.x - left, b.z) for b in target.blocks)


def translations_of(targets: Iterable[Target], of: Iterable[Target]) -> list[Target]:
    """The targets that are sideways translations of one of ``of`` (same blocks, same order)."""
    shapes = {shape(t) for t in of}
    return [t for t in targets if shape(t) in shapes]


def random_targets(
    n_blocks: int,
    attempts: int,
    seed: int,
    width: int = GRID_WIDTH,
    height: int = GRID_HEIGHT,
    verify: bool = True,
) -> list[Target]:
    """Random stable, buildable N-block targets, distinct from each other.

    Each attempt drops ``n_blocks`` blocks of random orientation at random columns, keeping
    the structure low enough that a standing block can still spawn above it. With
    ``verify`` every placement must pass the environment's physics stability check.
    """
    if n_blocks < 1:
        raise ValueError(f"n_blocks must be >= 1, got {n_blocks}")
    rng = np.random.default_rng(seed)
    max_top = height - BLOCK_LENGTH - 1
    seen: set[bytes] = set()
    found: list[Target] = []
    world = None
    if verify:
        from envs.physics import PhysicsWorld  # here, not at the top: naming a set needs no simulator

        world = PhysicsWorld()
    try:
        for _ in range(attempts):
            grid = np.zeros((height, width), dtype=bool)
            blocks: list[Block] = []
            for _ in range(n_blocks):
                orientation = ORIENTATIONS[int(rng.integers(2))]
                w, h = block_extent(orientation)
                x = int(rng.integers(0, width - w + 1))
                z = drop_row(grid, orientation, x)
                if z is None or z + h > max_top:
                    break
                block = Block(orientation, x, z)
                blocks.append(block)
                paint(grid, block)
            if len(blocks) != n_blocks:
                continue
            key = np.packbits(grid).tobytes()
            if key in seen:
                continue
            seen.add(key)
            target = Target(f"r{n_blocks}-{len(found):03d}", tuple(blocks))
            if world is not None and not world.builds_stably(target.blocks):
                continue
            found.append(target)
    finally:
        if world is not None:
            world.close()
    return found


@functools.lru_cache(maxsize=None)
def _random_pool(n_blocks: int) -> tuple[Target, ...]:
    return tuple(random_targets(n_blocks, RANDOM_POOL_ATTEMPTS, RANDOM_POOL_SEED + n_blocks))


@functools.lru_cache(maxsize=None)
def _more_pool(n_blocks: int) -> tuple[Target, ...]:
    found = random_targets(n_blocks, MORE_POOL_ATTEMPTS, MORE_POOL_SEED + n_blocks)
    return tuple(dataclasses.replace(t, name=f"r{n_blocks}m-{i:04d}") for i, t in enumerate(found) if not is_held_out(t))


@functools.lru_cache(maxsize=None)
def _novel_pool(n_blocks: int) -> tuple[Target, ...]:
    # Every attempt of the larger training pool counts, stable or not (a superset of its shapes,
    # so no shape of a training set slips in), and only new shapes get the physics check.
    trained = {shape(t) for t in _random_pool(n_blocks)}
    trained |= {shape(t) for t in random_targets(n_blocks, MORE_POOL_ATTEMPTS, MORE_POOL_SEED + n_blocks, verify=False)}
    from envs.physics import PhysicsWorld  # here, not at the top: naming a set needs no simulator

    world, found = PhysicsWorld(), []
    try:
        for t in random_targets(n_blocks, NOVEL_POOL_ATTEMPTS, NOVEL_POOL_SEED + n_blocks, verify=False):
            if shape(t) not in trained and world.builds_stably(t.blocks):
                trained.add(shape(t))  # one target per shape
                found.append(dataclasses.replace(t, name=f"r{n_blocks}n-{len(found):02d}"))
                if len(found) == NOVEL_SET_SIZE:
                    break
    finally:
        world.close()
    return tuple(found)


def get_target_set(name: str) -> tuple[Target, ...]:
    """Targets of a named set: ``paper-2|3|4``, ``random-N``, ``random-N-heldout``,
    ``random-N-more`` or ``random-N-novel``."""
    if name.startswith("paper-") and name[6:].isdigit() and int(name[6:]) in PAPER_TARGETS:
        return PAPER_TARGETS[int(name[6:])]
    parts = name.split("-")
    if (
        len(parts) in (2, 3)
        and parts[0] == "random"
        and parts[1].isdigit()
        and int(parts[1]) in RANDOM_BLOCK_COUNTS
        and (len(parts) == 2 or parts[2] in ("heldout", "more", "novel"))
    ):
        if len(parts) == 3 and parts[2] == "more":
            return _more_pool(int(parts[1]))
        if len(parts) == 3 and parts[2] == "novel":
            return _novel_pool(int(parts[1]))
        held_out = len(parts) == 3
        return tuple(t for t in _random_pool(int(parts[1])) if is_held_out(t) == held_out)
    raise ValueError(f"unknown target set {name!r}; allowed: {', '.join(target_set_names())}")


def validate_targets(targets: Iterable[Target], width: int, height: int) -> tuple[Target, ...]:
    targets = tuple(targets)
    if not targets:
        raise ValueError("the target set is empty")
    for target in targets:
        check_buildable(target, width, height)
    return targets
