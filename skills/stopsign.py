"""Stop signs: found in a camera frame, then placed on the ground through the homography.

Two backends give the same :class:`Detection`:

- ``classical`` (the default; no model file): a stop sign is a red octagon with a white border
  and a white legend. Red pixels are grouped into outer contours; a contour's convex hull must
  fill its box as an octagon does (a disc fills 0.79, an octagon 0.83, a lane-shaped patch of red
  floor much less), be red or white all over (the legend), show seven to nine corners and white
  inside once it is big enough to, and have a border lighter than its red all round. The border
  is what tells a sign from a lit red lamp, whose surround is a black housing. A sign cut by the
  top edge of the frame (0.5 m ahead) is judged by what is left: its width and its legend.
- ``yolo`` (:class:`YoloOnnx`): a YOLO-family detector exported to ONNX, run with onnxruntime from a
  path the user gives (COCO class 11 is "stop sign", as the original team's YOLOv5n used). This
  module does the letterbox, the decoding of YOLOv5 ``(1, N, 5 + C)`` and YOLOv8 ``(1, 4 + C, N)``
  outputs and the non-maximum suppression; no weights are shipped or fetched.

:func:`sign_ground_point` puts a box's sign on the ground. The homography holds for floor pixels
only, so the sign's *base* pixel is estimated from the box: below the box bottom by a multiple of
the box size. The original team used 1.5 box heights for their sign; the simulator's sign implies
:data:`SIM_BASE_FACTOR` for the classical box, whose top and bottom edges are measured to a
fraction of a pixel (at 5 m one pixel of the base row is 8 % of the distance). Per frame::

    dets = detect_stop_signs(frame)                    # or detect_stop_signs(frame, model=yolo)
    ground = sign_ground_point(dets[0].box, homography) if dets else None   # (x, y) or None

with ``sign_ground_point(box, homography, ORIGINAL_BASE_FACTOR, edge_px=0.0)`` for a YOLO box on
the course's real sign.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from skills import quantiles
from skills.colour import Band, Box, FrameColours, check_bgr
from skills.homography import Homography

#: COCO's class index of "stop sign" in the 80-class list YOLO models are trained on.
COCO_STOP_SIGN = 11

#: The original team's correction: the sign's base is 1.5 box heights below the box bottom.
ORIGINAL_BASE_FACTOR = 1.5

# The simulator's sign (sim/camera.py ``_stop``): an octagon of circumradius 0.15 m, corners at
# 22.5 + 45k degrees (flat top and bottom), centred 0.45 m above its base, painted red inside 0.9
# of the radius, white outside. The classical box is the red part: it is 2 * 0.9 * 0.15 * sin(67.5)
# high, and its bottom is 0.45 - 0.9 * 0.15 * sin(67.5) above the base.
_SIM_RED_HALF = 0.9 * 0.15 * math.sin(math.radians(67.5))
#: Base below the box bottom, in box sizes, for a classical box on the simulator's sign (~1.30).
SIM_BASE_FACTOR = (0.45 - _SIM_RED_HALF) / (2 * _SIM_RED_HALF)
#: OpenCV's anti-aliased polygons come out this much larger than drawn at every edge, and the
#: classical box measures the drawn red (measured on clean renders at 1-6 m: 0.5-1.0 px).
SIM_EDGE_PX = 0.7


@dataclass(frozen=True)
class Detection:
    """A stop sign: ``box`` in image pixels, ``score`` in [0, 1], ``backend`` that found it."""

    box: Box
    score: float
    backend: str


@dataclass(frozen=True)
class SignParams:
    """Thresholds of the classical backend; the defaults work on the course photo and the
    simulator."""

    red_hue: tuple[int, int] = (165, 10)  # OpenCV hue, wrapping through 0
    s_min: int = 80
    v_min: int = 100  # an unlit red lamp behind its lens is darker
    min_px: int = 10  # smallest box side, px (the simulator's sign is 11 px high at 6 m; red
    # patches on the track's walls and banners are smaller)
    aspect: tuple[float, float] = (0.7, 1.45)  # width / height, for a box clear of the frame edge
    fill: tuple[float, float] = (0.6, 0.95)  # hull area / box area; an octagon fills 0.83
    solidity_min: float = 0.88  # red or white pixels over the convex hull
    corners_px: int = 28  # from this size on, the polygon must show 7-9 corners ...
    legend_px: int = 30  # ... and white must be inside (the legend)
    legend_min: float = 0.04  # fraction of the hull that is white
    white_s: int = 130  # white: low saturation (a blurred legend is pink) ...
    white_v: int = 140  # ... and bright
    ring: float = 0.03  # border ring width, as a fraction of the sign's size (>= 1 px)
    border_rel: float = 0.6  # a border pixel is light: its value is this fraction of the red's
    border_min: float = 0.5  # fraction of the ring around the red that is light
    clipped_frac: float = 0.2  # a sign cut by the top edge is at least this wide (of the height)
    min_score: float = 0.5


def sign_band(params: SignParams | None = None) -> Band:
    """The red :func:`detect_stop_signs` masks (for a shared ColourTable)."""
    p = params or SignParams()
    return Band(p.red_hue, p.s_min, p.v_min)


_DEFAULTS = SignParams()
_DEFAULT_BAND = sign_band(_DEFAULTS)


def detect_stop_signs(image_bgr: np.ndarray, model: YoloOnnx | None = None,
                      params: SignParams | None = None, colours: FrameColours | None = None) -> list[Detection]:
    """Stop signs in a BGR frame, best first: the classical backend, or ``model``'s when given.

    ``colours``: the frame's shared colour work (a FrameColours of this very image), when other
    detectors read the frame too; the detections are the same with or without it.
    Raises ValueError for anything that is not an HxWx3 uint8 image of at least 16 px a side."""
    if model is not None:
        return model.detect(image_bgr)
    img = check_bgr(image_bgr, "detect_stop_signs")
    p = params or _DEFAULTS  # (frozen: the defaults' one instance, and its band, made once)
    if colours is None:
        colours = FrameColours(img)
    band = _DEFAULT_BAND if p is _DEFAULTS else sign_band(p)
    extent = colours.extent(band)
    if extent is None:  # not a red pixel: no sign
        return []
    red = colours.mask(band)
    y0, y1, x0, x1 = extent  # (all the red: its contours traced there are the frame's)
    contours, _ = cv2.findContours(red[y0:y1, x0:x1], cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE, offset=(x0, y0))
    out = []
    for c in contours:
        x, y, w, h = cv2.boundingRect(c)
        if min(w, h) < p.min_px and y > 0:  # (one cut by the top edge is judged by its width)
            continue
        k = int(p.ring * max(w, h)) + 2  # >= _judge_sign's border ring: the rows its window reads
        judged = _judge_sign(c, (x, y, w, h), colours.hsv_rows(y - k, y + h + k), red, p)
        if judged is not None:
            score, legend = judged
            top, bottom = _edges_subpixel(img, red, x, y, w, h)
            left, right = float(x), float(x + w)
            if not legend:  # no letters reach into the side strips: measure them too
                left, right = _edges_subpixel(img.transpose(1, 0, 2), red.T, y, x, h, w)
            out.append(Detection(Box(left, top, right, bottom), score, "classical"))
    # A piece of red between the letters of a near sign is a sign-like blob of its own.
    out = [d for d in out if not any(o is not d and _inside(d.box, o.box) for o in out)]
    out.sort(key=lambda d: -d.score)
    return out


def _inside(a: Box, b: Box) -> bool:
    return a.x0 >= b.x0 and a.x1 <= b.x1 and a.y0 >= b.y0 and a.y1 <= b.y1 and (a.width * a.height < b.width * b.height)


def _edges_subpixel(img: np.ndarray, red: np.ndarray, x: int, y: int, w: int, h: int) -> tuple[float, float]:
    """The sign's top and bottom edges to a fraction of a pixel (pixel row i spans i to i + 1);
    its left and right edges when given the image and mask transposed.

    The ground distance hangs on the bottom edge and the size: at 5 m one pixel is 8 % of it,
    and a mask's box is off by one where anti-aliasing and blur soften the edge. Across the
    middle columns each pixel's redness (R - max(G, B), linear in how much of the pixel the red
    covers) over the sign's full redness is the covered fraction; summed down a strip that
    starts inside the red (clear of the legend) and ends outside, it is the edge's distance from
    the strip's start. An edge cut by the frame stays where the box says."""
    rows, cols = red.shape
    c0, c1 = x + int(0.35 * w), max(x + int(0.65 * w), x + int(0.35 * w) + 1)
    k = max(2, int(0.2 * h))
    y_lo, y_hi = max(y - 2, 0), min(y + h + 2, rows)
    win = img[y_lo:y_hi, c0:c1].astype(np.int16)
    redness = win[..., 2] - np.maximum(win[..., 0], win[..., 1])
    inside = red[y_lo:y_hi, c0:c1] > 0
    if not inside.any():
        return float(y), float(y + h)
    full = quantiles.median(redness[inside])
    if full <= 0:
        return float(y), float(y + h)
    cover = np.clip(redness / full, 0.0, 1.0)
    bottom_start = y + h - k
    bottom = bottom_start + float(cover[bottom_start - y_lo:].sum(axis=0).mean())
    top = float(y)
    if y >= 2:
        top_end = y + k
        top = top_end - float(cover[:top_end - y_lo].sum(axis=0).mean())
    return top, bottom


