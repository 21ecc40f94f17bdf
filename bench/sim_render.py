"""The simulator camera's render, by part, on the frames of a real city drive.

    .venv/bin/python bench/sim_render.py [--seconds 20] [--passes 2] [--exact]

Drives the city engine (pure pursuit along the lane, seed 0) for ``--seconds`` and records each
frame's pose, billboards and exposure; then renders those frames again ``--passes`` times in this
process and prints ``thread_time`` per frame of the whole render and of its parts (the floor warp,
the walls, the billboards, exposure and noise), and a hash of the frames (equal across trees that
render the same bytes). Run it from two trees, alternating, to compare them. ``--exact`` renders
with the floor's levels of detail off (CameraParams.floor_lod=False: every floor pixel from the
full texture, as before them). The parts: ``warp`` (every cv2.warpPerspective of the floor),
``upsample`` (the interpolated floor pixels), ``bgr`` (BGRA -> BGR), ``mask`` (the background
beyond the floor), ``draw_walls``, ``visible_billboards``, ``place_billboards`` (their image
positions, in ``draw_billboards`` before it), ``draw_billboards``, ``degrade``
(exposure and noise); a tree without a part shows none.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import cv2  # noqa: E402

import sim.camera as camera_module  # noqa: E402
from bench.sim import drive_lane  # noqa: E402
from sim.camera import CameraParams  # noqa: E402
from sim.engine import SimConfig, Simulation  # noqa: E402
from sim.world import load_world, resolve_world  # noqa: E402


def record(seconds: float, camera: CameraParams | None = None) -> tuple[Simulation, list[tuple]]:
    world = load_world(resolve_world("city"))
    sim = Simulation(world, SimConfig(seed=0) if camera is None else SimConfig(seed=0, camera=camera))
    cam = sim.camera
    frames = []
    render = cam.render

    def recording(x, y, yaw, billboards=(), rng=None, exposure=None):
        frames.append((x, y, yaw, list(billboards), exposure))
        return render(x, y, yaw, billboards, rng, exposure)

    cam.render = recording
    sim.start()
    drive_lane(sim, world, seconds)
    cam.render = render
    return sim, frames


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--passes", type=int, default=2)
    ap.add_argument("--exact", action="store_true", help="the floor's levels of detail off")
    args = ap.parse_args()
    cv2.setNumThreads(1)  # as the simulator's process runs (sim/cli.py)
    exact = args.exact and "floor_lod" in CameraParams.__dataclass_fields__
    sim, frames = record(args.seconds, CameraParams(floor_lod=False) if exact else None)
    cam = sim.camera
    parts: dict[str, float] = {}

    def timed(name, fn):
        def wrapper(*a, **kw):
            t0 = time.thread_time()
            out = fn(*a, **kw)
            parts[name] = parts.get(name, 0.0) + time.thread_time() - t0
            return out
        return wrapper

    for name in ("_draw_walls", "_visible_billboards", "_place_billboards", "_draw_billboards", "_degrade"):
        if hasattr(cam, name):
            setattr(cam, name, timed(name.strip("_"), getattr(cam, name)))
    originals = {name: getattr(cv2, name) for name in ("warpPerspective", "cvtColor", "copyTo")}
    for name, part in (("warpPerspective", "warp"), ("cvtColor", "bgr"), ("copyTo", "mask")):
        setattr(camera_module.cv2, name, timed(part, originals[name]))
    upsample = getattr(camera_module, "_upsample", None)
    if upsample is not None:
        camera_module._upsample = timed("upsample", upsample)
    try:
        digest = hashlib.sha256()
        for x, y, yaw, billboards, exposure in frames:  # also warms every cache and kernel
            digest.update(cam.render(x, y, yaw, billboards, exposure=exposure).tobytes())
        print(f"{len(frames)} frames of a {args.seconds:g} s city drive; frames sha256 {digest.hexdigest()[:16]}")
        for k in range(args.passes):
            parts.clear()
            cam._static = None  # the first frame of a pass draws its pose afresh
            t0 = time.thread_time()
            for x, y, yaw, billboards, exposure in frames:
                cam.render(x, y, yaw, billboards, exposure=exposure)
            total = time.thread_time() - t0
            per = {name: f"{1000 * v / len(frames):.3f}" for name, v in parts.items()}
            print(f"pass {k}: render {1000 * total / len(frames):.3f} ms a frame; parts {per}; "
                  f"{time.strftime('%H:%M:%S', time.gmtime())} UTC, load {os.getloadavg()[0]:.1f}")
    finally:
        for name, fn in originals.items():
            setattr(camera_module.cv2, name, fn)
        if upsample is not None:
            camera_module._upsample = upsample
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
