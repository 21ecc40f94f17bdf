"""What the traffic detectors share: the image check, pixel boxes and the HSV colour bands.

A lit lamp and a stop sign are both found by colour first. OpenCV's hue runs 0-179, so red wraps
around 0 and takes two ``inRange`` calls. The bands are parameters of the detectors, not
constants here, since a real camera and the simulator's differ.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit

#: Smallest frame side the detectors accept: below this a frame is a caller's mistake, not a view.
MIN_SIDE = 16


@dataclass(frozen=True)
class Box:
    """A rectangle in pixel coordinates where pixel (i, j) spans [i, i + 1) x [j, j + 1): for whole
    pixels ``x1``/``y1`` are exclusive (``width = x1 - x0``). Edges found to a fraction of a pixel
    (a sign's top and bottom) are floats."""

    x0: float
    y0: float
    x1: float
    y1: float

    @property
    def width(self) -> float:
        return self.x1 - self.x0

    @property
    def height(self) -> float:
        return self.y1 - self.y0

    @property
    def centre(self) -> tuple[float, float]:
        return (self.x0 + self.x1) / 2.0, (self.y0 + self.y1) / 2.0

    def iou(self, other: Box) -> float:
        """Intersection over union, 0 for disjoint boxes."""
        iw = min(self.x1, other.x1) - max(self.x0, other.x0)
        ih = min(self.y1, other.y1) - max(self.y0, other.y0)
        if iw <= 0 or ih <= 0:
            return 0.0
        inter = iw * ih
        return inter / float(self.width * self.height + other.width * other.height - inter)


def check_bgr(image: np.ndarray, who: str) -> np.ndarray:
    """``image`` as a contiguous HxWx3 uint8 array, or a ValueError naming ``who`` and the problem.

    OpenCV's own errors for a wrong array come from deep inside C++ and name no caller; a camera
    driver that hands over a mono or 16-bit frame should hear what it got."""
    if not isinstance(image, np.ndarray):
        raise ValueError(f"{who}: expected a numpy BGR image, got {type(image).__name__}")
    if image.size == 0:
        raise ValueError(f"{who}: the image is empty (shape {image.shape})")
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"{who}: expected an HxWx3 BGR image, got shape {image.shape}")
    if image.dtype != np.uint8:
        raise ValueError(f"{who}: expected uint8 pixels, got {image.dtype}")
    if min(image.shape[:2]) < MIN_SIDE:
        raise ValueError(f"{who}: a {image.shape[1]}x{image.shape[0]} image is smaller than {MIN_SIDE} px a side")
    return np.ascontiguousarray(image)


def hue_mask(hsv: np.ndarray, hue: tuple[int, int], s_min: int, v_min: int) -> np.ndarray:
    """uint8 mask (255 set) of pixels with hue in ``hue`` (inclusive; ``lo > hi`` wraps through 0,
    as red does), saturation >= ``s_min`` and value >= ``v_min``."""
    lo, hi = hue
    if lo <= hi:
        return cv2.inRange(hsv, (lo, s_min, v_min), (hi, 255, 255))
    mask = cv2.inRange(hsv, (0, s_min, v_min), (hi, 255, 255))
    return cv2.bitwise_or(mask, cv2.inRange(hsv, (lo, s_min, v_min), (179, 255, 255)), dst=mask)


@dataclass(frozen=True)
class Band:
    """One :func:`hue_mask`: the hue range (``lo > hi`` wraps through 0), least saturation and value."""

    hue: tuple[int, int]
    s_min: int
    v_min: int


class ColourTable:
    """Up to eight :class:`Band` masks of a frame in one pass over its pixels.

    A 2^24-entry table (16 MB) holds, for every BGR colour, one bit per band; it is filled by
    OpenCV's own HSV conversion and ``inRange`` on an image of all colours, so each mask is bit
    for bit :func:`hue_mask`'s, whatever OpenCV's rounding. Looking a frame's pixels up costs
    0.25 ms at 672x376; the conversion and five ``inRange`` calls that three masks take cost four
    times that. Build one per process (0.2 s) and share it: it never changes."""

    def __init__(self, bands: Sequence[Band]):
        self.bands = tuple(bands)
        if not 1 <= len(self.bands) <= 8:
            raise ValueError(f"ColourTable: 1 to 8 bands, got {len(self.bands)}")
        table = np.zeros(1 << 24, dtype=np.uint8)
        chunk = 1 << 20  # 16 slices of the colour cube: a few MB at a time, not 200
        for start in range(0, 1 << 24, chunk):
            # Entry (r << 16) | (g << 8) | b: its little-endian bytes are b, g, r, 0 -- a BGRA pixel.
            every = np.arange(start, start + chunk, dtype="<u4").view(np.uint8).reshape(1024, 1024, 4)
            hsv = cv2.cvtColor(cv2.cvtColor(every, cv2.COLOR_BGRA2BGR), cv2.COLOR_BGR2HSV)
            part = table[start:start + chunk]
            for i, band in enumerate(self.bands):
                bit = hue_mask(hsv, band.hue, band.s_min, band.v_min).reshape(-1)
                part |= (bit >> 7) << i  # 255 -> 1 << i
        self._table = table
        self._index = {band: i for i, band in enumerate(self.bands)}

    def bits(self, image_bgr: np.ndarray) -> np.ndarray:
        """(H, W) uint8, bit i set where the pixel is in band i."""
        out = np.empty(image_bgr.shape[:2], dtype=np.uint8)
        _lookup(np.ascontiguousarray(image_bgr), self._table, out)
        return out

    def bit(self, band: Band) -> int | None:
        """The bit of ``band`` in :meth:`bits`, None for a band not in the table."""
        i = self._index.get(band)
        return None if i is None else 1 << i


class FrameColours:
    """One frame's colour work, done once however many detectors read the frame: its HSV image
    (converted on first use: a frame with no lamp- or sign-coloured pixel never needs it) and its
    band masks, from a shared :class:`ColourTable` where it has the band, else by :func:`hue_mask`."""

    def __init__(self, image_bgr: np.ndarray, table: ColourTable | None = None):
        self.image = image_bgr
        self._table = table
        self._bits = None
        self._hsv = None
        self._masks: dict[Band, np.ndarray] = {}

    @property
    def hsv(self) -> np.ndarray:
        if self._hsv is None:
            self._hsv = cv2.cvtColor(self.image, cv2.COLOR_BGR2HSV)
        return self._hsv

    def mask(self, band: Band) -> np.ndarray:
        """``hue_mask`` of the whole frame for ``band`` (255 set), computed once; do not write it."""
        mask = self._masks.get(band)
        if mask is None:
            bit = self._table.bit(band) if self._table is not None else None
            if bit is None:
                mask = hue_mask(self.hsv, band.hue, band.s_min, band.v_min)
            else:
                if self._bits is None:
                    self._bits = self._table.bits(self.image)
                mask = cv2.compare(cv2.bitwise_and(self._bits, bit), 0, cv2.CMP_GT)
            self._masks[band] = mask
        return mask


@njit(cache=True, nogil=True)
def _lookup(img, table, out):
    h, w = img.shape[:2]
    flat, o = img.reshape(h * w, 3), out.reshape(h * w)
    for p in range(h * w):
        o[p] = table[(np.int64(flat[p, 2]) << 16) | (np.int64(flat[p, 1]) << 8) | np.int64(flat[p, 0])]
