"""``npts-roll dashboard``: the node's topics on a Foxglove WebSocket server and a live web page.

Wires the ROS side (:mod:`npts_roll.ros.topic_tap`, raw subscriptions) to the servers
(:mod:`npts_roll.dashboard.server`). The process runs at a lower priority (``--nice``, 10 by
default): on a machine it shares with the node, a display must not take the node's CPU.

The link (docs/security.md): both servers bind 127.0.0.1 unless ``--host`` says otherwise, and
answer only requests whose ``Host`` and ``Origin`` are the dashboard's own (``--allow-origin``,
``--allow-host`` for more). Any other address is network mode: TLS (``--tls-cert/--tls-key``, or a
local CA made once in ``--state-dir``) and pairing (a token made at start or kept in
``--token-file``; the console shows the pairing URL and its QR code). ``--require-pairing`` turns
network mode on for a loopback address too. Network mode without them refuses to start unless
``--insecure``. SIGHUP makes a new token (written to ``--token-file``) and revokes every session;
SIGUSR1 lists the paired devices' sessions on the console.
SIGINT and SIGTERM stop the servers and the subscriptions and exit 130 / 143 (the command line's
own handling, ``npts_roll.cli.main``).
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import signal
import sys
from pathlib import Path
from typing import Any

from ..core.errors import NptsRollError, ParameterError
from ..dashboard.access import url_host
from ..dashboard.foxglove_server import CLIENT_TIMEOUT_S, MAX_CLIENTS
from ..dashboard.server import Dashboard, EndTrip, Link, SetWeight, check_trip_end_allowed, is_loopback
from ..dashboard.views import Thresholds


def _port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"a port is 0..65535 (0: any free one), got {value}")
    return value


def _lower_priority(n: int) -> None:
    """Nice every thread of this process by ``n``, before the servers and the middleware start.

    Linux keeps a nice value per thread: ``os.nice`` changes the calling thread's, new threads
    inherit their creator's, and threads started at import (a BLAS pool) keep their own, so each
    is set by its id (sched(7), "The nice value"; setpriority(2) with PRIO_PROCESS and a thread id).
    """
    tasks = Path("/proc/self/task")
    if not tasks.is_dir():
        os.nice(n)
        return
    for task in tasks.iterdir():
        tid = int(task.name)
        with contextlib.suppress(OSError):  # a thread that ended meanwhile
            os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + n))


def default_state_dir() -> Path:
    """``$XDG_STATE_HOME/npts-roll``, by default ``~/.local/state/npts-roll`` (XDG Base Directory spec)."""
    base = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(base) / "npts-roll"


def add_dashboard_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--namespace", default="", help="namespace the node runs in (its -r __ns:=...)")
    parser.add_argument("--host", default="127.0.0.1",
                        help="address both servers bind (default 127.0.0.1, this machine only; 0.0.0.0 for a "
                        "tablet on the vehicle's network: TLS and pairing are then on)")
    parser.add_argument("--port", type=_port, default=8080, help="web page port (default 8080; 0: any free port)")
    parser.add_argument("--foxglove-port", type=_port, default=8765,
                        help="Foxglove WebSocket port (default 8765; 0: any free port)")
    parser.add_argument("--allow-origin", action="append", default=[], metavar="ORIGIN",
                        help="a web origin besides the dashboard's own page that may use it (https://host:port); "
                        "repeat for more")
    parser.add_argument("--allow-host", action="append", default=[], metavar="NAME",
                        help="a name clients reach the dashboard by besides its addresses and host name (a site's "
                        "DNS name); repeat for more")
    parser.add_argument("--require-pairing", action="store_true",
                        help="network mode (TLS and pairing) on a loopback --host too")
    parser.add_argument("--tls-cert", type=Path, default=None, metavar="PEM",
                        help="the site's own server certificate (chain), with --tls-key")
    parser.add_argument("--tls-key", type=Path, default=None, metavar="PEM", help="the key of --tls-cert")
    parser.add_argument("--state-dir", type=Path, default=None, metavar="DIR",
                        help="where the local CA and server certificate are kept (default "
                        "$XDG_STATE_HOME/npts-roll or ~/.local/state/npts-roll)")
    parser.add_argument("--token-file", type=Path, default=None, metavar="FILE",
                        help="keep the pairing token in FILE (0600; made when missing), and the paired devices' "
                        "sessions in --state-dir, so paired devices stay paired across restarts")
    parser.add_argument("--rotate-token", action="store_true",
                        help="make a new pairing token (into --token-file): every device pairs again")
    parser.add_argument("--show-token", action="store_true",
                        help="print the pairing URL and QR code even when the output is not a terminal (a journal, a "
                        "file); without it only the token's fingerprint goes there")
    parser.add_argument("--insecure", action="store_true",
                        help="serve off loopback without TLS and pairing: anyone on the network reads the data")
    parser.add_argument("--max-clients", type=int, default=MAX_CLIENTS, metavar="N",
                        help=f"WebSocket clients at once (default {MAX_CLIENTS})")
    parser.add_argument("--client-timeout", type=float, default=CLIENT_TIMEOUT_S, metavar="S",
                        help=f"close a WebSocket client that takes no data for S seconds (default {CLIENT_TIMEOUT_S:g})")
    parser.add_argument("--alert-a-w", type=float, default=None, metavar="M_S2",
                        help="alert when the patient's frequency-weighted r.m.s. a_w (either axis) exceeds M_S2 [m/s^2]")
    parser.add_argument("--alert-vdv", type=float, default=None, metavar="M_S175",
                        help="alert when the patient's vibration dose value (either axis) exceeds M_S175 [m/s^1.75]")
    parser.add_argument("--allow-trip-end", action="store_true",
                        help="the page gets an 'End this trip' button (the node's trip/end service); on loopback, "
                        "or paired over TLS, never with --insecure; each use is logged with who asked")
    parser.add_argument("--allow-patient-weight", action="store_true",
                        help="the trip card gets a 'Patient weight' form (the node's patient.mass_kg); the same "
                        "conditions and log as --allow-trip-end")
    parser.add_argument("--nice", type=int, default=10, metavar="N",
                        help="lower this process's scheduling priority by N (default 10; 0 keeps it), so that on "
                        "the node's machine the node gets the CPU first")
    parser.add_argument("--ros-args", dest="ros_args", nargs=argparse.REMAINDER, default=[],
                        help="everything after it goes to rclpy")


def _say(line: str) -> None:
    print(f"npts-roll dashboard: {line}", file=sys.stderr, flush=True)


def build_link(args: argparse.Namespace) -> tuple[Link, Any, list[str]]:
    """The link's settings from the command line: (Link, the token or None, the served names)."""
    from ..dashboard import pairing, tls  # cryptography and segno only for the dashboard

    if args.max_clients < 1:
        raise ParameterError(f"--max-clients must be at least 1, got {args.max_clients}")
    if not (math.isfinite(args.client_timeout) and args.client_timeout >= 1):
        raise ParameterError(f"--client-timeout must be at least 1 s, got {args.client_timeout}")
    if (args.tls_cert is None) != (args.tls_key is None):
        raise ParameterError("--tls-cert and --tls-key go together")
    network = args.require_pairing or not is_loopback(args.host)
    hosts = [*tls.served_addresses(args.host), *(h.lower() for h in args.allow_host)]
    material = None
    if args.tls_cert is not None:
        material = tls.site_tls(args.tls_cert, args.tls_key)
        # The names the site's certificate was issued for are names clients reach it by (a
        # wildcard cannot be matched exactly: give such a name with --allow-host).
        hosts += [h for h in tls.certificate_hosts(args.tls_cert) if "*" not in h and h not in hosts]
    elif network and not args.insecure:
        try:
            material = tls.local_tls(args.state_dir or default_state_dir(), hosts)
        except NptsRollError as exc:  # off loopback, no TLS is no start
            raise type(exc)(f"{exc}; off loopback the dashboard serves TLS (--tls-cert/--tls-key, --state-dir), "
                            "or --insecure to serve without it") from None
    token = None
    if (network and not args.insecure) or args.token_file is not None:
        if args.token_file is not None:
            token, _ = pairing.ensure_token_file(args.token_file, rotate=args.rotate_token)
        else:
            token = pairing.new_token()
    elif args.rotate_token:
        raise ParameterError("--rotate-token: there is no pairing token on loopback (give --token-file)")
    # With a kept token, the paired devices are kept too (signed sessions in the state directory).
    store = (pairing.SessionStore(args.state_dir or default_state_dir())
             if token is not None and args.token_file is not None else None)
    link = Link(
        hosts=tuple(hosts), allow_origins=tuple(args.allow_origin),
        ssl_context=tls.server_ssl_context(material) if material is not None else None,
        pairing=pairing.Pairing(token, store=store) if token is not None else None,
        ca_pem=material.ca_cert_path.read_bytes() if material is not None and material.ca_cert_path else None,
        ca_fingerprint_sha256=material.ca_fingerprint_sha256 if material is not None else None,
        insecure=network and args.insecure, max_clients=args.max_clients, client_timeout_s=args.client_timeout)
    return link, token, hosts


