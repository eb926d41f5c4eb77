"""Pairing: a secret token that a client shows once, in exchange for a session cookie.

Off loopback every client of the dashboard needs a credential. The dashboard holds one pairing
token (:func:`new_token` at start, or :func:`read_token_file`); its console shows a pairing URL and
a QR code of it (:func:`pairing_url`, :func:`qr_terminal`). The page takes the token from the URL
and trades it for a session cookie (:meth:`Pairing.open_session`, :meth:`Pairing.cookie_header`),
which the WebSocket then checks (:meth:`Pairing.check_session`). A client without a browser (a
script, Lichtblick) presents the token itself on each connection (:meth:`Pairing.check_token`).

* Tokens compare in constant time: SHA-256 digests of the presented and the real token through
  :func:`hmac.compare_digest`, so neither the content nor the length of the real one leaks.
* Wrong tokens are rate-limited per peer, with back-off; the right token is never refused, so no
  stranger can lock the team out (a token of 128 bits and more cannot be guessed at any rate).
  Each wrong token is logged with the peer's address (``logging``, logger
  ``npts_roll.dashboard.pairing``, or a callback). The memory of peers is bounded.
* Sessions are one per paired device (named, with a public id), bounded in number, ending
  ``session_ttl_s`` after they were opened; a cookie is the session's id signed with a key
  (itsdangerous), which a :class:`SessionStore` keeps in the state directory with the sessions, so
  they survive a restart. :meth:`Pairing.revoke` ends one, :meth:`Pairing.rotate` every one and
  the old token; the revocation listeners (the servers) then close the connections admitted on them.

The clock is an argument (``time.monotonic`` by default): session ends and rate windows do not move
when the wall clock is set.
"""

from __future__ import annotations

import contextlib
import enum
import hashlib
import hmac
import io
import ipaddress
import json
import logging
import os
import secrets
import stat
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Final
from urllib.parse import parse_qs, quote, urlsplit, urlunsplit

import segno
from itsdangerous import BadData, URLSafeSerializer

from ..core.errors import NptsRollError

log = logging.getLogger(__name__)

#: Random bytes in a new token or session value: 256 bits, 43 URL-safe characters.
TOKEN_BYTES: Final = 32
#: The shortest token accepted from a file: 22 base64url characters carry 128 bits.
MIN_TOKEN_CHARS: Final = 22
#: Longer presented tokens are wrong without being hashed (a client sending megabytes).
MAX_TOKEN_CHARS: Final = 512
#: Characters a token may have: RFC 3986 "unreserved", so it goes unescaped into a URL, a query
#: and an ``Authorization: Bearer`` header (RFC 6750 b64token).
TOKEN_ALPHABET: Final = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789-._~")
#: Cookie names. ``__Host-`` makes a browser take the cookie only from a secure origin, for this
#: host, path ``/`` (RFC 6265bis sec. 4.1.3.2): no other site or plain-HTTP page can plant one.
COOKIE_SECURE: Final = "__Host-npts_roll_session"
COOKIE_PLAIN: Final = "npts_roll_session"
#: A longer ``Cookie`` header is not read (browsers send at most a few kB for one host).
MAX_COOKIE_HEADER_CHARS: Final = 8192


class PairingError(NptsRollError):
    """A token file or token that cannot be used."""


def new_token() -> str:
    """A fresh pairing token: 256 random bits from :mod:`secrets`, URL-safe base64 (43 characters)."""
    return secrets.token_urlsafe(TOKEN_BYTES)


def token_fingerprint(token: str) -> str:
    """What names a token in a log without giving it away: ``sha256:`` and the first 16 hex
    digits of its SHA-256 (64 bits: enough to tell two tokens apart, nothing to guess it by)."""
    return "sha256:" + hashlib.sha256(token.encode("utf-8")).hexdigest()[:16]


