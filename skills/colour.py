"""What the traffic detectors share: the image check, pixel boxes and the HSV colour bands.

A lit lamp and a stop sign are both found by colour first. OpenCV's hue runs 0-179, so red wraps
around 0 and takes two ``inRange`` calls. The bands are parameters of the detectors, not
constants here, since a real camera and the simulator's differ.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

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
