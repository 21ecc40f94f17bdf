"""Stop signs: found in a camera frame, then placed on the ground through the homography.

Two backends give the same :class:`Detection`:

- ``classical`` (the default; no model file): a stop sign is a red octagon with a white border
  and a white legend. Red pixels are grouped into outer contours; a contour must be convex and
  solid, fill its box as an octagon does (a disc fills 0.79, an octagon 0.83, a lane-shaped patch
  of red floor much less), have seven to nine corners once it is big enough to show them, carry
  white inside (the legend, once it is big enough to be drawn) and have a light border around it.
  The border is what tells a sign from a lit red lamp, whose surround is a black housing.
- ``yolo`` (:class:`YoloOnnx`): a YOLO-family detector exported to ONNX, run with onnxruntime from a
  path the user gives (COCO class 11 is "stop sign", as the original team's YOLOv5n used). This
  module does the letterbox, the decoding of YOLOv5 ``(1, N, 5 + C)`` and YOLOv8 ``(1, 4 + C, N)``
  outputs and the non-maximum suppression; no weights are shipped or fetched.

:func:`sign_ground_point` puts a box's sign on the ground. The homography holds for floor pixels
only, so the sign's *base* pixel is estimated from the box: below the box bottom by a multiple of
the box size. The original team used 1.5 box heights for their sign; the simulator's sign implies
:data:`SIM_BASE_FACTOR` for the classical box.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from skills.colour import Box, check_bgr, hue_mask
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
    v_min: int = 60
    min_px: int = 7  # smallest box side, px (the simulator's sign is 11 px high at 6 m)
    aspect: tuple[float, float] = (0.7, 1.45)  # width / height, for a box clear of the frame edge
    fill: tuple[float, float] = (0.68, 0.95)  # contour area / box area; an octagon fills 0.83
    solidity_min: float = 0.88  # contour area / convex hull area
    corners_px: int = 28  # from this size on, the polygon must show 7-9 corners ...
    legend_px: int = 30  # ... and white must be inside (the legend)
    legend_min: float = 0.04  # fraction of the box that is white, inside the contour
    white_s: int = 80  # white: low saturation ...
    white_v: int = 140  # ... and bright
    border_min: float = 0.45  # fraction of a thin ring around the red that is light, not dark
    min_score: float = 0.5


def detect_stop_signs(image_bgr: np.ndarray, model: YoloOnnx | None = None,
                      params: SignParams | None = None) -> list[Detection]:
    """Stop signs in a BGR frame, best first: the classical backend, or ``model``'s when given.

    Raises ValueError for anything that is not an HxWx3 uint8 image of at least 16 px a side."""
    if model is not None:
        return model.detect(image_bgr)
    img = check_bgr(image_bgr, "detect_stop_signs")
    p = params or SignParams()
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    red = hue_mask(hsv, p.red_hue, p.s_min, p.v_min)
    contours, _ = cv2.findContours(red, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    out = []
    for c in contours:
        x, y, w, h = cv2.boundingRect(c)
        if min(w, h) < p.min_px and max(w, h) < 2 * p.min_px:
            continue
        score = _judge_sign(c, (x, y, w, h), hsv, p)
        if score is not None:
            out.append(Detection(Box(x, y, x + w, y + h), score, "classical"))
    out.sort(key=lambda d: -d.score)
    return out


def _judge_sign(contour: np.ndarray, rect, hsv: np.ndarray, p: SignParams) -> float | None:
    x, y, w, h = rect
    rows, cols = hsv.shape[:2]
    clipped = x == 0 or y == 0 or x + w == cols or y + h == rows
    if not clipped and not (p.aspect[0] <= w / h <= p.aspect[1]):
        return None
    area = cv2.contourArea(contour)
    fill = area / float(w * h)
    if not clipped and not (p.fill[0] <= fill <= p.fill[1]):
        return None
    hull = cv2.convexHull(contour)
    hull_area = cv2.contourArea(hull)
    if hull_area <= 0 or area / hull_area < p.solidity_min:
        return None
    size = max(w, h)
    if size >= p.corners_px and not clipped:
        corners = len(cv2.approxPolyDP(hull, 0.04 * cv2.arcLength(hull, True), True))
        if not 7 <= corners <= 9:
            return None
    s, v = hsv[y:y + h, x:x + w, 1], hsv[y:y + h, x:x + w, 2]
    white = (s < p.white_s) & (v >= p.white_v)
    if size >= p.legend_px:
        inside = np.zeros((h, w), dtype=np.uint8)
        cv2.drawContours(inside, [contour - np.array([x, y])], -1, 1, -1)
        legend = np.count_nonzero(white & (inside > 0)) / float(w * h)
        if legend < p.legend_min:
            return None
    border = _border_light(hsv, x, y, w, h, p)
    if border is None or border < p.border_min:
        return None
    score = min(1.0, border) * min(1.0, area / hull_area)
    return score if score >= p.min_score else None


def _border_light(hsv: np.ndarray, x: int, y: int, w: int, h: int, p: SignParams) -> float | None:
    """Fraction of a thin ring just outside the box that is light (white or pale), None when the
    ring is off the frame. A stop sign's white border makes it so; a lamp's black housing not."""
    rows, cols = hsv.shape[:2]
    k = max(1, int(round(0.06 * max(w, h))))
    X0, Y0, X1, Y1 = max(x - k, 0), max(y - k, 0), min(x + w + k, cols), min(y + h + k, rows)
    outer = hsv[Y0:Y1, X0:X1]
    light = outer[..., 2] >= p.white_v
    inner = light[y - Y0:y - Y0 + h, x - X0:x - X0 + w]
    n = outer.shape[0] * outer.shape[1] - h * w
    if n <= 0:
        return None
    return (np.count_nonzero(light) - np.count_nonzero(inner)) / float(n)


def sign_ground_point(box: Box, homography: Homography,
                      base_factor: float = SIM_BASE_FACTOR) -> tuple[float, float] | None:
    """Where the sign of ``box`` stands on the ground: (x forward, y left) in metres in the frame
    the homography maps to (the car's), or None when that base pixel is at or above the horizon.

    The base pixel is below the box's bottom centre by ``base_factor`` times the box size. The
    size is the box height, or its width when that is larger: a sign cut by the top edge of the
    frame keeps its width. Use :data:`ORIGINAL_BASE_FACTOR` (1.5) for the original team's rule
    and :data:`SIM_BASE_FACTOR` for the classical box on the simulator's sign.
    """
    size = max(box.height, box.width)
    u = (box.x0 + box.x1) / 2.0
    v = box.y1 + base_factor * size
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
