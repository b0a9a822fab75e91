"""The pybullet side of target stacking: block bodies, the stability check, TinyRenderer.

Free motion of the moving block is kinematic and never touches pybullet (the environment
tracks it on the grid). pybullet runs only when a block is released: the new block becomes a
dynamic body at its grid pose and the whole structure is simulated for ``check_steps`` steps
at 60 Hz. If any block moved more than ``max_displacement_m`` or turned more than
``max_rotation_deg`` the structure has collapsed. Otherwise every block is snapped back to its
pre-check pose with zero velocity, so the structure stays exactly on the grid and the next
check starts from rest.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pybullet as pb

from envs.blocks import BLOCK_DEPTH, LYING, STANDING, Block, block_extent


@dataclasses.dataclass(frozen=True)
class PhysicsParams:
    """Physical constants of the stacking world.

    unit_m: side of one grid unit in metres (a block is 5 x 2 x 1 units).
    density: block density in kg/m^3 (wood).
    friction: lateral friction of blocks and ground.
    time_step: simulation step in seconds; the paper simulates at 60 Hz.
    check_steps: steps simulated after each placement (30 steps = 0.5 s).
    substeps: pybullet sub-steps per step (0 is fast and tells centred from off-centre
        placements apart reliably; more is more accurate and slower).
    max_displacement_m: a block displaced further than this during the check means collapse.
    max_rotation_deg: a block turned further than this during the check means collapse.
    """

    unit_m: float = 0.05
    density: float = 600.0
    friction: float = 0.6
    time_step: float = 1.0 / 60.0
    check_steps: int = 30
    substeps: int = 0
    max_displacement_m: float = 0.01
    max_rotation_deg: float = 5.0

    def __post_init__(self):
        for field in ("unit_m", "density", "time_step", "max_displacement_m", "max_rotation_deg"):
            if getattr(self, field) <= 0:
                raise ValueError(f"physics {field} must be > 0, got {getattr(self, field)}")
        if self.check_steps < 1 or self.substeps < 0:
            raise ValueError(
                f"physics check_steps must be >= 1 and substeps >= 0, got "
                f"{self.check_steps} and {self.substeps}"
            )


_COLOURS = {LYING: (0.85, 0.55, 0.25, 1.0), STANDING: (0.30, 0.55, 0.85, 1.0)}


class PhysicsWorld:
    """One pybullet DIRECT client holding a ground box and the placed blocks."""

    def __init__(self, params: PhysicsParams | None = None):
        self.params = params or PhysicsParams()
        self.client = pb.connect(pb.DIRECT)
        self._closed = False
        self._shapes: dict[str, tuple[int, int]] = {}
        self._bodies: list[int] = []
        self._spare: dict[str, list[int]] = {LYING: [], STANDING: []}
        self._orientation_of: dict[int, str] = {}
        self._setup()

    def _setup(self) -> None:
        p, c = self.params, self.client
        pb.setGravity(0, 0, -9.81, physicsClientId=c)
        pb.setPhysicsEngineParameter(
            fixedTimeStep=p.time_step, numSubSteps=p.substeps, physicsClientId=c
        )
        # A box, not GEOM_PLANE, as the ground: fewer false collapses.
        half = [50 * p.unit_m, 50 * p.unit_m, 0.5 * p.unit_m]
        shape = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=c)
        visual = pb.createVisualShape(
            pb.GEOM_BOX, halfExtents=half, rgbaColor=(0.35, 0.35, 0.35, 1), physicsClientId=c
        )
        self.ground = pb.createMultiBody(0, shape, visual, [0, 0, -half[2]], physicsClientId=c)
        pb.changeDynamics(self.ground, -1, lateralFriction=p.friction, physicsClientId=c)
        for orientation in (LYING, STANDING):
            w, h = block_extent(orientation)
            half = [w * p.unit_m / 2, BLOCK_DEPTH * p.unit_m / 2, h * p.unit_m / 2]
            self._shapes[orientation] = (
                pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=c),
                pb.createVisualShape(
                    pb.GEOM_BOX, halfExtents=half, rgbaColor=_COLOURS[orientation],
                    physicsClientId=c,
                ),
            )

    # -- bodies ---------------------------------------------------------------------------
    def _position(self, block: Block) -> list[float]:
        u = self.params.unit_m
        return [(block.x + block.width / 2) * u, 0.0, (block.z + block.height / 2) * u]

    def _park(self, body: int, index: int) -> None:
        # Spare bodies wait far away as static bodies instead of being removed: creating
        # bodies gets slower as a client accumulates them.
        pb.changeDynamics(body, -1, mass=0, physicsClientId=self.client)
        pb.resetBasePositionAndOrientation(
            body, [1000.0 + 10 * index, 1000.0, 0], [0, 0, 0, 1], physicsClientId=self.client
        )

    def clear(self) -> None:
        """Remove every placed block (they become spare bodies for later episodes)."""
        for i, body in enumerate(self._bodies):
            self._park(body, len(self._spare[LYING]) + len(self._spare[STANDING]) + i)
            self._spare[self._orientation_of[body]].append(body)
        self._bodies = []

    def add(self, block: Block) -> int:
        """Add a dynamic body for a placed block at its grid pose."""
        p, c = self.params, self.client
        spare = self._spare[block.orientation]
        mass = p.density * BLOCK_DEPTH * block.width * block.height * p.unit_m**3
        if spare:
            body = spare.pop()
            pb.changeDynamics(body, -1, mass=mass, physicsClientId=c)
            pb.resetBasePositionAndOrientation(
                body, self._position(block), [0, 0, 0, 1], physicsClientId=c
            )
            pb.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0], physicsClientId=c)
        else:
            collision, visual = self._shapes[block.orientation]
            body = pb.createMultiBody(
                mass, collision, visual, self._position(block), physicsClientId=c
            )
            pb.changeDynamics(body, -1, lateralFriction=p.friction, physicsClientId=c)
            self._orientation_of[body] = block.orientation
        self._bodies.append(body)
        return body

    def remove_last(self) -> None:
        body = self._bodies.pop()
        self._park(body, 0)
        self._spare[self._orientation_of[body]].append(body)

    # -- the stability check ----------------------------------------------------------------
    def settle(self) -> tuple[bool, float, float]:
        """Simulate the check window; return (stable, max displacement m, max rotation deg).

        A stable structure is snapped back to its pre-check poses at rest.
        """
        p, c = self.params, self.client
        before = [pb.getBasePositionAndOrientation(b, physicsClientId=c) for b in self._bodies]
        for _ in range(p.check_steps):
            pb.stepSimulation(physicsClientId=c)
        displacement = rotation = 0.0
        for body, (pos0, orn0) in zip(self._bodies, before):
            pos1, orn1 = pb.getBasePositionAndOrientation(body, physicsClientId=c)
            displacement = max(displacement, math.dist(pos0, pos1))
            dot = min(1.0, abs(sum(a * b for a, b in zip(orn0, orn1))))
            rotation = max(rotation, math.degrees(2 * math.acos(dot)))
        stable = displacement <= p.max_displacement_m and rotation <= p.max_rotation_deg
        if stable:
            for body, (pos0, orn0) in zip(self._bodies, before):
                pb.resetBasePositionAndOrientation(body, pos0, orn0, physicsClientId=c)
                pb.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0], physicsClientId=c)
        return stable, displacement, rotation

    def place(self, block: Block) -> tuple[bool, float, float]:
        """Release a block at its grid pose and run the stability check."""
        self.add(block)
        return self.settle()

    def builds_stably(self, blocks) -> bool:
        """True when the blocks, placed one by one in order, pass every stability check."""
        self.clear()
        try:
            return all(self.place(block)[0] for block in blocks)
        finally:
            self.clear()

    # -- rendering for people -----------------------------------------------------------------
    def render(self, width_units: int, height_units: int, size: int, moving: Block | None):
        """An RGB front view from TinyRenderer with an orthographic projection."""
        c, u = self.client, self.params.unit_m
        shown = None
        if moving is not None:
            shown = self.add(moving)
            pb.changeDynamics(shown, -1, mass=0, physicsClientId=c)
        try:
            view = pb.computeViewMatrix(
                cameraEyePosition=[width_units * u / 2, -5.0, height_units * u / 2],
                cameraTargetPosition=[width_units * u / 2, 0, height_units * u / 2],
                cameraUpVector=[0, 0, 1],
                physicsClientId=c,
            )
            projection = orthographic_matrix(width_units * u, height_units * u, size)
            _, _, rgba, _, _ = pb.getCameraImage(
                size, size, viewMatrix=view, projectionMatrix=projection,
                renderer=pb.ER_TINY_RENDERER, shadow=0, physicsClientId=c,
            )
        finally:
            if shown is not None:
                self.remove_last()
        return np.asarray(rgba, dtype=np.uint8).reshape(size, size, 4)[..., :3].copy()

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            pb.disconnect(physicsClientId=self.client)


def orthographic_matrix(width_m: float, height_m: float, size: int) -> list[float]:
    """Column-major orthographic projection that TinyRenderer accepts.

    TinyRenderer draws nothing with the textbook matrix; with the depth row replaced by
    ``[0, 0, -1/20, 10]`` it renders, and sizes no longer depend on depth. The window is
    shifted by half a pixel so blocks come out with exact pixel sizes.
    """
    sx, sy = 2.0 / width_m, 2.0 / height_m
    half_pixel_x, half_pixel_y = 1.0 / size, 1.0 / size
    rows = [
        [sx, 0, 0, -half_pixel_x],
        [0, sy, 0, -half_pixel_y],
        [0, 0, -1.0 / 20, 10],
        [0, 0, 0, 1],
    ]
    return [rows[r][col] for col in range(4) for r in range(4)]
