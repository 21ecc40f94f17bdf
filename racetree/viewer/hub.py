"""What the viewers show, gathered from Zenoh: every service's snapshots, status, events, pose and scan.

One client session subscribes to the racetree keys and to the pose, odometry and LiDAR keys, with
and without a one-chunk namespace prefix (``car1/racetree/tree``), so every service on the network
appears, each on its own: a service is ``<namespace>/<name>`` (the name from its snapshots). A
service that was running before the viewer started is asked for its full snapshot (the
``racetree/tree`` queryable) and its scene (``racetree/scene``).

The hub keeps the last ``keep_s`` seconds (clock time) of snapshots, each with the blackboard as it
stood then, and of poses and scans, so a viewer can rewind: :meth:`Hub.frame` is the picture at
one snapshot, live or past.
"""

from __future__ import annotations

import bisect
import contextlib
import json
import threading
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import zenoh

from bridges import cdr
from racetree.bus import client_config
from racetree.profile import Profile
from racetree.scene import SCENE_KEY

POSE_HZ = 10.0  # poses kept per clock second (the trail); scans
SCAN_HZ = 4.0
SCAN_BEAMS = 360  # beams kept of a scan (every k-th)
TRAIL_POINTS = 800


@dataclass
class ServiceView:
    """One service's retained history."""

    id: str
    namespace: str
    name: str
    tree: str = ""
    snapshots: list[tuple[dict, dict]] = field(default_factory=list)  # (snapshot, blackboard then)
    times: list[float] = field(default_factory=list)  # snapshot clock times, for bisect
    board: dict[str, Any] = field(default_factory=dict)
    status: dict | None = None
    scene: dict | None = None
    received: int = 0  # snapshots ever received (the first retained one is received - len)


@dataclass
class SensorView:
    """One namespace's poses (t, x, y, yaw) and scans (t, pose, angle_min, increment, ranges)."""

    poses: deque = field(default_factory=lambda: deque(maxlen=20000))
    pose_times: deque = field(default_factory=lambda: deque(maxlen=20000))
    scans: deque = field(default_factory=lambda: deque(maxlen=4000))
    events: deque = field(default_factory=lambda: deque(maxlen=300))
    pose_source: str = ""


