"""The static picture a viewer draws the car over: map, centerline, and a world's lights and signs.

The service answers ``racetree/scene`` with what its tree's leaves load (a ``map`` and a
``centerline`` parameter, as PlanPath has), so a viewer on a laptop needs no copy of the car's files.
``racetree view --world FILE`` adds a world file's traffic lights, stop signs and goals (the
documented world format, docs/sim.md); a light's colour at a clock time follows from its
``red_s``/``green_s``/``amber_s``/``phase_s`` cycle (red, green, amber), so the viewer colours it
from the snapshot's time.
"""

from __future__ import annotations

import base64
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from skills.maps import FREE, OCCUPIED, MapError, load_centerline, load_map

#: the service's scene queryable (namespaced like every racetree key; not a profile channel: static,
#: asked for once, never remapped)
SCENE_KEY = "racetree/scene"

WORLD_AMBER_S = 3.0  # a world light's amber when its file gives none (docs/sim.md; sim.world.AMBER_S)


def map_picture(map_yaml: str | Path) -> dict[str, Any]:
    """A map_server map as a PNG (top row = largest y) with what it takes to place it."""
    occ = load_map(map_yaml)
    pixels = np.full(occ.grid.shape, 205, dtype=np.uint8)
    pixels[occ.grid == FREE] = 254
    pixels[occ.grid == OCCUPIED] = 120
    ok, png = cv2.imencode(".png", np.flipud(pixels))
    if not ok:
        raise MapError(f"{map_yaml}: cannot encode the map as PNG")
    rows, cols = occ.grid.shape
    return {"png": base64.b64encode(png.tobytes()).decode(), "resolution": occ.resolution,
            "origin": [float(v) for v in occ.origin], "width": cols, "height": rows, "source": str(map_yaml)}


def scene_from_files(map_yaml: str | Path | None = None, centerline: str | Path | None = None) -> dict[str, Any]:
    scene: dict[str, Any] = {}
    if map_yaml:
        scene["map"] = map_picture(map_yaml)
    if centerline:
        scene["centerline"] = np.round(load_centerline(centerline), 3).tolist()
    return scene


def scene_from_tree(root) -> dict[str, Any]:
    """The map and centerline the tree's leaves use (the first leaf that names each)."""
    map_yaml = centerline = None
    for node in root.iterate():
        p = getattr(node, "p", None)
        if p is None:
            continue
        map_yaml = map_yaml or getattr(p, "map", None)
        centerline = centerline or getattr(p, "centerline", None)
    try:
        return scene_from_files(map_yaml, centerline)
    except MapError as exc:
        return {"error": str(exc)}


def scene_from_world(world_yaml: str | Path) -> dict[str, Any]:
    """A world file's map, lane, lights, signs and goals (paths relative to the file)."""
    path = Path(world_yaml)
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise MapError(f"{path}: cannot read world file: {exc}") from exc
    if not isinstance(data, dict) or "map" not in data:
        raise MapError(f"{path}: a world file is a mapping with at least 'map'")
    scene = scene_from_files(path.parent / data["map"], path.parent / data["lane"] if data.get("lane") else None)
    scene["lights"] = [{"amber_s": WORLD_AMBER_S} | {k: float(light[k]) for k in
                                                      ("x", "y", "yaw", "red_s", "green_s", "amber_s", "phase_s") if k in light}
                       for light in data.get("traffic_lights") or []]
    scene["signs"] = [{"x": float(s["x"]), "y": float(s["y"]), "yaw": float(s.get("yaw", 0.0))}
                      for s in data.get("stop_signs") or []]
    scene["goals"] = [[float(x), float(y)] for x, y in data.get("goals") or []]
    return scene
