"""Samples that arrive but carry no news (a scan with no returns, a frozen camera, a stream late
past its max age) do not make their input fresh; without Zenoh (tests/faults/ runs them for real)."""

from __future__ import annotations

import numpy as np
import pytest

from bridges.types import Image, Scan
from racetree import watchdog as wd
from racetree.bus import SensorInbox
from racetree.clock import SimClock, WallClock
from racetree.profile import load_profile


def scan(ranges, stamp: float = 0.0) -> Scan:
    r = np.asarray(ranges, dtype=np.float32)
    return Scan(stamp, -2.35, 4.7 / len(r), 0.06, 10.0, r)


@pytest.mark.parametrize("fill, usable", [(np.nan, False), (np.inf, False), (-np.inf, False), (30.0, False),
                                          (0.01, False), (2.0, True)])
def test_a_scan_is_usable_only_with_returns_in_its_range(fill, usable):
    assert wd.scan_usable(scan(np.full(1080, fill))) is usable


def test_a_scan_with_some_nan_or_inf_beams_stays_usable_and_too_few_returns_is_none():
    r = np.full(1080, 2.0)
    r[::3] = np.nan
    r[1::3] = np.inf  # a third of the beams left
    assert wd.scan_usable(scan(r))
    few = np.full(1080, np.nan)
    few[:50] = 2.0  # 4.6 % of the beams: below MIN_VALID_BEAMS
    assert not wd.scan_usable(scan(few))
    few[:60] = 2.0
    assert wd.scan_usable(scan(few))
    assert not wd.scan_usable(Scan(0.0, 0.0, 0.01, 0.06, 10.0, np.zeros(0, np.float32)))


def test_a_repeated_frame_is_told_from_a_noisy_one():
    rng = np.random.default_rng(1)
    frame = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)
    frames = wd.FrameRepeat()
    assert not frames.repeated(frame)
    assert frames.repeated(frame.copy())  # the same bytes again: a frozen driver
    noisy = frame.copy()
    noisy[rng.integers(0, 480, 2000), rng.integers(0, 640, 2000)] ^= 1  # sensor noise on 0.7 % of the pixels
    assert not frames.repeated(noisy)
    assert not frames.repeated(Image(0.0, frame).pixels)


def _gathered_scan_usable(s: Scan) -> bool:
    """scan_usable as numpy says it (the expression the compiled count must agree with)."""
    ok = np.count_nonzero((s.ranges >= s.range_min) & (s.ranges <= s.range_max))
    return bool(ok >= max(1, wd.MIN_VALID_BEAMS * len(s.ranges)))


@pytest.mark.filterwarnings("ignore:overflow encountered in cast")  # numpy's, at the 1e39 limits
def test_the_compiled_scan_count_agrees_with_numpy_at_the_range_limits():
    # float32 ranges against Python float limits compare in float32, as numpy does: a beam at
    # float32(0.06) (below the double 0.06) is within range_min 0.06
    edge = np.float32(0.06)
    rng = np.random.default_rng(3)
    for lo, hi in ((0.06, 10.0), (0.1, 0.3), (float(edge), 5.0), (0.0, 1e39), (-1e39, 2.0), (np.nan, 10.0)):
        for _ in range(200):
            r = rng.choice(np.array([edge, np.nextafter(edge, 0), 10.0, np.nextafter(np.float32(10), 20), 2.0,
                                     np.nan, np.inf, -np.inf, 0.3], np.float32), int(rng.integers(0, 120)))
            s = Scan(0.0, 0.0, 0.01, lo, hi, np.frombuffer(r.tobytes(), np.float32))  # read-only, as decoded
            assert wd.scan_usable(s) is _gathered_scan_usable(s), (lo, hi, r)
    one = Scan(0.0, 0.0, 0.01, 0.06, 10.0, np.array([edge], np.float32))
    assert wd.scan_usable(one) and _gathered_scan_usable(one)