class Hub:
    def __init__(self, profile: Profile, connect: list[str], namespace: str | None = None,
                 keep_s: float = 300.0, world_scene: dict | None = None):
        self.profile = profile
        self.namespace = namespace or ""
        self.keep_s = keep_s
        self.world_scene = world_scene or {}
        self.services: dict[str, ServiceView] = {}
        self.sensors: dict[str, SensorView] = {}
        self._lock = threading.RLock()
        self.dropped = 0  # malformed samples skipped
        conf = client_config(connect, namespace)
        self.session = zenoh.open(conf)
        self._handles = []
        prefixes = [""] if namespace else ["", "*/"]
        json_channels = {"tree": self._on_snapshot, "status": self._on_status, "events": self._on_event}
        for prefix in prefixes:
            for channel, handler in json_channels.items():
                self._subscribe(prefix + profile.key(channel), handler)
            for channel in ("pose", "odom"):
                self._subscribe(prefix + profile.key(channel), lambda s, ch=channel: self._on_pose(s, ch))
            self._subscribe(prefix + profile.key("scan"), self._on_scan)
        self.discover()

    # --- Zenoh -----------------------------------------------------------------------------------
    def _subscribe(self, key: str, handler) -> None:
        self._handles.append(self.session.declare_subscriber(key, lambda sample: self._safe(handler, sample)))

    def _safe(self, handler, sample) -> None:
        try:
            handler(sample)
        except (ValueError, KeyError, TypeError, AttributeError, cdr.DecodeError):  # skipped and counted, not fatal
            self.dropped += 1

    def _namespace_of(self, key: str, channel: str) -> str:
        suffix = self.profile.key(channel)
        prefix = key[: -len(suffix)].rstrip("/") if key.endswith(suffix) else ""
        return prefix or self.namespace

    def discover(self, timeout: float = 1.0) -> None:
        """Ask running services for their full snapshot and scene (late join)."""
        prefixes = [""] if self.namespace else ["", "*/"]
        for prefix in prefixes:
            for reply in self.session.get(prefix + self.profile.key("tree"), timeout=timeout):
                if reply.ok is not None:
                    self._safe(self._on_snapshot, reply.ok)

    def _fetch_scene(self, view: ServiceView) -> None:
        prefix = f"{view.namespace}/" if view.namespace and not self.namespace else ""
        try:
            replies = list(self.session.get(prefix + SCENE_KEY, timeout=2.0))
        except Exception:  # session closing
            return
        for reply in replies:
            if reply.ok is None:
                continue
            scene = json.loads(reply.ok.payload.to_bytes())
            if scene.get("service", view.name) == view.name:
                with self._lock:
                    view.scene = scene
                return

    def _view(self, namespace: str, name: str, tree: str = "") -> ServiceView:
        sid = f"{namespace}/{name}" if namespace else name
        with self._lock:
            view = self.services.get(sid)
            if view is None:
                view = self.services[sid] = ServiceView(sid, namespace, name, tree)
                threading.Thread(target=self._fetch_scene, args=(view,), daemon=True).start()
            return view

    def _on_snapshot(self, sample) -> None:
        snap = json.loads(sample.payload.to_bytes())
        ns = self._namespace_of(str(sample.key_expr), "tree")
        view = self._view(ns, snap.get("service", "racetree"), snap.get("tree", ""))
        if not snap.get("behaviours"):
            return
        with self._lock:
            board = view.board
            full = snap.get("blackboard", {}).get("data")
            if full is not None:  # a full snapshot (late join): every key
                board = dict(full)
            board = {**board, **snap.get("blackboard", {}).get("changed", {})}
            if not snap.get("changed", True) and view.snapshots and view.snapshots[-1][0]["tick"] == snap["tick"]:
                view.board = board  # the queryable's copy of a snapshot we have: take its full board only
                return
            t = float(snap.get("time", 0.0))
            if view.times and t < view.times[-1]:  # the clock went back: a new run; start afresh
                view.snapshots.clear()
                view.times.clear()
            view.board = board
            view.tree = snap.get("tree", view.tree)
            view.snapshots.append((snap, board))
            view.times.append(t)
            view.received += 1
            while view.times and view.times[-1] - view.times[0] > self.keep_s:
                view.snapshots.pop(0)
                view.times.pop(0)

    def _on_status(self, sample) -> None:
        status = json.loads(sample.payload.to_bytes())
        ns = self._namespace_of(str(sample.key_expr), "status")
        view = self._view(ns, status.get("name", "racetree"), status.get("tree", ""))
        with self._lock:
            view.status = status

    def _on_event(self, sample) -> None:
        event = json.loads(sample.payload.to_bytes())
        ns = self._namespace_of(str(sample.key_expr), "events")
        with self._lock:
            self._sensor_view(ns).events.append(event)

    def _sensor_view(self, ns: str) -> SensorView:
        view = self.sensors.get(ns)
        if view is None:
            view = self.sensors[ns] = SensorView()
        return view

    def _on_pose(self, sample, channel: str) -> None:
        ns = self._namespace_of(str(sample.key_expr), channel)
        with self._lock:
            view = self._sensor_view(ns)
            if channel == "odom" and view.pose_source == "pose":
                return  # the localized pose is what the map frame means; odometry only without it
            odom = cdr.ODOMETRY.decode(sample.payload.to_bytes())
            view.pose_source = channel
            if view.pose_times and odom.stamp < view.pose_times[-1]:
                view.poses.clear()
                view.pose_times.clear()
            if view.pose_times and odom.stamp - view.pose_times[-1] < 1.0 / POSE_HZ:
                return
            view.poses.append((round(odom.stamp, 3), round(odom.x, 3), round(odom.y, 3), round(odom.yaw, 3)))
            view.pose_times.append(odom.stamp)

    def _on_scan(self, sample) -> None:
        ns = self._namespace_of(str(sample.key_expr), "scan")
        scan = cdr.SCAN.decode(sample.payload.to_bytes())
        with self._lock:
            view = self._sensor_view(ns)
            if view.scans and 0 <= scan.stamp - view.scans[-1][0] < 1.0 / SCAN_HZ:
                return
            if view.scans and scan.stamp < view.scans[-1][0]:
                view.scans.clear()
            step = max(1, len(scan.ranges) // SCAN_BEAMS)
            ranges = [round(float(r), 2) if r == r and r < 1e6 else None for r in scan.ranges[::step]]
            view.scans.append((scan.stamp, scan.angle_min, scan.angle_increment * step, ranges))

    # --- what viewers ask ------------------------------------------------------------------------
    def service_list(self) -> list[dict]:
        with self._lock:
            return [{"id": v.id, "namespace": v.namespace, "name": v.name, "tree": v.tree,
                     "snapshots": len(v.snapshots), "time": v.times[-1] if v.times else None}
                    for v in self.services.values()]

    def scene(self, sid: str) -> dict:
        with self._lock:
            view = self.services.get(sid)
            scene = dict(view.scene or {}) if view else {}
        for key, value in self.world_scene.items():  # the --world file fills what the service lacks
            scene.setdefault(key, value)
        return scene

    def frame(self, sid: str, index: int | None = None) -> dict:
        """The picture at retained snapshot ``index`` (None: the latest), with what surrounds it."""
        with self._lock:
            view = self.services.get(sid)
            if view is None or not view.snapshots:
                return {"service": sid, "snapshot": None, "count": 0,
                        "status": view.status if view else None}
            n = len(view.snapshots)
            i = n - 1 if index is None or index < 0 or index >= n else index
            snap, board = view.snapshots[i]
            t = view.times[i]
            live = i == n - 1
            sensors = self.sensors.get(view.namespace)
            pose, trail, scan, events = None, [], None, []
            if sensors is not None:
                poses = list(sensors.poses)
                end = len(poses) if live else bisect.bisect_right(list(sensors.pose_times), t + 1e-6)
                past = poses[:end]
                if past:
                    pose = past[-1]
                    step = max(1, len(past) // TRAIL_POINTS)
                    trail = [p[1:3] for p in past[::step]] + [past[-1][1:3]]
                scans = list(sensors.scans)
                if scans:
                    before = scans if live else [s for s in scans if s[0] <= t + 1e-6]
                    if before:
                        s = before[-1]
                        scan = {"t": s[0], "angle_min": s[1], "increment": s[2], "ranges": s[3]}
                evs = list(sensors.events)
                events = evs[-30:] if live else [e for e in evs if e.get("t", 0) <= t + 1e-6][-30:]
            return {"service": sid, "index": i, "count": n, "live": live, "first": view.received - n,
                    "times": [view.times[0], view.times[-1]],
                    "snapshot": {**snap, "blackboard": {"changed": snap.get("blackboard", {}).get("changed", {}),
                                                        "data": board}},
                    "status": view.status, "pose": pose, "trail": trail, "scan": scan, "events": events}

    def close(self) -> None:
        for handle in self._handles:
            with contextlib.suppress(Exception):  # the session may be closing already
                handle.undeclare()
        self.session.close()
