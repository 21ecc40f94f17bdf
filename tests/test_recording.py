"""Recording and replay: a simulated mission recorded to MCAP runs through a second service tick for tick,
and readers other than the one that wrote the file (rosbags) open it as a ROS 2 bag."""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from racetree.recording import RecordingError, read_messages, replay, select_channels
from tests.conftest import REPO, free_port, zenoh_session


def _tree_sequence(snapshots: list[dict]) -> list[tuple]:
    """What a user sees change: each snapshot's clock time, every node's status, the winner and why."""
    return [(s["time"], tuple(sorted((i, b["status"]) for i, b in s["behaviours"].items())),
             s["decision"]["source"], s["decision"]["reason"]) for s in snapshots]


@pytest.fixture(scope="module")
def recorded_run(tmp_path_factory) -> Path:
    """30 simulated seconds of the city mission, recorded by ``racetree sim --record``."""
    path = tmp_path_factory.mktemp("recording") / "run.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "racetree", "sim", "--world", "city", "--max-time", "30", "--quiet",
                             "--record", str(path)], cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    try:
        _, err = proc.communicate(timeout=240)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)  # the simulator, and the service and recorder it started
        proc.communicate()
        raise
    assert path.is_file(), err[-2000:]
    assert "racetree record:" in err, err[-2000:]
    yield path
    path.unlink()  # about 0.7 GB of camera frames: not left for pytest's kept temp dirs


@pytest.mark.slow
def test_a_recorded_mission_replays_through_a_second_service_with_the_same_tree_statuses(recorded_run: Path):
    recorded = [json.loads(data) for topic, _, data, _ in read_messages(recorded_run, ["racetree/tree"])]
    assert len(recorded) > 10 and recorded[-1]["time"] >= 29.0
    assert len({r["decision"]["source"] for r in recorded}) >= 2  # the mission did something worth comparing

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh_session("router", listen=[endpoint])
    replayed: list[dict] = []
    sub = router.declare_subscriber("racetree/tree", lambda s: replayed.append(json.loads(s.payload.to_bytes())))
    service = subprocess.Popen([sys.executable, "-m", "racetree", "run", "trees/city_driving.yaml", "--profile", "sim",
                                "--connect", endpoint, "--quiet"], cwd=REPO, stderr=subprocess.PIPE, text=True)
    try:
        # Through the CLI, as a user would: only what a service reads, at the pace it was recorded,
        # in lockstep with the service. (The recorded run was lockstep as fast as the host allowed,
        # twice real time on a quiet one; at that pace alone a service on a loaded host fell more
        # than SimClock's 256 clocks behind and skipped some, and samples put with Zenoh's default
        # congestion control were dropped: 4 of 4 replays differed beside two busy loops.)
        out = subprocess.run([sys.executable, "-m", "racetree", "replay", str(recorded_run), "--connect", endpoint,
                              "--keys", "inputs", "--rate", "1", "--wait-for", "racetree/alive/*", "--lockstep"],
                             cwd=REPO, capture_output=True, text=True, timeout=240)
        assert out.returncode == 0, out.stderr
        assert "waiting for a liveliness token on racetree/alive/*" in out.stderr
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and (not replayed or replayed[-1]["time"] < recorded[-1]["time"]):
            time.sleep(0.1)
    finally:
        service.send_signal(signal.SIGINT)
        try:
            _, err = service.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            service.kill()
            _, err = service.communicate()
        sub.undeclare()
        router.close()
    final = [s for s in replayed if s["time"] <= recorded[-1]["time"]]
    assert _tree_sequence(final) == _tree_sequence(recorded), err[-1500:]


@pytest.mark.slow
def test_the_recording_opens_in_rosbags_and_its_scans_and_images_decode(recorded_run: Path):
    from rosbags.highlevel import AnyReader

    from bridges.cdr import TYPESTORE

    # The writer's own library, checking every chunk's CRC: what it wrote is consistent.
    with recorded_run.open("rb") as f:
        reader = make_reader(f, validate_crcs=True)
        counts = {c.topic: 0 for c in reader.get_summary().channels.values()}
        for _, channel, _ in reader.iter_messages():
            counts[channel.topic] += 1
    assert counts["/scan"] > 500 and counts["/zed/zed_node/rgb/image_rect_color"] > 500 and counts["/clock"] >= 1499

    # rosbags: an independent MCAP reader and CDR decoder, the file opened as a ROS 2 bag.
    decoded = {"sensor_msgs/msg/LaserScan": 0, "sensor_msgs/msg/Image": 0}
    with AnyReader([recorded_run], default_typestore=TYPESTORE) as bag:
        types = {c.topic: c.msgtype for c in bag.connections}
        assert types["/scan"] == "sensor_msgs/msg/LaserScan" and types["/drive"] == "ackermann_msgs/msg/AckermannDriveStamped"
        assert {c.topic: c.msgcount for c in bag.connections} == counts  # rosbags sees every message
        wanted = [c for c in bag.connections if c.msgtype in decoded]
        for conn, _, raw in bag.messages(connections=wanted):
            msg = bag.deserialize(raw, conn.msgtype)
            decoded[conn.msgtype] += 1
            if conn.msgtype.endswith("Image"):
                assert msg.encoding == "bgr8" and len(msg.data) == msg.height * msg.step > 0
            else:
                assert len(msg.ranges) > 100 and msg.angle_increment > 0
    assert decoded["sensor_msgs/msg/LaserScan"] == counts["/scan"]
    assert decoded["sensor_msgs/msg/Image"] == counts["/zed/zed_node/rgb/image_rect_color"]

    # racetree's JSON channels: JSON, with their JSON Schemas in the file's metadata.
    with recorded_run.open("rb") as f:
        reader = make_reader(f)
        schemas = {m.name: m.metadata for m in reader.iter_metadata()}["racetree.json_schemas"]
        assert set(schemas) == {"racetree/goals", "racetree/status", "racetree/tree", "racetree/events"}
        for _, channel, message in reader.iter_messages(topics=["racetree/status"]):
            assert channel.message_encoding == "json" and json.loads(message.data)["tree"] == "city_driving"


