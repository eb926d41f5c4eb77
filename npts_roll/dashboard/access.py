"""Who may talk to the dashboard: the Host and Origin allow-list and the client's credential.

One :class:`Gate` is asked by both servers (the web page's HTTP server and the Foxglove
WebSocket server) before they answer anything:

* ``Host`` must name an address the dashboard serves on (any port): a page of
  ``http://evil.example`` whose name an attacker re-points at 127.0.0.1 (DNS rebinding) sends
  ``Host: evil.example`` and is refused, on loopback too;
* ``Origin``, when a browser sends one (always on a WebSocket, on every cross-origin ``fetch``),
  must be the dashboard's own page (its scheme, one of its host names, its port) or an entry of
  ``--allow-origin``; a browser's ``Sec-Fetch-Site: cross-site`` without an allowed ``Origin`` is
  refused as well (a ``<script src>`` or ``<img>`` of another site sends no ``Origin``);
* off loopback (network mode), a credential: the session cookie the page got for the pairing
  token, or the token itself (``Authorization: Bearer TOKEN`` or ``?token=TOKEN``), checked by
  :class:`npts_roll.dashboard.pairing.Pairing` (constant time, rate-limited failures).

Refusals are 403 (401 for a missing or wrong credential, 429 when rate-limited) with one log
line naming the peer, and no data. Origin: RFC 6454 sec. 7; Host: RFC 9110 sec. 7.2;
Sec-Fetch-Site: https://www.w3.org/TR/fetch-metadata/.
"""

from __future__ import annotations

import ipaddress
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from http import HTTPStatus
from typing import Any, Final
from urllib.parse import urlsplit

from .pairing import Outcome, Pairing, presented_token, session_from_cookies

#: Least time between two log lines of refusals of one peer address with one status [s].
LOG_EVERY_S: Final = 10.0
DEFAULT_PORTS: Final[Mapping[str, int]] = {"http": 80, "https": 443, "ws": 80, "wss": 443}


@dataclass(frozen=True)
class Refusal:
    """Why a request is not answered: an HTTP status and a reason for the log and the client."""

    status: HTTPStatus
    reason: str


def _always() -> bool:
    return True


@dataclass(frozen=True)
class Admitted:
    """A request let in, and on what ground: ``loopback``, ``session``, ``token`` or ``insecure``;
    ``still_valid()`` turns False when that credential is revoked or ends (a server closes the
    connection then); ``device``/``session_id``: the paired device of a session."""

    credential: str
    still_valid: Callable[[], bool] = _always
    device: str = ""
    session_id: str = ""


#: A client's value in a log line is cut to this many characters.
MAX_LOGGED_CHARS: Final = 120


def loggable(text: object, limit: int = MAX_LOGGED_CHARS) -> str:
    """``text`` as it may go into a console or log line when a client chose it: every character
    that is not printable (ESC and the rest of C0 and C1, DEL, line and paragraph separators,
    bidirectional overrides) written as a ``\\x..``/``\\u....`` escape, so no client can move the
    cursor, clear the screen, draw a fake QR code or start a line of its own; and cut to
    ``limit`` characters, with an ellipsis."""
    raw = str(text)
    cut = raw[:limit]
    out = "".join(c if c.isprintable() else c.encode("unicode_escape").decode("ascii") for c in cut)
    return out + ("..." if len(raw) > limit else "")


def host_name(text: str) -> str | None:
    """The host of a ``Host`` header (``name``, ``name:port``, ``[v6]:port``), lower case; None if malformed."""
    try:
        parts = urlsplit("//" + text.strip())
        _ = parts.port  # a port that is not a number is a malformed header
    except ValueError:
        return None
    if not parts.hostname or parts.username is not None or parts.path or parts.query:
        return None
    return parts.hostname.lower()


def origin_key(text: str) -> tuple[str, str, int] | None:
    """(scheme, host, port) of an origin such as ``https://tablet.local:8080``; None for ``null`` or junk."""
    try:
        parts = urlsplit(text.strip())
        port = parts.port
    except ValueError:
        return None
    scheme = parts.scheme.lower()
    if scheme not in DEFAULT_PORTS or not parts.hostname or parts.path not in ("", "/"):
        return None
    return scheme, parts.hostname.lower(), port if port is not None else DEFAULT_PORTS[scheme]


def url_host(host: str) -> str:
    """``host`` as it appears in a URL: an IPv6 address in brackets."""
    try:
        return f"[{host}]" if ipaddress.ip_address(host).version == 6 else host
    except ValueError:
        return host