def run_dashboard(args: argparse.Namespace) -> int:
    for name in ("alert_a_w", "alert_vdv"):
        value = getattr(args, name)
        if value is not None and not (math.isfinite(value) and value > 0):
            raise ParameterError(f"--{name.replace('_', '-')} must be a positive number, got {value}")
    thresholds = Thresholds(a_w_m_s2=args.alert_a_w, vdv_m_s175=args.alert_vdv)
    if not 0 <= args.nice <= 19:
        raise ParameterError(f"--nice must be within 0..19, got {args.nice}")
    try:
        link, token, hosts = build_link(args)
    except ValueError as exc:  # an --allow-origin that is not an origin
        raise ParameterError(str(exc)) from None
    if args.allow_trip_end:
        check_trip_end_allowed(link)  # before the warning and before any DDS participant is made
    if args.allow_patient_weight:
        check_trip_end_allowed(link, "--allow-patient-weight")
    if link.insecure:
        _say(f"WARNING: --insecure: serving on {args.host} without TLS and without pairing: anyone who can reach it "
             "reads the patient's data")
    if args.nice:
        _lower_priority(args.nice)
    with contextlib.ExitStack() as stack:
        end_trip: EndTrip | None = None
        set_weight: SetWeight | None = None
        if args.allow_trip_end or args.allow_patient_weight:
            from ..ros.trip_client import TripEnder

            ender = stack.enter_context(TripEnder(args.namespace, ros_args=args.ros_args))

            def ask_node() -> tuple[bool, str]:
                answer = ender.end()
                return answer.success, answer.message

            def give_weight(kg: float) -> tuple[bool, str]:
                answer = ender.give_weight(kg)
                return answer.success, answer.message

            end_trip = ask_node if args.allow_trip_end else None
            set_weight = give_weight if args.allow_patient_weight else None

        dashboard = Dashboard(namespace=args.namespace, host=args.host, port=args.port,
                              foxglove_port=args.foxglove_port, thresholds=thresholds, link=link, end_trip=end_trip,
                              set_weight=set_weight)
        return _serve(args, dashboard, link, token, hosts)