def _judge_sign(contour: np.ndarray, rect, hsv: np.ndarray, red: np.ndarray,
                p: SignParams) -> tuple[float, bool] | None:
    """(score, whether a legend shows) of one red contour, None when a test fails."""
    x, y, w, h = rect
    rows, cols = hsv.shape[:2]
    if x == 0 or x + w == cols or y + h == rows:
        return None  # cut by the side or bottom edge: too little of it to judge
    # A sign near enough to be cut by the top edge is big and shows its legend.
    clipped = y == 0
    if clipped and w < p.clipped_frac * rows:
        return None
    if not clipped and not (p.aspect[0] <= w / h <= p.aspect[1]):
        return None
    hull = cv2.convexHull(contour)
    if not clipped and not p.fill[0] <= cv2.contourArea(hull) / float(w * h) <= p.fill[1]:
        return None
    size = max(w, h)
    if size >= p.corners_px and not clipped:
        corners = len(cv2.approxPolyDP(hull, 0.04 * cv2.arcLength(hull, True), True))
        if not 7 <= corners <= 9:
            return None
    # The sign's pixels in a window around it, with a ring's width to spare.
    k = max(1, int(round(p.ring * size)))
    X0, Y0, X1, Y1 = max(x - k, 0), max(y - k, 0), min(x + w + k, cols), min(y + h + k, rows)
    win = hsv[Y0:Y1, X0:X1]
    white = (win[..., 1] < p.white_s) & (win[..., 2] >= p.white_v)
    inside = np.zeros(win.shape[:2], dtype=np.uint8)
    cv2.drawContours(inside, [hull - np.array([X0, Y0])], -1, 1, -1)
    n_in = np.count_nonzero(inside)
    if n_in == 0:
        return None
    # Solid: red or white (the legend, letters cut by the frame edge) all over the hull.
    inside_b = inside > 0
    sign_px = inside_b & ((red[Y0:Y1, X0:X1] > 0) | white)
    solidity = np.count_nonzero(sign_px) / n_in
    if solidity < p.solidity_min:
        return None
    if (size >= p.legend_px or clipped) and np.count_nonzero(white & inside_b) / n_in < p.legend_min:
        return None
    # White well inside the red: a legend, which would spoil a sub-pixel measure of the sides.
    core = cv2.erode(inside, np.ones((5, 5), np.uint8)) > 0
    legend = np.count_nonzero(white & core) >= 2
    # The border: light all round, as a sign's white rim is and a lamp's black housing is not.
    ring = cv2.dilate(inside, np.ones((2 * k + 1, 2 * k + 1), np.uint8)) > inside
    n_ring = np.count_nonzero(ring)
    if n_ring == 0:
        return None
    red_in = inside_b & (red[Y0:Y1, X0:X1] > 0)
    red_v = quantiles.median(win[..., 2][red_in]) if red_in.any() else 255.0
    border = np.count_nonzero(ring & (win[..., 2] >= p.border_rel * red_v)) / n_ring
    if border < p.border_min:
        return None
    score = float(border * solidity)
    return (score, legend) if score >= p.min_score else None


