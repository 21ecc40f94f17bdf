"""The deadman against a real router, service and observer, as separate processes on loopback.

Three kills here (the 20-kill p99 is bench/deadman.py's): SIGKILL of a driving service puts a
stop on the safety key within 300 ms (the median of the three; none may take a second: on this
shared 2-core machine at load 15 single kills reach 0.6-0.9 s, docs/benchmarks.md), the deadman
says why on racetree/events and releases when the restarted service drives again; a killed router
is noticed within 300 ms (the deadman's log, which journald keeps), and when it comes back
without the service the car sees a stop (within a second) and nothing that drives.
"""

from __future__ import annotations

import time

import pytest

from tests.deadman_rig import Rig

pytestmark = pytest.mark.slow
LIMIT_S = 0.3


def test_sigkill_of_the_service_stops_the_car_and_fresh_commands_release_it(tmp_path):
    with Rig(tmp_path) as rig:
        rig.wait_driving()
        rig.observer.put("drive", b"\x00\x01\x00\x00garbage")  # counted and dropped, not fatal
        latencies = []
        for _ in range(3):
            killed = rig.kill_service()
            latency = rig.first_stop_after(killed)
            assert latency is not None, "no stop on the safety key after the service was killed"
            latencies.append(latency)
            # the stop keeps coming at the mux's rate while the service is gone
            stops = rig.since(killed, "safety")
            assert all(speed == 0.0 for _, _, speed in stops)
            # why: the token's deletion (or, when it is late on a loaded machine, the stale drive
            # first and then the token: a deadman_reasons event)
            said = rig.events_since(killed, "deadman_stop") + rig.events_since(killed, "deadman_reasons")
            assert any("service_gone" in e["reasons"] for e in said), said
            rig.start_service()
            rig.wait_driving()
            assert rig.events_since(killed, "deadman_release"), "released without saying so"
        # Load-robust form of "within 300 ms": the median of three kills, and none near a second.
        # The per-kill p99 over 20 kills is bench/deadman.py's figure (docs/benchmarks.md).
        assert sorted(latencies)[1] < LIMIT_S and max(latencies) < 1.0, latencies
        assert rig.deadman_running()
        assert any(e.get("detail", {}).get("drive_dropped") for e in rig.deadman_log_events()), "garbage not counted"


def test_router_loss_is_noticed_and_the_car_stays_stopped_when_it_returns_without_the_service(tmp_path):
    with Rig(tmp_path) as rig:
        rig.wait_driving()
        killed = rig.kill_router()
        noticed = rig.router_lost_after(killed)
        assert noticed is not None and noticed < LIMIT_S, noticed
        rig.kill_service()  # the service dies too while the router is away: nothing may drive on
        rig.start_router()
        back = time.monotonic()
        first_stop = rig.first_stop_after(back, timeout=10)
        assert first_stop is not None, "no stop on the safety key after the router returned"
        assert first_stop < 1.0, f"the deadman's first stop came {first_stop:.3f} s after the router returned"
        time.sleep(0.3)
        assert not [s for s in rig.since(back, "drive") if s[2] > 0], "something drove with no service"
        # the deadman saw the router return and still stops for the service (its log: the
        # observer may reconnect after that event went out)
        reasons = [e for e in rig.deadman_log_events() if e["type"] == "deadman_reasons" and e["wall"] > killed]
        assert reasons and reasons[-1]["reasons"] == ["service_gone", "drive_stale"], reasons
        rig.start_service()
        rig.wait_driving()
        assert rig.events_since(back, "deadman_release")