def check_token_text(token: str, where: str = "the token") -> str:
    """``token`` if it is a usable pairing token, else a :class:`PairingError` saying why."""
    if len(token) < MIN_TOKEN_CHARS:
        raise PairingError(f"{where} is {len(token)} characters long; a token needs at least {MIN_TOKEN_CHARS} "
                           "(128 random bits): leave the file out to have one made")
    if len(token) > MAX_TOKEN_CHARS:
        raise PairingError(f"{where} is {len(token)} characters long; at most {MAX_TOKEN_CHARS}")
    bad = sorted(set(token) - TOKEN_ALPHABET)
    if bad:
        raise PairingError(f"{where} has characters a URL would have to escape ({''.join(bad)!r}); "
                           "use letters, digits and - . _ ~ only")
    return token


def read_token_file(path: Path) -> str:
    """The token in ``path`` (one line; surrounding white space ignored).

    Refused: a file that group or others may read or write (the token is a password), one that is
    not a regular file, and a token that is empty, short or not URL-safe.
    """
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
    except FileNotFoundError:
        raise PairingError(f"the token file {path} does not exist") from None
    except OSError as exc:
        raise PairingError(f"cannot open the token file {path}: {exc.strerror}"
                           + (" (a symbolic link is not followed)" if os.path.islink(path) else "")) from None
    with os.fdopen(fd, "rb") as f:
        # The rights of the file opened, not of whatever the name points to a moment later.
        st = os.fstat(f.fileno())
        if not stat.S_ISREG(st.st_mode):
            raise PairingError(f"the token file {path} is not a regular file")
        if st.st_mode & 0o077:
            raise PairingError(f"the token file {path} is open to other users (mode {stat.filemode(st.st_mode)}): "
                               f"chmod 600 {path}")
        data = f.read(MAX_TOKEN_CHARS + 64)
    try:
        text = data.decode("ascii").strip()
    except UnicodeDecodeError:
        raise PairingError(f"the token file {path} is not ASCII text") from None
    if not text:
        raise PairingError(f"the token file {path} is empty")
    return check_token_text(text, f"the token in {path}")


def write_token_file(path: Path, token: str) -> None:
    """Write ``token`` to ``path``: created 0600 (never wider, not even for a moment), through a
    temporary file and a rename so a reader sees the old token or the new one."""
    path = Path(path)
    check_token_text(token)
    _write_private(path, (token + "\n").encode("ascii"), what=f"the token file {path}")


def _write_private(path: Path, data: bytes, *, what: str) -> None:
    """``data`` into ``path`` through a temporary file and a rename, created 0600 (never wider,
    not even for a moment, whatever the umask) in a folder made 0700 if missing."""
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with contextlib.suppress(FileNotFoundError):
        tmp.unlink()
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
        try:
            os.fchmod(fd, 0o600)
            os.write(fd, data)
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise PairingError(f"cannot write {what}: {exc.strerror}") from None


def ensure_token_file(path: Path, *, rotate: bool = False) -> tuple[str, bool]:
    """The token of ``path``, or a new one written there when the file is missing or ``rotate``.
    Returns the token and whether it is new."""
    path = Path(path)
    if not rotate and (path.exists() or path.is_symlink()):
        return read_token_file(path), False
    token = new_token()
    write_token_file(path, token)
    return token, True


def _digest(value: str) -> bytes:
    return hashlib.sha256(value.encode("utf-8", "surrogatepass")).digest()


def peer_key(peer: str) -> str:
    """What rate limits count by: the address; an IPv6 address by its /64 (one host may hold a
    whole /64, RFC 4291 sec. 2.5.1), an IPv4-mapped one as its IPv4. A peer given with a port
    ("host:port", "[v6]:port") is not recognised as an address and counts as it is given."""
    text = peer.strip().strip("[]").split("%", 1)[0]
    try:
        ip = ipaddress.ip_address(text)
    except ValueError:
        return peer
    if isinstance(ip, ipaddress.IPv6Address):
        if ip.ipv4_mapped is not None:
            return str(ip.ipv4_mapped)
        return str(ipaddress.IPv6Network((ip, 64), strict=False))
    return str(ip)


