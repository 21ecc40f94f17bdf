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
    """Up to eight :class:`Band` masks of a frame from one pass over its pixels (:meth:`scan`),
    which also says which bands each row and column holds, so that a detector skips a band with no
    pixel and looks at the others only over their pixels' extent.

    Each mask is bit for bit :func:`hue_mask`'s, whatever OpenCV's rounding. The bands are filled
    into a 2^24-entry table (one bit per band for every BGR colour) by OpenCV's own HSV conversion
    and ``inRange`` on an image of all colours, and the pass is run on that image too: where it
    gives the table's bits for every colour, it computes a pixel's bits as OpenCV's 8-bit BGR to
    HSV does (its fixed-point ``sdiv``/``hdiv`` tables), after a test of the pixel's value and
    spread (max - min of its channels) that a grey or dark pixel, most of a frame, fails and that
    no colour in a band fails; the 16 MB table, which fell out of the cache between two frames,
    is then dropped. Where it does not (another OpenCV), the pass looks every pixel up in the
    table. Build one per process (0.5 s) and share it: it never changes."""

    def __init__(self, bands: Sequence[Band], arithmetic: bool = True):
        self.bands = tuple(bands)
        if not 1 <= len(self.bands) <= 8:
            raise ValueError(f"ColourTable: 1 to 8 bands, got {len(self.bands)}")
        self._tabs = _band_tables(self.bands)
        self._pre = _pretest(min(b.s_min for b in self.bands), min(b.v_min for b in self.bands))
        table = np.zeros(1 << 24, dtype=np.uint8)
        same = arithmetic
        rows, cols, mine = np.zeros(1024, np.uint8), np.zeros(1024, np.uint8), np.empty((1024, 1024), np.uint8)
        spans = np.empty((2, 1024, len(self.bands)), np.int32)
        chunk = 1 << 20  # 16 slices of the colour cube: a few MB at a time, not 200
        for start in range(0, 1 << 24, chunk):
            # Entry (r << 16) | (g << 8) | b: its little-endian bytes are b, g, r, 0 -- a BGRA pixel.
            every = cv2.cvtColor(np.arange(start, start + chunk, dtype="<u4").view(np.uint8).reshape(1024, 1024, 4),
                                 cv2.COLOR_BGRA2BGR)
            hsv = cv2.cvtColor(every, cv2.COLOR_BGR2HSV)
            part = table[start:start + chunk]
            for i, band in enumerate(self.bands):
                bit = hue_mask(hsv, band.hue, band.s_min, band.v_min).reshape(-1)
                part |= (bit >> 7) << i  # 255 -> 1 << i
            if same:
                spans[0], spans[1] = -1, 0
                _scan(every, self._pre, self._tabs, _SDIV, _HDIV, rows, cols, mine, spans)
                same = np.array_equal(mine.reshape(-1), part)
        self.arithmetic = same  # whether the pass computes the bits (else it looks them up)
        self._table = None if same else table
        self._index = {band: i for i, band in enumerate(self.bands)}

    def warm(self) -> None:
        """Load (or compile) the pass's kernels for the frames a camera leaf gets, writable or not."""
        img = np.zeros((MIN_SIDE, MIN_SIDE, 3), np.uint8)
        img[3:6, 3:6] = (0, 0, 255)
        for frame in (img.copy(), img):
            frame.flags.writeable = frame is not img
            colours = FrameColours(frame, self)
            for band in self.bands:
                colours.mask(band)
                colours.box_mask(band)
            colours = FrameColours(frame, self)
            colours.box_mask(self.bands[0])  # (a box the band shares with others: filled)

    def scan(self, image_bgr: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(rows, cols, bits, spans) of a frame: per row and per column the OR of its pixels' band
        bits, the (H, W) uint8 image of them (bit i set where the pixel is in band i), and the
        (2, H, bands) int32 spans: per row and band the first column with the band's bit and one
        past the last (-1 and 0 in a row without it). A band's box over
        some rows is then a pass over those rows (:meth:`FrameColours.extent`), not over the
        pixels of each: the yellow centre line is in the amber lamp band and in half the rows."""
        img = np.ascontiguousarray(image_bgr)
        h, w = img.shape[:2]
        rows, cols = np.zeros(h, np.uint8), np.zeros(w, np.uint8)
        spans = np.empty((2, h, len(self.bands)), np.int32)
        spans[0], spans[1] = -1, 0
        if self._table is None:
            bits = np.empty((h, w), np.uint8)  # (the pass writes every pixel of it: no zeros first)
            _scan(img, self._pre, self._tabs, _SDIV, _HDIV, rows, cols, bits, spans)
        else:
            bits = np.zeros((h, w), np.uint8)
            _scan_table(img, self._table, rows, cols, bits, spans)
        return rows, cols, bits, spans

    def bit(self, band: Band) -> int | None:
        """The bit of ``band`` in :meth:`scan`'s bits, None for a band not in the table."""
        i = self._index.get(band)
        return None if i is None else 1 << i

    def index(self, band: Band) -> int | None:
        """``band``'s place in the table (its bit is 1 << it), None for a band not in the table."""
        return self._index.get(band)


class FrameColours:
    """One frame's colour work, done once however many detectors read the frame, and only as far
    as they need it: from a shared :class:`ColourTable` (where it has the band) which bands each
    row and column holds, a band's mask only over its pixels' extent, and the HSV image only in
    the rows a judged blob reads (:meth:`hsv_rows`); without the table, :func:`hue_mask` on the
    HSV image."""

    def __init__(self, image_bgr: np.ndarray, table: ColourTable | None = None):
        self.image = image_bgr
        self._table = table
        self._rows = self._cols = self._bits = self._spans = None
        self._hsv = self._done = None
        self._hsv_whole = False
        self._masks: dict[Band, np.ndarray] = {}
        self._extents: dict[Band, tuple[int, int, int, int] | None] = {}

    @property
    def hsv(self) -> np.ndarray:
        """The frame's HSV image, all of it converted."""
        if not self._hsv_whole:
            if self._hsv is None:
                self._hsv = cv2.cvtColor(self.image, cv2.COLOR_BGR2HSV)
            else:
                cv2.cvtColor(self.image, cv2.COLOR_BGR2HSV, dst=self._hsv)
            self._hsv_whole = True
        return self._hsv

    def hsv_rows(self, y0: int, y1: int) -> np.ndarray:
        """The frame's (H, W, 3) HSV image with at least rows ``y0`` to ``y1`` (clipped to the
        frame) converted; other rows may not be. A blob's tests read a window around it: the
        conversion is the same pixel for pixel, at a fraction of the frame's cost."""
        if self._hsv_whole:
            return self._hsv
        h = self.image.shape[0]
        y0, y1 = max(int(y0), 0), min(int(y1), h)
        if self._hsv is None:
            self._hsv, self._done = np.empty(self.image.shape, dtype=np.uint8), (0, 0)
        lo, hi = self._done  # the converted rows are one run: no per-row flags to search and set
        if y0 >= y1 or (lo <= y0 and y1 <= hi):
            return self._hsv
        if lo == hi:
            lo, hi = y0, y1
            cv2.cvtColor(self.image[lo:hi], cv2.COLOR_BGR2HSV, dst=self._hsv[lo:hi])
        else:  # widen the run to take the rows asked for (those between too: a few rows of a small window)
            if y0 < lo:
                cv2.cvtColor(self.image[y0:lo], cv2.COLOR_BGR2HSV, dst=self._hsv[y0:lo])
                lo = y0
            if hi < y1:
                cv2.cvtColor(self.image[hi:y1], cv2.COLOR_BGR2HSV, dst=self._hsv[hi:y1])
                hi = y1
        self._done = (lo, hi)
        return self._hsv

    def extent(self, band: Band, r0: int = 0, r1: int | None = None) -> tuple[int, int, int, int] | None:
        """(y0, y1, x0, x1), the box of the pixels of ``band`` in rows ``r0`` to ``r1`` (its rows
        counted from ``r0``), or None when those rows have none: a detector need not look there."""
        h = self.image.shape[0]
        r0, r1 = max(int(r0), 0), h if r1 is None else min(int(r1), h)
        i = self._table.index(band) if self._table is not None else None
        if i is None:
            m = self.mask(band)[r0:r1]
            if not cv2.countNonZero(m):
                return None
            x, y, w, h = cv2.boundingRect(m)
            return y, y + h, x, x + w
        if self._rows is None:
            self._rows, _, self._bits, self._spans = self._table.scan(self.image)
        y0, y1, x0, x1 = _extent(self._rows, self._spans, i, r0, r1)
        return None if y0 < 0 else (y0 - r0, y1 - r0, x0, x1)

    def box_mask(self, band: Band, r0: int = 0, r1: int | None = None
                 ) -> tuple[np.ndarray, tuple[int, int, int, int]] | None:
        """(mask, (y0, y1, x0, x1)): :meth:`extent`'s box of ``band``'s pixels in rows ``r0`` to
        ``r1`` (rows counted from ``r0``) and a uint8 array of that box, nonzero exactly where the
        band's pixels are (not always 255); None when those rows have none. Do not write it.

        A detector that reads its mask only inside the box (contours, a blob's pixels) pays for no
        frame-sized zeros. Where no other band has a pixel in the box's rows, as in most frames'
        amber (the yellow centre line), the mask is the pass's own bit image over the box, not
        even filled."""
        extent = self.extent(band, r0, r1)
        if extent is None:
            return None
        y0, y1, x0, x1 = extent
        r0 = max(int(r0), 0)
        bit = self._table.bit(band) if self._table is not None else None
        if bit is None:
            return self.mask(band, r0, r1)[r0 + y0:r0 + y1, x0:x1], extent
        if _rows_only(self._rows, bit, r0 + y0, r0 + y1):
            return self._bits[r0 + y0:r0 + y1, x0:x1], extent
        box = np.empty((y1 - y0, x1 - x0), np.uint8)
        _fill_box(self._bits, bit, r0 + y0, x0, box)
        return box, extent

    def mask(self, band: Band, r0: int = 0, r1: int | None = None) -> np.ndarray:
        """``hue_mask`` of the frame for ``band`` (255 set), right at least in rows ``r0`` to ``r1``
        (all by default; a detector that reads some rows need not pay for the others), computed
        once; do not write it."""
        h = self.image.shape[0]
        r0, r1 = max(int(r0), 0), h if r1 is None else min(int(r1), h)
        found = self._masks.get(band)
        if found is None:
            bit = self._table.bit(band) if self._table is not None else None
            if bit is None:
                found = hue_mask(self.hsv, band.hue, band.s_min, band.v_min), np.ones(h, dtype=bool)
            else:
                found = np.zeros(self.image.shape[:2], dtype=np.uint8), np.zeros(h, dtype=bool)
            self._masks[band] = found
        mask, done = found
        if not done[r0:r1].all():
            extent = self.extent(band, r0, r1)
            if extent is not None:  # (elsewhere in the rows the band has no pixel: the mask's zeros are right)
                y0, y1, x0, x1 = extent
                y0, y1 = y0 + r0, y1 + r0
                _fill_mask(self._bits, self._table.bit(band), y0, y1, x0, x1, mask)
            done[r0:r1] = True
        return mask


def _hsv_tables() -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's fixed-point reciprocals for 8-bit BGR to HSV (imgproc's ``initHSVTables``, hue
    range 180): round((255 << 12) / v) and round((180 << 12) / (6 diff)), no ties among them."""
    i = np.arange(1, 256, dtype=np.float64)
    sdiv, hdiv = np.zeros(256, dtype=np.int64), np.zeros(256, dtype=np.int64)
    sdiv[1:] = np.floor((255 << 12) / i + 0.5)
    hdiv[1:] = np.floor((180 << 12) / (6.0 * i) + 0.5)
    return sdiv, hdiv


_SDIV, _HDIV = _hsv_tables()


def _band_tables(bands: Sequence[Band]) -> np.ndarray:
    """(3, 256) uint8: per hue, saturation and value, the bits of the bands that admit it
    (``inRange``'s inclusive bounds; a wrapping hue band is 0 to hi and lo to 179)."""
    tabs = np.zeros((3, 256), dtype=np.uint8)
    x = np.arange(256)
    for i, band in enumerate(bands):
        lo, hi = band.hue
        hue = (lo <= x) & (x <= hi) if lo <= hi else (x <= hi) | ((lo <= x) & (x <= 179))
        tabs[0, hue] |= 1 << i
        tabs[1, band.s_min:] |= 1 << i
        tabs[2, band.v_min:] |= 1 << i
    return tabs


def _pretest(s_min: int, v_min: int) -> np.ndarray:
    """(v_min, c, s_min) of the pass's first test: a pixel with saturation >= s_min and value >=
    v_min has value v = max(b, g, r) >= v_min and spread d = v - min(b, g, r) with 256 d >= c v,
    c the largest integer true of every such (v, d) under OpenCV's saturation round(255 d / v)
    (``sdiv``; ColourTable's check over the colour cube runs this very test)."""
    v = np.arange(256, dtype=np.int64)[:, None]
    d = np.arange(256, dtype=np.int64)[None, :]
    s = (d * _SDIV[v] + 2048) >> 12
    ok = (d <= v) & (v >= v_min) & (s >= s_min)
    c = int(((256 * d) // np.maximum(v, 1))[ok].min()) if ok.any() else 256
    return np.array([v_min, c, s_min], dtype=np.int64)


@njit(cache=True, nogil=True)
def _scan(img, pre, tabs, sdiv, hdiv, rows, cols, bits, spans):
    """ColourTable.scan's pass, a row at a time while the row is in the cache: a first test on
    each of its pixels (value and spread; no branch, so the compiler vectorises it), then
    OpenCV's HSV arithmetic and the bands only where it passed. ``bits`` (any content on entry)
    gets every pixel's band bits (0 for most); ``spans`` (-1s and 0s on entry): each row's first
    and past-last column of each band."""
    h, w = img.shape[0], img.shape[1]
    flat = img.reshape(h * w * 3)
    out_bits = bits.reshape(h * w)
    v_min, c, k256 = np.float32(pre[0]), np.float32(pre[1]), np.float32(256)
    nw = (w + 7) // 8
    cand = np.zeros(nw * 8, np.uint8)  # the row's tests (its tail past w stays 0)
    words = cand.view(np.uint64)  # eight pixels' tests at a time: most are all zero
    hue_bits, s_bits, v_bits = tabs[0], tabs[1], tabs[2]
    for y in range(h):
        p0 = y * w
        for x in range(w):  # (float32 lanes, exact: 256 d and c v are integers below 2^17; numba widens integers to 64 bits)
            q = 3 * (p0 + x)
            b, g, r = np.float32(flat[q]), np.float32(flat[q + 1]), np.float32(flat[q + 2])
            v = max(b, max(g, r))
            cand[x] = np.uint8(v >= v_min) & np.uint8((v - min(b, min(g, r))) * k256 >= c * v)
            out_bits[p0 + x] = 0
        acc = np.uint8(0)
        for k in range(nw):
            if words[k]:
                for x in range(8 * k, min(8 * k + 8, w)):
                    if cand[x]:
                        q = 3 * (p0 + x)
                        out = _hsv_bits(np.int64(flat[q]), np.int64(flat[q + 1]), np.int64(flat[q + 2]),
                                        hue_bits, s_bits, v_bits, sdiv, hdiv)
                        if out:
                            out_bits[p0 + x] = out
                            cols[x] |= out
                            acc |= out
                            _span(spans, y, x, out)
        rows[y] = acc


@njit(cache=True, nogil=True, inline="always")
def _span(spans, y, x, out):
    """Column ``x`` of row ``y`` has the bits ``out``: widen those bands' spans of the row (the
    columns of a row come in order, so the first one seen is the least)."""
    for i in range(spans.shape[2]):
        if (out >> i) & 1:
            if spans[0, y, i] < 0:
                spans[0, y, i] = x
            spans[1, y, i] = x + 1


@njit(cache=True, nogil=True, inline="always")
def _hsv_bits(b, g, r, hue_bits, s_bits, v_bits, sdiv, hdiv):
    """The band bits of one pixel: its hue, saturation and value by OpenCV's BGR2HSV arithmetic
    (8 bits, hue 0-179), then the bands with that hue, with s_min <= s and with v_min <= v."""
    v = max(b, max(g, r))
    diff = v - min(b, min(g, r))
    s = (diff * sdiv[v] + 2048) >> 12
    if v == r:
        hue = g - b
    elif v == g:
        hue = b - r + 2 * diff
    else:
        hue = r - g + 4 * diff
    hue = (hue * hdiv[diff] + 2048) >> 12
    if hue < 0:
        hue += 180
    return hue_bits[hue] & s_bits[s] & v_bits[v]


@njit(cache=True, nogil=True)
def _scan_table(img, table, rows, cols, bits, spans):
    h, w = img.shape[0], img.shape[1]
    for y in range(h):
        acc = np.uint8(0)
        for x in range(w):
            out = table[(np.int64(img[y, x, 2]) << 16) | (np.int64(img[y, x, 1]) << 8) | np.int64(img[y, x, 0])]
            if out:
                bits[y, x] = out
                cols[x] |= out
                acc |= out
                _span(spans, y, x, out)
        rows[y] = acc


@njit(cache=True, nogil=True)
def _fill_mask(bits, bit, y0, y1, x0, x1, mask):
    """255 where ``bits`` has ``bit``, 0 elsewhere, over rows y0 to y1 and columns x0 to x1 of
    ``mask`` (one pass; numpy's and, compare and multiply made two temporaries of the box)."""
    for y in range(y0, y1):
        for x in range(x0, x1):
            mask[y, x] = 255 if bits[y, x] & bit else 0


@njit(cache=True, nogil=True)
def _rows_only(rows, bit, y0, y1):
    """Whether rows y0 to y1 hold no band bit but ``bit`` (``rows``: each row's OR of the bits)."""
    for y in range(y0, y1):  # noqa: SIM110 (numba compiles the loop, not all() of a generator)
        if rows[y] & ~bit:
            return False
    return True


@njit(cache=True, nogil=True)
def _fill_box(bits, bit, y0, x0, out):
    """255 where ``bits`` has ``bit``, 0 elsewhere, into ``out``: the box of ``bits`` from row y0, column x0."""
    for y in range(out.shape[0]):
        for x in range(out.shape[1]):
            out[y, x] = 255 if bits[y0 + y, x0 + x] & bit else 0


@njit(cache=True, nogil=True)
def _extent(rows, spans, i, r0, r1):
    """(y0, y1, x0, x1) of the pixels of band ``i`` in rows r0 to r1 (``rows``: each row's OR of
    the band bits, ``spans``: each row's columns of each band, as the pass leaves them), -1s for
    none."""
    bit = 1 << i
    y0 = y1 = x0 = x1 = -1
    for y in range(r0, r1):
        if rows[y] & bit:
            if y0 < 0:
                y0, x0, x1 = y, spans[0, y, i], spans[1, y, i]
            y1 = y + 1
            x0 = min(x0, spans[0, y, i])
            x1 = max(x1, spans[1, y, i])
    return y0, y1, x0, x1
