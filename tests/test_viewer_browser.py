"""End to end in a real browser: the simulator and the service, ``racetree view``, headless Chromium.

Debian's chromium (``make test`` installs it, scripts/install_chromium.sh) driven by Playwright with
that executable; Playwright's own browser downloads are not used. The page must show the tree's
nodes with statuses that change as the mission runs, a map on which the car moves, and a node's
details on a click; the screenshot is left in the test's temp dir.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import REPO, free_port
from tests.test_snapshot import big_tree

CHROMIUM = shutil.which("chromium")
pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(CHROMIUM is None, reason="Debian's chromium is not installed (make test installs it)")]
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync"]


def start_viewer(port: int, *extra: str) -> tuple[subprocess.Popen, str]:
    proc = subprocess.Popen([sys.executable, "-m", "racetree", "view", "--connect", f"tcp/127.0.0.1:{port}",
                             "--port", "0", *extra], cwd=REPO, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    said = []
    for line in proc.stderr:  # "waiting for a Zenoh router" until the simulator listens, then the URL
        said.append(line)
        match = re.search(r"(http://127\.0\.0\.1:\d+/)", line)
        if match:
            return proc, match.group(1)
    raise AssertionError(f"racetree view said {said}")


def stop(proc: subprocess.Popen) -> None:
    """SIGINT, as Ctrl-C: the simulator then stops the service it started too. If that takes too
    long, SIGKILL to the process group (each process here starts its own), children included."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def statuses(page) -> dict[str, str]:
    return dict(page.eval_on_selector_all("#tree .node", "els => els.map(e => [e.dataset.name, e.dataset.status])"))


