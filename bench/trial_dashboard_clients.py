"""Trial: 20 Foxglove clients on ``npts-roll dashboard`` at 1 kHz, one of them never reading.

The set-up of ``bench/bench_dashboard.py``, its ``start_node``, ``start_dashboard`` and Foxglove
clients too (a paced 1 kHz floor IMU publisher, ``roll_node``, this process taking ``receive wall
clock - stamp`` of every ``patient/accel``), first with the
node alone (``--baseline-seconds``), then for ``--seconds`` with ``npts-roll dashboard`` and 20
clients in one subprocess (the ``websockets`` package, subprotocol ``foxglove.websocket.v1``):

* 17 take the JSON channels as the built-in page does, 2 take every channel (the raw 1 kHz topics
  too, as a Foxglove layout of the node's topics);
* 1 subscribes to every channel and never reads a byte (its receive buffer is made small); each
  time the dashboard closes it (``--client-timeout``) it connects again, as a hostile client would.

Every ``--sample`` seconds the dashboard's RSS is read from /proc. Printed: the RSS after
``--warmup`` seconds and its largest value after that, their ratio (the target: within 1.2x), the
never-reading client's reconnections and drops (``/diagnostics``), the messages per client, and
the node's p50/p99 latency and CPU with the dashboard against the node alone, side by side.

    .venv/bin/python bench/trial_dashboard_clients.py                       # 10 min, warm-up 1 min
    .venv/bin/python bench/trial_dashboard_clients.py --seconds 150 --warmup 60

DDS stays on this machine (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST) on its own domain
(ROS_DOMAIN_ID, default 66); every subprocess inherits both.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import sys
import threading
import time
import urllib.request
from pathlib import Path
from typing import Any

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("ROS_DOMAIN_ID", "66")

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_node_latency as lat  # after the environment, which rclpy reads
from bench_dashboard import run_foxglove_clients, start_dashboard, start_node

from npts_roll.dashboard.views import JSON_CHANNELS
from npts_roll.io import topics

SUBPROTOCOL = "foxglove.websocket.v1"


# --- the clients, as a subprocess ----------------------------------------------------------------


def _masked_text(text: str) -> bytes:
    """One client text frame (RFC 6455 sec. 5.2), masked with a zero key (a valid mask)."""
    payload = text.encode()
    n = len(payload)
    head = bytes([0x81]) + (bytes([0x80 | n]) if n < 126 else bytes([0x80 | 126]) + n.to_bytes(2, "big"))
    return head + b"\x00\x00\x00\x00" + payload


def _stalled_once(port: int, n_channels: int) -> None:
    """Handshake, subscribe to channels 1..n_channels, then never read; returns when closed."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.connect(("127.0.0.1", port))
    sock.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                  "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n"
                  f"Sec-WebSocket-Protocol: {SUBPROTOCOL}\r\n\r\n").encode())
    subs = [{"id": i, "channelId": i} for i in range(1, n_channels + 1)]
    sock.sendall(_masked_text(json.dumps({"op": "subscribe", "subscriptions": subs})))
    # Never read. A ping a second (a masked, empty client ping frame) finds out when the dashboard
    # has given up on the connection: a send to a closed peer fails.
    try:
        while True:
            time.sleep(1.0)
            sock.sendall(b"\x89\x80\x00\x00\x00\x00")
    except OSError:
        pass
    finally:
        sock.close()


def run_clients(port: int, n: int, n_channels: int) -> None:
    """n-1 reading clients and 1 that never reads, until SIGINT; then a line of counts."""
    reconnects = [0]
    stop_stalled = threading.Event()

    def stalled() -> None:
        while not stop_stalled.is_set():
            _stalled_once(port, n_channels)
            reconnects[0] += 1

    # 17 take the JSON channels as the page does, 2 every channel; the stalled one starts once they are subscribed.
    counts = run_foxglove_clients(port, n - 1, subprotocol=SUBPROTOCOL, everything=lambda i: i < 2,
                                  on_subscribed=threading.Thread(target=stalled, daemon=True).start)
    stop_stalled.set()
    print(f"CLIENTS received {' '.join(map(str, counts))} stalled_connections {reconnects[0] + 1}", flush=True)


# --- orchestration -------------------------------------------------------------------------------


def diagnostics(port: int) -> dict[str, Any]:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/diagnostics", timeout=10) as answer:
        result: dict[str, Any] = json.loads(answer.read())
        return result


def run_node(listener: lat.Listener, namespace: str, seconds: float, extra: Any = None) -> tuple[float, float, float]:
    """Publish at 1 kHz for ``seconds``; (p50 us, p99 us, node CPU %). ``extra(node)`` runs alongside."""
    node = start_node(listener, namespace)
    try:
        ctx = extra(namespace) if extra else None
        try:
            pub = lat.start_publisher(listener, namespace, 1000, seconds)
            c0, t0 = lat.cpu_seconds(node.proc.pid), time.monotonic()
            listener.spin_while(pub)
            c1, t1 = lat.cpu_seconds(node.proc.pid), time.monotonic()
        finally:
            if ctx is not None:
                ctx.close()
    finally:
        node.stop()
    la = listener.latencies
    return lat.percentile(la, 50), lat.percentile(la, 99), 100.0 * (c1 - c0) / (t1 - t0)


