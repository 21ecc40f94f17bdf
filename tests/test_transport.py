"""A real zenohd killed and restarted under a driving service, with the deadman on the car side.

Zenoh re-declares the service's subscribers, publishers, queryables and liveliness token on the
new link by itself (racetree/link.py); what racetree adds is a fast connect retry and the
``router_lost`` / ``reconnected`` events. While the router is down nothing reaches the car; when
it is back the deadman's first sample on the safety key is a stop, the service's drive commands
resume within a second or so and the deadman lets go. The measured figures are in
docs/reliability.md (bench/reconnect.py).
"""

from __future__ import annotations

import json
import time

import pytest

from tests.conftest_bridge import bridge_cache_dir
from tests.deadman_rig import Rig, wall_of

pytestmark = pytest.mark.slow
ZENOHD = bridge_cache_dir() / "zenohd"
RESUME_LIMIT_S = 1.5  # ours: <= 0.5 s retry period + the handshake; Zenoh's default retry (1, 2, 4 s) misses it


def wait_for_release(rig: Rig, wall: float, timeout: float = 5.0) -> list[str]:
    """The deadman's logged event types since ``wall``, once it logged a release (or at the timeout).

    Its release can lag the first fresh drive command the car sees: after a router restart a client
    learns of the liveliness token (and of the subscribers its stops would reach) from the router's
    declarations, a moment after its link is up."""
    end = time.monotonic() + timeout
    while True:
        kinds = [e["type"] for e in rig.deadman_log_events() if e["wall"] >= wall]
        if "deadman_release" in kinds or time.monotonic() > end:
            return kinds
        time.sleep(0.05)


def service_status(rig: Rig) -> dict:
    replies = [r for r in rig.observer.get("racetree/status", timeout=2.0) if r.ok is not None]
    assert replies, "the service does not answer racetree/status (its queryable was not declared again?)"
    return json.loads(replies[0].ok.payload.to_bytes())


@pytest.mark.skipif(not ZENOHD.is_file(), reason=f"zenohd not built in {ZENOHD.parent} (scripts/build_zenoh_bridge.sh)")
def test_router_restart_stops_the_car_then_the_service_reconnects_and_drives_on(tmp_path):
    with Rig(tmp_path, zenohd=ZENOHD) as rig:
        rig.wait_driving()
        ticks_before = service_status(rig)["ticks"]["count"]
        killed, back = rig.restart_router(down_s=1.2)
        # nothing from the service reached the car while its router was down
        assert not [s for s in rig.since(killed + 0.05, "drive") if s[0] < back]
        resumed = rig.first_drive_after(back)
        assert resumed is not None, f"no drive command after the router came back; logs in {rig.dir}"
        assert resumed - back < RESUME_LIMIT_S, f"drive commands resumed {resumed - back:.3f} s after the router was back"
        # the car side: the deadman held the car stopped while its router was gone (its log:
        # journald's copy), never put anything but stops, and let go on the fresh commands
        lost_wall = wall_of(killed)
        assert rig.router_lost_after(lost_wall) is not None, "the deadman did not notice the router loss"
        rig.wait_driving()
        assert all(speed == 0.0 for _, _, speed in rig.since(killed, "safety"))
        kinds = wait_for_release(rig, lost_wall)
        assert kinds[0] == "deadman_stop" and "deadman_release" in kinds, f"the deadman did not stop, then release: {kinds}"
        # the service said what happened (a subscriber of the events key may miss `reconnected`
        # while the router's declarations reach the new link; the status keeps the recent ones)
        status = service_status(rig)  # the queryable is declared again, and the mission went on
        assert status["state"] == "running" and status["ticks"]["count"] > ticks_before
        assert status["link"]["up"] and status["link"]["losses"] == 1
        events = {e["type"]: e for e in status["recent_events"]}
        assert "router_lost" in events and events["reconnected"]["down_s"] >= 1.0, status["recent_events"]
        assert events["router_lost"]["wall"] < events["reconnected"]["wall"]
        # and the liveliness token is back: the deadman sees the service again
        tokens = [r for r in rig.observer.liveliness().get("racetree/alive/**", timeout=2.0) if r.ok is not None]
        assert [str(r.ok.key_expr) for r in tokens] == ["racetree/alive/racetree"]
