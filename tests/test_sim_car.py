"""The car model against closed forms, and its limits, latency, odometry and collisions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.car import Car, CarParams, WheelOdometry
from sim.testing import box_world
from sim.world import load_world


def _settled(params: CarParams, speed: float, steer: float) -> Car:
    car = Car(params, 0.0, 0.0, 0.0)
    car.state.speed, car.state.steer = speed, steer
    car.command(-1.0, speed, steer)  # already acting
    return car


@pytest.mark.parametrize("steer", [0.1, 0.34, -0.25])
def test_constant_steer_is_the_closed_form_circle(steer):
    p = CarParams()
    v = 2.0
    car = _settled(p, v, steer)
    radius = p.wheelbase / math.tan(steer)
    t, dt = 0.0, 0.005
    for _ in range(1000):  # 5 s, more than a full circle at the tightest steer
        car.step(t, dt)
        t += dt
    heading = v * t / radius
    expected = (radius * math.sin(heading), radius * (1 - math.cos(heading)))
    assert car.state.x == pytest.approx(expected[0], abs=1e-6)
    assert car.state.y == pytest.approx(expected[1], abs=1e-6)
    assert math.cos(car.state.yaw - heading) == pytest.approx(1.0, abs=1e-9)
    # Every point is on the circle of radius L / tan(delta) around (0, R).
    assert math.hypot(car.state.x, car.state.y - radius) == pytest.approx(abs(radius), abs=1e-6)


def test_limits_and_latency():
    p = CarParams(latency_s=0.05, max_accel=2.0, max_steer_rate=1.0)
    car = Car(p, 0.0, 0.0, 0.0)
    car.command(0.0, 10.0, 1.0)  # beyond both limits
    t, dt = 0.0, 0.005
    speeds, steers = [], []
    while t < 3.0 - 1e-9:
        car.step(t, dt)
        t += dt
        speeds.append(car.state.speed)
        steers.append(car.state.steer)
    speeds, steers = np.array(speeds), np.array(steers)
    assert speeds[:10].max() == 0.0  # nothing moves during the 50 ms latency
    assert speeds[10] > 0
    assert np.diff(speeds).max() <= p.max_accel * dt + 1e-12
    assert np.diff(steers).max() <= p.max_steer_rate * dt + 1e-12
    assert speeds[-1] == pytest.approx(p.max_speed)
    assert steers[-1] == pytest.approx(p.max_steer)


def test_braking_uses_the_deceleration_limit():
    p = CarParams(latency_s=0.0)
    car = _settled(p, 3.0, 0.0)
    car.command(0.0, 0.0, 0.0)
    t = 0.0
    while car.state.speed > 0:
        car.step(t, 0.005)
        t += 0.005
    assert t == pytest.approx(3.0 / p.max_decel, abs=0.01)


def test_collision_stops_the_car_at_the_wall(tmp_path):
    world = load_world(box_world(tmp_path, size=(4.0, 3.0), start=(1.5, 2.0, 0.0)))
    p = CarParams(latency_s=0.0)
    car = Car(p, *world.start, world.map)
    car.command(0.0, 1.0, 0.0)
    t, hits = 0.0, 0
    while t < 5.0:
        hits += car.step(t, 0.005)
        t += 0.005
    assert hits > 0 and car.colliding
    front = car.state.x + p.front
    assert 4.5 - 0.06 <= front <= 4.5  # the wall starts at x = 4.5 (0.5 m wall + 4 m room)
    assert car.state.speed == 0.0
    # Backing away frees it again.
    car.command(t, -1.0, 0.0)
    for _ in range(50):
        car.step(t, 0.005)
        t += 0.005
    assert not car.colliding and car.state.speed < 0 and car.state.x + p.front < 4.41


def test_odometry_is_noisy_but_unbiased_dead_reckoning():
    p = CarParams()
    odom = WheelOdometry(p, np.random.default_rng(1))
    for _ in range(2000):
        odom.update(1.0, 0.0, 0.005)
    assert odom.x == pytest.approx(10.0, rel=0.01)
    assert abs(odom.yaw) < 0.1
    quiet = WheelOdometry(CarParams(odom_speed_noise=0.0, odom_yaw_rate_noise=0.0), np.random.default_rng(1))
    for _ in range(200):
        quiet.update(1.0, 0.5, 0.005)
    assert quiet.yaw == pytest.approx(0.5)
