"""Traffic lights: the lit lamp in a camera frame, a per-frame hysteresis, and the map gate.

The original team thresholded HSV red in a band of the image and counted pixels. On the course
that fires on the red track, on red clothing and on a stop sign as readily as on the lamp. A lit
lamp is more than a colour, and each test below removes one kind of impostor:

1. *Colour*: lamp-hued pixels (red wraps through hue 0; green) that are saturated and not dark,
   in the band of rows where lights appear. Over-exposed lamp centres are white, so they are not
   in the mask; the blob's outer contour still encloses them.
2. *Shape*: one blob, small (a lamp, not the floor), about as wide as tall, and filled once its
   white centre is counted, as a disc is and a stripe of tape or a lettered banner is not.
3. *Lit*: its bright pixels come near saturation (``lit_v``; less for a lamp of a few pixels,
   which the optics' blur dims) and nothing around is brighter. A stop sign's red is paint,
   darker than the lamp behind a lens and than the sign's own white border; so is red clothing.
4. *Housing*: the ring just outside the lamp is dark, as a light's black housing is, and the
   blob's own edge meets dark pixels, not a light rim. This is the test the red floor, the
   banners on the track walls and a sign on its white board fail.

The amber and green lamps are found the same way with their hue bands, and :func:`read_light`
reports the strongest of the three. :class:`LightState` makes one odd frame irrelevant, and the map gate
(:func:`light_ahead`) makes a detection count only where a mapped light can be. Per camera frame,
a behaviour does::

    reading = read_light(frame)                                   # red / amber / green / none, score, box
    if light_ahead((x, y, yaw), speed, lights, fov) is None:      # no mapped light to stand for
        reading = LightReading(NONE, 0.0, None)
    state = tracker.update(reading.state)                         # tracker = LightState(frames=3)

with ``lights`` from :func:`load_traffic_map` (or ``MappedLight(l.x, l.y, l.yaw)`` for a world's
lights) and ``fov = horizontal_fov(focal_px, width_px)`` of the camera.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numba import njit

from skills import quantiles
from skills.colour import Band, Box, FrameColours, check_bgr
from skills.maps import MapError

RED, AMBER, GREEN, NONE = "red", "amber", "green", "none"
STATES = (RED, AMBER, GREEN, NONE)


@dataclass(frozen=True)
class LightParams:
    """Thresholds of :func:`read_light`; the defaults work on the course photos and the simulator."""

    band: tuple[float, float] = (0.0, 0.7)  # rows searched, as fractions of the image height
    red_hue: tuple[int, int] = (165, 10)  # OpenCV hue (0-179); lo > hi wraps through 0
    amber_hue: tuple[int, int] = (14, 32)
    amber_lit_v: int = 200  # lit_v of an amber lamp: brighter than amber paint (a sign on the course's track
    # walls, 9 px in a dark box, reaches 181)
    green_hue: tuple[int, int] = (40, 95)
    s_min: int = 90  # a lamp's coloured rim is saturated ...
    v_min: int = 120  # ... and not dark (the glow a lamp throws on its housing is dimmer)
    min_px: int = 3  # lamp diameter range, pixels (a 9 cm lamp is 3 px at 8 m on the course camera)
    max_px_frac: float = 0.16  # ... up to this fraction of the image height
    aspect: tuple[float, float] = (0.55, 1.8)  # box width / height
    fill_min: float = 0.45  # lamp pixels (coloured or white-hot) over the box; a disc fills 0.79, one of
    # 5 px as little as 0.5
    core_v: int = 200  # a white-hot centre pixel counts as lamp
    lit_v: int = 175  # the 90th percentile of the coloured pixels' value reaches this ...
    brightest: float = 0.88  # ... and this fraction of the brightest pixel around the lamp
    small_px: int = 6  # a lamp this small (a light 6 m off or more) is dimmed by the optics' blur ...
    small_lit_v: int = 165  # ... so its coloured pixels need only reach this
    ring: float = 0.25  # housing ring width, as a fraction of the lamp's size (>= 1 px)
    dark_v: int = 120  # housing pixels are darker than this
    housing_min: float = 0.55  # fraction of the ring that must be dark
    rim_v: float = 0.6  # an edge pixel is pale at this fraction of the blob's brightness ...
    rim_s: float = 0.75  # ... and of its saturation; a lamp's edge has up to 0.17 of them pale,
    rim_max: float = 0.3  # a far sign's (its white border blurred in) 0.43 and more
    saturated_v: int = 235  # a lamp's inside at this value is saturated: its edge cannot be brighter
    min_score: float = 0.45


@dataclass(frozen=True)
class LightReading:
    """One frame's verdict: ``state`` in (red, amber, green, none), ``score`` in [0, 1] (0 with none), and
    the lamp's box in image pixels (None with none)."""

    state: str
    score: float
    box: Box | None