def test_view_shows_the_live_tree_the_moving_car_and_details(tmp_path: Path):
    playwright = pytest.importorskip("playwright.sync_api")
    port = free_port()
    # On simulated time paced to the wall: the mission (about 100 s) outlasts the checks on any host.
    sim = subprocess.Popen([sys.executable, "-m", "racetree", "sim", "--world", "city", "--port", str(port),
                            "--max-time", "200", "--quiet", "--realtime"], cwd=REPO,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    viewer = second = None
    try:
        viewer, url = start_viewer(port, "--world", str(REPO / "maps" / "city" / "world.yaml"))
        # A second service on the same network, in its own namespace, with a 200-node tree. Started
        # now, while the simulator (the router) runs: it ends with the mission, and the viewer keeps
        # what it saw.
        big = tmp_path / "big.yaml"
        big.write_text(big_tree(33))
        second = subprocess.Popen([sys.executable, "-m", "racetree", "run", str(big), "--profile", "local",
                                   "--mode", "client", "--connect", f"tcp/127.0.0.1:{port}",
                                   "--namespace", "car2", "--quiet"], cwd=REPO,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        with playwright.sync_playwright() as pw:
            context = pw.chromium.launch_persistent_context(
                str(tmp_path / "chromium-profile"), executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS,
                viewport={"width": 1500, "height": 950})
            try:
                page = context.new_page()
                page.goto(url)
                page.click("#services button[data-id='racetree']", timeout=60_000)  # the city service's tab
                page.wait_for_selector("#tree .node[data-name='Drive to goal']", timeout=60_000)
                seen = [statuses(page)]
                assert {"City driving", "Safety", "Mission", "Plan route", "Drive to goal"} <= set(seen[0])
                assert set(seen[0].values()) <= {"SUCCESS", "FAILURE", "RUNNING", "INVALID"}

                # The map: the car is drawn where the pose says, and it moves.
                page.wait_for_function("document.getElementById('map').dataset.car !== undefined", timeout=30_000)
                cars = [page.eval_on_selector("#map", "c => c.dataset.car")]
                deadline = time.monotonic() + 40
                while time.monotonic() < deadline:
                    time.sleep(0.5)
                    seen.append(statuses(page))
                    cars.append(page.eval_on_selector("#map", "c => c.dataset.car"))
                    moved = _distance(cars[0], cars[-1]) > 1.0
                    changed = any(s != seen[0] for s in seen)
                    if moved and changed:
                        break
                assert _distance(cars[0], cars[-1]) > 1.0, f"the car did not move on the map: {cars[0]} -> {cars[-1]}"
                assert any(s != seen[0] for s in seen), "no node changed status while the mission ran"
                pixel = page.evaluate("""() => { const c = document.getElementById('map');
                    const [x, y] = c.dataset.carPx.split(',').map(Number);
                    return Array.from(c.getContext('2d').getImageData(x, y, 1, 1).data); }""")
                assert max(pixel[:3]) < 60 and pixel[3] == 255, f"no car drawn at its pose: pixel {pixel}"
                # The planned path's colour is on the canvas too (the route PlanPath wrote).
                magenta = page.evaluate("""() => { const c = document.getElementById('map');
                    const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data; let n = 0;
                    for (let i = 0; i < d.length; i += 4) if (d[i] > 170 && d[i+1] < 60 && d[i+2] > 110) n++;
                    return n; }""")
                assert magenta > 20, "the planned path is not drawn"

                # A click on a leaf shows its parameters, keys and feedback.
                page.click("#tree .node[data-name='Plan route']")
                page.wait_for_selector("#details-table")
                details = page.inner_text("#details")
                assert "Plan route" in details and "behaviors.navigation.PlanPath" in details
                assert "param lane_offset" in details and "writes /mission/path" in details
                assert "route" in details  # its feedback: "route 50.7 m to (40.32, 14.00)"

                # The drive command and its reason, and the events.
                drive = page.inner_text("#drive")
                source = re.search(r"\u2190 (.+?):", drive)
                assert source and source.group(1) in set(seen[-1]) and "priority" in drive, drive
                assert "goal_accepted" in page.inner_text("#events")

                # The timeline rewinds to the first snapshot and comes back to live.
                page.eval_on_selector("#timeline", "t => { t.value = 0; t.dispatchEvent(new Event('input')); }")
                page.wait_for_function("document.getElementById('when').textContent.includes('snapshot 1/')")
                page.click("#live")
                page.wait_for_function("document.getElementById('when').textContent.startsWith('live')")
                page.screenshot(path=str(tmp_path / "viewer.png"))
                assert (tmp_path / "viewer.png").stat().st_size > 10_000

                # The second service (started at the top): a tab of its own, 200 nodes drawn.
                page.click("#services button[data-id='car2/racetree']", timeout=30_000)
                page.wait_for_function("document.querySelectorAll('#tree .node').length === 200", timeout=20_000)
                assert sorted(page.eval_on_selector_all("#services button", "bs => bs.map(b => b.dataset.id)")) == \
                    ["car2/racetree", "racetree"]
                assert statuses(page)["Branch 0"] == "RUNNING"
                page.click("#tree .node[data-name='Drive 7']")  # a leaf far in the wide tree
                page.wait_for_function("document.getElementById('details').innerText.includes('Drive 7')")
                took = page.evaluate("""() => { const t0 = performance.now(); state.drawnKey = null; render();
                    return performance.now() - t0; }""")
                assert took < 500, f"drawing the 200-node tree took {took:.0f} ms"
                page.screenshot(path=str(tmp_path / "viewer-200.png"))
            finally:
                context.close()
    finally:
        for proc in (second, viewer):
            if proc is not None:
                stop(proc)
        stop(sim)
    if os.environ.get("RACETREE_KEEP_SCREENSHOT"):
        shutil.copy(tmp_path / "viewer.png", os.environ["RACETREE_KEEP_SCREENSHOT"])


def _distance(a: str, b: str) -> float:
    (ax, ay, _), (bx, by, _) = (map(float, a.split(",")), map(float, b.split(",")))
    return ((ax - bx) ** 2 + (ay - by) ** 2) ** 0.5
