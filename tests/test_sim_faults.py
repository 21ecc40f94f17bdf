"""sim/faults.py alone: the SPEC grammar and its errors, what each fault does to a sample stream
(checked on real CDR bytes), and the staleness judgement of the report."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bridges.cdr import CLOCK, IMAGE, ODOMETRY, SCAN, DecodeError
from bridges.types import Image, Odometry, Scan
from sim import cli
from sim.engine import Sample
from sim.faults import (
    FaultError,
    FaultInjector,
    garble,
    parse_fault,
    parse_faults,
    parse_max_ages,
    truncate,
)

TICK = 0.02


def scan(t: float, value: float = 2.0) -> Sample:
    return Sample("scan", t, Scan(t, -2.35, 0.0044, 0.06, 10.0, np.full(1081, value, np.float32)))


def image(t: float, level: int) -> Sample:
    return Sample("image", t, Image(t, np.full((4, 6, 3), level, np.uint8)))


def injector(*specs: str) -> FaultInjector:
    return FaultInjector(parse_faults(list(specs)), TICK, {"image": 0.02},
                         {"scan": 0.025, "image": 1 / 30, "odom": 0.02, "pose": 0.025, "clock": TICK})


def test_spec_fields_and_defaults():
    f = parse_fault("scan-dropout@20:0.5")
    assert (f.channel, f.kind, f.start, f.end, f.param) == ("scan", "dropout", 20.0, 20.5, None)
    assert parse_fault("image-delay@3:1").param == 0.2
    assert parse_fault("odom-delay@3:1,0.05").param == 0.05
    assert parse_fault("scan-corrupt@1:1,garble").param == "garble"
    assert parse_fault("scan-flood@1:1").param == 10
    assert parse_fault("clock-jump@1:1").param == -5.0 and parse_fault("clock-jump@1:1,2.5").param == 2.5
    inj = injector("clock-jump@1:1,-5", "clock-dropout@3:1")
    assert inj.clock(1.5) == (True, None, -5.0) and inj.clock(3.5) == (False, None, 0.0) and inj.clock(2.0)[2] == 0


@pytest.mark.parametrize("spec, says", [
    ("scan-dropout", "expected CHANNEL-KIND@START:DURATION"),
    ("scan-vanish@1:1", "unknown kind 'vanish'"),
    ("clock-delay@1:1", "delay applies to scan, image, odom, pose, not 'clock'"),
    ("image-nan@1:1", "nan applies to scan"),
    ("scan-dropout@x:1", "start 'x' is not a number"),
    ("scan-dropout@-1:1", "start must be >= 0"),
    ("scan-dropout@1:0", "duration must be > 0"),
    ("scan-dropout@1:inf", "duration must be finite"),
    ("scan-dropout@1:1,3", "dropout takes no parameter"),
    ("scan-corrupt@1:1,shred", "one of truncate, garble"),
    ("scan-nan@1:1,1.5", "fraction of beams must be in (0, 1]"),
    ("scan-duplicate@1:1,1", "copies must be a whole number in [2, 100]"),
    ("scan-delay@1:1,soon", "is not a number"),
    ("clock-jump@1:1,0", "seconds must not be 0"),
    ("scan-jump@1:1", "jump applies to clock"),
])
def test_bad_specs_say_what_is_wrong(spec, says):
    with pytest.raises(FaultError, match=r"--fault '" + spec.replace(".", r"\.").replace("+", r"\+") + "'") as err:
        parse_fault(spec)
    assert says in str(err.value)


def test_overlapping_windows_on_one_channel_are_refused():
    with pytest.raises(FaultError, match="windows on scan overlap"):
        parse_faults(["scan-dropout@1:1", "scan-nan@1.5:1"])
    assert len(parse_faults(["scan-dropout@1:1", "scan-nan@2:1", "odom-dropout@1:1"])) == 3


def test_max_age_items():
    assert parse_max_ages(["scan=0.1", "clock=0.3"]) == {"scan": 0.1, "clock": 0.3}
    for bad in ("scan", "lidar=0.1", "scan=0", "scan=soon"):
        with pytest.raises(FaultError, match="--max-age"):
            parse_max_ages([bad])


def test_cli_refuses_a_bad_fault_before_starting(capsys):
    assert cli.main(["--world", "track", "--fault", "scan-dropout@1"]) == 2
    assert "expected CHANNEL-KIND@START:DURATION" in capsys.readouterr().err


def test_dropout_delay_duplicate_and_flood_routing():
    inj = injector("scan-dropout@1:0.5", "odom-delay@1:0.5,0.1", "pose-duplicate@1:0.5,3", "image-flood@3:1,4")
    assert inj.route(scan(1.0), 50) == [] and len(inj.route(scan(1.5), 75)) == 1
    odom = Sample("odom", 1.02, Odometry(1.02, 0, 0, 0))
    assert [d.tick for d in inj.route(odom, 51)] == [56]  # 1.02 + 0.1 s
    assert len(inj.route(Sample("pose", 1.0, odom.value), 50)) == 3
    copies = inj.route(image(3.0, 7), 151)
    assert len(copies) == 4 and [d.excess_s for d in copies] == pytest.approx([0, 1 / 120, 2 / 120, 3 / 120])


def test_reorder_swaps_pairs_and_releases_the_last():
    inj = injector("scan-reorder@1:0.1")
    first, second, third, after = scan(1.0), scan(1.025), scan(1.05), scan(1.2)
    assert inj.route(first, 50) == []
    pair = inj.route(second, 52)
    assert [d.sample.stamp for d in pair] == [1.025, 1.0] and {d.tick for d in pair} == {52}
    assert inj.route(third, 53) == []
    assert [d.sample.stamp for d in inj.route(after, 60)] == [1.2, 1.05]


@pytest.mark.parametrize("codec, value", [
    (SCAN, scan(1.0).value), (ODOMETRY, Odometry(1.0, 1.0, 2.0, 0.3, 1.5)),
    (IMAGE, Image(1.0, np.zeros((376, 672, 3), np.uint8), "cam")), (CLOCK, 12.5)])
@pytest.mark.parametrize("spoil", [truncate, garble])
def test_corrupt_payloads_do_not_decode(codec, value, spoil):
    good = codec.encode(value)
    codec.decode(good)
    bad = spoil(good)
    assert len(bad) < len(good) or bad != good
    if codec is CLOCK and spoil is garble:  # 8 bytes of time: inverted, it runs backwards
        assert codec.decode(bad) < 0
        return
    with pytest.raises(DecodeError):
        codec.decode(bad)


def test_nan_inf_and_freeze_spoil_the_values():
    inj = injector("scan-nan@1:1,0.3", "scan-inf@3:1,1", "image-freeze@5:1")
    (d,) = inj.route(scan(1.0), 50)
    ranges = d.transform(d.sample.value).ranges
    assert np.isnan(ranges).mean() == pytest.approx(0.3, abs=0.01) and d.excess_s == 0
    (d,) = inj.route(scan(3.0), 150)
    assert np.isinf(d.transform(d.sample.value).ranges).all()
    assert inj.route(image(5.0, 10), 251)[0].transform is None
    (d,) = inj.route(image(5.1, 99), 256)
    frozen = d.transform(d.sample.value)
    assert frozen.stamp == 5.1 and (frozen.pixels == 10).all() and d.excess_s == pytest.approx(0.1)
    everything = injector("scan-nan@1:1,1").route(scan(1.0), 50)[0]
    assert everything.excess_s == math.inf  # a scan of NaN carries no news


def _drive(inj: FaultInjector, channel: str, stop_at: float | None, until: float = 4.0, news_until: float = 2.0,
           resume: float = 3.0) -> None:
    """A car at 2 m/s that stops (commanded) at ``stop_at``; the channel arrives every tick but
    carries no news between ``news_until`` and ``resume``."""
    x = 0.0
    v = 2.0
    for k in range(int(until / TICK)):
        t = k * TICK
        news = t < news_until or t >= resume
        inj.arrived(channel, t, 0.0 if news else math.inf)
        commanded = 0.0 if stop_at is not None and t >= stop_at else 2.0
        inj.commanded(t, commanded)
        v = max(0.0, v - 6.0 * TICK) if commanded == 0.0 else 2.0
        x += v * TICK
        inj.observe(t + TICK, x, 0.0, v)


def test_report_the_stop_and_the_car_that_did_not():
    ages = {"scan": 0.1, "image": 0.2, "odom": 0.2, "pose": 0.2, "clock": 0.25}
    for stop_at, moved in ((2.1, False), (None, True), (2.6, True)):
        inj = injector("scan-dropout@2:1")
        _drive(inj, "scan", stop_at)
        (entry,) = inj.report(ages, 0.1, 0.04, 3.0, 6.0)
        (stale,) = entry["stale"]
        assert stale["from_s"] == pytest.approx(2.08) and stale["until_s"] == pytest.approx(3.0)
        assert entry["moved_while_stale"] is moved, entry
        if stop_at == 2.1:
            assert entry["reaction_s"] == pytest.approx(0.02) and entry["moved_while_stale_m"] == 0
        if stop_at is None:
            assert entry["reaction_s"] is None and entry["moved_while_stale_m"] > 0.5