def light_bands(params: LightParams | None = None) -> tuple[Band, Band, Band]:
    """The red, amber and green lamp colours :func:`read_light` masks (for a shared ColourTable)."""
    p = params or LightParams()
    return Band(p.red_hue, p.s_min, p.v_min), Band(p.amber_hue, p.s_min, p.v_min), Band(p.green_hue, p.s_min, p.v_min)


_DEFAULTS = LightParams()
_DEFAULT_BANDS = light_bands(_DEFAULTS)


def read_light(image_bgr: np.ndarray, params: LightParams | None = None,
               colours: FrameColours | None = None) -> LightReading:
    """The lit lamp in a BGR frame: red, green or none, with a score and the lamp's box.

    ``colours``: the frame's shared colour work (a FrameColours of this very image), when other
    detectors read the frame too; the verdict is the same with or without it.
    Raises ValueError for anything that is not an HxWx3 uint8 image of at least 16 px a side."""
    p = params or _DEFAULTS  # (frozen: the defaults' one instance, and its bands, made once)
    img = check_bgr(image_bgr, "read_light")
    if colours is None:
        colours = FrameColours(img)
    h = img.shape[0]
    r0, r1 = int(p.band[0] * h), max(int(p.band[1] * h), int(p.band[0] * h) + 1)
    max_px = max(p.min_px, int(p.max_px_frac * h))
    best = LightReading(NONE, 0.0, None)
    bands = _DEFAULT_BANDS if p is _DEFAULTS else light_bands(p)
    for (state, lit_v), band in zip(((RED, p.lit_v), (AMBER, p.amber_lit_v), (GREEN, p.lit_v)), bands, strict=True):
        boxed = colours.box_mask(band, r0, r1)
        if boxed is None:  # no pixel of the band in the rows: no blob
            continue
        mask, extent = boxed  # (the band's pixels over their box in the rows: all a lamp's tests read of it)
        found = _best_lamp(mask, extent, lambda y0, y1: colours.hsv_rows(r0 + y0, r0 + y1)[r0:r1], max_px, p, lit_v)
        if found is not None and found[0] > best.score:
            score, (x0, y0, x1, y1) = found
            best = LightReading(state, score, Box(x0, y0 + r0, x1, y1 + r0))
    return best


def warm() -> None:
    """Load (or compile) the judging kernels for the arrays read_light gives them (a mask that is
    a view of the colour pass's bits or a box of its own, the V channel of an HSV image), so that
    the first lamp a camera leaf judges does not pay for it in a tick."""
    hsv = np.zeros((8, 8, 3), np.uint8)
    box = np.ones((4, 4), np.uint8)
    for mask in (box, np.ones((8, 8), np.uint8)[2:6, 2:6]):
        _lamp_pixels(mask, 2, 2, hsv[..., 2], 3, 3, 5, 5, 2, 2, 6, 6, 200, 120)
    edge = _blob_pixels(box, hsv[1:5, 1:5])[0]
    _hot_sums(hsv[..., 2][2:5, 2:6])
    _pale_edge(edge, hsv[1:5, 1:5], 1.0, 1.0)


