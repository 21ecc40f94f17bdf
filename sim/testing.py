"""Small hand-made worlds written as real files, for tests and for users' first experiments."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from skills.maps import OccupancyMap, save_centerline, save_map


def box_world(directory: Path, size: tuple[float, float] = (10.0, 6.0), wall: float = 0.5, res: float = 0.05,
              start: tuple[float, float, float] = (2.0, 3.0, 0.0), lane: np.ndarray | None = None,
              extra: dict | None = None) -> Path:
    """A rectangular room, ``size`` metres of free floor inside ``wall``-thick walls, origin at the
    outer lower-left corner, so the free area is [wall, wall + w] x [wall, wall + h]."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    w, h = size
    cols, rows = int(round((w + 2 * wall) / res)), int(round((h + 2 * wall) / res))
    k = int(round(wall / res))
    occupied = np.ones((rows, cols), dtype=bool)
    occupied[k:rows - k, k:cols - k] = False
    save_map(OccupancyMap.from_grid(occupied, res), directory / "room.yaml")
    if lane is None:
        lane = np.array([[wall + 0.5, wall + h / 2], [wall + w - 0.5, wall + h / 2]])
    save_centerline(lane, directory / "lane.json")
    doc = {"map": "room.yaml", "lane": "lane.json", "start": {"x": start[0], "y": start[1], "yaw": start[2]}}
    doc.update(extra or {})
    path = directory / "world.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path
