"""Occupancy maps in the ROS map_server format, and the LineTrajectory centerline format.

The grid is kept in ROS ``OccupancyGrid`` order: row 0 is the *bottom* row of the image, so that
``row`` grows with the map's local y and ``col`` with its local x. Every consumer (planner, ray
caster, simulator, scorer) then shares one cell convention, and the map's ``origin`` (the pose of
the lower-left corner of cell (0, 0), yaw included) is the only transform between cells and metres.

Loading and saving touch files; everything else here is pure array work, so the skills that use a
map can be tested on a grid built in memory (:meth:`OccupancyMap.from_grid`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import yaml
from scipy import ndimage

FREE = 0
OCCUPIED = 100
UNKNOWN = -1


class MapError(ValueError):
    """A map or centerline file that cannot be used; the message names the file and the problem."""


@dataclass(frozen=True)
class OccupancyMap:
    """An occupancy grid (int8: 0 free, 100 occupied, -1 unknown) placed in the world."""

    grid: np.ndarray
    resolution: float
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    source: str = "<memory>"
    _cos_sin: tuple[float, float] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.grid.ndim != 2 or self.grid.dtype != np.int8:
            raise MapError(f"{self.source}: grid must be a 2-D int8 array, got {self.grid.dtype} {self.grid.shape}")
        if not (self.resolution > 0 and math.isfinite(self.resolution)):
            raise MapError(f"{self.source}: resolution must be a positive number, got {self.resolution}")
        yaw = self.origin[2]
        object.__setattr__(self, "_cos_sin", (math.cos(yaw), math.sin(yaw)))

    @classmethod
    def from_grid(
        cls,
        occupied: np.ndarray,
        resolution: float,
        origin: tuple[float, float, float] = (0.0, 0.0, 0.0),
        source: str = "<memory>",
    ) -> OccupancyMap:
        """A map from a boolean ``occupied[row, col]`` array (row 0 at the bottom)."""
        grid = np.where(np.asarray(occupied, dtype=bool), OCCUPIED, FREE).astype(np.int8)
        return cls(grid, float(resolution), tuple(float(v) for v in origin), source)

    @property
    def shape(self) -> tuple[int, int]:
        return self.grid.shape  # (rows, cols)

    @property
    def occupied(self) -> np.ndarray:
        """Cells that block: occupied *or unknown*, since a car must not plan through the unseen."""
        return self.grid != FREE

    @property
    def free(self) -> np.ndarray:
        return self.grid == FREE

    # --- transforms -------------------------------------------------------------------------
    def world_to_cell(self, x, y):
        """Metres in the map frame -> (row, col) as integer arrays (or ints for scalars).

        Cells outside the grid are returned as they are; use :meth:`in_bounds` to check.
        """
        lx, ly = self._to_local(np.asarray(x, dtype=float), np.asarray(y, dtype=float))
        col = np.floor(lx / self.resolution).astype(np.int64)
        row = np.floor(ly / self.resolution).astype(np.int64)
        if col.ndim == 0:
            return int(row), int(col)
        return row, col

    def cell_to_world(self, row, col):
        """(row, col) -> metres at the cell's centre."""
        lx = (np.asarray(col, dtype=float) + 0.5) * self.resolution
        ly = (np.asarray(row, dtype=float) + 0.5) * self.resolution
        c, s = self._cos_sin
        x = self.origin[0] + c * lx - s * ly
        y = self.origin[1] + s * lx + c * ly
        if x.ndim == 0:
            return float(x), float(y)
        return x, y

    def world_to_local(self, x, y):
        """Metres in the map frame -> metres along the grid's columns and rows (float)."""
        return self._to_local(np.asarray(x, dtype=float), np.asarray(y, dtype=float))

    def _to_local(self, x: np.ndarray, y: np.ndarray):
        c, s = self._cos_sin
        dx = x - self.origin[0]
        dy = y - self.origin[1]
        return c * dx + s * dy, -s * dx + c * dy

    def in_bounds(self, row, col):
        rows, cols = self.grid.shape
        return (np.asarray(row) >= 0) & (np.asarray(row) < rows) & (np.asarray(col) >= 0) & (np.asarray(col) < cols)

    def lookup(self, cells: np.ndarray, x, y) -> np.ndarray:
        """``cells[row, col]`` (a boolean grid of this map's shape) at map-frame points; False
        outside the grid."""
        row, col = self.world_to_cell(np.atleast_1d(np.asarray(x, dtype=float)), np.atleast_1d(np.asarray(y, dtype=float)))
        inside = self.in_bounds(row, col)
        out = np.zeros(row.shape, dtype=bool)
        out[inside] = cells[row[inside], col[inside]]
        return out

    def is_free_world(self, x: float, y: float) -> bool:
        row, col = self.world_to_cell(x, y)
        return bool(self.in_bounds(row, col)) and bool(self.grid[row, col] == FREE)

    # --- derived grids ----------------------------------------------------------------------
    def clearance(self) -> np.ndarray:
        """Distance in metres from each cell centre to the nearest blocking cell (0 inside one)."""
        return ndimage.distance_transform_edt(~self.occupied) * self.resolution

    def inflated_free(self, radius_m: float) -> np.ndarray:
        """Free cells whose centre is more than ``radius_m`` from any blocking cell.

        This is the configuration space of a disc-shaped car: plan on it and the car's body stays
        clear. Uses an exact Euclidean distance transform rather than a square max-pool, which
        would inflate diagonals by up to 41 %.
        """
        if radius_m <= 0:
            return self.free.copy()
        return self.clearance() > radius_m

    def bounds_world(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the grid's corners in the map frame."""
        rows, cols = self.grid.shape
        corners_local = np.array([[0, 0], [cols, 0], [0, rows], [cols, rows]], dtype=float) * self.resolution
        c, s = self._cos_sin
        xs = self.origin[0] + c * corners_local[:, 0] - s * corners_local[:, 1]
        ys = self.origin[1] + s * corners_local[:, 0] + c * corners_local[:, 1]
        return float(xs.min()), float(ys.min()), float(xs.max()), float(ys.max())


def load_map(yaml_path: str | Path) -> OccupancyMap:
    """Load a map_server map (YAML + PGM/PNG), trinary mode, with ``negate`` and thresholds."""
    yaml_path = Path(yaml_path)
    try:
        meta = yaml.safe_load(yaml_path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise MapError(f"{yaml_path}: cannot read map YAML: {exc}") from exc
    if not isinstance(meta, dict):
        raise MapError(f"{yaml_path}: a map YAML must be a mapping with image, resolution, origin")
    for key in ("image", "resolution", "origin"):
        if key not in meta:
            raise MapError(f"{yaml_path}: missing '{key}'")
    mode = meta.get("mode", "trinary")
    if mode not in ("trinary", "scale"):
        raise MapError(f"{yaml_path}: mode '{mode}' is not supported (trinary or scale)")
    origin = meta["origin"]
    if not (isinstance(origin, list) and len(origin) == 3 and all(isinstance(v, int | float) for v in origin)):
        raise MapError(f"{yaml_path}: origin must be [x, y, yaw], got {origin!r}")
    image_path = (yaml_path.parent / str(meta["image"])).resolve()
    pixels = cv2.imread(str(image_path), cv2.IMREAD_UNCHANGED)
    if pixels is None:
        raise MapError(f"{yaml_path}: cannot read map image {image_path}")
    if pixels.ndim == 3:  # colour or grey+alpha: map_server averages the colour channels
        pixels = pixels[..., :3].mean(axis=2) if pixels.shape[2] >= 3 else pixels[..., 0]
    pixels = pixels.astype(np.float64)
    if pixels.max() > 255:  # 16-bit images
        pixels = pixels / 257.0
    occ = pixels / 255.0 if meta.get("negate", 0) else (255.0 - pixels) / 255.0
    occ_t = float(meta.get("occupied_thresh", 0.65))
    free_t = float(meta.get("free_thresh", 0.196))
    grid = np.full(occ.shape, UNKNOWN, dtype=np.int8)
    grid[occ > occ_t] = OCCUPIED
    grid[occ < free_t] = FREE
    return OccupancyMap(np.ascontiguousarray(np.flipud(grid)), float(meta["resolution"]),
                        tuple(float(v) for v in origin), str(yaml_path))


def save_map(occ_map: OccupancyMap, yaml_path: str | Path, image_name: str | None = None) -> Path:
    """Write a map as map_server YAML + PNG (0 occupied, 254 free, 205 unknown)."""
    yaml_path = Path(yaml_path)
    image_name = image_name or yaml_path.with_suffix(".png").name
    pixels = np.full(occ_map.grid.shape, 205, dtype=np.uint8)
    pixels[occ_map.grid == FREE] = 254
    pixels[occ_map.grid == OCCUPIED] = 0
    if not cv2.imwrite(str(yaml_path.parent / image_name), np.flipud(pixels)):
        raise MapError(f"{yaml_path}: cannot write map image {image_name}")
    meta = {
        "image": image_name,
        "resolution": occ_map.resolution,
        "origin": [float(v) for v in occ_map.origin],
        "negate": 0,
        "occupied_thresh": 0.65,
        "free_thresh": 0.196,
    }
    yaml_path.write_text(yaml.safe_dump(meta, sort_keys=False))
    return yaml_path


def load_centerline(path: str | Path) -> np.ndarray:
    """Load a LineTrajectory JSON (``{"points": [{"x":..,"y":..}, ...]}``) as an (N, 2) array."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
        points = np.array([[float(p["x"]), float(p["y"])] for p in data["points"]], dtype=float)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise MapError(f"{path}: not a LineTrajectory JSON with points [{{x, y}}, ...]: {exc}") from exc
    if len(points) < 2 or not np.isfinite(points).all():
        raise MapError(f"{path}: a centerline needs at least 2 finite points, got {len(points)}")
    return points


def save_centerline(points: np.ndarray, path: str | Path) -> Path:
    path = Path(path)
    path.write_text(json.dumps({"points": [{"x": float(x), "y": float(y)} for x, y in points]}))
    return path
