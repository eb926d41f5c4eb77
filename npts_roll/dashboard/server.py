"""The dashboard's servers: a Foxglove WebSocket server with the node's topics, and the web page.

:class:`Dashboard` owns both, starts them and stops them (``with Dashboard(...) as d:``). Its
:meth:`Dashboard.on_message` takes what a subscriber received (topic, type, CDR bytes, receive
time) and logs it:

* on a channel of the topic's own name with schema encoding ``ros2msg`` (the type's text as
  rosbag2 writes it into mcap) and message encoding ``cdr``: the bytes as received, no decode and
  re-encode, timestamped with the receive time, so the Foxglove app (or Lichtblick) decodes them
  as it decodes a ROS bag;
* through :class:`npts_roll.dashboard.views.DashboardState` on the JSON channels that the built-in
  page and a Foxglove layout plot (``dashboard/...`` under the namespace, schema ``jsonschema``).

The WebSocket server (:mod:`npts_roll.dashboard.foxglove_server`) speaks ``foxglove.websocket.v1``
and ``foxglove.sdk.v1``, read only, with a bounded queue per client. Both servers ask one
:class:`npts_roll.dashboard.access.Gate` before they answer: ``Host`` and ``Origin`` on the
allow-list, and off loopback a credential (the pairing token or its session cookie), over TLS.
The server fans each message out to its clients, so the node sees the one subscriber of this
process whatever the number of browser tabs.
"""

from __future__ import annotations

import ipaddress
import json
import math
import socket
import ssl
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from http import HTTPStatus
from types import TracebackType
from typing import Any, Final

from ..core import patient
from ..core.errors import NptsRollError, OutputError, ParameterError
from ..io import topics
from .access import Admitted, Gate, loggable
from .foxglove_server import CLIENT_TIMEOUT_S, MAX_CLIENTS, SUBPROTOCOLS, Admission, Channel, FoxgloveServer
from .pairing import Pairing
from .views import JSON_CHANNELS, DashboardState, Published, Thresholds, ros2msg_schema, schema_of
from .web import ACTION_HEADER, StaticServer

#: Names a loopback dashboard answers to besides its own address.
LOOPBACK_NAMES: Final = ("localhost", "127.0.0.1", "::1")
#: The page's "End this trip" button: its path and the action name its request carries.
TRIP_END_PATH: Final = "/trip/end"
TRIP_END_ACTION: Final = "end-trip"
#: At most one trip end per this many seconds, whoever asks [s]: a double tap, a page reloaded
#: with a resubmit, or a client in a loop ends one trip, not the next patient's too.
TRIP_END_MIN_INTERVAL_S: Final = 5.0

#: The trip card's "Patient weight" form: its path and action name. Its body is JSON,
#: ``{"mass_kg": 1.9}``.
PATIENT_WEIGHT_PATH: Final = "/trip/patient-weight"
PATIENT_WEIGHT_ACTION: Final = "patient-weight"
#: At most one weight set per this many seconds [s]: each is a model restart and a segment of the
#: trip's record, so a client in a loop must not cut the trip into slivers. A refused weight
#: (the page's check, the dashboard's or the node's) does not count.
PATIENT_WEIGHT_MIN_INTERVAL_S: Final = 5.0

#: Ends the node's trip: () -> (whether a trip was ended, the node's answer); raises
#: NptsRollError when no node answers.
EndTrip = Callable[[], tuple[bool, str]]
#: Sets the node's ``patient.mass_kg``: kg -> (whether the node took it, its answer or refusal);
#: raises NptsRollError when no node answers.
SetWeight = Callable[[float], tuple[bool, str]]


def check_trip_end_allowed(link: Link, option: str = "--allow-trip-end") -> None:
    """ParameterError when the page's trip-end button (or weight form) would be open to the whole network."""
    if link.insecure:
        what = "end the patient's trip" if option == "--allow-trip-end" else "change the patient's weight"
        raise ParameterError(f"{option} with --insecure would let anyone on the network {what}: serve with TLS "
                             "and pairing to allow it")