class Outcome(enum.Enum):
    OK = "ok"
    WRONG = "wrong"
    RATE_LIMITED = "rate_limited"


@dataclass(frozen=True)
class Verdict:
    """What :meth:`Pairing.check_token` found; ``retry_after_s`` is set when rate-limited
    (an HTTP server may send it as ``Retry-After``, rounded up)."""

    outcome: Outcome
    retry_after_s: float = 0.0

    @property
    def ok(self) -> bool:
        return self.outcome is Outcome.OK


#: A device name is cut to this many characters.
MAX_DEVICE_NAME_CHARS: Final = 40


def device_name(text: str) -> str:
    """A device's name as given at pairing, made safe to show and log: printable characters only
    (no control or escape sequence, no line break), cut to :data:`MAX_DEVICE_NAME_CHARS`."""
    return "".join(c for c in text[:4 * MAX_DEVICE_NAME_CHARS] if c.isprintable())[:MAX_DEVICE_NAME_CHARS].strip()


@dataclass(frozen=True)
class Session:
    """One paired device: a public id (for lists and revocation), its name, when it paired
    (wall clock, for people) and its end (the pairing's clock)."""

    id: str
    name: str
    opened_s: float
    end: float


class SessionStore:
    """Paired devices kept across restarts: ``sessions.json`` (id, device, paired, end, all wall
    clock; no secret) and ``session-key`` (the key cookies are signed with) in a state directory,
    both 0600, each written through a temporary file and a rename. The sessions hold only while
    the pairing token is the one they were opened under (its fingerprint is kept with them)."""

    def __init__(self, state_dir: Path) -> None:
        self.dir = Path(state_dir)
        self.sessions_path = self.dir / "sessions.json"
        self.key_path = self.dir / "session-key"

    def _write(self, path: Path, data: bytes) -> None:
        self.dir.mkdir(mode=0o700, parents=True, exist_ok=True)
        _write_private(path, data, what=str(path))

    def key(self, *, new: bool = False) -> bytes:
        """The signing key (32 random bytes), made when missing or ``new``."""
        if not new:
            try:
                st = self.key_path.lstat()
                if stat.S_ISREG(st.st_mode) and not st.st_mode & 0o077:
                    text = self.key_path.read_text(encoding="ascii").strip()
                    if len(text) == 64:
                        return bytes.fromhex(text)
                log.warning("%s is not a private 64-hex-digit key: a new one is made (devices pair again)",
                            self.key_path)
            except (FileNotFoundError, ValueError, UnicodeDecodeError):
                pass
        key = secrets.token_bytes(32)
        self._write(self.key_path, key.hex().encode("ascii") + b"\n")
        return key

    def load(self, token_fingerprint_now: str, wall_now: float) -> list[Session]:
        """The sessions saved under the current token that have not ended (end in wall-clock time)."""
        try:
            document = json.loads(self.sessions_path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            return []
        except (OSError, ValueError, UnicodeDecodeError) as exc:
            log.warning("%s cannot be read (%s): devices pair again", self.sessions_path, exc)
            return []
        if not isinstance(document, dict) or document.get("token") != token_fingerprint_now:
            return []  # another token: its sessions were revoked with it
        out: list[Session] = []
        for entry in document.get("sessions", []) if isinstance(document.get("sessions"), list) else []:
            try:
                session = Session(str(entry["id"]), device_name(str(entry["device"])), float(entry["paired"]),
                                  float(entry["end"]))
            except (KeyError, TypeError, ValueError):
                continue
            if session.end > wall_now and len(session.id) <= 64:
                out.append(session)
        return out

    def save(self, token_fingerprint_now: str, sessions: list[Session]) -> None:
        document = {"token": token_fingerprint_now,
                    "sessions": [{"id": s.id, "device": s.name, "paired": s.opened_s, "end": s.end} for s in sessions]}
        self._write(self.sessions_path, json.dumps(document, indent=1).encode("utf-8"))


@dataclass
class _PeerRecord:
    """One peer's recent wrong tokens, its hold-off (clock time) and how many it has earned."""

    times: deque[float]
    held_until: float = -float("inf")
    hold_offs: int = 0
    hold_logged: bool = True


#: ``on_failure(peer, outcome, failures_in_window)``, called for each refused token.
FailureHook = Callable[[str, Outcome, int], None]


class Pairing:
    """The pairing token and the sessions it opened, with rate limits on wrong tokens.

    Limits are per peer, and nothing one peer does refuses another's right token: a stranger on
    the vehicle network, or a guesser with many addresses, cannot lock the team out.
    ``max_failures_per_peer`` wrong tokens within ``window_s`` hold that peer off for
    ``hold_off_s``, doubled at each hold-off that follows within the peer's memory (back-off),
    up to ``max_hold_off_s``; while held off its wrong tokens are answered "rate limited" and
    logged once. The right token is always compared and always let in: with 128 bits and more a
    token cannot be guessed at any rate, so the limit is there to keep the log, the CPU and an
    operator's attention bounded, not to guard the token. At most ``max_peers`` peers are
    remembered (the least recent is forgotten first) and ``max_sessions`` sessions are open (the
    oldest closes first). Thread safe.
    """

    def __init__(self, token: str, *, session_ttl_s: float = 12 * 3600.0, clock: Callable[[], float] = time.monotonic,
                 max_failures_per_peer: int = 10, window_s: float = 60.0, hold_off_s: float = 60.0,
                 max_hold_off_s: float = 900.0, max_peers: int = 4096, max_sessions: int = 64,
                 on_failure: FailureHook | None = None, store: SessionStore | None = None) -> None:
        for name, value in (("session_ttl_s", session_ttl_s), ("window_s", window_s), ("hold_off_s", hold_off_s)):
            if not value > 0:
                raise PairingError(f"{name} must be positive, not {value}")
        if not max_hold_off_s >= hold_off_s:
            raise PairingError(f"max_hold_off_s ({max_hold_off_s}) must be at least hold_off_s ({hold_off_s})")
        for name, count in (("max_failures_per_peer", max_failures_per_peer), ("max_peers", max_peers),
                            ("max_sessions", max_sessions)):
            if count < 1:
                raise PairingError(f"{name} must be at least 1, not {count}")
        self._digest = _digest(check_token_text(token))
        self._token_fingerprint = token_fingerprint(token)
        self._store = store
        # Cookie values are session ids signed with this key (itsdangerous, HMAC-SHA1 over a
        # derived key); kept in the state directory with a store, so sessions survive a restart.
        self._key = store.key() if store is not None else secrets.token_bytes(32)
        self.session_ttl_s = float(session_ttl_s)
        self._clock = clock
        self.max_failures_per_peer = max_failures_per_peer
        self.window_s = float(window_s)
        self.hold_off_s = float(hold_off_s)
        self.max_hold_off_s = float(max_hold_off_s)
        self.max_peers = max_peers
        self.max_sessions = max_sessions
        self._on_failure = on_failure
        self._lock = threading.Lock()
        #: peer key -> its recent wrong tokens and hold-off.
        self._peers: OrderedDict[str, _PeerRecord] = OrderedDict()
        #: session id -> its device and end (clock time); insertion order is age.
        self._sessions: OrderedDict[str, Session] = OrderedDict()
        self._opened = 0
        #: Incremented at each rotation: a connection admitted on the token holds the one it saw.
        self.generation = 0
        self._listeners: list[Callable[[], None]] = []
        if store is not None:
            now, wall = self._clock(), time.time()
            for session in store.load(self._token_fingerprint, wall)[-max_sessions:]:
                self._sessions[session.id] = Session(session.id, session.name, session.opened_s,
                                                     now + min(session.end - wall, self.session_ttl_s))
        #: Counters for diagnostics.
        self.wrong_count = 0
        self.rate_limited_count = 0

    # -- tokens ---------------------------------------------------------------------------

    def check_token(self, presented: str | None, peer: str) -> Verdict:
        """Whether ``presented`` is the pairing token, for a client at address ``peer``."""
        key = peer_key(peer)
        good = (presented is not None and len(presented) <= MAX_TOKEN_CHARS
                and hmac.compare_digest(_digest(presented), self._digest))
        with self._lock:
            now = self._clock()
            record = self._peers.get(key)
            if good:
                if record is not None and record.held_until <= now:
                    del self._peers[key]  # a peer that pairs starts afresh (unless still held off)
                return Verdict(Outcome.OK)
            if record is None:
                record = _PeerRecord(deque(maxlen=self.max_failures_per_peer))
                self._peers[key] = record
                while len(self._peers) > self.max_peers:
                    self._peers.popitem(last=False)
            else:
                self._peers.move_to_end(key)
            if record.held_until > now:
                self.rate_limited_count += 1
                verdict = Verdict(Outcome.RATE_LIMITED, record.held_until - now)
                loud, count = not record.hold_logged, len(record.times)
                record.hold_logged = True
            else:
                self.wrong_count += 1
                times = record.times
                while times and times[0] <= now - self.window_s:
                    times.popleft()
                times.append(now)
                verdict, loud, count = Verdict(Outcome.WRONG), True, len(times)
                if count >= self.max_failures_per_peer:
                    hold = min(self.max_hold_off_s, self.hold_off_s * 2.0 ** record.hold_offs)
                    record.hold_offs += 1
                    record.held_until = now + hold
                    record.hold_logged = False
                    times.clear()
        if loud:
            self._report(peer, verdict, count)
        return verdict

    def retry_after_s(self, peer: str) -> float:
        """Seconds until the wrong tokens of ``peer`` are no longer held off (0 when they are not)."""
        with self._lock:
            record = self._peers.get(peer_key(peer))
            return max(0.0, record.held_until - self._clock()) if record is not None else 0.0

    def _report(self, peer: str, verdict: Verdict, count: int) -> None:
        if self._on_failure is not None:
            self._on_failure(peer, verdict.outcome, count)
        if verdict.outcome is Outcome.WRONG:
            log.warning("wrong pairing token from %s (%d in the last %.0f s)", peer, count, self.window_s)
        else:
            log.warning("wrong pairing tokens from %s held off for %.0f s (too many); further wrong ones in that "
                        "time are refused without a log line (the right token is let in)", peer, verdict.retry_after_s)

    def rotate(self, new_token: str) -> None:
        """Make ``new_token`` the pairing token: the old one and every session stop working, and
        the revocation listeners are told (the servers close the connections admitted on them)."""
        digest = _digest(check_token_text(new_token))
        with self._lock:
            self._digest = digest
            self._token_fingerprint = token_fingerprint(new_token)
            self.generation += 1
            self._sessions.clear()
            # A new signing key too: no cookie of before verifies, whatever a store still holds.
            self._key = self._store.key(new=True) if self._store is not None else secrets.token_bytes(32)
            self._save()
        self._revoked()

    def _signer(self) -> URLSafeSerializer:
        return URLSafeSerializer(self._key, salt="npts-roll dashboard session")

    def _save(self) -> None:
        """Write the open sessions to the store (under the lock)."""
        if self._store is None:
            return
        now, wall = self._clock(), time.time()
        self._store.save(self._token_fingerprint, [Session(s.id, s.name, s.opened_s, wall + (s.end - now))
                                                   for s in self._sessions.values() if s.end > now])

    def token_check(self) -> Callable[[], bool]:
        """For a connection admitted on the token now: whether that token is still the pairing
        token (False once it is rotated)."""
        generation = self.generation
        return lambda: self.generation == generation

    def add_revocation_listener(self, listener: Callable[[], None]) -> None:
        """``listener()`` is called after each rotation and revocation (from the caller's thread)."""
        self._listeners.append(listener)

    def _revoked(self) -> None:
        for listener in list(self._listeners):
            listener()

    # -- sessions -------------------------------------------------------------------------

    def open_session(self, name: str = "") -> str:
        """A new session for a device (``name``, cut to :data:`MAX_DEVICE_NAME_CHARS` printable
        characters; a made-up one when empty): the cookie value to hand to a client that showed
        the right token."""
        with self._lock:
            now = self._clock()
            for session_id, session in list(self._sessions.items()):
                if session.end <= now:
                    del self._sessions[session_id]
            while len(self._sessions) >= self.max_sessions:
                self._sessions.popitem(last=False)
            self._opened += 1
            session_id = secrets.token_hex(8)
            label = device_name(name) or f"device {self._opened}"
            self._sessions[session_id] = Session(session_id, label, time.time(), now + self.session_ttl_s)
            value = self._signer().dumps(session_id)
            self._save()
        return value

    def session_of(self, value: str | None) -> Session | None:
        """The open session of cookie value ``value`` (its signature good, not expired, not
        revoked), else None."""
        if not value or len(value) > MAX_TOKEN_CHARS:
            return None
        with self._lock:
            try:
                session_id = self._signer().loads(value)
            except BadData:
                return None
            session = self._sessions.get(session_id) if isinstance(session_id, str) else None
            if session is None:
                return None
            if self._clock() >= session.end:
                del self._sessions[session_id]
                self._save()
                return None
            return session

    def check_session(self, value: str | None) -> bool:
        """Whether ``value`` is an open session (not expired, not revoked)."""
        return self.session_of(value) is not None

    def session_check(self, session_id: str) -> Callable[[], bool]:
        """For a connection admitted on a session: whether that session is still open."""
        def open_now() -> bool:
            now = self._clock()
            with self._lock:
                session = self._sessions.get(session_id)
                return session is not None and session.end > now
        return open_now

    def revoke(self, session_id: str) -> Session | None:
        """End the session of id ``session_id`` (a lost tablet); the revoked session, or None."""
        with self._lock:
            session = self._sessions.pop(session_id, None)
            if session is not None:
                self._save()
        if session is not None:
            self._revoked()
        return session

    def sessions(self) -> list[dict[str, object]]:
        """The open sessions, oldest first: id, device name, opened (UTC) and seconds left."""
        now = self._clock()
        with self._lock:
            return [{"id": s.id, "device": s.name,
                     "opened": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(s.opened_s)),
                     "expires_in_s": round(s.end - now)} for s in self._sessions.values() if s.end > now]

    def close_session(self, value: str) -> None:
        """End one session (a page's "unpair")."""
        found = self.session_of(value)
        with self._lock:
            session = self._sessions.pop(found.id, None) if found is not None else None
            if session is not None:
                self._save()
        if session is not None:
            self._revoked()

    @property
    def peers_remembered(self) -> int:
        """Peers whose wrong tokens are remembered (at most ``max_peers``)."""
        with self._lock:
            return len(self._peers)

    @property
    def sessions_open(self) -> int:
        now = self._clock()
        with self._lock:
            return sum(1 for session in self._sessions.values() if session.end > now)

    def cookie_header(self, value: str, *, secure: bool = True) -> str:
        """The ``Set-Cookie`` header value for session ``value``: sent back on this host only
        (``Path=/``, no ``Domain``), never to scripts (``HttpOnly``), never over plain HTTP
        (``Secure``, with the ``__Host-`` name), never on a request another site started
        (``SameSite=Strict``), and forgotten when the session ends (``Max-Age``).

        ``secure=False`` is for plain HTTP (``--insecure``), where a browser would drop a Secure cookie.
        """
        if not value or set(value) - TOKEN_ALPHABET:
            raise PairingError("a session value is URL-safe text from open_session()")
        name = COOKIE_SECURE if secure else COOKIE_PLAIN
        attrs = [f"{name}={value}", f"Max-Age={int(self.session_ttl_s)}", "Path=/", "HttpOnly"]
        if secure:
            attrs.append("Secure")
        attrs.append("SameSite=Strict")
        return "; ".join(attrs)