def _serve(args: argparse.Namespace, dashboard: Dashboard, link: Link, token: Any, hosts: list[str]) -> int:
    from ..ros.topic_tap import spin_tap, tapped_topics  # rclpy only when it runs

    with dashboard:
        scheme = "https" if dashboard.tls else "http"
        # The address bound, or for every interface (0.0.0.0, ::) this machine's name.
        shown = args.host
        if args.host.strip("[]") in ("0.0.0.0", "::"):
            shown = next((h for h in hosts if h != "localhost"), args.host)
        elif is_loopback(args.host) and not args.require_pairing:
            shown = "localhost"
        page = f"{scheme}://{url_host(shown)}:{dashboard.port}/"

        def announce_token(token: str) -> None:
            from ..dashboard.pairing import pairing_url, qr_terminal, token_fingerprint

            # The token is a password: on a terminal (a person reads it) or on request, never into
            # a service's journal or a log file; there its fingerprint names it.
            if args.show_token or sys.stdout.isatty():
                url = pairing_url(page, token)
                print(f"npts-roll dashboard: pairing URL (open it on the tablet, or scan the code):\n  {url}", flush=True)
                print(qr_terminal(url), flush=True)
            else:
                where = f"it is in {args.token_file}" if args.token_file is not None else "give --token-file to keep it"
                print(f"npts-roll dashboard: pairing token {token_fingerprint(token)} (its fingerprint): the token is "
                      f"shown on a terminal only, or with --show-token; {where}", flush=True)
            print(f"npts-roll dashboard: a client without a browser presents the token: wss://{url_host(shown)}:"
                  f"{dashboard.foxglove_port}/?token=TOKEN or the header 'Authorization: Bearer TOKEN'", flush=True)

        def ready() -> None:
            ws = "wss" if dashboard.tls else "ws"
            print(f"npts-roll dashboard: page {page} ; Foxglove {ws}://{url_host(shown)}:"
                  f"{dashboard.foxglove_port} ; the {len(dashboard.raw_topics())} topics of "
                  f"{args.namespace or '/'}", flush=True)
            if link.ca_fingerprint_sha256:
                print(f"npts-roll dashboard: TLS by the local CA of {args.state_dir or default_state_dir()}, SHA-256 "
                      f"fingerprint {link.ca_fingerprint_sha256}; install it on a tablet from {page}ca.html", flush=True)
            if token is not None:
                announce_token(token)

        def rotate(signum: int, frame: Any) -> None:
            from ..dashboard import pairing

            assert link.pairing is not None
            new = pairing.new_token()
            if args.token_file is not None:
                pairing.write_token_file(args.token_file, new)
            link.pairing.rotate(new)
            _say("SIGHUP: a new pairing token; every session is revoked")
            announce_token(new)

        def list_sessions(signum: int, frame: Any) -> None:
            assert link.pairing is not None
            sessions = link.pairing.sessions()
            _say(f"SIGUSR1: {len(sessions)} paired device(s)" + (":" if sessions else ""))
            for session in sessions:
                _say(f"  session {session['id']}: {session['device']!r}, paired {session['opened']}, "
                     f"{int(session['expires_in_s']) // 60} min left")  # type: ignore[call-overload]

        if link.pairing is not None and hasattr(signal, "SIGHUP"):
            signal.signal(signal.SIGHUP, rotate)
            signal.signal(signal.SIGUSR1, list_sessions)
        spin_tap(tapped_topics(args.namespace), dashboard.on_message, on_tick=dashboard.on_tick, on_ready=ready,
                 wanted=dashboard.wanted_topics, ros_args=args.ros_args)
    return 0
