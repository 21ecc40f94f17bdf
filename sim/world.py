"""World files: the map, the lane, the start pose and everything that moves or signals in a run.

A world is a YAML file whose paths are relative to the file itself, so a world directory can be
moved or shipped as a unit. The loader checks every field and reports *all* problems it finds as
``FILE:LINE:COL: message`` (1-based), the way the service reports trees and profiles, so a user
fixes a hand-written world in one pass. (``sim`` may not import ``racetree``, hence the small copy of
the position helpers below.)
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path

import numpy as np
import yaml

from skills.maps import MapError, OccupancyMap, load_centerline, load_map

KNOWN_WORLDS = ("track", "city", "basement")  # basement needs ../shared/data (sim/worldgen.py)
MAPS_DIR = Path(__file__).resolve().parents[1] / "maps"


class WorldError(ValueError):
    """One or more problems in a world file; ``str()`` lists them one per line."""

    def __init__(self, problems: list[str]):
        self.problems = problems
        super().__init__("\n".join(problems))


# --- the things in a world ----------------------------------------------------------------------

AMBER_S = 3.0  # s of amber between green and red: a realistic amber for a car at these speeds


@dataclass(frozen=True)
class TrafficLight:
    """A light at (x, y) facing ``yaw`` (towards the cars it controls). Each cycle is red for
    ``red_s``, green for ``green_s``, then amber for ``amber_s``, as a real light goes."""

    x: float
    y: float
    yaw: float
    red_s: float
    green_s: float
    phase_s: float = 0.0
    amber_s: float = AMBER_S

    @property
    def cycle_s(self) -> float:
        return self.red_s + self.green_s + self.amber_s

    def state(self, t: float) -> str:
        """'red', 'green' or 'amber' at sim time ``t``."""
        p = (t + self.phase_s) % self.cycle_s
        return "red" if p < self.red_s else "green" if p < self.red_s + self.green_s else "amber"

    def is_red(self, t: float) -> bool:
        # state(t) == "red", without the strings: scoring asks every light at every physics step.
        return (t + self.phase_s) % self.cycle_s < self.red_s


@dataclass(frozen=True)
class StopSign:
    x: float
    y: float
    yaw: float  # the sign's face points this way, towards the cars that must stop


@dataclass(frozen=True)
class Pedestrian:
    """Walks ``path`` at ``speed`` in the first half of each period and back in the second half,
    waiting at the ends; so a crosswalk is busy part of the time, on a timetable fixed by the file."""

    path: np.ndarray  # (N, 2)
    speed: float
    period_s: float
    radius: float = 0.25
    phase_s: float = 0.0

    @cached_property
    def _segments(self) -> list[float]:
        return [float(v) for v in np.linalg.norm(np.diff(self.path, axis=0), axis=1)]

    @cached_property
    def _walk(self) -> tuple[list[tuple[float, float, float, float, float]], float]:
        """Each segment as Python floats (length, x0, y0, x1 - x0, y1 - y0), and the path's length.
        position runs at every physics step for every pedestrian: float arithmetic on these is
        numpy's on the path's rows, operation for operation, without its per-call overhead."""
        pts = [(float(x), float(y)) for x, y in self.path]
        seg = [(d, x0, y0, x1 - x0, y1 - y0) for d, (x0, y0), (x1, y1) in zip(self._segments, pts[:-1], pts[1:], strict=True)]
        return seg, sum(self._segments)

    @property
    def length(self) -> float:
        return sum(self._segments)

    def position(self, t: float) -> tuple[float, float]:
        half = self.period_s / 2.0
        p = (t + self.phase_s) % self.period_s
        seg, length = self._walk
        s = min(self.speed * p, length) if p < half else max(length - self.speed * (p - half), 0.0)
        last = len(seg) - 1
        for i, (d, x0, y0, dx, dy) in enumerate(seg):
            if s <= d or i == last:
                f = min(s, d) / d if d > 0 else 0.0
                return x0 + dx * f, y0 + dy * f
            s -= d
        return float(self.path[-1][0]), float(self.path[-1][1])


@dataclass(frozen=True)
class Marking:
    """Text painted on the floor (lane numbers), ``size`` metres tall, upright when read facing yaw."""

    text: str
    x: float
    y: float
    yaw: float
    size: float = 0.6


@dataclass(frozen=True)
class Crosswalk:
    """White stripes centred at (x, y); pedestrians cross along ``yaw``; ``length`` along that
    direction, ``width`` along the road."""

    x: float
    y: float
    yaw: float
    length: float
    width: float = 1.0


@dataclass
class World:
    path: Path
    map: OccupancyMap
    lane: np.ndarray  # (N, 2) centerline (city) or the start lane's centre (track)
    start: tuple[float, float, float]
    traffic_lights: list[TrafficLight] = field(default_factory=list)
    stop_signs: list[StopSign] = field(default_factory=list)
    pedestrians: list[Pedestrian] = field(default_factory=list)
    lane_lines: list[np.ndarray] = field(default_factory=list)  # track: every painted line
    markings: list[Marking] = field(default_factory=list)
    crosswalks: list[Crosswalk] = field(default_factory=list)
    goals: list[tuple[float, float]] = field(default_factory=list)  # default mission, if any
    floor_bgr: tuple[int, int, int] = (110, 110, 110)
    line_bgr: tuple[int, int, int] = (255, 255, 255)
    line_width: float = 0.05
    wall_height: float = 2.0  # metres; what the camera draws blocking cells as
    map_file: Path | None = None  # the map_server YAML and the lane JSON the world names (absolute),
    lane_file: Path | None = None  # which `racetree sim` binds to a tree's `map` and `centerline` arguments

    @property
    def kind(self) -> str:
        """``track`` scores breaches of any lane line; ``city`` scores crossing the centerline."""
        return "track" if self.lane_lines else "city"

    @property
    def name(self) -> str:
        return self.path.parent.name if self.path.name == "world.yaml" else self.path.stem


def vary_traffic(world: World, seed: int) -> World:
    """The world with each light's and pedestrian's phase shifted by a seeded random offset.

    So the seeds of a campaign meet the lights and pedestrians at different points of their cycles
    instead of replaying one timetable. Seed 0 is the world as written (the demo, the tests that
    depend on a known timetable). Its own generator, so the run's other random draws are unchanged.
    """
    if seed == 0:
        return world
    rng = np.random.default_rng([seed, 0x7AFF1C])
    lights = [replace(lt, phase_s=round(lt.phase_s + float(rng.uniform(0.0, lt.cycle_s)), 3))
              for lt in world.traffic_lights]
    peds = [replace(p, phase_s=round(p.phase_s + float(rng.uniform(0.0, p.period_s)), 3)) for p in world.pedestrians]
    return replace(world, traffic_lights=lights, pedestrians=peds)


# --- loading ------------------------------------------------------------------------------------

def resolve_world(spec: str | Path) -> Path:
    """``track``/``city``/``basement`` name a shipped world; anything else is a path to a world YAML."""
    if str(spec) in KNOWN_WORLDS:
        return MAPS_DIR / str(spec) / "world.yaml"
    return Path(spec)


class _Checker:
    """Collects problems with positions while converting composed YAML nodes to values."""

    def __init__(self, file: str):
        self.file = file
        self.problems: list[str] = []

    def at(self, node: yaml.Node | None, message: str) -> None:
        line, col = (node.start_mark.line + 1, node.start_mark.column + 1) if node is not None else (1, 1)
        self.problems.append(f"{self.file}:{line}:{col}: {message}")

    def mapping(self, node: yaml.Node, what: str, required: tuple[str, ...], optional: tuple[str, ...]):
        if not isinstance(node, yaml.MappingNode):
            self.at(node, f"{what} must be a mapping")
            return None
        out: dict[str, yaml.Node] = {}
        for k, v in node.value:
            key = k.value if isinstance(k, yaml.ScalarNode) else None
            if key in out:
                self.at(k, f"duplicate key '{key}' in {what}")
            elif key not in required + optional:
                allowed = ", ".join(required + optional)
                self.at(k, f"unknown key '{key}' in {what} (allowed: {allowed})")
            else:
                out[key] = v
        missing = [k for k in required if k not in out]
        if missing:
            self.at(node, f"{what} is missing {', '.join(repr(m) for m in missing)}")
            return None
        return out

    def number(self, node: yaml.Node, what: str, positive: bool = False, nonneg: bool = False) -> float | None:
        value = None
        if isinstance(node, yaml.ScalarNode) and node.tag in ("tag:yaml.org,2002:int", "tag:yaml.org,2002:float"):
            try:
                value = float(yaml.safe_load(node.value))
            except (ValueError, TypeError, yaml.YAMLError):
                value = None
        if value is None or not math.isfinite(value):
            self.at(node, f"{what} must be a finite number, got {getattr(node, 'value', '?')!r}")
            return None
        if positive and value <= 0:
            self.at(node, f"{what} must be > 0, got {value:g}")
            return None
        if nonneg and value < 0:
            self.at(node, f"{what} must be >= 0, got {value:g}")
            return None
        return value

    def string(self, node: yaml.Node, what: str) -> str | None:
        if not isinstance(node, yaml.ScalarNode) or not node.value:
            self.at(node, f"{what} must be a non-empty string")
            return None
        return str(node.value)

    def seq(self, node: yaml.Node, what: str) -> list[yaml.Node] | None:
        if not isinstance(node, yaml.SequenceNode):
            self.at(node, f"{what} must be a list")
            return None
        return list(node.value)

    def point(self, node: yaml.Node, what: str) -> tuple[float, float] | None:
        items = self.seq(node, what)
        if items is None:
            return None
        if len(items) != 2:
            self.at(node, f"{what} must be [x, y], got {len(items)} values")
            return None
        x, y = self.number(items[0], f"{what} x"), self.number(items[1], f"{what} y")
        return None if x is None or y is None else (x, y)

    def points(self, node: yaml.Node, what: str, min_len: int) -> np.ndarray | None:
        items = self.seq(node, what)
        if items is None:
            return None
        pts = [self.point(n, f"{what}[{i}]") for i, n in enumerate(items)]
        if any(p is None for p in pts):
            return None
        if len(pts) < min_len:
            self.at(node, f"{what} needs at least {min_len} points, got {len(pts)}")
            return None
        return np.array(pts, dtype=float)

    def pose(self, node: yaml.Node, what: str, extra_required=(), extra_optional=()):
        m = self.mapping(node, what, ("x", "y", "yaw") + tuple(extra_required), tuple(extra_optional))
        if m is None:
            return None
        vals = {k: self.number(v, f"{what} {k}") for k, v in m.items() if k in ("x", "y", "yaw")}
        return None if any(v is None for v in vals.values()) else (vals, m)

    def file_ref(self, node: yaml.Node, base: Path, what: str) -> Path | None:
        name = self.string(node, what)
        if name is None:
            return None
        path = (base / name).resolve()
        if not path.is_file():
            self.at(node, f"{what} file not found: {path}")
            return None
        return path


_TOP_REQUIRED = ("map", "lane", "start")
_TOP_OPTIONAL = ("traffic_lights", "stop_signs", "pedestrians", "lane_lines", "markings", "crosswalks",
                 "goals", "surface")


def load_world(path: str | Path) -> World:
    """Load and validate a world YAML; raises :class:`WorldError` listing every problem."""
    path = Path(path)
    file = str(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise WorldError([f"{file}:1:1: cannot read world file: {exc.strerror or exc}"]) from None
    try:
        root = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        line, col = (mark.line + 1, mark.column + 1) if mark else (1, 1)
        raise WorldError([f"{file}:{line}:{col}: YAML syntax error: {exc.problem or exc.context}"]) from None
    except yaml.YAMLError as exc:
        raise WorldError([f"{file}:1:1: YAML error: {exc}"]) from None
    c = _Checker(file)
    if root is None:
        raise WorldError([f"{file}:1:1: empty world file (needs map, lane, start)"])
    top = c.mapping(root, "a world", _TOP_REQUIRED, _TOP_OPTIONAL)
    if top is None:
        raise WorldError(c.problems)
    base = path.parent

    occ_map = None
    map_path = c.file_ref(top["map"], base, "map")
    if map_path is not None:
        try:
            occ_map = load_map(map_path)
        except MapError as exc:
            c.at(top["map"], f"cannot load map: {exc}")

    lane = None
    lane_path = c.file_ref(top["lane"], base, "lane")
    if lane_path is not None:
        try:
            lane = load_centerline(lane_path)
        except MapError as exc:
            c.at(top["lane"], f"cannot load lane: {exc}")

    start = None
    got = c.pose(top["start"], "start")
    if got is not None:
        start = (got[0]["x"], got[0]["y"], got[0]["yaw"])

    lights: list[TrafficLight] = []
    for i, n in enumerate(c.seq(top["traffic_lights"], "traffic_lights") or [] if "traffic_lights" in top else []):
        got = c.pose(n, f"traffic_lights[{i}]", ("red_s", "green_s"), ("phase_s", "amber_s"))
        if got is None:
            continue
        vals, m = got
        red = c.number(m["red_s"], "red_s", nonneg=True)
        green = c.number(m["green_s"], "green_s", nonneg=True)
        phase = c.number(m["phase_s"], "phase_s") if "phase_s" in m else 0.0
        amber = c.number(m["amber_s"], "amber_s", nonneg=True) if "amber_s" in m else AMBER_S
        if None not in (red, green, amber) and red + green + amber <= 0:
            c.at(n, f"traffic_lights[{i}]: red_s + green_s + amber_s must be > 0")
        elif None not in (red, green, phase, amber):
            lights.append(TrafficLight(vals["x"], vals["y"], vals["yaw"], red, green, phase, amber))

    signs: list[StopSign] = []
    for i, n in enumerate(c.seq(top["stop_signs"], "stop_signs") or [] if "stop_signs" in top else []):
        got = c.pose(n, f"stop_signs[{i}]")
        if got is not None:
            signs.append(StopSign(got[0]["x"], got[0]["y"], got[0]["yaw"]))

    peds: list[Pedestrian] = []
    for i, n in enumerate(c.seq(top["pedestrians"], "pedestrians") or [] if "pedestrians" in top else []):
        m = c.mapping(n, f"pedestrians[{i}]", ("path", "speed", "period_s"), ("radius", "phase_s"))
        if m is None:
            continue
        pts = c.points(m["path"], f"pedestrians[{i}] path", 2)
        speed = c.number(m["speed"], "speed", positive=True)
        period = c.number(m["period_s"], "period_s", positive=True)
        radius = c.number(m["radius"], "radius", positive=True) if "radius" in m else 0.25
        phase = c.number(m["phase_s"], "phase_s") if "phase_s" in m else 0.0
        if None in (speed, period, radius, phase) or pts is None:
            continue
        ped = Pedestrian(pts, speed, period, radius, phase)
        if ped.length / speed > period / 2 + 1e-9:
            c.at(m["period_s"], f"period_s {period:g} is too short: walking the path ({ped.length:.2f} m at "
                                f"{speed:g} m/s) and back takes {2 * ped.length / speed:.2f} s")
            continue
        peds.append(ped)

    lines: list[np.ndarray] = []
    if "lane_lines" in top:
        lines_path = c.file_ref(top["lane_lines"], base, "lane_lines")
        if lines_path is not None:
            try:
                lines = _load_lane_lines(lines_path)
            except MapError as exc:
                c.at(top["lane_lines"], str(exc))

    markings: list[Marking] = []
    for i, n in enumerate(c.seq(top["markings"], "markings") or [] if "markings" in top else []):
        got = c.pose(n, f"markings[{i}]", ("text",), ("size",))
        if got is None:
            continue
        vals, m = got
        text = c.string(m["text"], "text")
        size = c.number(m["size"], "size", positive=True) if "size" in m else 0.6
        if text is not None and size is not None:
            markings.append(Marking(text, vals["x"], vals["y"], vals["yaw"], size))

    crosswalks: list[Crosswalk] = []
    for i, n in enumerate(c.seq(top["crosswalks"], "crosswalks") or [] if "crosswalks" in top else []):
        got = c.pose(n, f"crosswalks[{i}]", ("length",), ("width",))
        if got is None:
            continue
        vals, m = got
        length = c.number(m["length"], "length", positive=True)
        width = c.number(m["width"], "width", positive=True) if "width" in m else 1.0
        if length is not None and width is not None:
            crosswalks.append(Crosswalk(vals["x"], vals["y"], vals["yaw"], length, width))

    goals: list[tuple[float, float]] = []
    if "goals" in top:
        pts = c.points(top["goals"], "goals", 1)
        if pts is not None:
            goals = [(float(x), float(y)) for x, y in pts]

    surface = {}
    if "surface" in top:
        m = c.mapping(top["surface"], "surface", (), ("floor_bgr", "line_bgr", "line_width", "wall_height"))
        for key in ("floor_bgr", "line_bgr"):
            if m and key in m:
                items = c.seq(m[key], key)
                vals = [c.number(v, key) for v in items or []]
                if len(vals) != 3 or any(v is None or not 0 <= v <= 255 for v in vals):
                    c.at(m[key], f"{key} must be [b, g, r] with values 0-255")
                else:
                    surface[key] = tuple(int(v) for v in vals)
        for key in ("line_width", "wall_height"):
            if m and key in m:
                w = c.number(m[key], key, positive=True)
                if w is not None:
                    surface[key] = w

    if occ_map is not None:
        _check_inside(c, occ_map, top, start, "start")
    if c.problems:
        raise WorldError(c.problems)
    return World(path, occ_map, lane, start, lights, signs, peds, lines, markings, crosswalks, goals, **surface,
                 map_file=map_path, lane_file=lane_path)


def _check_inside(c: _Checker, occ_map: OccupancyMap, top: dict, start, what: str) -> None:
    if start is not None and not occ_map.is_free_world(start[0], start[1]):
        c.at(top["start"], f"start ({start[0]:g}, {start[1]:g}) is not on a free cell of the map")


def _load_lane_lines(path: Path) -> list[np.ndarray]:
    """``{"lines": [{"points": [{"x":..,"y":..}, ...]}, ...]}``: each line a LineTrajectory."""
    try:
        data = json.loads(path.read_text())
        lines = [np.array([[float(p["x"]), float(p["y"])] for p in line["points"]]) for line in data["lines"]]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise MapError(f"{path}: not a lane-lines JSON {{\"lines\": [{{\"points\": [...]}}]}}: {exc}") from exc
    if not lines or any(len(v) < 2 or not np.isfinite(v).all() for v in lines):
        raise MapError(f"{path}: every lane line needs at least 2 finite points")
    return lines


def save_lane_lines(lines: list[np.ndarray], path: Path) -> None:
    path.write_text(json.dumps({"lines": [{"points": [{"x": round(float(x), 3), "y": round(float(y), 3)}
                                                      for x, y in line]} for line in lines]}))
