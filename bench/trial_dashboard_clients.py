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

``--attack cookie|tokens|slow`` is the trial of docs/security.md ("Under attack"), without the
node: a dashboard in network mode (TLS by a local CA in a temporary directory, pairing) in this
process logs ``--rate`` messages a second on one topic; a paired client in a subprocess reads them
and counts them second by second; an attacker in another subprocess, for ``--seconds``, sends
handshakes with 8 kB (WebSocket) and 32 kB (``/config.json``) of escaped quotes in ``Cookie`` 20
a second (``cookie``), wrong tokens from rotating 127.0.0.0/8 addresses two a second and 100 from
one (``tokens``), or holds 5000 slow connections on each port (``slow``). Halfway, a new paired
client connects (its time printed), and with ``tokens`` the right token is tried on both ports.
Then a rotation: the bytes the reader gets after it. Printed: the rate each second, the targets
and whether each is met.

    .venv/bin/python bench/trial_dashboard_clients.py --attack cookie --seconds 30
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


# --- the attacks -----------------------------------------------------------------------------------

COOKIE_8K = 'a="' + '\\"' * 3990 + '"'


def _tls_request(port: int, request: bytes, ca: str, source: str = "127.0.0.1") -> bytes:
    import ssl

    ctx = ssl.create_default_context(cafile=ca)
    with socket.create_connection(("127.0.0.1", port), timeout=10, source_address=(source, 0)) as raw, \
            ctx.wrap_socket(raw, server_hostname="127.0.0.1") as conn:
        conn.sendall(request)
        try:
            return conn.recv(64)
        except OSError:
            return b""


def _ws_request(query: str, headers: str = "") -> bytes:
    return (f"GET /{query} HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n"
            f"Sec-WebSocket-Protocol: {SUBPROTOCOL}\r\n{headers}\r\n").encode()


def run_attacker(kind: str, page: int, ws: int, ca: str, seconds: float) -> None:
    """One attack for ``seconds``, each attempt in a thread of its own (at most 64 at once)."""
    slots = threading.BoundedSemaphore(64)
    t0 = time.monotonic()

    def fire(fn: Any, *a: Any) -> None:
        if not slots.acquire(timeout=1):
            return

        def go() -> None:
            try:
                fn(*a)
            except OSError:
                pass
            finally:
                slots.release()

        threading.Thread(target=go, daemon=True).start()

    if kind == "slow":
        held: list[socket.socket] = []
        for i in range(5000):
            for port in (page, ws):
                try:
                    s = socket.create_connection(("127.0.0.1", port), timeout=5,
                                                 source_address=(f"127.1.{i // 250}.{1 + i % 250}", 0))
                    s.sendall(b"\x16\x03\x01\x00")
                    held.append(s)
                except OSError:
                    pass
            if time.monotonic() - t0 > seconds:
                break
        print(f"held {len(held)}", flush=True)
        time.sleep(max(0.0, t0 + seconds - time.monotonic()))
        return
    i = 0
    while time.monotonic() - t0 < seconds:
        if kind == "cookie":
            fire(_tls_request, ws, _ws_request("", f"Cookie: {COOKIE_8K}\r\n"), ca)
            if i % 2 == 0:
                fire(_tls_request, page, f"GET /config.json HTTP/1.1\r\nHost: 127.0.0.1\r\nCookie: {COOKIE_8K * 4}"
                     "\r\n\r\n".encode(), ca)
            period = 0.05
        else:
            fire(_tls_request, ws, _ws_request(f"?token=wrong{i:06d}" + "x" * 30), ca, f"127.2.{i // 250 % 250}.{1 + i % 250}")
            if i < 100:
                fire(_tls_request, ws, _ws_request(f"?token=again{i:06d}" + "x" * 30), ca, "127.3.0.1")
            period = 0.5
        i += 1
        time.sleep(max(0.0, t0 + i * period - time.monotonic()))


def run_reader(ws: int, ca: str, token: str, seconds: float, topic: str) -> None:
    """The paired client: per-second counts of data frames, as one JSON line."""
    import ssl

    from websockets.sync.client import connect

    counts: list[int] = []
    ctx = ssl.create_default_context(cafile=ca)
    with connect(f"wss://127.0.0.1:{ws}/?token={token}", ssl=ctx, subprotocols=[SUBPROTOCOL],  # type: ignore[list-item]
                 open_timeout=20) as conn:
        while True:
            frame = conn.recv(timeout=20)
            if isinstance(frame, str) and json.loads(frame)["op"] == "advertise":
                channel = next(c["id"] for c in json.loads(frame)["channels"] if c["topic"] == topic)
                break
        conn.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": channel}]}))
        print("subscribed", flush=True)
        t0 = time.monotonic()
        while time.monotonic() - t0 < seconds:
            try:
                frame = conn.recv(timeout=0.5)
            except TimeoutError:
                continue
            except Exception:
                break
            if isinstance(frame, bytes):
                k = int(time.monotonic() - t0)
                counts += [0] * (k + 1 - len(counts))
                counts[k] += 1
    print(json.dumps(counts), flush=True)


