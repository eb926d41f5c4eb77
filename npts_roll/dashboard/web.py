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
tablet installs once. Over TLS when the dashboard has a certificate. One asyncio loop in a thread
of its own answers every request (aiohttp's server), behind the accept loop of
:mod:`npts_roll.dashboard.listener`: connections are capped in number, in all and per peer, from
their accept on (in their TLS handshake too), with one deadline for handshake and request head.

Actions (``POST`` to a path of ``actions``: ``/trip/end`` when the dashboard was started with
``--allow-trip-end``, ``/trip/patient-weight`` with ``--allow-patient-weight``) pass the same two
checks and, besides, must carry the header ``X-Npts-Roll-Action`` naming the action: a page of
another site cannot send that header without a CORS preflight, which this server never grants,
and an HTML form cannot send it at all. An action's body is at most :data:`MAX_ACTION_BODY` bytes
(413 beyond, before a byte of it is read) and reaches the action only after those checks.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import socket
import ssl
import threading
from collections.abc import Callable, Mapping
from concurrent.futures import Future
from http import HTTPStatus
from importlib import resources
from typing import Any, Final
from urllib.parse import urlsplit

from aiohttp import web
from aiohttp.http_exceptions import HttpProcessingError

from ..core.errors import OutputError
from .access import Admitted, Gate, Refusal, host_name, peer_ip, url_host
from .listener import HEAD_DEADLINE_S, MAX_CONNECTIONS, MAX_PER_PEER, GuardedServer, bind
from .pairing import device_name

#: A keep-alive connection silent this long is closed, and a request body must arrive within it [s].
IDLE_TIMEOUT_S: Final = 10.0
#: Longest request line and header line [bytes], and most header lines.
MAX_LINE_BYTES: Final = 8190
MAX_HEADERS: Final = 64
#: Largest body of ``POST /pair`` [bytes] (a token is 43 characters).
MAX_PAIR_BODY: Final = 1024
#: The header by which ``POST /pair`` may name the device (shown in /diagnostics and the console).
DEVICE_HEADER: Final = "X-Npts-Roll-Device"
#: The header an action's request must carry, with the action's name as its value.
ACTION_HEADER: Final = "X-Npts-Roll-Action"
#: Largest body of an action's request [bytes] (a weight is a few bytes of JSON).
MAX_ACTION_BODY: Final = 1024

#: An action: (peer, credential, body) -> (HTTP status, JSON answer). It logs what it did itself.
Action = Callable[[str, str, bytes], tuple[HTTPStatus, Mapping[str, Any]]]

CONTENT_TYPES: Final[Mapping[str, str]] = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".json": "application/json",
    ".txt": "text/plain; charset=utf-8",
    ".svg": "image/svg+xml",
    ".png": "image/png",
}
#: The page may load only its own files and talk only to its own host and its Foxglove WebSocket
#: (``{connect}``: ``'self'`` and ``wss://HOST:PORT`` of the request's own host).
CSP: Final = ("default-src 'self'; connect-src {connect}; img-src 'self' data:; "
              "style-src 'self' 'unsafe-inline'; "
              "frame-ancestors 'none'; base-uri 'none'; form-action 'self'")

