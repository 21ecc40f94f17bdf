"""Image pixel <-> ground plane, from hand-measured calibration pairs.

The car's software reasons about lane lines and sign bases on the ground, in metres, in the car
frame (x forward, y left). The course team measured four pixel/ground pairs for the ZED camera and
used the plane-to-plane homography they define; we keep that homography as *the* camera model, so
the simulator (which renders the ground through it) and the lane follower agree exactly.

The four course pairs span image rows 170-222 only and no pinhole matches their homography over
the whole image (FACTS.md; :func:`fit_pinhole` has the numbers), so a pinhole is only fitted
approximately and is meant for the *sizes* of upright objects in the simulator, never for ground
positions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np
from scipy.optimize import least_squares

INCH = 0.0254

#: The course ZED camera pairs, from the original team's lane follower (ground in inches).
COURSE_IMAGE_PX = np.array([[364, 175], [623, 170], [585, 217], [133, 222]], dtype=np.float64)
COURSE_GROUND_IN = np.array([[132.5, 3], [122, -97], [33.5, -25], [35, 35]], dtype=np.float64)
COURSE_IMAGE_SIZE = (672, 376)  # (width, height) of the rectified ZED frames


def _as_points(a: np.ndarray, name: str) -> np.ndarray:
    pts = np.asarray(a, dtype=np.float64)
    if pts.ndim == 1 and pts.shape[0] == 2:
        pts = pts[None, :]
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"{name}: expected an (N, 2) array of points, got shape {pts.shape}")
    return pts


def _apply(matrix: np.ndarray, pts: np.ndarray) -> np.ndarray:
    # Plain projective map; points at or behind the horizon come out with w <= 0 and are NaN,
    # so a caller cannot mistake a sky pixel for a far ground point.
    out = pts @ matrix[:2, :2].T + matrix[:2, 2]
    w = pts @ matrix[2, :2] + matrix[2, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        out /= np.where(w > 0, w, np.nan)[:, None]
    return out


@dataclass(frozen=True, eq=False)
class Homography:
    """A plane-to-plane map: ``matrix`` sends homogeneous image pixels to ground metres."""

    #: 3x3, image (u, v, 1) -> ground (x, y, 1), x forward, y left, metres; scaled so that w > 0
    #: on the ground side of the horizon (:meth:`from_pairs` does this).
    matrix: np.ndarray

    def __post_init__(self) -> None:
        m = np.asarray(self.matrix, dtype=np.float64)
        if m.shape != (3, 3) or not np.all(np.isfinite(m)):
            raise ValueError(f"homography matrix must be a finite 3x3 array, got {m.shape}")
        if abs(np.linalg.det(m)) < 1e-12:
            raise ValueError("homography matrix is singular (degenerate calibration pairs?)")
        object.__setattr__(self, "matrix", m)
        object.__setattr__(self, "_inverse", np.linalg.inv(m))

    @classmethod
    def from_pairs(cls, image_px: np.ndarray, ground_m: np.ndarray) -> Homography:
        """Fit from >= 4 pixel/ground pairs (exact for 4, least squares for more)."""
        img = _as_points(image_px, "image_px")
        gnd = _as_points(ground_m, "ground_m")
        if img.shape != gnd.shape:
            raise ValueError(f"image_px has {len(img)} points but ground_m has {len(gnd)}")
        if len(img) < 4:
            raise ValueError(f"a homography needs at least 4 point pairs, got {len(img)}")
        if len(img) == 4:
            matrix = cv2.getPerspectiveTransform(img.astype(np.float32), gnd.astype(np.float32))
        else:
            matrix, _ = cv2.findHomography(img, gnd, 0)
        if matrix is None or not np.all(np.isfinite(matrix)):
            raise ValueError("calibration pairs are degenerate (three or more collinear points?)")
        matrix = np.asarray(matrix, dtype=np.float64)
        # A homography is defined up to scale; fix the sign so that the homogeneous w is positive
        # on the calibrated side of the horizon, which lets _apply reject the other side.
        if matrix[2] @ np.array([img[0, 0], img[0, 1], 1.0]) < 0:
            matrix = -matrix
        return cls(matrix)

    @classmethod
    def course(cls) -> Homography:
        """The course ZED camera as mounted on the course car."""
        return cls.from_pairs(COURSE_IMAGE_PX, COURSE_GROUND_IN * INCH)

    @property
    def inverse(self) -> np.ndarray:
        """3x3 ground -> image."""
        return self._inverse  # type: ignore[attr-defined]

    def to_ground(self, uv: np.ndarray) -> np.ndarray:
        """(N, 2) pixels -> (N, 2) ground metres; NaN for pixels at or above the horizon."""
        return _apply(self.matrix, _as_points(uv, "uv"))

    def to_image(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) ground metres -> (N, 2) pixels; NaN for points behind the camera."""
        return _apply(self.inverse, _as_points(xy, "xy"))

    def horizon_v(self, u: float) -> float:
        """Image row of the horizon (the vanishing line of the ground) at column ``u``."""
        h = self.matrix
        # Ground w = h20*u + h21*v + h22 = 0 on the horizon.
        if abs(h[2, 1]) < 1e-15:
            return -math.inf
        return float(-(h[2, 0] * u + h[2, 2]) / h[2, 1])


