"""What a real car does that the ideal simulated one does not: options and the ``realistic`` set.

Every imperfection is off by default, so a run without these options is the ideal car of the
tests and the recorded laps. ``--imperfections realistic`` turns on the set below (each figure a
plausible value for a 1/10 car under hall lights, not a measurement of one car); any single
option given as well overrides its value.

| option | realistic | what it models |
|---|---:|---|
| ``--steer-trim`` | -0.01 rad | servo centred 0.6 deg to the right (outwards, counter-clockwise) |
| ``--steer-gain`` | 0.92 | the linkage gives 8 % less angle than commanded |
| ``--speed-gain`` | 0.95 | wheels 5 % slower than commanded: a sagging battery |
| ``--exposure-time`` | 0.02 s | motion blur: a yaw rate w smears a frame by focal * w * 20 ms |
| ``--light-gain`` | 0.5 | hall lights every 8 m: up to 50 % brighter under one, the auto exposure following in 0.3 s |
| ``--drop-rate`` | 0.05 | 5 % of camera frames lost |
"""

from __future__ import annotations

import argparse
import math

from sim.camera import CameraParams
from sim.car import CarParams

#: option -> (params class, field, realistic value)
OPTIONS: dict[str, tuple[type, str, float]] = {
    "steer_trim": (CarParams, "steer_trim", -0.01),
    "steer_gain": (CarParams, "steer_gain", 0.92),
    "speed_gain": (CarParams, "speed_gain", 0.95),
    "exposure_time": (CameraParams, "exposure_time_s", 0.02),
    "light_gain": (CameraParams, "light_gain", 0.5),
    "drop_rate": (CameraParams, "drop_rate", 0.05),
}
_HELP = {
    "steer_trim": "servo offset, rad (positive left)",
    "steer_gain": "servo angle per commanded angle",
    "speed_gain": "wheel speed per commanded speed (below 1: a sagging battery)",
    "exposure_time": "camera exposure, s: motion blur of focal * yaw rate * this px",
    "light_gain": "extra brightness under the hall lights (auto exposure follows in 0.3 s)",
    "drop_rate": "fraction of camera frames lost",
}
_RANGES = {"steer_trim": (-0.1, 0.1), "steer_gain": (0.5, 1.5), "speed_gain": (0.5, 1.0),
           "exposure_time": (0.0, 0.1), "light_gain": (0.0, 2.0), "drop_rate": (0.0, 0.9)}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--imperfections", choices=("none", "realistic"), default="none",
                        help="a set of car and camera imperfections (sim/imperfections.py; default none)")
    for name, (cls, fld, real) in OPTIONS.items():
        ideal = getattr(cls(), fld)
        parser.add_argument(f"--{name.replace('_', '-')}", type=float, default=None,
                            help=f"{_HELP[name]} (ideal {ideal:g}, realistic {real:g})")


def chosen(args: argparse.Namespace) -> tuple[dict[str, float], dict[str, float]]:
    """(CarParams fields, CameraParams fields) the options ask for; ValueError names a bad one."""
    car: dict[str, float] = {}
    camera: dict[str, float] = {}
    for name, (cls, fld, real) in OPTIONS.items():
        value = getattr(args, name, None)
        if value is None:
            if getattr(args, "imperfections", "none") != "realistic":
                continue
            value = real
        lo, hi = _RANGES[name]
        if not (math.isfinite(value) and lo <= value <= hi):
            raise ValueError(f"--{name.replace('_', '-')} must be in [{lo:g}, {hi:g}], got {value}")
        (car if cls is CarParams else camera)[fld] = float(value)
    return car, camera