class WithDashboard:
    """The dashboard, its clients and an RSS sampler, for one run of the node."""

    def __init__(self, namespace: str, args: argparse.Namespace) -> None:
        self.args = args
        self.dashboard, self.page_port, ws_port = start_dashboard(
            namespace, "--max-clients", str(args.clients + 4), "--client-timeout", str(args.client_timeout))
        n_channels = len(topics.TYPES) + len(JSON_CHANNELS)  # the ids the dashboard advertises, 1..n
        self.clients = lat.Proc([sys.executable, __file__, "--role", "clients", "--port", str(ws_port),
                                 "--clients", str(args.clients), "--channels", str(n_channels)])
        self.clients.wait_for("CLIENTS subscribed", timeout_s=120)
        self.samples: list[tuple[float, float]] = []
        self.last_clients: list[dict[str, Any]] = []
        self.diag_errors: list[str] = []
        self.started = time.monotonic()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()
        self.counts_line = ""

    def _sample(self) -> None:
        while not self._stop.wait(self.args.sample):
            self.samples.append((time.monotonic() - self.started, lat.rss_mb(self.dashboard.proc.pid)))
            try:
                clients = diagnostics(self.page_port)["clients"]
            except OSError as exc:
                self.diag_errors.append(f"{time.monotonic() - self.started:.0f}s: {exc}")
                continue
            self.last_clients = clients

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self.clients.stop()
        self.counts_line = self.clients.wait_for("CLIENTS received")
        self.dashboard.stop()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--role", choices=["trial", "clients"], default="trial")
    parser.add_argument("--port", type=int, default=0)
    parser.add_argument("--channels", type=int, default=17)
    parser.add_argument("--clients", type=int, default=20)
    parser.add_argument("--seconds", type=float, default=600.0, help="the trial's length at 1 kHz (default 600)")
    parser.add_argument("--warmup", type=float, default=60.0, help="RSS reference after this long (default 60)")
    parser.add_argument("--baseline-seconds", type=float, default=20.0, help="the node alone (default 20)")
    parser.add_argument("--sample", type=float, default=5.0, help="RSS sampling period [s]")
    parser.add_argument("--client-timeout", type=float, default=15.0, help="the dashboard's --client-timeout")
    args = parser.parse_args()
    if args.role == "clients":
        run_clients(args.port, args.clients, args.channels)
        return 0
    if args.warmup >= args.seconds:
        parser.error("--warmup must be shorter than --seconds")

    listener = lat.Listener()
    holder: dict[str, WithDashboard] = {}
    try:
        print(f"... the node alone, 1 kHz for {args.baseline_seconds:g} s", flush=True)
        base = run_node(listener, "/trial_base", args.baseline_seconds)
        print(f"... the node, the dashboard and {args.clients} clients (one never reading), 1 kHz for "
              f"{args.seconds:g} s", flush=True)

        def start(namespace: str) -> WithDashboard:
            holder["d"] = WithDashboard(namespace, args)
            return holder["d"]

        with_dash = run_node(listener, "/trial_dash", args.seconds, start)
    finally:
        listener.close()
    d = holder["d"]
    after = [(t, r) for t, r in d.samples if t >= args.warmup]
    ref_t, ref = after[0]
    peak = max(r for _, r in after)
    last = after[-1][1]
    print()
    print("dashboard RSS [MB] over time: " + " ".join(f"{t:.0f}s:{r:.0f}" for t, r in d.samples))
    print(f"RSS after {ref_t:.0f} s: {ref:.1f} MB; largest after: {peak:.1f} MB (x{peak / ref:.3f}); last: {last:.1f} MB "
          f"(x{last / ref:.3f}); target: within x1.2 -> {'met' if peak <= 1.2 * ref else 'NOT met'}")
    print(f"clients: {d.counts_line.split('CLIENTS received', 1)[1].strip()} (messages per reading client; "
          "the never-reading one's connections)")
    print("at the last sample, per client (sent/dropped/queued kB): " + " ".join(
        f"{c['sent']}/{c['dropped']}/{c['queued_bytes'] // 1024}" for c in sorted(d.last_clients, key=lambda c: c["sent"])))
    if d.diag_errors:
        print(f"/diagnostics unanswered {len(d.diag_errors)} times: {'; '.join(d.diag_errors[:3])}")
    print(f"node alone:          p50 {base[0]:.0f} us  p99 {base[1]:.0f} us  cpu {base[2]:.1f} %")
    print(f"node with dashboard: p50 {with_dash[0]:.0f} us  p99 {with_dash[1]:.0f} us  cpu {with_dash[2]:.1f} %  "
          f"(x{with_dash[0] / base[0]:.2f} p50, x{with_dash[1] / base[1]:.2f} p99, x{with_dash[2] / base[2]:.2f} cpu)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