def find_red_light(image_bgr: np.ndarray, params: LightParams | None = None) -> Box | None:
    """The box of a lit red lamp in the frame, or None (also when the light shows green)."""
    reading = read_light(image_bgr, params)
    return reading.box if reading.state == RED else None


def _best_lamp(mask: np.ndarray, extent: tuple[int, int, int, int], hsv_of: Callable[[int, int], np.ndarray],
               max_px: int, p: LightParams, lit_v: int):
    """(score, (x0, y0, x1, y1)) of the best lamp-like blob, or None. ``mask`` is the band's
    pixels (nonzero) over ``extent`` (y0, y1, x0, x1), the box of all of them in the searched
    rows: the contours are traced there (the same contours as in the rows' whole mask, at a
    fraction of its cost). ``hsv_of(y0, y1)`` gives the HSV image with at least
    those rows converted, asked for only once a blob is worth judging, for the rows its tests read
    (the housing ring is at most ``ring`` of the lamp outside it)."""
    y0, y1, x0, x1 = extent
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE, offset=(x0, y0))
    best = None
    for c in contours:
        x, y, w, h = cv2.boundingRect(c)
        if min(w, h) < p.min_px or max(w, h) > max_px or not (p.aspect[0] <= w / h <= p.aspect[1]):
            continue
        k = int(p.ring * min(w, h)) + 2  # >= _judge_lamp's ring and _painted's 1 px
        hsv = hsv_of(y - k, y + h + k)
        value = hsv[..., 2]
        box = _lamp_square(value, x, y, w, h)
        found = _judge_lamp(mask, (y0, x0), value, box, p, lit_v)
        if found is not None and (best is None or found > best[0]) and not _painted(c, hsv, x, y, w, h, p):
            best = (found, box)
    return best


def _painted(contour: np.ndarray, hsv: np.ndarray, x: int, y: int, w: int, h: int, p: LightParams) -> bool:
    """Whether the blob looks like paint with a white border (a stop sign), not a lamp: its edge
    is mostly pale (about as bright as the blob but less saturated, where the red meets the
    border, blurred into it or not), or brighter than its unsaturated inside. A lamp's edge
    meets its black housing and only darkens. Only a candidate that passed every other test
    gets here."""
    rows, cols = hsv.shape[:2]
    X0, Y0, X1, Y1 = max(x - 1, 0), max(y - 1, 0), min(x + w + 1, cols), min(y + h + 1, rows)
    win = hsv[Y0:Y1, X0:X1]
    blob = np.zeros(win.shape[:2], dtype=np.uint8)
    cv2.drawContours(blob, [contour - np.array([X0, Y0])], -1, 1, -1)
    # The blob's 3x3 erosion (``inner``) and the pixels its 3x3 dilation adds to it (``edge``: one
    # pixel either side of the contour), as cv2.erode/dilate make them, and the V and S channels
    # gathered where they are read: one kernel, not a dozen numpy and OpenCV calls.
    edge, v_in, s_in, v_inner, v_rim = _blob_pixels(blob, win)
    lit = quantiles.percentile(v_in, 90)
    sat = quantiles.median(s_in)
    n_pale, n_edge = _pale_edge(edge, win, p.rim_v * lit, p.rim_s * sat)
    if n_pale > p.rim_max * n_edge:
        return True
    if not v_inner.size:
        return False
    core = quantiles.median(v_inner)
    return core < p.saturated_v and quantiles.median(v_rim) >= core