@dataclass(frozen=True)
class Pinhole:
    """An approximate pinhole camera over a flat ground; good for object sizes, not positions."""

    f: float  # focal length, px (square pixels)
    cx: float
    cy: float
    height: float  # camera height above the ground, m
    pitch: float  # rad, positive looking down
    yaw: float  # rad, positive looking left
    roll: float  # rad, positive rotating the image clockwise as seen by the viewer
    rms_px: float = 0.0  # reprojection error of the fit
    x: float = 0.0  # camera position in the car frame (m), forward of the origin
    y: float = 0.0  # ... and to the left of it

    def rotation(self) -> np.ndarray:
        """World (x fwd, y left, z up) -> camera (x right, y down, z optical axis)."""
        return _rotation(self.yaw, self.pitch, self.roll)

    def project(self, xyz: np.ndarray) -> np.ndarray:
        """(N, 3) points in the car frame (z up from the ground) -> (N, 2) pixels; NaN behind."""
        pts = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        cam = (pts - np.array([self.x, self.y, self.height])) @ self.rotation().T
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.where(cam[:, 2] > 1e-9, cam[:, 2], np.nan)
            u = self.cx + self.f * cam[:, 0] / z
            v = self.cy + self.f * cam[:, 1] / z
        return np.stack([u, v], axis=1)

    def pixels_per_metre(self, distance: float) -> float:
        """Image scale of an upright object ``distance`` metres ahead along the optical axis."""
        return self.f / max(distance, 1e-6)


def _rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    # Base: world forward -> optical axis, world left -> -x_cam, world up -> -y_cam.
    base = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    cy_, sy_ = math.cos(yaw), math.sin(yaw)
    r_yaw = np.array([[cy_, sy_, 0.0], [-sy_, cy_, 0.0], [0.0, 0.0, 1.0]])  # world, about z
    cp, sp = math.cos(pitch), math.sin(pitch)
    r_pitch = np.array([[1.0, 0.0, 0.0], [0.0, cp, -sp], [0.0, sp, cp]])  # camera, about x
    cr, sr = math.cos(roll), math.sin(roll)
    r_roll = np.array([[cr, -sr, 0.0], [sr, cr, 0.0], [0.0, 0.0, 1.0]])  # camera, about z
    return r_roll @ r_pitch @ base @ r_yaw


def fit_pinhole(
    image_px: np.ndarray = COURSE_IMAGE_PX,
    ground_m: np.ndarray | None = None,
    image_size: tuple[int, int] = COURSE_IMAGE_SIZE,
    free_position: bool = False,
) -> Pinhole:
    """Least-squares pinhole with the principal point at the image centre.

    Unknowns: f, height, pitch, yaw, roll, and with ``free_position`` also the camera's x, y in
    the car frame. With the camera held over the car's origin, four pairs give 8 residuals for 5
    unknowns and the course pairs fit to 1-9.5 px (f ~270 px, height 0.20 m, pitch 6 deg). Letting
    the camera sit off the origin (~0.1 m behind it) they fit to under 1 px (f ~296 px, height
    0.20 m, pitch 5.4 deg, yaw 6.7 deg), yet it departs from the homography by ~6 px between the
    pairs and, since they only span image rows 170-222, by ~50 px at the bottom row; and neither
    puts the horizon where the real frames show it (row ~144, flat; both say 151-165, tilted). So:
    use it for the size of upright objects only.
    """
    img = _as_points(image_px, "image_px")
    gnd = _as_points(COURSE_GROUND_IN * INCH if ground_m is None else ground_m, "ground_m")
    if img.shape != gnd.shape or len(img) < 3:
        raise ValueError("fit_pinhole needs matching (N, 2) arrays with N >= 3")
    cx, cy = (image_size[0] - 1) / 2.0, (image_size[1] - 1) / 2.0
    xyz = np.column_stack([gnd, np.zeros(len(gnd))])

    def camera(p: np.ndarray) -> Pinhole:
        pos = (p[5], p[6]) if free_position else (0.0, 0.0)
        return Pinhole(p[0], cx, cy, p[1], p[2], p[3], p[4], x=pos[0], y=pos[1])

    def residuals(p: np.ndarray) -> np.ndarray:
        r = camera(p).project(xyz) - img
        return np.nan_to_num(r, nan=1e4).ravel()

    x0 = [300.0, 0.2, math.radians(5.0), 0.0, 0.0]
    lower = [20.0, 0.02, math.radians(-30), math.radians(-45), math.radians(-30)]
    upper = [3000.0, 2.0, math.radians(60), math.radians(45), math.radians(30)]
    scale = [100, 0.1, 0.1, 0.1, 0.1]
    if free_position:
        x0 += [0.0, 0.0]
        lower += [-1.0, -1.0]
        upper += [1.0, 1.0]
        scale += [0.1, 0.1]
    sol = least_squares(residuals, np.array(x0), bounds=(lower, upper), x_scale=scale)
    rms = float(np.sqrt(np.mean(residuals(sol.x).reshape(-1, 2) ** 2) * 2))
    return replace(camera(sol.x), rms_px=rms)
