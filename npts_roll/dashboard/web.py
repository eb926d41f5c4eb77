"""The built-in web page: the files of ``static/`` and ``/config.json``, over plain HTTP.

The files are package data, read once through :mod:`importlib.resources` (so they come from the
installed wheel as well as from a checkout) and kept in memory. Only those files are served, by
their names: a request for anything else, ``..`` and encoded tricks included, is a 404 and never
touches the file system. ``/config.json`` tells the page the Foxglove WebSocket port and the
channels to subscribe to; the page connects to that port on the host it was loaded from.
"""

from __future__ import annotations

import json
import socket
import threading
from collections.abc import Callable, Mapping
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from typing import Any, Final
from urllib.parse import urlsplit

from ..core.errors import OutputError

#: A connection silent this long is closed [s].
IDLE_TIMEOUT_S: Final = 10.0

CONTENT_TYPES: Final[Mapping[str, str]] = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".json": "application/json",
    ".txt": "text/plain; charset=utf-8",
    ".svg": "image/svg+xml",
    ".png": "image/png",
}


def static_files() -> dict[str, tuple[bytes, str]]:
    """URL path -> (content, content type) of every file shipped in ``npts_roll/dashboard/static``."""
    root = resources.files(__package__).joinpath("static")
    out: dict[str, tuple[bytes, str]] = {}
    for entry in root.iterdir():
        if entry.is_file() and not entry.name.startswith("."):
            suffix = "." + entry.name.rsplit(".", 1)[-1] if "." in entry.name else ""
            out["/" + entry.name] = (entry.read_bytes(), CONTENT_TYPES.get(suffix, "application/octet-stream"))
    if "/index.html" not in out:
        raise OutputError(f"the dashboard's page is missing from {root}: is the package installed in full?")
    out["/"] = out["/index.html"]
    return out


class StaticServer:
    """A threaded HTTP server of the page's files and ``/config.json``, in a thread of its own."""

    def __init__(self, host: str, port: int, config: Callable[[], Mapping[str, Any]]) -> None:
        self.host = host
        self._port = port
        self._config = config
        self.files = static_files()
        self._httpd: ThreadingHTTPServer | None = None
        self._thread: threading.Thread | None = None

    @property
    def port(self) -> int:
        return self._httpd.server_address[1] if self._httpd is not None else self._port

    def start(self) -> None:
        files, config = self.files, self._config

        class Handler(BaseHTTPRequestHandler):
            server_version = "npts-roll-dashboard"
            sys_version = ""
            # A socket timeout per connection (socketserver.StreamRequestHandler.timeout): a client
            # that connects and sends nothing, or stops half-way (a tablet out of range), is dropped
            # instead of holding a thread of the server for ever.
            timeout = IDLE_TIMEOUT_S

            def do_GET(self) -> None:
                self._answer(body=True)

            def do_HEAD(self) -> None:
                self._answer(body=False)

            def _answer(self, *, body: bool) -> None:
                path = urlsplit(self.path).path
                if path == "/config.json":
                    content, ctype = json.dumps(config()).encode(), "application/json"
                elif path in files:
                    content, ctype = files[path]
                else:
                    self.send_error(HTTPStatus.NOT_FOUND, "not part of the dashboard")
                    return
                self.send_response(HTTPStatus.OK)
                self.send_header("Content-Type", ctype)
                self.send_header("Content-Length", str(len(content)))
                self.send_header("Cache-Control", "no-cache")
                self.send_header("X-Content-Type-Options", "nosniff")
                self.end_headers()
                if body:
                    self.wfile.write(content)

            def log_message(self, format: str, *args: Any) -> None:
                pass  # a tablet reloading the page is not news

        class Server(ThreadingHTTPServer):
            address_family = socket.AF_INET6 if ":" in self.host else socket.AF_INET

        try:
            self._httpd = Server((self.host, self._port), Handler)
        except OSError as exc:
            raise OutputError(f"--port {self._port} on {self.host}: {exc.strerror or exc}; pick another") from None
        self._httpd.daemon_threads = True
        self._thread = threading.Thread(target=self._httpd.serve_forever, kwargs={"poll_interval": 0.2},
                                        name="npts_roll_dashboard_http", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        if self._httpd is not None:
            self._httpd.shutdown()
            self._httpd.server_close()
            self._httpd = None
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None
