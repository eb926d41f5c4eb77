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

The Foxglove server (foxglove-sdk, https://docs.foxglove.dev/docs/sdk/python) speaks the
subprotocol ``foxglove.sdk.v1`` and is started with no capabilities: no client publishing, no
parameters, no services, read only. It answers a malformed request with a status message to that
client and serves on. The server fans each message out to its clients, so the node sees the one
subscriber of this process whatever the number of browser tabs. A client that does not keep up
loses its oldest data messages (the SDK's per-client backlog), not the others' and not the node's.
"""

from __future__ import annotations

import ipaddress
import json
import socket
import sys
import threading
from collections.abc import Mapping, Sequence
from types import TracebackType
from typing import Any, Final

import foxglove

from ..core.errors import NptsRollError, OutputError
from ..io import topics
from .views import JSON_CHANNELS, DashboardState, Published, Thresholds, ros2msg_schema, schema_of
from .web import StaticServer

#: Messages buffered per Foxglove client before its oldest data messages are dropped (the SDK's
#: default is 1024; a 1 kHz topic fills that in one second of a stalled tab).
CLIENT_BACKLOG: Final = 4096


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
    ) -> None:
        self.namespace = namespace
        self.host = host
        self.state = DashboardState(namespace, thresholds)
        self._lock = threading.Lock()  # on_message and on_tick may come from different threads
        self._context = foxglove.Context()
        # One raw channel per topic of the contract, advertised before any message arrives.
        self._raw: dict[str, foxglove.Channel] = {}
        for topic, msgtype in (contract or topics.TYPES).items():
            name = topics.join_namespace(namespace, topic)
            schema = foxglove.Schema(name=msgtype, encoding="ros2msg", data=ros2msg_schema(msgtype).encode())
            self._raw[name] = foxglove.Channel(name, schema=schema, message_encoding="cdr", context=self._context)
        self._json: dict[str, foxglove.Channel] = {
            c: foxglove.Channel(topics.join_namespace(namespace, c), schema=schema_of(c), context=self._context)
            for c in JSON_CHANNELS
        }
        self._foxglove_port = foxglove_port
        self._static = StaticServer(host, port, self._config)
        self._server: Any = None

    # --- lifetime --------------------------------------------------------------------------------

    def start(self) -> None:
        check_port_free(self.host, self._foxglove_port, "--foxglove-port")
        try:
            self._server = foxglove.start_server(
                name=f"npts-roll dashboard {topics.join_namespace(self.namespace, topics.NODE_NAME)}",
                host=self.host, port=self._foxglove_port, capabilities=[], context=self._context,
                message_backlog_size=CLIENT_BACKLOG,
            )
        except RuntimeError as exc:
            raise OutputError(f"cannot start the Foxglove server on {self.host}:{self._foxglove_port}: {exc}") from None
        try:
            self._static.start()
        except BaseException:
            self.stop()
            raise

    def stop(self) -> None:
        self._static.stop()
        if self._server is not None:
            self._server.stop()
            self._server = None

    def __enter__(self) -> Dashboard:
        self.start()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.stop()

    @property
    def foxglove_port(self) -> int:
        if self._server is None:
            raise NptsRollError("the Foxglove server is not running")
        return int(self._server.port)

    @property
    def port(self) -> int:
        return self._static.port

    def _config(self) -> dict[str, Any]:
        """What the page needs to know: where the WebSocket is and what to subscribe to."""
        return {
            "foxglove_port": self.foxglove_port,
            "subprotocol": "foxglove.sdk.v1",
            "namespace": self.namespace,
            "channels": {c: topics.join_namespace(self.namespace, c) for c in JSON_CHANNELS},
            "thresholds": {"a_w_m_s2": self.state.thresholds.a_w_m_s2,
                           "vdv_m_s175": self.state.thresholds.vdv_m_s175},
            "psd_keys": list(topics.PSD_TOPICS),
        }

    def raw_topics(self) -> Sequence[str]:
        return list(self._raw)

    def wanted_topics(self) -> set[str]:
        """The raw topics some client is subscribed to now."""
        return {name for name, channel in self._raw.items() if channel.has_sinks()}

    # --- data ------------------------------------------------------------------------------------

    def on_message(self, topic: str, msgtype: str, raw: bytes, receive_ns: int) -> None:
        channel = self._raw.get(topic)
        if channel is not None:
            channel.log(raw, log_time=receive_ns)
        with self._lock:
            published = self.state.on_message(topic, msgtype, raw, receive_ns)
        self._publish(published, receive_ns)

    def on_tick(self, now_ns: int) -> None:
        with self._lock:
            published = self.state.on_tick(now_ns)
        self._publish(published, now_ns)

    def _publish(self, published: Published, log_time_ns: int) -> None:
        for channel, message in published:
            try:
                data = json.dumps(message, allow_nan=False, separators=(",", ":"))
            except ValueError as exc:  # a NaN that slipped through: a fault here, not the client's
                print(f"npts-roll dashboard: not sent on {channel}: {exc}", file=sys.stderr)
                continue
            self._json[channel].log(data.encode(), log_time=log_time_ns)