def run_attack_trial(args: argparse.Namespace) -> int:
    import ssl
    import subprocess
    import tempfile

    from npts_roll.dashboard import pairing, tls
    from npts_roll.dashboard.server import Dashboard, Link

    ns, hosts = "/trial_attack", ["127.0.0.1", "localhost"]
    topic = f"{ns}/npts/state"
    with tempfile.TemporaryDirectory() as tmp:
        material = tls.local_tls(Path(tmp) / "state", hosts)
        ca = str(material.ca_cert_path)
        token = pairing.new_token()
        link = Link(hosts=tuple(hosts), ssl_context=tls.server_ssl_context(material), pairing=pairing.Pairing(token))
        lines: list[str] = []
        with Dashboard(namespace=ns, host="127.0.0.1", port=0, foxglove_port=0, link=link, log=lines.append) as d:
            me = [sys.executable, __file__, "--port", str(d.foxglove_port), "--ca", ca]
            total = args.seconds + 4.0
            reader = subprocess.Popen([*me, "--role", "reader", "--token", token, "--seconds", str(total),
                                       "--topic", topic], stdout=subprocess.PIPE, text=True)
            assert reader.stdout is not None
            reader.stdout.readline()  # subscribed
            stop = threading.Event()

            def produce() -> None:
                n, t0 = 0, time.monotonic()
                while not stop.is_set():
                    n += 1
                    d.on_message(topic, topics.JOINT_STATE_TYPE, b"\x00\x01\x00\x00" + n.to_bytes(8, "little"), n)
                    pause = t0 + n / args.rate - time.monotonic()
                    if pause > 0:
                        time.sleep(pause)

            producer = threading.Thread(target=produce, daemon=True)
            producer.start()
            time.sleep(2.0)  # the rate before the attack
            attacker = subprocess.Popen([*me, "--role", "attacker", "--attack", args.attack, "--page-port",
                                         str(d.port), "--seconds", str(args.seconds)] if args.attack != "none"
                                        else [sys.executable, "-c", f"import time; time.sleep({args.seconds})"])
            time.sleep(args.seconds / 2)
            ctx = ssl.create_default_context(cafile=ca)
            from websockets.sync.client import connect

            t_new = time.monotonic()
            with connect(f"wss://127.0.0.1:{d.foxglove_port}/?token={token}", ssl=ctx, subprotocols=[SUBPROTOCOL],  # type: ignore[list-item]
                         open_timeout=20) as newcomer:
                newcomer.recv(timeout=20)
            joined_s = time.monotonic() - t_new
            right = [_tls_request(d.foxglove_port, _ws_request(f"?token={token}"), ca, "127.2.0.1")[:12],
                     _tls_request(d.port, f"POST /pair HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: {len(token)}"
                                  f"\r\n\r\n{token}".encode(), ca, "127.2.0.1")[:12]]
            guards = {"page": d._static.guard, "ws": d._foxglove._guard}
            held = {k: (g.open_connections if g is not None else -1) for k, g in guards.items()}
            threads = threading.active_count()
            attacker.wait(timeout=args.seconds + 60)
            time.sleep(1.0)
            stop.set()
            producer.join(timeout=10)
            out, _ = reader.communicate(timeout=total + 60)
    counts = json.loads(out.strip().splitlines()[-1])
    during = counts[3:3 + int(args.seconds) - 1]
    least, mean = min(during), sum(during) / len(during)
    print(f"load average at the end: {Path('/proc/loadavg').read_text().strip()}")
    print(f"attack {args.attack} for {args.seconds:g} s; the paired stream, messages per second "
          f"(logged {args.rate:g}/s): {' '.join(map(str, counts))}")
    print(f"during the attack: mean {mean:.0f}/s ({100 * mean / args.rate:.0f} %, target >= 90 % -> "
          f"{'met' if mean >= 0.9 * args.rate else 'NOT met'}), least {least}/s ({100 * least / args.rate:.0f} %, "
          f"target >= 50 % -> {'met' if least >= 0.5 * args.rate else 'NOT met'})")
    print(f"a new paired client connected in {joined_s:.3f} s (target < 1 s -> {'met' if joined_s < 1 else 'NOT met'})")
    print(f"the right token from an attacker's address: WebSocket {right[0]!r}, POST /pair {right[1]!r}")
    print(f"connections held by the dashboard halfway: page {held['page']}, WebSocket {held['ws']} (cap 256 a port); "
          f"threads of the dashboard's process: {threads}")
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--role", choices=["trial", "clients", "attacker", "reader"], default="trial")
    parser.add_argument("--attack", choices=["none", "cookie", "tokens", "slow"], default=None,
                        help="the trial of an attack (none: the same without an attacker, to compare)")
    parser.add_argument("--rate", type=float, default=2000.0, help="messages a second of the paired stream (--attack)")
    parser.add_argument("--page-port", type=int, default=0)
    parser.add_argument("--ca", default="")
    parser.add_argument("--token", default="")
    parser.add_argument("--topic", default="")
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
    if args.role == "attacker":
        run_attacker(args.attack, args.page_port, args.port, args.ca, args.seconds)
        return 0
    if args.role == "reader":
        run_reader(args.port, args.ca, args.token, args.seconds, args.topic)
        return 0
    if args.attack is not None:
        return run_attack_trial(args)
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