def parse_weight(body: bytes) -> float:
    """The weight [kg] of a ``POST /trip/patient-weight`` body (``{"mass_kg": KG}``), checked by
    :func:`npts_roll.core.patient.check` (the node's own validator) and given (not 0);
    ParameterError with what was wrong otherwise."""
    try:
        document = json.loads(body.decode("utf-8"))
    except (UnicodeDecodeError, ValueError):
        raise ParameterError('the body must be JSON: {"mass_kg": KG}') from None
    if not isinstance(document, dict) or "mass_kg" not in document:
        raise ParameterError('the body must be JSON: {"mass_kg": KG}')
    value = document["mass_kg"]
    kg = patient.check(value)  # a string, a bool, NaN, Infinity, out of range: ParameterError
    if kg is None:
        raise ParameterError(f"{patient.PARAM} must be within [{patient.MIN_KG:g}, {patient.MAX_KG:g}] kg, got 0 "
                             "(0 is 'not given', which the form does not set)")
    return kg


def is_loopback(host: str) -> bool:
    """Whether ``host`` names this machine only (127.0.0.0/8, ::1, localhost)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_port_free(host: str, port: int, what: str) -> None:
    """An :class:`OutputError` naming the option when ``port`` cannot be bound on ``host``."""
    if port == 0:
        return
    try:
        with socket.create_server((host, port), family=socket.AF_INET6 if ":" in host else socket.AF_INET):
            pass
    except OSError as exc:
        raise OutputError(f"{what} {port} on {host}: {exc.strerror or exc}; pick another") from None


def _stderr(line: str) -> None:
    # Escaped once more at the console itself: no line of the dashboard's carries a control character.
    print(f"npts-roll dashboard: {loggable(line, 2000)}", file=sys.stderr, flush=True)


@dataclass(frozen=True)
class Link:
    """How clients reach the dashboard and what they must show.

    ``hosts``: names and addresses clients use for it (the ``Host`` allow-list; the bound address
    and, on loopback, ``localhost``/127.0.0.1/::1 are always in); ``allow_origins``: web origins
    besides the dashboard's own page (``--allow-origin``); ``ssl_context``: TLS of both servers,
    None for plain HTTP; ``pairing``: a :class:`npts_roll.dashboard.pairing.Pairing`, or None when
    no credential is asked (loopback, ``--insecure``); ``ca_pem`` / ``ca_fingerprint_sha256``: the
    local CA the page offers for download; ``insecure``: served off loopback without TLS or
    pairing, said in the page.
    """

    hosts: tuple[str, ...] = ()
    allow_origins: tuple[str, ...] = ()
    ssl_context: ssl.SSLContext | None = None
    pairing: Pairing | None = None
    ca_pem: bytes | None = None
    ca_fingerprint_sha256: str | None = None
    insecure: bool = False
    max_clients: int = MAX_CLIENTS
    client_timeout_s: float = CLIENT_TIMEOUT_S
    session_ttl_s: float = field(default=12 * 3600.0)


class Dashboard:
    """The Foxglove server, the JSON channels and the static web server of one namespace."""

    def __init__(
        self,
        *,
        namespace: str = "",
        host: str = "127.0.0.1",
        port: int = 8080,
        foxglove_port: int = 8765,
        thresholds: Thresholds | None = None,
        contract: Mapping[str, str] | None = None,
        link: Link | None = None,
        log: Callable[[str], None] = _stderr,
        end_trip: EndTrip | None = None,
        set_weight: SetWeight | None = None,
    ) -> None:
        self.namespace = namespace
        self.host = host
        self.link = link or Link()
        if not is_loopback(host) and not self.link.insecure and (self.link.pairing is None
                                                                  or self.link.ssl_context is None):
            raise ParameterError(f"serving on {host}, off loopback, needs TLS and pairing (a Link with ssl_context "
                                 "and pairing), or insecure=True")
        if end_trip is not None:
            check_trip_end_allowed(self.link)
        if set_weight is not None:
            check_trip_end_allowed(self.link, "--allow-patient-weight")
        self._end_trip = end_trip
        self._end_lock = threading.Lock()
        self._last_end_mono = -math.inf
        self._set_weight = set_weight
        self._weight_lock = threading.Lock()
        self._last_weight_mono = -math.inf
        self.state = DashboardState(namespace, thresholds)
        self._lock = threading.Lock()  # on_message and on_tick may come from different threads
        self._log = log
        channels: list[Channel] = []
        # One raw channel per topic of the contract, advertised before any message arrives.
        self._raw: dict[str, int] = {}
        for topic, msgtype in (contract or topics.TYPES).items():
            name = topics.join_namespace(namespace, topic)
            self._raw[name] = len(channels) + 1
            channels.append(Channel(len(channels) + 1, name, "cdr", msgtype, ros2msg_schema(msgtype), "ros2msg"))
        self._json: dict[str, int] = {}
        for c in JSON_CHANNELS:
            schema = schema_of(c)
            self._json[c] = len(channels) + 1
            channels.append(Channel(len(channels) + 1, topics.join_namespace(namespace, c), "json", schema["title"],
                                    json.dumps(schema), "jsonschema"))
        hosts = {host.lower(), *(h.lower() for h in self.link.hosts)}
        if is_loopback(host):
            hosts.update(LOOPBACK_NAMES)
        self.gate = Gate(hosts=hosts, page_port=lambda: self.port, tls=self.link.ssl_context is not None,
                         allow_origins=self.link.allow_origins, pairing=self.link.pairing,
                         insecure=self.link.insecure, log=log)
        self._foxglove = FoxgloveServer(
            name=f"npts-roll dashboard {topics.join_namespace(namespace, topics.NODE_NAME)}", channels=channels,
            host=host, port=foxglove_port, admit=self._admit_ws, ssl_context=self.link.ssl_context,
            max_clients=self.link.max_clients, client_timeout_s=self.link.client_timeout_s, log=log)
        self._foxglove_port = foxglove_port
        self._static = StaticServer(host, port, self._config, gate=self.gate, ssl_context=self.link.ssl_context,
                                    diagnostics=self.diagnostics, ca_pem=self.link.ca_pem,
                                    ca_fingerprint=self.link.ca_fingerprint_sha256,
                                    session_ttl_s=self.link.session_ttl_s,
                                    actions=self._actions(),
                                    log=log)
        self._started_s = time.time()
        self._running = False
        if self.link.pairing is not None:
            # A rotation or a revoked session closes the live connections admitted on it at once.
            self.link.pairing.add_revocation_listener(self._foxglove.revalidate)

    # --- lifetime --------------------------------------------------------------------------------

    def start(self) -> None:
        check_port_free(self.host, self._foxglove_port, "--foxglove-port")
        self._static.start()  # first: the WebSocket's Origin check needs the page's port
        try:
            self._foxglove.start()
        except BaseException:
            self.stop()
            raise
        self._running = True

    def stop(self) -> None:
        self._running = False
        self._static.stop()
        self._foxglove.stop()

    def __enter__(self) -> Dashboard:
        self.start()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.stop()

    @property
    def foxglove_port(self) -> int:
        if not self._running:
            raise NptsRollError("the Foxglove server is not running")
        return self._foxglove.port

    @property
    def port(self) -> int:
        return self._static.port

    @property
    def tls(self) -> bool:
        return self.link.ssl_context is not None

    def _admit_ws(self, headers: Any, target: str, peer: str) -> tuple[HTTPStatus, str] | Admission:
        refusal = self.gate.check_site(headers, peer, "a WebSocket")
        if refusal is None:
            verdict = self.gate.check_credential(headers, target, peer, "a WebSocket")
            if isinstance(verdict, Admitted):
                return Admission(verdict.credential, verdict.still_valid, verdict.device, verdict.session_id)
            refusal = verdict
        return refusal.status, refusal.reason

    def _config(self) -> dict[str, Any]:
        """What the page needs to know: where the WebSocket is and what to subscribe to."""
        return {
            "foxglove_port": self.foxglove_port,
            "subprotocol": SUBPROTOCOLS[0],
            "tls": self.tls,
            "paired": self.gate.paired,
            "insecure": self.link.insecure,
            "namespace": self.namespace,
            "channels": {c: topics.join_namespace(self.namespace, c) for c in JSON_CHANNELS},
            "thresholds": {"a_w_m_s2": self.state.thresholds.a_w_m_s2,
                           "vdv_m_s175": self.state.thresholds.vdv_m_s175},
            "psd_keys": list(topics.PSD_TOPICS),
            # How the operator ends the trip: the page's button when the dashboard was started with
            # --allow-trip-end, else the command on the vehicle's computer (docs/dashboard.md, "Ending a trip").
            "trip_end": {"service": topics.join_namespace(self.namespace, topics.TRIP_END),
                         "type": topics.TRIP_END_TYPE, "button": self._end_trip is not None,
                         "path": TRIP_END_PATH, "header": {ACTION_HEADER: TRIP_END_ACTION},
                         "command": "npts-roll end-trip" + (f" --namespace {self.namespace}" if self.namespace else "")},
            # The trip card's weight form when started with --allow-patient-weight, else the command.
            "patient_weight": {"form": self._set_weight is not None, "path": PATIENT_WEIGHT_PATH,
                               "header": {ACTION_HEADER: PATIENT_WEIGHT_ACTION}, "parameter": patient.PARAM,
                               "min_kg": patient.MIN_KG, "max_kg": patient.MAX_KG,
                               "command": "npts-roll start-trip --same-trip --patient-kg KG"
                               + (f" --namespace {self.namespace}" if self.namespace else "")},
        }

    def _actions(self) -> dict[str, tuple[str, Any]]:
        actions: dict[str, tuple[str, Any]] = {}
        if self._end_trip is not None:
            actions[TRIP_END_PATH] = (TRIP_END_ACTION, self._end_trip_action)
        if self._set_weight is not None:
            actions[PATIENT_WEIGHT_PATH] = (PATIENT_WEIGHT_ACTION, self._weight_action)
        return actions

    def _weight_action(self, peer: str, credential: str, body: bytes) -> tuple[HTTPStatus, dict[str, Any]]:
        """``POST /trip/patient-weight`` from the page: the weight checked here, then by the node
        (whose refusal is the answer); one at a time, at most one set per
        :data:`PATIENT_WEIGHT_MIN_INTERVAL_S`; each request logged with who asked and what came of it."""
        assert self._set_weight is not None
        who = f"patient weight asked by {peer} ({credential})"
        try:
            kg = parse_weight(body)
        except ParameterError as exc:
            self._log(f"{who}: refused: {exc}")
            return HTTPStatus.BAD_REQUEST, {"success": False, "message": str(exc)}
        if not self._weight_lock.acquire(blocking=False):
            self._log(f"{who}: {kg:g} kg held back, another is being set")
            return HTTPStatus.CONFLICT, {"success": False, "message": "a weight is already being set"}
        try:
            wait_s = self._last_weight_mono + PATIENT_WEIGHT_MIN_INTERVAL_S - time.monotonic()
            if wait_s > 0:
                self._log(f"{who}: {kg:g} kg held back, one was set {PATIENT_WEIGHT_MIN_INTERVAL_S - wait_s:.1f} s ago")
                return HTTPStatus.TOO_MANY_REQUESTS, {
                    "success": False, "message": f"a weight was set less than {PATIENT_WEIGHT_MIN_INTERVAL_S:g} s "
                                                 f"ago: wait {math.ceil(wait_s):.0f} s"}
            try:
                taken, message = self._set_weight(kg)
            except NptsRollError as exc:
                self._log(f"{who}: {kg:g} kg not set: {exc}")
                return HTTPStatus.SERVICE_UNAVAILABLE, {"success": False, "message": str(exc)}
            if taken:
                self._last_weight_mono = time.monotonic()
                self._log(f"{who}: {message}, set")
                return HTTPStatus.OK, {"success": True, "mass_kg": kg, "message": message}
            self._log(f"{who}: {kg:g} kg refused by the node: {message}")
            return HTTPStatus.UNPROCESSABLE_ENTITY, {"success": False, "mass_kg": kg,
                                                     "message": f"the node refused {kg:g} kg: {message}"}
        finally:
            self._weight_lock.release()

    def _end_trip_action(self, peer: str, credential: str, body: bytes) -> tuple[HTTPStatus, dict[str, Any]]:
        """``POST /trip/end`` from the page: one at a time, at most one per
        :data:`TRIP_END_MIN_INTERVAL_S`, each logged with who asked and what the node answered."""
        assert self._end_trip is not None
        if not self._end_lock.acquire(blocking=False):
            self._log(f"trip end asked by {peer} ({credential}): held back, another is being asked for")
            return HTTPStatus.CONFLICT, {"success": False, "message": "a trip end is already being asked for"}
        try:
            wait_s = self._last_end_mono + TRIP_END_MIN_INTERVAL_S - time.monotonic()
            if wait_s > 0:
                self._log(f"trip end asked by {peer} ({credential}): held back, one was ended "
                          f"{TRIP_END_MIN_INTERVAL_S - wait_s:.1f} s ago")
                return HTTPStatus.TOO_MANY_REQUESTS, {
                    "success": False, "message": f"a trip was ended less than {TRIP_END_MIN_INTERVAL_S:g} s ago: "
                                                 f"wait {math.ceil(wait_s):.0f} s"}
            self._last_end_mono = time.monotonic()
            try:
                ended, message = self._end_trip()
            except NptsRollError as exc:
                self._log(f"trip end asked by {peer} ({credential}): not done: {exc}")
                return HTTPStatus.SERVICE_UNAVAILABLE, {"success": False, "message": str(exc)}
            self._log(f"trip end asked by {peer} ({credential}): {message}")
            return HTTPStatus.OK, {"success": ended, "message": message}
        finally:
            self._end_lock.release()

    def diagnostics(self) -> dict[str, Any]:
        """The link as a user checks it: encrypted, paired, who is connected, what they lost."""
        return {
            "link": {"encrypted": self.tls, "paired": self.gate.paired, "insecure": self.link.insecure,
                     "host": self.host, "page_port": self.port, "foxglove_port": self._foxglove.port,
                     "allowed_hosts": sorted(self.gate.hosts), "allow_origins": list(self.link.allow_origins),
                     "ca_fingerprint_sha256": self.link.ca_fingerprint_sha256,
                     "max_clients": self._foxglove.max_clients, "client_timeout_s": self._foxglove.client_timeout_s},
            "clients": self._foxglove.clients(),
            "sessions": self.link.pairing.sessions() if self.link.pairing is not None else [],
            "refused_websockets": self._foxglove.refused,
            "since": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(self._started_s)),
        }

    def revoke(self, session_id: str) -> bool:
        """End one paired device's session (its id as ``/diagnostics`` lists it); its live
        connections are closed at once. False when no such session is open."""
        if self.link.pairing is None:
            return False
        session = self.link.pairing.revoke(session_id)
        if session is not None:
            self._log(f"revoked the session {session.id} of device {session.name!r}")
        return session is not None

    def raw_topics(self) -> Sequence[str]:
        return list(self._raw)

    def wanted_topics(self) -> set[str]:
        """The raw topics some client is subscribed to now."""
        return {name for name, channel in self._raw.items() if self._foxglove.has_subscribers(channel)}

    # --- data ------------------------------------------------------------------------------------

    def on_message(self, topic: str, msgtype: str, raw: bytes, receive_ns: int) -> None:
        channel = self._raw.get(topic)
        if channel is not None:
            self._foxglove.log(channel, raw, receive_ns)
        with self._lock:
            published = self.state.on_message(topic, msgtype, raw, receive_ns)
        self._publish(published, receive_ns)

    def on_tick(self, now_ns: int) -> None:
        with self._lock:
            published = self.state.on_tick(now_ns)
        self._publish(published, now_ns)

    def _publish(self, published: Published, log_time_ns: int) -> None:
        for channel, message in published:
            if not self._foxglove.has_subscribers(self._json[channel]):
                continue
            try:
                data = json.dumps(message, allow_nan=False, separators=(",", ":"))
            except ValueError as exc:  # a NaN that slipped through: a fault here, not the client's
                self._log(f"not sent on {channel}: {exc}")
                continue
            self._foxglove.log(self._json[channel], data.encode(), log_time_ns)
