"""What ``npts-roll dashboard`` costs the node: latency and CPU at 1 kHz with and without it.

The set-up of ``bench/bench_node_latency.py`` (a paced 1 kHz floor IMU publisher, ``roll_node``,
and this process taking ``receive wall clock - stamp`` of every ``patient/accel``), in three
scenarios measured in the same run, interleaved over ``--rounds``:

* ``node``: the node alone (the baseline);
* ``dashboard``: the node and ``npts-roll dashboard`` on its namespace, no client;
* ``dashboard+5``: the same with 5 Foxglove WebSocket clients (one process, the ``websockets``
  package) subscribed to every channel: the raw 1 kHz topics as well as the JSON ones, more
  than a browser tab takes (the page subscribes to the JSON channels only);
* ``dashboard+5 pages`` (``--pages``): 5 tabs of the built-in page in one headless Chromium.

Printed side by side: node p50/p99 latency, drops (sent by the publisher, not received here),
the node's own count of what it received and dropped, node CPU, the dashboard process's CPU, the
clients' CPU (with their child processes: Chromium's renderers) and how many messages each
client received, and the ratios to the baseline.
CPU is utime + stime from /proc/<pid>/stat over the publishing window, in % of one core.

    .venv/bin/python bench/bench_dashboard.py                  # 10 s per scenario, 2 rounds
    .venv/bin/python bench/bench_dashboard.py --seconds 5 --rounds 1 --pages

DDS stays on this machine (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST) on its own domain
(ROS_DOMAIN_ID, default 65); every subprocess inherits both.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import re
import signal
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("ROS_DOMAIN_ID", "65")

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_node_latency as lat  # after the environment, which rclpy reads

READY = re.compile(r"page http://localhost:(\d+)/ ; Foxglove ws://localhost:(\d+)")
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--no-first-run", "--disable-quic"]


# --- the clients, as a subprocess ----------------------------------------------------------------


async def _ws_client(port: int, counts: list[int], index: int, subscribed: asyncio.Event, *, subprotocol: str,
                     everything: bool) -> None:
    """One Foxglove client: subscribes to every advertised channel (``everything``) or to the JSON ones, counts
    the message frames (op 0x01) it receives."""
    from websockets.asyncio.client import connect

    async with connect(f"ws://127.0.0.1:{port}", subprotocols=[subprotocol], max_size=None) as ws:  # type: ignore[list-item]
        async for frame in ws:
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg.get("op") == "advertise":
                    chans = [c for c in msg["channels"] if everything or c["encoding"] == "json"]
                    await ws.send(json.dumps({"op": "subscribe",
                                              "subscriptions": [{"id": c["id"], "channelId": c["id"]} for c in chans]}))
                    subscribed.set()
            elif frame[:1] == b"\x01":
                counts[index] += 1


def run_foxglove_clients(port: int, n: int, *, subprotocol: str = "foxglove.sdk.v1",
                         everything: Callable[[int], bool] = lambda i: True,
                         on_subscribed: Callable[[], None] | None = None) -> list[int]:
    """n Foxglove clients in this process until SIGINT; returns the messages each received.

    Client ``i`` takes every channel if ``everything(i)``, else the JSON ones. Once all are
    subscribed, ``on_subscribed()`` runs and "CLIENTS subscribed" is printed (what the parent waits for).
    """
    counts = [0] * n

    async def main() -> None:
        events = [asyncio.Event() for _ in range(n)]
        tasks = [asyncio.create_task(_ws_client(port, counts, i, events[i], subprotocol=subprotocol,
                                                everything=everything(i))) for i in range(n)]
        await asyncio.gather(*(e.wait() for e in events))
        if on_subscribed is not None:
            on_subscribed()
        print("CLIENTS subscribed", flush=True)
        stop = asyncio.Event()
        asyncio.get_running_loop().add_signal_handler(signal.SIGINT, stop.set)
        await stop.wait()
        for t in tasks:
            t.cancel()

    asyncio.run(main())
    return counts


def run_ws_clients(port: int, n: int) -> None:
    """n Foxglove clients subscribed to everything, until SIGINT; then one line of counts."""
    counts = run_foxglove_clients(port, n)
    print("CLIENTS received " + " ".join(str(c) for c in counts), flush=True)


def run_pages(port: int, n: int) -> None:
    """n tabs of the built-in page in one headless Chromium, until SIGINT."""
    from playwright.sync_api import sync_playwright

    stop = False

    def on_signal(signum: int, frame: object) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGINT, on_signal)
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        pages = [browser.new_page() for _ in range(n)]
        for page in pages:
            page.goto(f"http://127.0.0.1:{port}/")
        for page in pages:
            page.wait_for_function("() => window.__dashboard && window.__dashboard.connected", timeout=60_000)
        print("CLIENTS subscribed", flush=True)
        while not stop:
            time.sleep(0.1)
        counts = [sum(page.evaluate("() => Object.values(window.__dashboard.messages)")) for page in pages]
        browser.close()
    print("CLIENTS received " + " ".join(str(c) for c in counts), flush=True)


# --- orchestration -------------------------------------------------------------------------------


@dataclass
class Row:
    scenario: str
    sent: int
    received: int
    p50_us: float
    p99_us: float
    node_cpu_pct: float
    dashboard_cpu_pct: float
    clients_cpu_pct: float
    client_messages: list[int]
    diag: dict[str, str]


def _tree_cpu_s(pid: int) -> float:
    """CPU seconds of ``pid`` and its live descendants (Chromium's renderers are the driver's children)."""
    parents: dict[int, int] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            parents[int(stat.parent.name)] = int(stat.read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
    tree, frontier = {pid}, [pid]
    while frontier:
        children = [c for c, p in parents.items() if p in frontier and c not in tree]
        tree.update(children)
        frontier = children
    total = 0.0
    for p in tree:
        try:
            total += lat.cpu_seconds(p)
        except (OSError, ValueError, IndexError):
            continue
    return total


def _cpu(procs: list[lat.Proc | None]) -> float:
    return sum(_tree_cpu_s(p.proc.pid) for p in procs if p is not None)


def start_dashboard(namespace: str, *extra: str) -> tuple[lat.Proc, int, int]:
    """``npts-roll dashboard`` on ``namespace`` on free loopback ports, once it is ready:
    (process, page port, Foxglove WebSocket port). ``extra`` is added to its command line."""
    dashboard = lat.Proc([sys.executable, "-m", "npts_roll.cli.main", "dashboard", "--namespace", namespace,
                          "--port", "0", "--foxglove-port", "0", *extra])
    ports = READY.search(dashboard.wait_for("npts-roll dashboard: page"))
    if ports is None:
        dashboard.stop()
        raise RuntimeError("npts-roll dashboard did not say its ports")
    return dashboard, int(ports[1]), int(ports[2])


def start_node(listener: lat.Listener, namespace: str) -> lat.Proc:
    """``roll_node`` on ``namespace``, its ``patient/accel`` watched by ``listener``, once it is ready
    (stopped again if it never is)."""
    node = lat.Proc([sys.executable, "-m", "npts_roll.ros.node", "--ros-args", "-r", f"__ns:={namespace}"])
    listener.watch(namespace)
    try:
        node.wait_for("npts_roll roll_node ready")
    except BaseException:
        node.stop()
        raise
    return node


def measure(listener: lat.Listener, scenario: str, seconds: float, index: int) -> Row:
    namespace = f"/bench_dash_{index}"
    node = start_node(listener, namespace)
    dashboard = clients = None
    try:
        if scenario != "node":
            dashboard, page_port, ws_port = start_dashboard(namespace)
            if scenario != "dashboard":
                role, port = ("pages", page_port) if "pages" in scenario else ("clients", ws_port)
                clients = lat.Proc([sys.executable, __file__, "--role", role, "--port", str(port), "--clients", "5"])
                clients.wait_for("CLIENTS subscribed", timeout_s=120)
            time.sleep(2.0)  # the dashboard's subscriptions matched
        pub = lat.start_publisher(listener, namespace, 1000, seconds)
        c0 = [_cpu([node]), _cpu([dashboard]), _cpu([clients])]
        t0 = time.monotonic()
        listener.spin_while(pub)
        c1 = [_cpu([node]), _cpu([dashboard]), _cpu([clients])]
        t1 = time.monotonic()
        listener.spin_for(1.0)
        sent = int(pub.wait_for("SENT").split()[1])
        counts: list[int] = []
        if clients is not None:
            clients.stop()
            line = clients.wait_for("CLIENTS received")
            counts = [int(c) for c in line.split()[2:]]
    finally:
        for proc in (clients, dashboard, node):
            if proc is not None:
                proc.stop()
    pct = [100.0 * (b - a) / (t1 - t0) for a, b in zip(c0, c1, strict=True)]
    la = listener.latencies
    return Row(scenario, sent, len(la), lat.percentile(la, 50), lat.percentile(la, 99), pct[0],
               pct[1] if dashboard else math.nan, pct[2] if clients else math.nan, counts, dict(listener.diag))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--role", choices=["bench", "clients", "pages"], default="bench")
    parser.add_argument("--port", type=int, default=0)
    parser.add_argument("--clients", type=int, default=5)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--pages", action="store_true", help="also 5 tabs of the page in headless Chromium")
    args = parser.parse_args()
    if args.role == "clients":
        run_ws_clients(args.port, args.clients)
        return 0
    if args.role == "pages":
        run_pages(args.port, args.clients)
        return 0

    scenarios = ["node", "dashboard", "dashboard+5", *(["dashboard+5 pages"] if args.pages else [])]
    listener = lat.Listener()
    rows: list[Row] = []
    try:
        for r in range(args.rounds):
            for s in scenarios:
                print(f"... round {r + 1}: {s}, 1 kHz for {args.seconds:g} s", flush=True)
                rows.append(measure(listener, s, args.seconds, len(rows)))
    finally:
        listener.close()

    print()
    print(f"{'scenario':<18} {'sent':>6} {'drops':>6} {'p50_us':>7} {'p99_us':>7} {'node_cpu%':>9} {'dash_cpu%':>9} "
          f"{'clients_cpu%':>12} {'node_recv':>9} {'lag_drop':>8} {'mw_drop':>7}  messages per client")
    for row in rows:
        print(f"{row.scenario:<18} {row.sent:>6} {row.sent - row.received:>6} {row.p50_us:>7.0f} {row.p99_us:>7.0f} "
              f"{row.node_cpu_pct:>9.1f} {row.dashboard_cpu_pct:>9.1f} {row.clients_cpu_pct:>12.1f} "
              f"{row.diag.get('received', '-'):>9} {row.diag.get('dropped.lag', '-'):>8} "
              f"{row.diag.get('dropped.middleware', '-'):>7}  "
              f"{' '.join(map(str, row.client_messages)) or '-'}")
    print()
    med = {s: [r for r in rows if r.scenario == s] for s in scenarios}

    def m(s: str, attr: str) -> float:
        return statistics.median(getattr(r, attr) for r in med[s])

    base_p50, base_p99, base_cpu = m("node", "p50_us"), m("node", "p99_us"), m("node", "node_cpu_pct")
    print("medians over the rounds, against the node alone:")
    for s in scenarios[1:]:
        print(f"  {s:<18} p50 x{m(s, 'p50_us') / base_p50:.2f}  p99 x{m(s, 'p99_us') / base_p99:.2f}  "
              f"node cpu x{m(s, 'node_cpu_pct') / base_cpu:.2f} ({m(s, 'node_cpu_pct'):.1f} % vs {base_cpu:.1f} %)  "
              f"dashboard {m(s, 'dashboard_cpu_pct'):.1f} % of a core"
              + (f", clients {m(s, 'clients_cpu_pct'):.1f} %" if "+" in s else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
