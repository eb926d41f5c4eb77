"""The built-in web page: the files of ``static/``, ``/config.json`` and ``/diagnostics``.

The files are package data, read once through :mod:`importlib.resources` (so they come from the
installed wheel as well as from a checkout) and kept in memory. Only those files are served, by
their names: a request for anything else, ``..`` and encoded tricks included, is a 404 and never
touches the file system. ``/config.json`` tells the page the Foxglove WebSocket port and the
channels to subscribe to; the page connects to that port on the host it was loaded from.

Every request passes the :class:`npts_roll.dashboard.access.Gate` first (``Host``, ``Origin``). In
network mode, ``/config.json`` and ``/diagnostics`` also need a credential; ``POST /pair`` (the
page, with the token of its pairing URL's fragment) trades the token for a session cookie
(``HttpOnly; Secure; SameSite=Strict``); ``/ca.pem`` and ``/ca.html`` hand out the local CA that a
tablet installs once. Over TLS when the dashboard has a certificate (the handshake is made in the
request's own thread, under its timeout, so a client that never completes it holds nothing else).

Actions (``POST`` to a path of ``actions``, today only ``/trip/end`` when the dashboard was started
with ``--allow-trip-end``) pass the same two checks and, besides, must carry the header
``X-Npts-Roll-Action`` naming the action: a page of another site cannot send that header without
a CORS preflight, which this server never grants, and an HTML form cannot send it at all.
"""

from __future__ import annotations

import contextlib
import html
import json
import socket
import ssl
import threading
from collections.abc import Callable, Mapping
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from typing import Any, Final
from urllib.parse import urlsplit

from ..core.errors import OutputError
from .access import Admitted, Gate, Refusal
from .pairing import device_name

#: A connection silent this long is closed [s].
IDLE_TIMEOUT_S: Final = 10.0
#: Largest body of ``POST /pair`` [bytes] (a token is 43 characters).
MAX_PAIR_BODY: Final = 1024
#: The header by which ``POST /pair`` may name the device (shown in /diagnostics and the console).
DEVICE_HEADER: Final = "X-Npts-Roll-Device"
#: The header an action's request must carry, with the action's name as its value.
ACTION_HEADER: Final = "X-Npts-Roll-Action"

#: An action: (peer, credential) -> (HTTP status, JSON answer). It logs what it did itself.
Action = Callable[[str, str], tuple[HTTPStatus, Mapping[str, Any]]]

CONTENT_TYPES: Final[Mapping[str, str]] = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".json": "application/json",
    ".txt": "text/plain; charset=utf-8",
    ".svg": "image/svg+xml",
    ".png": "image/png",
}
#: The page may load only its own files and talk only to its own host (ws/wss on another port).
CSP: Final = ("default-src 'self'; connect-src 'self' ws: wss:; img-src 'self' data:; "
              "style-src 'self' 'unsafe-inline'; "
              "frame-ancestors 'none'; base-uri 'none'; form-action 'self'")

CA_PAGE: Final = """<!doctype html><html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1"><title>npts-roll dashboard: install its CA</title>
<link rel="stylesheet" href="style.css"></head><body><main><section class="card wide">
<h2>Trust this dashboard on a tablet</h2>
<p>The dashboard's certificate is signed by a certificate authority made on its own machine. Install that
authority once on each tablet, then this page opens without a warning.</p>
<ol>
<li>Check that the fingerprint below is the one the dashboard printed on its console:<br>
<code id="fingerprint">{fingerprint}</code></li>
<li>Download <a href="ca.pem" download="npts-roll-dashboard-ca.pem">the CA certificate (ca.pem)</a>.</li>
<li>Android: Settings &rarr; Security &rarr; Encryption &amp; credentials &rarr; Install a certificate &rarr;
CA certificate. iPadOS: open the file, then Settings &rarr; Profile Downloaded &rarr; Install, and
Settings &rarr; General &rarr; About &rarr; Certificate Trust Settings &rarr; enable it.
Desktop Chromium: Settings &rarr; Privacy and security &rarr; Security &rarr; Manage certificates &rarr;
Authorities &rarr; Import.</li>
<li>Open the pairing link (or scan the QR code) the dashboard printed.</li>
</ol></section></main></body></html>
"""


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