@njit(cache=True, nogil=True)
def _blob_pixels(blob, win):
    """(edge, V inside, S inside, V of the 3x3 erosion, V of the rest of the inside) of a 0/1
    ``blob`` over the HSV window ``win``: cv2.erode/dilate with a 3x3 square, whose default border
    neither erodes nor dilates (the in-frame neighbours only); edge is 1 where the dilation
    exceeds the erosion. The pixels come in row order, as numpy's boolean indexing gives them."""
    h, w = blob.shape
    edge = np.zeros((h, w), np.uint8)
    n = h * w
    v_in, s_in, v_inner, v_rim = (np.empty(n, np.uint8), np.empty(n, np.uint8), np.empty(n, np.uint8),
                                  np.empty(n, np.uint8))
    n_in = n_inner = n_rim = 0
    for y in range(h):
        for x in range(w):
            lo, hi = np.uint8(1), np.uint8(0)
            for yy in range(max(y - 1, 0), min(y + 2, h)):
                for xx in range(max(x - 1, 0), min(x + 2, w)):
                    b = blob[yy, xx]
                    lo = min(lo, b)
                    hi = max(hi, b)
            edge[y, x] = 1 if hi > lo else 0
            if blob[y, x]:
                v_in[n_in], s_in[n_in] = win[y, x, 2], win[y, x, 1]
                n_in += 1
                if lo:
                    v_inner[n_inner] = win[y, x, 2]
                    n_inner += 1
                else:
                    v_rim[n_rim] = win[y, x, 2]
                    n_rim += 1
    return edge, v_in[:n_in], s_in[:n_in], v_inner[:n_inner], v_rim[:n_rim]


@njit(cache=True, nogil=True)
def _pale_edge(edge, win, v_at, s_at):
    """(edge pixels with V >= ``v_at`` and S <= ``s_at``, edge pixels)."""
    n_pale = n_edge = 0
    for y in range(edge.shape[0]):
        for x in range(edge.shape[1]):
            if edge[y, x]:
                n_edge += 1
                if np.float64(win[y, x, 2]) >= v_at and np.float64(win[y, x, 1]) <= s_at:
                    n_pale += 1
    return n_pale, n_edge


def _lamp_square(value: np.ndarray, x: int, y: int, w: int, h: int) -> tuple[int, int, int, int]:
    """The lamp inside a blob's box: a square of the shorter side, centred on the blob's brightest
    pixels. A lens throws glints and glow beside the lamp that join its blob and stretch the box
    sideways (the course photo's lamp is 23 px across, its blob 37); the lamp is round, and the
    brightest part of the blob is its centre."""
    s = min(w, h)
    if w == h:
        return x, y, x + w, y + h
    n, sx, sy = _hot_sums(value[y:y + h, x:x + w])
    cx, cy = x + sx / n + 0.5, y + sy / n + 0.5  # (numpy's mean of the indices: their exact sum in float64 over n)
    x0 = int(round(min(max(cx - s / 2, x), x + w - s)))
    y0 = int(round(min(max(cy - s / 2, y), y + h - s)))
    return x0, y0, x0 + s, y0 + s


@njit(cache=True, nogil=True)
def _hot_sums(v):
    """(count, sum of columns, sum of rows) of the pixels of ``v`` within 10 of its brightest
    (and at least 1): the brightest part of a blob, whose mean place is the lamp's centre."""
    top = 0
    for y in range(v.shape[0]):
        for x in range(v.shape[1]):
            top = max(top, np.int64(v[y, x]))
    at = max(top - 10, 1)
    n = sx = sy = 0
    for y in range(v.shape[0]):
        for x in range(v.shape[1]):
            if v[y, x] >= at:
                n += 1
                sx += x
                sy += y
    return n, float(sx), float(sy)