def test_a_frame_on_its_payload_is_kept_and_compared_at_the_sampled_bytes():
    """Frames as decoded (read-only views on the payload's bytes) are kept, not sampled into a copy:
    the answers are those of comparing the sampled bytes, mixed with writable frames too."""
    rng = np.random.default_rng(2)
    frame = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)

    def received(pixels: np.ndarray) -> np.ndarray:  # as bridges.cdr.decode_image gives it: after a header
        return np.frombuffer(b"header" + pixels.tobytes(), np.uint8, pixels.size, 6).reshape(pixels.shape)

    frames = wd.FrameRepeat()
    assert not frames.repeated(received(frame))
    assert frames.repeated(received(frame))  # the same bytes again
    unsampled = frame.copy()
    unsampled.reshape(-1)[1] ^= 1  # not one of the sampled bytes: as before, still the same
    assert frames.repeated(received(unsampled))
    sampled = frame.copy()
    sampled.reshape(-1)[wd.FRAME_STRIDE * 40] ^= 1
    assert not frames.repeated(received(sampled))
    assert frames.repeated(sampled.copy())  # a writable frame against the kept one
    assert frames.repeated(received(sampled))  # and the kept one against a sample taken from a writable one
    assert not frames.repeated(received(frame[:47]))  # fewer samples
    assert not frames.repeated(frame)


def test_refused_samples_are_counted_do_not_refresh_and_are_in_the_reason():
    clock = SimClock()
    inbox = SensorInbox(clock, stamp_age=True)  # the sim clock's: its stamps are sim time
    clock.receive(1.0)
    assert clock.advance(float("-inf"), timeout=0.1)
    inbox.put("scan", scan(np.full(10, 2.0), 1.0))
    clock.receive(1.02)
    assert clock.advance(1.02, timeout=0.1)
    assert inbox.take()["scan"][1] == pytest.approx(1.0)  # no later than its stamp
    for _ in range(12):
        assert inbox.reject("scan", "invalid") in range(1, 13)
    assert inbox.take() == {} and inbox.rejected() == {"scan": ("invalid", 12)}
    assert inbox.summary()["scan"] == {"received": 13, "dropped": 0, "invalid": 12}
    dog = wd.InputWatchdog({"scan": 0.15})
    (st,), _ = dog.check(1.16, {"scan": 1.0}, {"scan": ["Obstacle ahead"]}, inbox.rejected())
    assert st.reason == "stale scan: 0.16 s since the last valid scan (max 0.15 s; 12 invalid)"
    inbox.put("scan", scan(np.full(10, 2.0), 1.16))
    assert inbox.rejected() == {}  # a usable one ends the run (the totals stay)
    assert inbox.summary()["scan"]["invalid"] == 12


def test_stamp_age_takes_the_header_stamp_when_older_never_when_newer():
    clock = WallClock()
    inbox = SensorInbox(clock, stamp_age=True)
    now = clock.now()
    inbox.put("scan", scan(np.full(10, 2.0), now - 0.6))  # a stream 0.6 s late
    inbox.put("odom", scan(np.full(10, 2.0), now + 5.0))  # a clock ahead: the arrival counts
    got = inbox.take()
    assert got["scan"][1] == pytest.approx(now - 0.6)
    assert 0.0 <= clock.now() - got["odom"][1] < 0.05
    off = SensorInbox(clock)  # the default for a car profile: by arrival only
    off.put("scan", scan(np.full(10, 2.0), now - 0.6))
    assert 0.0 <= clock.now() - off.take()["scan"][1] < 0.05


def test_stamp_age_is_a_profile_option_off_by_default(tmp_path):
    assert load_profile("course_car").limits.stamp_age is False
    path = tmp_path / "car.yaml"
    path.write_text("name: onboard\nlimits:\n  stamp_age: true\n")
    assert load_profile(str(path)).limits.stamp_age is True