def _log_stderr(line: str) -> None:
    import sys

    print(f"npts-roll dashboard: {line}", file=sys.stderr, flush=True)


class StaticServer:
    """A threaded HTTP(S) server of the page's files and its JSON, in a thread of its own."""

    def __init__(self, host: str, port: int, config: Callable[[], Mapping[str, Any]], *, gate: Gate | None = None,
                 ssl_context: ssl.SSLContext | None = None,
                 diagnostics: Callable[[], Mapping[str, Any]] | None = None, ca_pem: bytes | None = None,
                 ca_fingerprint: str | None = None, session_ttl_s: float = 12 * 3600.0,
                 actions: Mapping[str, tuple[str, Action]] | None = None) -> None:
        self.host = host
        self._port = port
        self._config = config
        self.files = static_files()
        self._ssl = ssl_context
        self.gate = gate or Gate(hosts={host, "localhost", "127.0.0.1", "::1"}, page_port=lambda: self.port,
                                 tls=ssl_context is not None, log=_log_stderr)
        self._diagnostics = diagnostics
        self._ca_pem = ca_pem
        self._ca_fingerprint = ca_fingerprint
        self._session_ttl_s = session_ttl_s
        #: URL path -> (action name, action).
        self._actions = dict(actions or {})
        self._httpd: ThreadingHTTPServer | None = None
        self._thread: threading.Thread | None = None

    @property
    def port(self) -> int:
        return self._httpd.server_address[1] if self._httpd is not None else self._port

    def start(self) -> None:
        files, config, gate, diagnostics = self.files, self._config, self.gate, self._diagnostics
        ca_pem, fingerprint, tls = self._ca_pem, self._ca_fingerprint, self._ssl is not None
        actions = self._actions

        class Handler(BaseHTTPRequestHandler):
            server_version = "npts-roll-dashboard"
            sys_version = ""
            # A socket timeout per connection (socketserver.StreamRequestHandler.timeout): a client
            # that connects and sends nothing, or stops half-way (a tablet out of range), is dropped
            # instead of holding a thread of the server for ever.
            timeout = IDLE_TIMEOUT_S

            def setup(self) -> None:
                super().setup()
                self.handshake_failed = False
                if isinstance(self.connection, ssl.SSLSocket):
                    try:
                        self.connection.do_handshake()
                    except (OSError, ssl.SSLError):  # plain HTTP on the TLS port, a bad CA, a timeout
                        self.handshake_failed = True

            def handle(self) -> None:
                if self.handshake_failed:
                    return
                with contextlib.suppress(OSError, ssl.SSLError):  # a client gone mid-request
                    super().handle()

            def do_GET(self) -> None:
                self._answer(body=True)

            def do_HEAD(self) -> None:
                self._answer(body=False)

            def do_POST(self) -> None:
                """``POST /pair`` with the token as its body: a session cookie for it (the page takes
                the token from its URL's fragment, which no request carries); or an action."""
                path = urlsplit(self.path).path
                if path in actions:
                    self._act(path, *actions[path])
                    return
                refusal = gate.check_site(self.headers, self._peer(), "POST /pair")
                if refusal is None and (path != "/pair" or not gate.paired):
                    self.send_error(HTTPStatus.NOT_FOUND, "not part of the dashboard")
                    return
                length = self._content_length()
                if refusal is None and not 0 < length <= MAX_PAIR_BODY:
                    refusal = Refusal(HTTPStatus.BAD_REQUEST, "the body of POST /pair is the token")
                if refusal is not None:
                    self._refuse(refusal)
                    return
                token = self.rfile.read(length).decode("utf-8", "replace").strip()
                verdict = gate.check_credential({"Authorization": f"Bearer {token}"}, "/", self._peer(), "pairing")
                if isinstance(verdict, Refusal):
                    self._refuse(verdict)
                    return
                pairing = gate.pairing
                assert pairing is not None  # gate.paired
                self.send_response(HTTPStatus.NO_CONTENT)
                name = device_name(self.headers.get(DEVICE_HEADER) or "") or f"a device at {self.client_address[0]}"
                value = pairing.open_session(name)
                session = pairing.session_of(value)
                gate.say(f"paired {name!r} from {self._peer()}"
                         + (f" (session {session.id}; revocable by that id)" if session is not None else ""))
                self.send_header("Set-Cookie", pairing.cookie_header(value, secure=tls))
                self.send_header("Cache-Control", "no-store")
                self.end_headers()

            def _act(self, path: str, name: str, action: Action) -> None:
                what = f"POST {path}"
                refusal = gate.check_site(self.headers, self._peer(), what)
                verdict: Admitted | Refusal | None = None
                if refusal is None:
                    verdict = gate.check_credential(self.headers, self.path, self._peer(), what)
                    if isinstance(verdict, Refusal):
                        refusal = verdict
                length = self._content_length()
                if refusal is None and (self.headers.get(ACTION_HEADER) or "").strip().lower() != name:
                    refusal = gate.refuse(self._peer(), what, Refusal(
                        HTTPStatus.FORBIDDEN, f"{what} must carry the header {ACTION_HEADER}: {name}"))
                if refusal is None and not 0 <= length <= MAX_PAIR_BODY:
                    refusal = Refusal(HTTPStatus.BAD_REQUEST, f"{what} takes no body")
                if refusal is not None:
                    self._refuse(refusal)
                    return
                if length:
                    self.rfile.read(length)
                assert isinstance(verdict, Admitted)
                status, answer = action(self._peer(), verdict.credential)
                content = json.dumps(answer).encode()
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(content)))
                self.send_header("Cache-Control", "no-store")
                self.send_header("X-Content-Type-Options", "nosniff")
                self.end_headers()
                self.wfile.write(content)

            def _content_length(self) -> int:
                """The request's Content-Length, 0 without one, -1 when it is not a number."""
                try:
                    return int(self.headers.get("Content-Length") or "0")
                except ValueError:
                    return -1

            def _peer(self) -> str:
                host, port = self.client_address[0], self.client_address[1]
                return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"

            def _refuse(self, refusal: Refusal) -> None:
                body = (refusal.reason + "\n").encode()
                self.send_response(refusal.status)
                self.send_header("Content-Type", "text/plain; charset=utf-8")
                self.send_header("Content-Length", str(len(body)))
                self.send_header("Cache-Control", "no-store")
                self.end_headers()
                self.wfile.write(body)

            def _answer(self, *, body: bool) -> None:
                what = f"GET {urlsplit(self.path).path[:80]}"
                refusal = gate.check_site(self.headers, self._peer(), what)
                if refusal is not None:
                    self._refuse(refusal)
                    return
                path = urlsplit(self.path).path
                if path in ("/config.json", "/diagnostics"):
                    verdict = gate.check_credential(self.headers, self.path, self._peer(), what)
                    if isinstance(verdict, Refusal):
                        self._refuse(verdict)
                        return
                    document = config() if path == "/config.json" else (diagnostics() if diagnostics else {})
                    content = json.dumps({**document, "credential": verdict.credential}).encode()
                    ctype = "application/json"
                elif path == "/ca.pem" and ca_pem is not None:
                    content, ctype = ca_pem, "application/x-pem-file"
                elif path == "/ca.html" and ca_pem is not None:
                    content = CA_PAGE.format(fingerprint=html.escape(fingerprint or "?")).encode()
                    ctype = "text/html; charset=utf-8"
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
                self.send_header("Content-Security-Policy", CSP)
                self.send_header("Referrer-Policy", "no-referrer")
                self.send_header("Cross-Origin-Resource-Policy", "same-origin")
                if tls:
                    self.send_header("Strict-Transport-Security", "max-age=31536000")
                self.end_headers()
                if body:
                    self.wfile.write(content)

            def log_message(self, format: str, *args: Any) -> None:
                pass  # a tablet reloading the page is not news

        ssl_context = self._ssl

        class Server(ThreadingHTTPServer):
            address_family = socket.AF_INET6 if ":" in self.host else socket.AF_INET

            def get_request(self) -> tuple[socket.socket, Any]:
                sock, address = super().get_request()
                if ssl_context is not None:
                    # The handshake is the handler thread's (Handler.setup), never the accept loop's.
                    sock = ssl_context.wrap_socket(sock, server_side=True, do_handshake_on_connect=False)
                return sock, address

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