def _judge_lamp(mask: np.ndarray, origin: tuple[int, int], value: np.ndarray, box: tuple[int, int, int, int],
                p: LightParams, lit_v: int) -> float | None:
    """The lamp score of ``box`` (fill times housing darkness), None when a test fails. ``mask``:
    the band's pixels (nonzero) over a box from row and column ``origin`` that holds ``box``;
    ``value``: the V channel of the searched rows."""
    x0, y0, x1, y1 = box
    rows, cols = value.shape
    size = x1 - x0
    k = max(1, int(round(p.ring * size)))
    X0, Y0, X1, Y1 = max(x0 - k, 0), max(y0 - k, 0), min(x1 + k, cols), min(y1 + k, rows)
    # The box's lamp pixels (coloured or white-hot) and coloured values, the ring's (the window
    # but the box) brightest value and dark pixels: one kernel over the window.
    n_lamp, coloured, around_max, n_dark = _lamp_pixels(mask, origin[0], origin[1], value, x0, y0, x1, y1,
                                                        X0, Y0, X1, Y1, p.core_v, p.dark_v)
    n_box = (y1 - y0) * (x1 - x0)
    fill = float(n_lamp) / n_box
    if fill < p.fill_min:
        return None
    if coloured.size == 0:
        return None
    lit = quantiles.percentile(coloured, 90)
    # A lamp is the brightest thing around it (its own white-hot centre may outshine the ring,
    # so the box is left out); a painted red (a stop sign, clothing) is darker than the white
    # beside it, however the exposure scales both.
    need = lit_v if size > p.small_px else p.small_lit_v
    if lit < need or lit < p.brightest * float(around_max):
        return None
    n_ring = (Y1 - Y0) * (X1 - X0) - n_box
    if n_ring < 0.5 * ((size + 2 * k) ** 2 - size * size):  # mostly off the frame: no housing to see
        return None
    dark = n_dark / n_ring
    if dark < p.housing_min:
        return None
    score = float(dark * min(1.0, fill / 0.79))
    return score if score >= p.min_score else None


@njit(cache=True, nogil=True)
def _lamp_pixels(mask, oy, ox, value, x0, y0, x1, y1, X0, Y0, X1, Y1, core_v, dark_v):
    """For the box (x0, y0)-(x1, y1) inside the window (X0, Y0)-(X1, Y1) of ``value``: the box's
    pixels in the band (``mask`` nonzero; its box starts at row ``oy``, column ``ox``) or at
    ``core_v`` and more, the band pixels' values in row order (as numpy's boolean indexing),
    and, over the window but the box, the largest value (0 for none) and the count under ``dark_v``."""
    n_lamp = 0
    coloured = np.empty((y1 - y0) * (x1 - x0), np.uint8)
    n_col = 0
    for y in range(y0, y1):
        for x in range(x0, x1):
            v = value[y, x]
            if mask[y - oy, x - ox]:
                coloured[n_col] = v
                n_col += 1
                n_lamp += 1
            elif v >= core_v:
                n_lamp += 1
    around_max = 0
    n_dark = 0
    for y in range(Y0, Y1):
        for x in range(X0, X1):
            if y0 <= y < y1 and x0 <= x < x1:
                continue
            v = value[y, x]
            around_max = max(around_max, np.int64(v))
            if v < dark_v:
                n_dark += 1
    return n_lamp, coloured[:n_col], around_max, n_dark


class LightState:
    """The light's state as a behaviour should act on it: a new state is taken only after
    ``frames`` consecutive frames report it, so one bad frame neither stops nor releases the car."""

    def __init__(self, frames: int = 3, initial: str = NONE):
        if frames < 1:
            raise ValueError(f"LightState: frames must be >= 1, got {frames}")
        if initial not in STATES:
            raise ValueError(f"LightState: unknown state {initial!r} (one of {STATES})")
        self.frames = frames
        self._state = initial
        self._candidate = initial
        self._count = 0

    @property
    def state(self) -> str:
        return self._state

    def update(self, observed: str) -> str:
        """Feed one frame's state (red, amber, green or none); returns the held state."""
        if observed not in STATES:
            raise ValueError(f"LightState.update: unknown state {observed!r} (one of {STATES})")
        if observed == self._state:
            self._candidate, self._count = observed, 0
        elif observed == self._candidate:
            self._count += 1
        else:
            self._candidate, self._count = observed, 1
        if self._candidate != self._state and self._count >= self.frames:
            self._state, self._count = self._candidate, 0
        return self._state

    def reset(self, state: str = NONE) -> None:
        """Forget the history and hold ``state`` (e.g. when the car leaves the light behind)."""
        if state not in STATES:
            raise ValueError(f"LightState.reset: unknown state {state!r} (one of {STATES})")
        self._state = self._candidate = state
        self._count = 0