def session_from_cookies(cookie_header: str | None, *, secure: bool = True) -> str | None:
    """The session value in a request's ``Cookie`` header (the name :meth:`Pairing.cookie_header`
    used for ``secure``), or ``None``.

    A strict parser in one pass over at most :data:`MAX_COOKIE_HEADER_CHARS` characters: the
    header is ``name=value`` pairs split at ``;`` (RFC 6265 sec. 4.2.1), and only a value of the
    session's own alphabet (URL-safe, at most :data:`MAX_TOKEN_CHARS`) counts; quotes and
    escapes are not undone. The standard library's ``http.cookies`` is not used: its unquoting
    takes time quadratic in a value of escaped quotes (CVE-2024-7592; 1.8 s for 16 KB on Python
    3.11.7), on the server's loop, before any credential is checked. A longer header holds no
    session (a browser's cookies for one host stay far below it).
    """
    if not cookie_header or len(cookie_header) > MAX_COOKIE_HEADER_CHARS:
        return None
    wanted = COOKIE_SECURE if secure else COOKIE_PLAIN
    for pair in cookie_header.split(";"):
        name, eq, value = pair.partition("=")
        if not eq or name.strip(" \t") != wanted:
            continue
        value = value.strip(" \t")
        if 0 < len(value) <= MAX_TOKEN_CHARS and not set(value) - TOKEN_ALPHABET:
            return value
    return None


