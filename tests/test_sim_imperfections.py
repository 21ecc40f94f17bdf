"""The real car's imperfections in the simulator, the lanes of the track, and their CLI options."""

from __future__ import annotations

import argparse
import math

import numpy as np
import pytest

from sim import cli, imperfections, track_lanes
from sim.camera import Camera, CameraParams, Exposure
from sim.car import Car, CarParams
from sim.engine import SimConfig, Simulation
from sim.testing import box_world
from sim.world import load_world, resolve_world


@pytest.fixture(scope="module")
def track():
    return load_world(resolve_world("track"))


def _settle(params: CarParams, speed: float, steer: float) -> Car:
    car = Car(params, 0.0, 0.0, 0.0)
    car.command(0.0, speed, steer)
    t = 0.0
    while t < 3.0:
        car.step(t, 0.005)
        t += 0.005
    return car


def test_car_trim_gain_and_slow_wheels():
    ideal = _settle(CarParams(), 3.0, 0.2)
    assert (ideal.state.speed, ideal.state.steer) == pytest.approx((3.0, 0.2))
    car = _settle(CarParams(steer_trim=-0.01, steer_gain=0.9, speed_gain=0.95), 3.0, 0.2)
    assert car.state.speed == pytest.approx(2.85)
    assert car.state.steer == pytest.approx(0.9 * 0.2 - 0.01)
    # The wheels stay capped at max_speed: a command above it makes up for the gain, no more.
    assert _settle(CarParams(speed_gain=0.95), 4.4, 0.0).state.speed == pytest.approx(4.0)
    assert _settle(CarParams(speed_gain=0.95), 4.0, 0.0).state.speed == pytest.approx(3.8)


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    # A small room with a lane line across it: cheap cameras (the texture is the world's size).
    return load_world(box_world(tmp_path_factory.mktemp("room"), size=(6.0, 4.0), start=(1.0, 2.5, 0.0)))


def _camera(world, **kw) -> Camera:
    return Camera(world, CameraParams(noise_std=0.0, gain_std=0.0, bias_std=0.0, **kw))


def test_camera_lights_auto_exposure_and_yaw_smear(room):
    e = Exposure(1.0, 0.0, -1)
    assert _camera(room).conditions(e, 0.0, 1.0, 2.5, 0.0, 0.5) is e  # off: the very same exposure

    def drive(cam):  # along x at 4 m/s under lights every 8 m, 30 frames a second
        return [cam.conditions(e, t, -10.0 + 4.0 * t, 0.0, 0.0, 0.0).gain for t in np.arange(0, 4, 1 / 30)]

    lit = _camera(room, light_gain=0.5, light_spacing=8.0, light_radius=2.5, exposure_time_s=0.02)
    gains = drive(lit)
    assert max(gains) > 1.15 and min(gains) < 0.9  # over-exposed coming in, dark leaving
    assert drive(_camera(room, light_gain=0.5)) == gains  # a function of the run, no randomness
    assert lit.conditions(e, 5.0, 1.0, 2.5, 0.0, 0.25).smear == pytest.approx(lit.focal * 0.25 * 0.02)
    sharp = lit.render(1.0, 2.5, 0.0, exposure=e)
    blurred = lit.render(1.0, 2.5, 0.0, exposure=Exposure(1.0, 0.0, -1, 4.0))
    # Gradient energy: a pan smears along the rows, hardly down the columns.
    across = [np.square(np.diff(img.astype(int), axis=1)).sum() for img in (sharp, blurred)]
    down = [np.square(np.diff(img.astype(int), axis=0)).sum() for img in (sharp, blurred)]
    assert across[1] < 0.75 * across[0] and down[1] > 0.9 * down[0]


def test_dropped_frames_are_drawn_from_the_seed(room):
    def images(seed, rate):
        sim = Simulation(room, SimConfig(seed=seed, lidar_enabled=False, camera=CameraParams(drop_rate=rate)))
        return [s.stamp for s in [*sim.start(), *sim.advance(2.0)] if s.channel == "image"]

    every, some = images(1, 0.0), images(1, 0.3)
    assert len(every) == 61 and 0.5 * 61 < len(some) < 0.9 * 61
    assert set(some) <= set(every) and some == images(1, 0.3)


def _args(**kw):
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    argv = []
    for k, v in kw.items():
        argv += ["--" + k.replace("_", "-")] if v is True else ["--" + k.replace("_", "-"), str(v)]
    return parser.parse_args(argv)


def test_the_realistic_set_and_overrides():
    car, cam = imperfections.chosen(_args(imperfections="realistic", speed_gain=0.9))
    assert car == {"steer_trim": -0.01, "steer_gain": 0.92, "speed_gain": 0.9}
    assert cam == {"exposure_time_s": 0.02, "light_gain": 0.5, "drop_rate": 0.05}
    assert imperfections.chosen(_args()) == ({}, {})
    assert imperfections.chosen(_args(drop_rate=0.1)) == ({}, {"drop_rate": 0.1})
    CarParams(**car), CameraParams(**cam)  # every name is a real field


def test_bad_options_exit_2(capsys):
    assert cli.run(_args(world="track", speed_gain=1.5, no_service=True)) == 2
    assert "--speed-gain must be in [0.5, 1], got 1.5" in capsys.readouterr().err
    assert cli.run(_args(world="track", lane=7, no_service=True)) == 2
    assert "--lane must be 1 to 6 on track, got 7" in capsys.readouterr().err
    assert cli.run(_args(world="city", lane=2, no_service=True)) == 2
    assert "--lane and --clockwise need a track world" in capsys.readouterr().err


def test_lanes_starts_and_floors(track):
    assert track_lanes.lane_count(track) == 6 and track_lanes.lane_of_start(track) == 1
    # Lane 1's running line, 0.3 m outside its inner line: 200 m at 0.2 m, plus 2 pi 0.1 m.
    assert track_lanes.running_line_m(track, 1) == pytest.approx(200.0 + 2 * math.pi * 0.1, abs=0.01)
    assert track_lanes.lap_floor_s(track, 3) == pytest.approx((200.0 + 2 * math.pi * 2.1) / 4.0, abs=0.01)
    for lane in (1, 3, 6):
        for cw in (False, True):
            w = track_lanes.start_in_lane(track, lane, cw)
            x, y, yaw = w.start
            assert (x, y) == pytest.approx((0.0, track.start[1] - (lane - 1)), abs=1e-3)
            assert math.cos(yaw) == pytest.approx(-1.0 if cw else 1.0)
            assert track_lanes.lane_of_start(w) == lane and w.map.is_free_world(x, y)


def test_clockwise_tree_follows_the_right_line(tmp_path):
    import yaml

    path = cli._clockwise_tree(cli.DEFAULT_TREES["track"], tmp_path)
    race = yaml.safe_load(path.read_text())["root"]["children"][1]["children"]
    assert race[1]["type"] == "FollowLane" and race[1]["side"] == "right"
    assert "side" not in race[0]["children"][0]  # CountLaps untouched
    assert path.read_text().count("side:") == 1