# --- the map gate ------------------------------------------------------------------------------
@dataclass(frozen=True)
class MappedLight:
    """A light's position in the map frame; ``yaw`` the way it faces (towards the cars it
    controls), or None when the map does not say (the original team's file does not)."""

    x: float
    y: float
    yaw: float | None = None


def braking_distance(speed: float) -> float:
    """The original team's gate, metres: 0.05 s of reaction, braking at 1.4 g, and 1 m to spare."""
    v = abs(float(speed))
    return v * 0.05 + v * v / (2 * 1.4 * 9.8) + 1.0


def horizontal_fov(focal_px: float, width_px: int) -> float:
    """Full horizontal field of view (rad) of a pinhole with its principal point at the centre."""
    return 2.0 * math.atan2(width_px / 2.0, focal_px)


def light_ahead(pose: Sequence[float], speed: float, lights: Iterable[MappedLight], fov: float,
                reach: float | None = None) -> tuple[MappedLight, float] | None:
    """The nearest mapped light that a red detection may stand for, with its distance (m), or None.

    A light qualifies when it is in front of the car, no further than ``reach`` (default: the
    braking distance at ``speed``), inside the camera's horizontal field of view ``fov`` (full
    angle, rad, camera looking along the car's heading) and, if its yaw is known, facing the car.
    ``pose`` is the car's (x, y, yaw) in the map frame.
    """
    x, y, yaw = (float(v) for v in pose[:3])
    limit = braking_distance(speed) if reach is None else float(reach)
    c, s = math.cos(yaw), math.sin(yaw)
    best = None
    for light in lights:
        dx, dy = light.x - x, light.y - y
        ahead, left = c * dx + s * dy, -s * dx + c * dy
        dist = math.hypot(dx, dy)
        if ahead <= 0.0 or dist > limit or abs(math.atan2(left, ahead)) > fov / 2.0:
            continue
        if light.yaw is not None and math.cos(light.yaw) * -dx + math.sin(light.yaw) * -dy <= 0.0:
            continue  # we see its back: it controls the other direction
        if best is None or dist < best[1]:
            best = (light, dist)
    return best


def parse_traffic_map(doc: Mapping, source: str = "<memory>", key: str = "traffic_lights") -> list[MappedLight]:
    """Lights from a decoded traffic map (the original team's ``stop_lights.json``:
    ``{"traffic_lights": [{"x": .., "y": ..}, ...]}``, an optional ``yaw`` per light).

    ``key`` names the list: a world's ``stop_signs`` have the same entries.
    Raises :class:`skills.maps.MapError` naming ``source`` and the bad entry."""
    if not isinstance(doc, Mapping) or key not in doc:
        raise MapError(f"{source}: expected an object with a '{key}' list")
    entries = doc[key]
    if not isinstance(entries, list):
        raise MapError(f"{source}: '{key}' must be a list, got {type(entries).__name__}")
    out = []
    for i, e in enumerate(entries):
        if not isinstance(e, Mapping) or "x" not in e or "y" not in e:
            raise MapError(f"{source}: {key}[{i}] needs numbers 'x' and 'y', got {e!r}")
        vals = []
        for field in ("x", "y", "yaw"):
            v = e.get(field)
            if v is None and field == "yaw":
                vals.append(None)
                continue
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise MapError(f"{source}: {key}[{i}].{field} must be a finite number, got {v!r}")
            vals.append(float(v))
        out.append(MappedLight(*vals))
    return out


def load_traffic_map(path: str | Path) -> list[MappedLight]:
    """:func:`parse_traffic_map` of a JSON file; MapError names the file when it cannot be used."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except OSError as e:
        raise MapError(f"{path}: cannot read the traffic map ({e.strerror or e})") from e
    except json.JSONDecodeError as e:
        raise MapError(f"{path}:{e.lineno}:{e.colno}: not JSON ({e.msg})") from e
    return parse_traffic_map(doc, str(path))