def sign_ground_point(box: Box, homography: Homography, base_factor: float = SIM_BASE_FACTOR,
                      edge_px: float = SIM_EDGE_PX) -> tuple[float, float] | None:
    """Where the sign of ``box`` stands on the ground: (x forward, y left) in metres in the frame
    the homography maps to (the car's), or None when that base pixel is at or above the horizon.

    The base pixel is below the box's bottom centre by ``base_factor`` times the box size: the
    mean of its height and width (equal for the octagon, and two measurements are steadier than
    one), or its width when the box touches the frame's top edge (a near sign is cut there and
    keeps its width). ``edge_px`` is how far the box overstates the sign at each edge (the simulator's
    anti-aliased sign: :data:`SIM_EDGE_PX`; a tight box: 0). Use :data:`ORIGINAL_BASE_FACTOR` (1.5) for the original team's rule
    and :data:`SIM_BASE_FACTOR` for the classical box on the simulator's sign.
    """
    size = (box.width if box.y0 <= 0 else (box.width + box.height) / 2) - 2 * edge_px
    u = (box.x0 + box.x1) / 2.0 - 0.5  # the homography's pixel (i, j) is the pixel's centre
    v = box.y1 - edge_px + base_factor * size - 0.5
    xy = homography.to_ground(np.array([[u, v]]))[0]
    if not np.all(np.isfinite(xy)):
        return None
    return float(xy[0]), float(xy[1])


