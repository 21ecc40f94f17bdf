"""Labelled camera frames of traffic lights and stop signs, for the perception tests and bench.

Each frame is the simulator's own camera (floor through the course homography, sprites, walls,
exposure, noise) looking at one target object a known distance and bearing ahead, or at none, with
distractors around (a sign when looking for lights, a lamp when looking for signs, pedestrians,
objects seen from behind). The room's floor can be the track's red, which a colour threshold
confuses with a red lamp.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim.camera import Billboard, Camera, CameraParams
from sim.testing import box_world
from sim.world import load_world
from skills.raycast import RayCaster

ROOM = (20.0, 12.0)  # free floor, metres
WALL = 0.5
TRACK_FLOOR_BGR = (45, 50, 175)  # the track world's red surface (maps/track/world.yaml)
#: Exposure and noise harsher than the simulator's default camera (gain, offset, noise, blur).
HARSH = CameraParams(noise_std=5.0, gain_std=0.12, bias_std=8.0, blur_sigma=0.8)
#: Half the horizontal field of view kept clear of the frame edge for a target, rad.
MAX_BEARING = math.radians(38.0)


@dataclass(frozen=True)
class Scene:
    """One frame: ``target`` is the billboard kind looked at (None: nothing of interest),
    ``ground`` its base in the car frame (x forward, y left; None without a target)."""

    image: np.ndarray
    target: str | None
    ground: tuple[float, float] | None
    pose: tuple[float, float, float]
    others: tuple[str, ...] = ()


class SceneMaker:
    """A room and a camera to render scenes in; ``floor_bgr`` None is the simulator's grey."""

    def __init__(self, directory: Path, params: CameraParams | None = None,
                 floor_bgr: tuple[int, int, int] | None = None, seed: int = 0):
        extra = None
        if floor_bgr is not None:
            extra = {"surface": {"floor_bgr": list(floor_bgr), "line_bgr": [245, 245, 245]}}
        start = (WALL + 1.0, WALL + ROOM[1] / 2, 0.0)
        world = load_world(box_world(Path(directory), size=ROOM, wall=WALL, start=start, extra=extra))
        self.camera = Camera(world, params or CameraParams(), caster=RayCaster(world.map, 30.0), seed=seed)

    def scene(self, rng: np.random.Generator, target: str | None, distance: float,
              others: tuple[str, ...] = ()) -> Scene:
        """``target`` ``distance`` m away (base to base_link) at a random bearing and facing the car
        to within 30 degrees; each of ``others`` (kinds; a ``_back`` suffix turns it away) placed
        at random elsewhere in view."""
        for _ in range(1000):
            yaw = rng.uniform(-math.pi, math.pi)
            bearing = rng.uniform(-MAX_BEARING, MAX_BEARING)
            ox, oy = self._inside(rng, margin=1.0)
            x, y = ox - distance * math.cos(yaw + bearing), oy - distance * math.sin(yaw + bearing)
            if self._is_inside(x, y, margin=0.6):
                break
        else:  # pragma: no cover - the room is far larger than any distance asked for
            raise RuntimeError("no pose found")
        boards = []
        if target is not None:
            boards.append(Billboard(target, ox, oy, math.atan2(y - oy, x - ox) + rng.uniform(-0.5, 0.5)))
        for kind in others:
            d = rng.uniform(1.0, 8.0)
            b = yaw + rng.uniform(-MAX_BEARING, MAX_BEARING)
            px, py = x + d * math.cos(b), y + d * math.sin(b)
            face = math.atan2(y - py, x - px) + (math.pi if kind.endswith("_back") else 0.0)
            boards.append(Billboard(kind.removesuffix("_back"), px, py, face + rng.uniform(-0.4, 0.4)))
        ground = None
        if target is not None:
            c, s = math.cos(yaw), math.sin(yaw)
            ground = (c * (ox - x) + s * (oy - y), -s * (ox - x) + c * (oy - y))
        image = self.camera.render(x, y, yaw, boards, rng=rng)
        return Scene(image, target, ground, (x, y, yaw), tuple(others))

    def _inside(self, rng: np.random.Generator, margin: float) -> tuple[float, float]:
        return (rng.uniform(WALL + margin, WALL + ROOM[0] - margin),
                rng.uniform(WALL + margin, WALL + ROOM[1] - margin))

    @staticmethod
    def _is_inside(x: float, y: float, margin: float) -> bool:
        return WALL + margin <= x <= WALL + ROOM[0] - margin and WALL + margin <= y <= WALL + ROOM[1] - margin
