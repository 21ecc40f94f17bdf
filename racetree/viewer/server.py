"""The web viewer's HTTP side: the page and its assets from this package, JSON from the :class:`Hub`.

Python's own threading HTTP server is enough: one user, a few requests a second, on the laptop or
the car. Every asset is a file under ``static/`` (no CDN, nothing fetched from outside), and the API
is three GET endpoints:

* ``/api/services`` - the services seen, each ``<namespace>/<name>``;
* ``/api/frame?service=ID[&index=N]`` - the snapshot at retained index N (default: the latest)
  with the blackboard then, the pose, trail, scan and events up to its time, and the status;
* ``/api/scene?service=ID`` - map, centerline, lights, signs, goals.
"""

from __future__ import annotations

import json
import mimetypes
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, urlparse

from racetree.viewer.hub import Hub

STATIC = Path(__file__).resolve().parent / "static"


def make_handler(hub: Hub) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        server_version = "racetree-view"

        def log_message(self, *args) -> None:  # no line per poll on the terminal
            pass

        def _send(self, code: int, body: bytes, content_type: str) -> None:
            self.send_response(code)
            self.send_header("Content-Type", content_type)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)

        def _json(self, obj) -> None:
            self._send(200, json.dumps(obj, separators=(",", ":")).encode(), "application/json")

        def do_GET(self) -> None:  # noqa: N802 (http.server's name)
            url = urlparse(self.path)
            q = {k: v[0] for k, v in parse_qs(url.query).items()}
            try:
                if url.path == "/api/services":
                    return self._json(hub.service_list())
                if url.path == "/api/frame":
                    index = int(q["index"]) if "index" in q else None
                    return self._json(hub.frame(q.get("service", ""), index))
                if url.path == "/api/scene":
                    return self._json(hub.scene(q.get("service", "")))
            except (KeyError, ValueError) as exc:
                return self._send(400, f"bad request: {exc}".encode(), "text/plain")
            name = "index.html" if url.path in ("/", "/index.html") else url.path.removeprefix("/static/")
            path = (STATIC / name).resolve()
            if STATIC not in path.parents or not path.is_file():
                return self._send(404, b"not found", "text/plain")
            ctype = mimetypes.guess_type(path.name)[0] or "application/octet-stream"
            self._send(200, path.read_bytes(), ctype + ("; charset=utf-8" if ctype.startswith("text/") or
                                                        ctype.endswith("javascript") else ""))

    return Handler


class ViewerServer:
    """The HTTP server on its own thread; ``port`` 0 picks a free one (see :attr:`url`)."""

    def __init__(self, hub: Hub, host: str = "127.0.0.1", port: int = 8080):
        self.httpd = ThreadingHTTPServer((host, port), make_handler(hub))
        self.httpd.daemon_threads = True
        self.url = f"http://{host}:{self.httpd.server_address[1]}/"
        self._thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    def start(self) -> ViewerServer:
        self._thread.start()
        return self

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()