# --- the YOLO / ONNX backend -------------------------------------------------------------------
class ModelError(ValueError):
    """A model file that cannot be used; the message names the file and what is wrong."""


def letterbox(image_bgr: np.ndarray, size: tuple[int, int], fill: int = 114):
    """Resize keeping the aspect ratio and pad to ``size`` (width, height), as YOLO trains.

    Returns (the padded image, scale, (left, top) padding in pixels); an input pixel (u, v) lands
    at (u * scale + left, v * scale + top)."""
    h, w = image_bgr.shape[:2]
    tw, th = size
    scale = min(tw / w, th / h)
    nw, nh = int(round(w * scale)), int(round(h * scale))
    left, top = int(round((tw - nw) / 2 - 0.1)), int(round((th - nh) / 2 - 0.1))
    out = np.full((th, tw, 3), fill, dtype=np.uint8)
    interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
    out[top:top + nh, left:left + nw] = cv2.resize(image_bgr, (nw, nh), interpolation=interp)
    return out, scale, (left, top)


def nms(boxes: np.ndarray, scores: np.ndarray, iou: float) -> np.ndarray:
    """Greedy non-maximum suppression: indices of the kept (N, 4) x0, y0, x1, y1 boxes, best first."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    order = np.argsort(-np.asarray(scores, dtype=np.float64), kind="stable")
    areas = np.maximum(boxes[:, 2] - boxes[:, 0], 0) * np.maximum(boxes[:, 3] - boxes[:, 1], 0)
    keep = []
    while order.size:
        i = order[0]
        keep.append(int(i))
        rest = order[1:]
        iw = np.clip(np.minimum(boxes[i, 2], boxes[rest, 2]) - np.maximum(boxes[i, 0], boxes[rest, 0]), 0, None)
        ih = np.clip(np.minimum(boxes[i, 3], boxes[rest, 3]) - np.maximum(boxes[i, 1], boxes[rest, 1]), 0, None)
        inter = iw * ih
        union = areas[i] + areas[rest] - inter
        overlap = np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)
        order = rest[overlap <= iou]
    return np.array(keep, dtype=np.int64)


def decode_yolo(output: np.ndarray, class_id: int = COCO_STOP_SIGN, num_classes: int = 80,
                conf: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
    """Boxes (N, 4; x0, y0, x1, y1 in the network's input pixels) and scores of ``class_id`` from
    a raw YOLO head: YOLOv5 ``(1, N, 5 + C)`` (cx, cy, w, h, objectness, C class scores; score =
    objectness * class) or YOLOv8 ``(1, 4 + C, N)`` (cx, cy, w, h, C class scores)."""
    out = np.asarray(output)
    if out.ndim == 3 and out.shape[0] == 1:
        out = out[0]
    if out.ndim != 2:
        raise ValueError(f"YOLO output must be (1, N, {5 + num_classes}) or (1, {4 + num_classes}, N), "
                         f"got {np.shape(output)}")
    if out.shape[1] == 5 + num_classes:
        rows = out.astype(np.float32, copy=False)
        score = rows[:, 4] * rows[:, 5 + class_id]
    elif out.shape[0] == 4 + num_classes:
        rows = out.T.astype(np.float32, copy=False)
        score = rows[:, 4 + class_id]
    else:
        raise ValueError(f"YOLO output must be (1, N, {5 + num_classes}) (YOLOv5) or "
                         f"(1, {4 + num_classes}, N) (YOLOv8), got {np.shape(output)}")
    keep = score >= conf
    cx, cy, bw, bh = (rows[keep, k] for k in range(4))
    boxes = np.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], axis=1)
    return boxes.astype(np.float64), score[keep].astype(np.float64)


class YoloOnnx:
    """A YOLO-family ONNX detector for one class (stop signs by default), on onnxruntime's CPU.

    ``path`` is the user's model file (e.g. YOLOv5n or YOLOv8n exported with a fixed input size);
    onnxruntime comes with the ``yolo`` extra (``pip install racetree[yolo]``). A missing file, a
    file that is not an ONNX model, or a model whose input is not (1, 3, H, W) or whose output is
    no YOLO head raises :class:`ModelError` saying which and why."""

    backend = "yolo"

    def __init__(self, path: str | Path, conf: float = 0.25, iou: float = 0.45,
                 class_id: int = COCO_STOP_SIGN, num_classes: int = 80, threads: int = 1):
        self.path = Path(path)
        self.conf, self.iou, self.class_id, self.num_classes = conf, iou, class_id, num_classes
        if not self.path.is_file():
            raise ModelError(f"{self.path}: no such model file")
        try:
            import onnxruntime as ort
        except ImportError as e:  # pragma: no cover - the dev install has it
            raise ModelError(f"{self.path}: the yolo backend needs onnxruntime (pip install 'racetree[yolo]')") from e
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(str(self.path), opts, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own exception types for a bad file
            raise ModelError(f"{self.path}: not a loadable ONNX model ({str(e).splitlines()[0][:200]})") from e
        inputs, outputs = self.session.get_inputs(), self.session.get_outputs()
        if len(inputs) != 1:
            raise ModelError(f"{self.path}: expected one image input, the model has {len(inputs)}")
        shape = inputs[0].shape
        ok = len(shape) == 4 and shape[1] == 3 and all(isinstance(d, int) and d > 0 for d in shape[2:])
        if not ok or (isinstance(shape[0], int) and shape[0] != 1):  # a named (dynamic) batch is fine
            raise ModelError(f"{self.path}: input {inputs[0].name!r} must be (1, 3, H, W) with a fixed H and W, "
                             f"got {shape}")
        self.input_name = inputs[0].name
        self.input_size = (int(shape[3]), int(shape[2]))  # (width, height)
        out = outputs[0].shape
        fixed = [d for d in out if isinstance(d, int)]
        if len(out) != 3 or (5 + num_classes not in fixed and 4 + num_classes not in fixed):
            raise ModelError(f"{self.path}: output {outputs[0].name!r} is not a YOLO head for {num_classes} classes: "
                             f"expected (1, N, {5 + num_classes}) or (1, {4 + num_classes}, N), got {out}")

    def detect(self, image_bgr: np.ndarray) -> list[Detection]:
        img = check_bgr(image_bgr, "YoloOnnx.detect")
        padded, scale, (left, top) = letterbox(img, self.input_size)
        blob = cv2.dnn.blobFromImage(padded, 1 / 255.0, swapRB=True)  # (1, 3, H, W) float32 RGB
        raw = self.session.run(None, {self.input_name: blob})[0]
        try:
            boxes, scores = decode_yolo(raw, self.class_id, self.num_classes, self.conf)
        except ValueError as e:
            raise ModelError(f"{self.path}: {e}") from e
        h, w = img.shape[:2]
        out = []
        for i in nms(boxes, scores, self.iou):
            x0, y0, x1, y1 = boxes[i]
            x0, x1 = ((np.array([x0, x1]) - left) / scale).clip(0, w)
            y0, y1 = ((np.array([y0, y1]) - top) / scale).clip(0, h)
            box = Box(int(math.floor(x0)), int(math.floor(y0)), int(math.ceil(x1)), int(math.ceil(y1)))
            if box.width > 0 and box.height > 0:
                out.append(Detection(box, float(scores[i]), self.backend))
        return out
