"""docs/viewer.png: the web viewer over a simulated city mission, in headless Chromium (`make screenshot`).

    .venv/bin/python scripts/viewer_screenshot.py [OUT.png] [--at 24]

Starts ``racetree sim`` (the city world, simulator and service) and ``racetree view``, waits until
the mission's clock passes ``--at`` seconds, clicks the route planner so the details panel is
filled, and saves the page. The same launch as tests/test_viewer_browser.py.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.conftest import free_port  # noqa: E402
from tests.test_viewer_browser import CHROMIUM, CHROMIUM_ARGS, start_viewer, stop  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", nargs="?", default=str(ROOT / "docs" / "viewer.png"))
    parser.add_argument("--at", type=float, default=24.0, help="simulated seconds into the mission")
    args = parser.parse_args()
    if CHROMIUM is None:
        print("chromium is not installed: bash scripts/install_chromium.sh", file=sys.stderr)
        return 1
    from playwright.sync_api import sync_playwright

    port = free_port()
    sim = subprocess.Popen([sys.executable, "-m", "racetree", "sim", "--world", "city", "--port", str(port),
                            "--max-time", "300", "--quiet", "--realtime"], cwd=ROOT,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    viewer = None
    try:
        viewer, url = start_viewer(port, "--world", str(ROOT / "maps" / "city" / "world.yaml"))
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": 1500, "height": 900})
            page.goto(url)
            page.wait_for_selector("#tree .node[data-name='Plan route']", timeout=90_000)
            page.wait_for_function(f"() => state.frame && state.frame.snapshot && state.frame.snapshot.time >= {args.at}",
                                   timeout=int(args.at * 1000 + 90_000))
            page.click("#tree .node[data-name='Plan route']")
            page.wait_for_selector("#details-table")
            page.wait_for_timeout(600)
            page.screenshot(path=args.out)
            browser.close()
    finally:
        if viewer is not None:
            stop(viewer)
        stop(sim)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