CA_PAGE: Final = """<!doctype html><html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1"><title>npts-roll dashboard: install its CA</title>
<link rel="stylesheet" href="style.css"></head><body><main><section class="card wide">
<h2>Trust this dashboard on a tablet</h2>
<p>The dashboard's certificate is signed by a certificate authority made on its own machine. Install that
authority once on each tablet, then this page opens without a warning.</p>
<ol>
<li>Download <a href="ca.pem" download="npts-roll-dashboard-ca.pem">the CA certificate (ca.pem)</a>.</li>
<li>Android: Settings &rarr; Security &rarr; Encryption &amp; credentials &rarr; Install a certificate &rarr;
CA certificate. iPadOS: open the file, then Settings &rarr; Profile Downloaded &rarr; Install, and
Settings &rarr; General &rarr; About &rarr; Certificate Trust Settings &rarr; enable it.
Desktop Chromium: Settings &rarr; Privacy and security &rarr; Security &rarr; Manage certificates &rarr;
Authorities &rarr; Import.</li>
<li id="check">Before you trust it, open the <em>installed</em> certificate's details on the tablet (Android:
Settings &rarr; Security &rarr; Encryption &amp; credentials &rarr; Trusted credentials &rarr; User; iPadOS:
Settings &rarr; General &rarr; VPN &amp; Device Management; Chromium: the authority's entry, View) and check
that its SHA-256 fingerprint is the one <strong>the dashboard printed on its own console</strong>. This page
does not show it: a page that came over the very connection you are checking could show any fingerprint.
If they differ, remove the certificate and tell the team.</li>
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


class _NotTheClientsFault(logging.Filter):
    """aiohttp logs a request it cannot parse (a line too long, junk) with its traceback: that is
    a client's doing, said by the 400 it gets, and no console line; an error of the dashboard's
    own handlers is still logged."""

    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        return not isinstance(exc, (HttpProcessingError, ConnectionError, asyncio.CancelledError))


#: aiohttp's server log, without the clients' malformed requests.
_HTTP_LOG = logging.getLogger(__name__ + ".http")
_HTTP_LOG.addFilter(_NotTheClientsFault())


def _log_stderr(line: str) -> None:
    import sys

    print(f"npts-roll dashboard: {line}", file=sys.stderr, flush=True)


class StaticServer:
    """An asyncio HTTP(S) server (aiohttp's) of the page's files and its JSON, in a thread of its own.

    Connections are accepted by :class:`npts_roll.dashboard.listener.GuardedServer`: at most
    ``max_connections`` at once (the oldest not yet answered make room for a newcomer), at most
    ``max_per_peer`` from one peer, and a TLS handshake plus request head within
    :data:`HEAD_DEADLINE_S` of the accept, however slowly it trickles in. aiohttp's request parser
    (llhttp) is linear in its input and caps a line and a header at 8190 bytes.
    """

    def __init__(self, host: str, port: int, config: Callable[[], Mapping[str, Any]], *, gate: Gate | None = None,
                 ssl_context: ssl.SSLContext | None = None,
                 diagnostics: Callable[[], Mapping[str, Any]] | None = None, ca_pem: bytes | None = None,
                 ca_fingerprint: str | None = None, session_ttl_s: float = 12 * 3600.0,
                 actions: Mapping[str, tuple[str, Action]] | None = None, ws_port: Callable[[], int] | None = None,
                 max_connections: int = MAX_CONNECTIONS, max_per_peer: int = MAX_PER_PEER,
                 log: Callable[[str], None] = _log_stderr) -> None:
        self.host = host
        self._port = port
        self._config = config
        self.files = static_files()
        self._ssl = ssl_context
        self.gate = gate or Gate(hosts={host, "localhost", "127.0.0.1", "::1"}, page_port=lambda: self.port,
                                 tls=ssl_context is not None, log=log)
        self._diagnostics = diagnostics
        self._ca_pem = ca_pem
        self._ca_fingerprint = ca_fingerprint
        self._session_ttl_s = session_ttl_s
        #: URL path -> (action name, action).
        self._actions = dict(actions or {})
        self._ws_port = ws_port
        self.max_connections = max_connections
        self.max_per_peer = max_per_peer
        self._log = log
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._stopping: asyncio.Event | None = None
        self.guard: GuardedServer | None = None
        self._bound_port: int | None = None

    @property
    def port(self) -> int:
        return self._bound_port if self._bound_port is not None else self._port

    @property
    def tls(self) -> bool:
        return self._ssl is not None

    def start(self) -> None:
        try:
            sock = bind(self.host, self._port)
        except OSError as exc:
            raise OutputError(f"--port {self._port} on {self.host}: {exc.strerror or exc}; pick another") from None
        self._bound_port = int(sock.getsockname()[1])
        started: Future[None] = Future()
        self._thread = threading.Thread(target=self._run, args=(sock, started), name="npts_roll_dashboard_http",
                                        daemon=True)
        self._thread.start()
        started.result(timeout=30)

    def _run(self, sock: socket.socket, started: Future[None]) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            loop.run_until_complete(self._serve(sock, started))
        finally:
            loop.close()

    async def _serve(self, sock: socket.socket, started: Future[None]) -> None:
        loop = asyncio.get_running_loop()
        server = web.Server(self._handle, keepalive_timeout=IDLE_TIMEOUT_S, access_log=None, logger=_HTTP_LOG,
                            max_line_size=MAX_LINE_BYTES, max_field_size=MAX_LINE_BYTES, max_headers=MAX_HEADERS,
                            lingering_time=1.0, handler_cancellation=True)
        self.guard = GuardedServer(loop, server, sock, ssl_context=self._ssl, max_connections=self.max_connections,
                                   max_per_peer=self.max_per_peer, head_deadline_s=HEAD_DEADLINE_S, log=self._log)
        await self.guard.start_serving()
        self._stopping = asyncio.Event()
        started.set_result(None)
        await self._stopping.wait()
        self.guard.close()
        self.guard.close_clients()
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(server.shutdown(1.0), 2.0)

    def stop(self) -> None:
        loop = self._loop
        if loop is not None and self._thread is not None and self._thread.is_alive() and self._stopping is not None:
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(self._stopping.set)
            self._thread.join(timeout=10)
        self._thread = None

    # --- requests --------------------------------------------------------------------------------

    async def _handle(self, request: web.BaseRequest) -> web.StreamResponse:
        guard = self.guard
        if guard is not None:
            guard.admit(request.protocol)  # its head is in: no longer evictable while answered
        try:
            response = await self._answer(request)
            response.headers["Server"] = "npts-roll-dashboard"  # not aiohttp's name and version
            return response
        finally:
            if guard is not None:
                guard.pending(request.protocol)  # keep-alive: the next head has its own deadline

    def _peer(self, request: web.BaseRequest) -> str:
        address = request.transport.get_extra_info("peername") if request.transport is not None else None
        if not address:
            return "?"
        host, port = str(address[0]), address[1]
        return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"

    def _headers(self, request: web.BaseRequest, ctype: str) -> dict[str, str]:
        headers = {"Content-Type": ctype, "Cache-Control": "no-store", "X-Content-Type-Options": "nosniff",
                   "Content-Security-Policy": self._csp(request), "Referrer-Policy": "no-referrer",
                   "Cross-Origin-Resource-Policy": "same-origin"}
        if self.tls:
            headers["Strict-Transport-Security"] = "max-age=31536000"
        return headers

    def _csp(self, request: web.BaseRequest) -> str:
        """The page may load only its own files and talk only to its own Foxglove WebSocket: the
        host it was loaded from (the Host header, already checked against the allow-list), the
        port ``/config.json`` tells the page, ws or wss as the page."""
        connect = "'self'"
        host = host_name(request.headers.get("Host") or "")
        with contextlib.suppress(Exception):  # the WebSocket not running yet: the page's own origin only
            port = self._ws_port() if self._ws_port is not None else self._config().get("foxglove_port")
            if host is not None and isinstance(port, int):
                connect += f" {'wss' if self.tls else 'ws'}://{url_host(host)}:{port}"
        return CSP.format(connect=connect)

    def _refuse(self, refusal: Refusal, retry_after_s: float | None = None) -> web.Response:
        headers = {"Cache-Control": "no-store", "X-Content-Type-Options": "nosniff"}
        if refusal.status == HTTPStatus.TOO_MANY_REQUESTS and retry_after_s:
            headers["Retry-After"] = str(max(1, math.ceil(retry_after_s)))
        return web.Response(status=int(refusal.status), text=refusal.reason + "\n", headers=headers,
                            content_type="text/plain")

    @staticmethod
    def _not_found() -> web.Response:
        return web.Response(status=404, text="not part of the dashboard\n", content_type="text/plain",
                            headers={"Cache-Control": "no-store", "X-Content-Type-Options": "nosniff"})

    async def _answer(self, request: web.BaseRequest) -> web.StreamResponse:
        path = urlsplit(request.raw_path).path
        if request.method in ("GET", "HEAD"):
            return self._get(request, path)
        if request.method == "POST":
            if path in self._actions:
                return await self._act(request, path, *self._actions[path])
            return await self._pair(request, path)
        return web.Response(status=405, text="the dashboard answers GET, HEAD and POST only\n",
                            headers={"Allow": "GET, HEAD, POST", "Cache-Control": "no-store"})

    def _get(self, request: web.BaseRequest, path: str) -> web.StreamResponse:
        gate, peer = self.gate, self._peer(request)
        what = f"GET {path}"
        refusal = gate.check_site(request.headers, peer, what)
        if refusal is not None:
            return self._refuse(refusal)
        if path in ("/config.json", "/diagnostics"):
            verdict = gate.check_credential(request.headers, request.raw_path, peer, what)
            if isinstance(verdict, Refusal):
                return self._refuse(verdict)
            document = self._config() if path == "/config.json" else (self._diagnostics() if self._diagnostics else {})
            content = json.dumps({**document, "credential": verdict.credential}).encode()
            ctype = "application/json"
        elif path == "/ca.pem" and self._ca_pem is not None:
            content, ctype = self._ca_pem, "application/x-pem-file"
        elif path == "/ca.html" and self._ca_pem is not None:
            content, ctype = CA_PAGE.encode(), "text/html; charset=utf-8"
        elif path in self.files:
            content, ctype = self.files[path]
        else:
            return self._not_found()
        return web.Response(status=200, body=content, headers=self._headers(request, ctype))

    async def _body(self, request: web.BaseRequest, limit: int) -> bytes | None:
        """The request's body of at most ``limit`` bytes within IDLE_TIMEOUT_S; None if longer or slower."""
        length = request.content_length
        if length is None or not 0 <= length <= limit:
            return None if length is not None else b""
        if length == 0:  # aiohttp's readexactly(0) raises IncompleteReadError on an ended body
            return b""
        try:
            async with asyncio.timeout(IDLE_TIMEOUT_S):
                return await request.content.readexactly(length)
        except (TimeoutError, asyncio.IncompleteReadError):
            return None

    async def _pair(self, request: web.BaseRequest, path: str) -> web.StreamResponse:
        """``POST /pair`` with the token as its body: a session cookie for it (the page takes the
        token from its URL's fragment, which no request carries)."""
        gate, peer = self.gate, self._peer(request)
        refusal = gate.check_site(request.headers, peer, "POST /pair")
        if refusal is None and (path != "/pair" or not gate.paired):
            return self._not_found()
        body = await self._body(request, MAX_PAIR_BODY) if refusal is None else None
        if refusal is None and not body:
            refusal = Refusal(HTTPStatus.BAD_REQUEST, "the body of POST /pair is the token")
        if refusal is not None:
            return self._refuse(refusal)
        assert body is not None
        token = body.decode("utf-8", "replace").strip()
        pairing = gate.pairing
        assert pairing is not None  # gate.paired
        verdict = gate.check_credential({"Authorization": f"Bearer {token}"}, "/", peer, "pairing")
        if isinstance(verdict, Refusal):
            held = pairing.retry_after_s(peer_ip(peer)) if verdict.status == HTTPStatus.TOO_MANY_REQUESTS else None
            return self._refuse(verdict, held)
        name = device_name(request.headers.get(DEVICE_HEADER) or "") or f"a device at {peer_ip(peer)}"
        value = pairing.open_session(name)
        session = pairing.session_of(value)
        gate.say(f"paired {name!r} from {peer}"
                 + (f" (session {session.id}; revocable by that id)" if session is not None else ""))
        return web.Response(status=204, headers={"Set-Cookie": pairing.cookie_header(value, secure=self.tls),
                                                 "Cache-Control": "no-store"})

    async def _act(self, request: web.BaseRequest, path: str, name: str, action: Action) -> web.StreamResponse:
        gate, peer = self.gate, self._peer(request)
        what = f"POST {path}"
        refusal = gate.check_site(request.headers, peer, what)
        verdict: Admitted | Refusal | None = None
        if refusal is None:
            verdict = gate.check_credential(request.headers, request.raw_path, peer, what)
            if isinstance(verdict, Refusal):
                refusal = verdict
        if refusal is None and (request.headers.get(ACTION_HEADER) or "").strip().lower() != name:
            refusal = gate.refuse(peer, what, Refusal(
                HTTPStatus.FORBIDDEN, f"{what} must carry the header {ACTION_HEADER}: {name}"))
        body: bytes | None = None
        if refusal is None:
            length = request.content_length
            if length is not None and length > MAX_ACTION_BODY:  # refused on its header, never read
                refusal = gate.refuse(peer, what, Refusal(
                    HTTPStatus.REQUEST_ENTITY_TOO_LARGE, f"{what}: a body of at most {MAX_ACTION_BODY} bytes"))
            else:
                body = await self._body(request, MAX_ACTION_BODY)
                if body is None:
                    refusal = Refusal(HTTPStatus.BAD_REQUEST, f"{what}: the body did not arrive within "
                                                              f"{IDLE_TIMEOUT_S:g} s")
        if refusal is not None:
            return self._refuse(refusal)
        assert isinstance(verdict, Admitted) and body is not None
        # An action may wait on the node (a ROS service call): off the loop that answers the others.
        status, answer = await asyncio.get_running_loop().run_in_executor(None, action, peer, verdict.credential,
                                                                          body)
        return web.Response(status=int(status), body=json.dumps(answer).encode(),
                            headers={"Content-Type": "application/json", "Cache-Control": "no-store",
                                     "X-Content-Type-Options": "nosniff"})