def test_bad_channels_and_files_are_refused_with_the_reason(tmp_path: Path):
    with pytest.raises(RecordingError, match="unknown channel 'lidar'; channels: scan"):
        select_channels(["lidar"])
    assert select_channels(["inputs"]) == ["scan", "image", "odom", "pose", "clock", "clicked_goals", "initialpose", "goals"]
    with pytest.raises(RecordingError, match="no such file"):
        replay(tmp_path / "missing.mcap", listen=[f"tcp/127.0.0.1:{free_port()}"])
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    with pytest.raises(RecordingError, match="not a readable MCAP file"):
        replay(junk, listen=[f"tcp/127.0.0.1:{free_port()}"])
    out = subprocess.run([sys.executable, "-m", "racetree", "replay", str(junk), "--rate", "0"], cwd=REPO,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "--rate must be > 0" in out.stderr


def test_record_then_replay_keeps_order_and_payloads(tmp_path: Path, router_endpoint):
    """Small and exact: what was put is what comes back, in order, byte for byte, with its timing."""
    from bridges.cdr import CLOCK
    from racetree.profile import Profile
    from racetree.recording import Recorder

    path = tmp_path / "small.mcap"
    recorder = Recorder(path, Profile(), [router_endpoint], channels=["clock", "goals"])
    put = zenoh_session("client", connect=[router_endpoint])
    time.sleep(0.3)
    sent = []
    for i in range(20):
        payload = CLOCK.encode(i * 0.02)
        put.put("clock", payload)
        sent.append(("/clock", payload))
        if i % 5 == 0:
            goal = json.dumps({"goals": [[float(i), 1.0]]}).encode()
            put.put("racetree/goals", goal)
            sent.append(("racetree/goals", goal))
        time.sleep(0.01)
    time.sleep(0.3)
    counts = recorder.close()
    assert counts == {"clock": 20, "racetree/goals": 4}
    got = [(topic, data) for topic, _, data, _ in read_messages(path)]
    assert got == sent

    back: list[tuple[str, bytes, float]] = []
    done = threading.Event()
    put.declare_subscriber("**", lambda s: back.append((str(s.key_expr), s.payload.to_bytes(), time.monotonic())))
    t0 = time.monotonic()
    assert replay(path, [router_endpoint], rate=1.0) == 24
    done.set()
    time.sleep(0.3)
    put.close()
    assert [(("/" + k) if k == "clock" else k, d) for k, d, _ in back] == sent
    assert back[-1][2] - t0 >= 0.15  # the 20 clocks were put over ~0.2 s, and so they come back


def test_a_lockstep_replay_waits_for_the_drive_that_answers_each_clock(tmp_path: Path, router_endpoint):
    """A stand-in service that answers each clock late: the replay never gets more than LOCKSTEP_AHEAD
    clocks ahead of its answers (without lockstep all 30 are out at once); with no answer it stops."""
    from bridges.cdr import CLOCK, DRIVE
    from bridges.types import Drive
    from racetree.profile import Profile
    from racetree.recording import LOCKSTEP_AHEAD, Recorder

    path = tmp_path / "clocks.mcap"
    recorder = Recorder(path, Profile(), [router_endpoint], channels=["clock"])
    put = zenoh_session("client", connect=[router_endpoint])
    time.sleep(0.3)
    for i in range(30):
        put.put("clock", CLOCK.encode(i * 0.02))
    time.sleep(0.3)
    assert recorder.close() == {"clock": 30}

    service = zenoh_session("client", connect=[router_endpoint])
    drive = service.declare_publisher("drive")
    clocks: queue.SimpleQueue[float] = queue.SimpleQueue()
    received = [0]

    def on_clock(sample) -> None:
        received[0] += 1
        clocks.put(CLOCK.decode(sample.payload.to_bytes()))

    service.declare_subscriber("clock", on_clock)
    ahead: list[int] = []  # clocks received and not answered yet, at each answer
    stop = threading.Event()

    def answer_late() -> None:  # a service whose every tick takes 20 ms of wall time
        for answered in range(30):
            while not stop.is_set():
                try:
                    t = clocks.get(timeout=0.2)
                    break
                except queue.Empty:
                    continue
            else:
                return
            time.sleep(0.02)
            ahead.append(received[0] - answered)
            drive.put(DRIVE.encode(Drive(t, 0.0, 0.0)))

    responder = threading.Thread(target=answer_late, daemon=True)
    responder.start()
    try:
        assert replay(path, [router_endpoint], rate=100.0, lockstep=True, lockstep_timeout=10) == 30
    finally:
        stop.set()
        responder.join(timeout=5)
    assert ahead and max(ahead) <= LOCKSTEP_AHEAD, ahead

    service.close()  # nobody answers now: the replay says so instead of running ahead
    with pytest.raises(RecordingError, match="lockstep: no drive command on drive answered the clock at 0.000 s"):
        replay(path, [router_endpoint], rate=100.0, lockstep=True, lockstep_timeout=0.5)
    put.close()