def presented_token(target: str, authorization: str | None = None) -> str | None:
    """The token a non-browser client shows on its WebSocket request: ``Authorization: Bearer
    TOKEN`` (RFC 6750 sec. 2.1), or else ``?token=TOKEN`` in the request target (for clients that
    cannot set a header, as a browser's WebSocket cannot); ``None`` when there is neither."""
    if authorization:
        scheme, _, credentials = authorization.strip().partition(" ")
        if scheme.lower() == "bearer" and credentials.strip():
            return credentials.strip()
    values = parse_qs(urlsplit(target).query, keep_blank_values=True).get("token")
    return values[0] if values else None


def pairing_url(base_url: str, token: str) -> str:
    """``base_url`` with the token in its fragment: ``https://host:port/#token=...``.

    The fragment, not a query: a browser never sends the fragment in a request (RFC 3986
    sec. 3.5; Fetch), so the token stays out of access logs, proxies and ``Referer`` headers, and
    the page removes it from the address bar and history once it has traded it for a cookie.
    """
    parts = urlsplit(base_url)
    if parts.scheme not in ("http", "https") or not parts.netloc:
        raise PairingError(f"{base_url!r} is not an http(s) URL with a host")
    check_token_text(token)
    return urlunsplit((parts.scheme, parts.netloc, parts.path or "/", parts.query, "token=" + quote(token, safe="")))


def qr_terminal(url: str, *, border: int = 4) -> str:
    """A QR code of ``url`` as text for a console (segno, https://segno.readthedocs.io).

    Two rows of modules per line in Unicode half blocks (segno's compact terminal output, no
    colour codes, so it survives a log file and a serial console); the light modules are the drawn
    ones, for the usual light-on-dark console. Error correction level M (15 % of the code may be
    unreadable: glare on a screen), byte mode, the smallest version that holds the URL, and the
    quiet zone of 4 modules ISO/IEC 18004 asks for.
    """
    qr = segno.make_qr(url, error="m", boost_error=False)
    out = io.StringIO()
    qr.terminal(out=out, border=border, compact=True)
    return out.getvalue()