class Gate:
    """The allow-list and the credential check shared by the HTTP and the WebSocket server.

    ``hosts``: the names and addresses the dashboard serves on (a request's ``Host`` must be one);
    ``page_port``: a callable giving the web page's port (known once its server is bound);
    ``tls``: whether the page is served over https; ``allow_origins``: further origins
    (``--allow-origin``); ``pairing``: the token and sessions to check, None on loopback or with
    ``--insecure`` (then no credential is asked); ``log``: where a refusal's line goes.
    """

    def __init__(self, *, hosts: Iterable[str], page_port: Callable[[], int], tls: bool,
                 allow_origins: Iterable[str] = (), pairing: Pairing | None = None, insecure: bool = False,
                 log: Callable[[str], None]) -> None:
        self.hosts = frozenset(h.lower().strip("[]") for h in hosts)
        self._page_port = page_port
        self.tls = tls
        self.pairing = pairing
        self.insecure = insecure
        self._log = log
        self._log_lock = threading.Lock()
        self._logged: dict[tuple[str, int], tuple[float, int]] = {}
        self.extra_origins: set[tuple[str, str, int]] = set()
        for text in allow_origins:
            key = origin_key(text)
            if key is None:
                raise ValueError(f"--allow-origin {text!r} is not an origin such as https://host:port")
            self.extra_origins.add(key)

    @property
    def paired(self) -> bool:
        """Whether clients must present a credential."""
        return self.pairing is not None

    def page_origins(self) -> set[tuple[str, str, int]]:
        scheme = "https" if self.tls else "http"
        port = self._page_port()
        return {(scheme, h, port) for h in self.hosts}

    def origin_allowed(self, origin: str) -> bool:
        key = origin_key(origin)
        return key is not None and (key in self.extra_origins or key in self.page_origins())

    def say(self, line: str) -> None:
        """One line on the dashboard's console (escaped: it may quote a client)."""
        self._log(loggable(line, 400))

    def refuse(self, peer: str, what: str, refusal: Refusal) -> Refusal:
        """Log a refusal, once per peer address and status every LOG_EVERY_S (a flood of bad
        requests must not become a flood of log lines)."""
        key = (peer_ip(peer), int(refusal.status))
        now = time.monotonic()
        with self._log_lock:
            last, quiet = self._logged.get(key, (-LOG_EVERY_S, 0))
            loud = now - last >= LOG_EVERY_S
            self._logged[key] = (now, 0) if loud else (last, quiet + 1)
            while len(self._logged) > 1024:
                self._logged.pop(next(iter(self._logged)))
        if loud:
            more = f"; {quiet} more refused since the last line" if quiet else ""
            # what and reason hold values the client chose (a path, a header): escaped and cut.
            self._log(f"refused {loggable(what)} from {loggable(peer, 60)}: {loggable(refusal.reason, 240)} "
                      f"({int(refusal.status)}){more}")
        return refusal

    def check_site(self, headers: Mapping[str, str] | Any, peer: str, what: str) -> Refusal | None:
        """The Host and Origin checks; None when both pass."""
        host_header = headers.get("Host")
        host = host_name(host_header) if host_header else None
        if host is None or host not in self.hosts:
            return self.refuse(peer, what, Refusal(HTTPStatus.FORBIDDEN, f"Host {host_header!r} is not an address "
                                                   "this dashboard serves on"))
        origin = headers.get("Origin")
        if origin is not None:
            if not self.origin_allowed(origin):
                return self.refuse(peer, what, Refusal(HTTPStatus.FORBIDDEN, f"Origin {origin!r} is not the "
                                                       "dashboard's page nor an --allow-origin entry"))
        elif (headers.get("Sec-Fetch-Site") or "none").lower() not in ("same-origin", "none"):
            return self.refuse(peer, what, Refusal(HTTPStatus.FORBIDDEN, "a request of another site "
                                                   f"(Sec-Fetch-Site {headers.get('Sec-Fetch-Site')!r})"))
        return None

    def presented(self, headers: Mapping[str, str] | Any, target: str) -> tuple[str | None, str | None]:
        """(session cookie, token) that a request carries, either may be None."""
        return (session_from_cookies(headers.get("Cookie"), secure=self.tls),
                presented_token(target, headers.get("Authorization")))

    def check_credential(self, headers: Mapping[str, str] | Any, target: str, peer: str,
                         what: str) -> Admitted | Refusal:
        """A client's credential in network mode: its session cookie, else its token."""
        if self.pairing is None:
            return Admitted("insecure" if self.insecure else "loopback")
        session_value, token = self.presented(headers, target)
        session = self.pairing.session_of(session_value)
        if session is not None:
            return Admitted("session", self.pairing.session_check(session.id), session.name, session.id)
        if token is None:
            return self.refuse(peer, what, Refusal(HTTPStatus.UNAUTHORIZED, "no session cookie and no token "
                                                   "(pair this device first)"))
        still_valid = self.pairing.token_check()  # the token as it is before the check
        verdict = self.pairing.check_token(token, peer_ip(peer))
        if verdict.ok:
            return Admitted("token", still_valid)
        # The pairing logs wrong tokens itself, once per hold-off when rate-limited.
        if verdict.outcome is Outcome.RATE_LIMITED:
            return Refusal(HTTPStatus.TOO_MANY_REQUESTS, f"too many wrong tokens: wait {verdict.retry_after_s:.0f} s")
        return Refusal(HTTPStatus.UNAUTHORIZED, "wrong token")


def peer_ip(peer: str) -> str:
    """The address part of a ``host:port`` or ``[v6]:port`` peer string."""
    if peer.startswith("["):
        return peer[1:].split("]", 1)[0]
    return peer.rsplit(":", 1)[0] if peer.count(":") == 1 else peer
