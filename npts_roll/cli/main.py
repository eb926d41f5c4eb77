"""``npts-roll``: the command-line front door.

Each verb lives in its own module and is imported only when called, so ``npts-roll modes`` does
not pay for rclpy. Errors a user can cause are printed as one line on stderr with a non-zero exit.

Interrupts: SIGINT and SIGTERM, from the first line of :func:`main` on (so also while the verb's
module and numpy are still importing), end the command with one line on stderr and exit status
128 + the signal's number, 130 and 143, after the ``finally`` blocks have run: the offline replay
removes what it wrote and ends its report process. The verbs that run rclpy (``node``,
``monitor``, live ``replay``) keep rclpy's own handling, which shuts them down cleanly.
"""

from __future__ import annotations

import argparse
import gc
import importlib
import os
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from types import FrameType

from ..core.errors import NptsRollError

#: Signals that came before :func:`main` installed its handlers (``python -m npts_roll.cli.main``).
_EARLY_SIGNALS: list[int] = []


def _remember(signum: int, frame: FrameType | None) -> None:
    _EARLY_SIGNALS.append(signum)


if __name__ == "__main__":  # pragma: no cover - run as a script, the interrupt goes to main()
    signal.signal(signal.SIGINT, _remember)
    signal.signal(signal.SIGTERM, _remember)


class Terminated(KeyboardInterrupt):
    """SIGTERM as an exception, so that ``finally`` blocks run as they do for Ctrl-C.

    A KeyboardInterrupt subclass: code that already stops cleanly on Ctrl-C stops the same way.
    """

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


def _raise_interrupt(signum: int, frame: FrameType | None) -> None:
    """SIGINT -> KeyboardInterrupt, SIGTERM -> Terminated, but never inside a finalizer.

    An exception raised in a ``__del__`` (or in the import machinery's lock callbacks) is printed
    as "Exception ignored in ..." and dropped, and the command would run on. There the signal
    is sent again a moment later, to be raised in ordinary code.
    """
    f = frame
    while f is not None:
        if f.f_code.co_name == "__del__" or f.f_code.co_filename.startswith("<frozen importlib"):
            threading.Timer(0.01, os.kill, (os.getpid(), signum)).start()
            return
        f = f.f_back
    if signum == signal.SIGINT:
        raise KeyboardInterrupt
    raise Terminated(signum)


def _interrupt_signum(exc: KeyboardInterrupt) -> int:
    return exc.signum if isinstance(exc, Terminated) else int(signal.SIGINT)


def _interrupted(verb: str, exc: KeyboardInterrupt) -> int:
    signum = _interrupt_signum(exc)
    notes = "; ".join(getattr(exc, "__notes__", ()))
    prog = f"npts-roll {verb}" if verb else "npts-roll"
    print(f"{prog}: interrupted by {signal.Signals(signum).name}" + (f"; {notes}" if notes else ""),
          file=sys.stderr)
    return 128 + signum


def _owns_signals(verb: str, args: argparse.Namespace) -> bool:
    """Verbs that run rclpy, whose own SIGINT/SIGTERM handling shuts them down cleanly."""
    return verb in ("node", "monitor") or (verb == "replay" and not getattr(args, "offline", False))

#: verb -> (module, one-line help). Each module has ``add_arguments(parser)`` and ``run(args)``.
VERBS: dict[str, tuple[str, str]] = {
    "modes": ("npts_roll.cli.model", "natural and damped frequencies, damping ratios of the model"),
    "simulate": ("npts_roll.cli.model", "integrate the model over floor motion from a CSV file"),
    "node": ("npts_roll.ros.node", "run the ROS 2 node (same as `ros2 run npts_roll roll_node`)"),
    "replay": ("npts_roll.cli.replay", "replay a road-test bag live through the node or offline"),
    "make-bag": ("npts_roll.cli.make_bag", "generate a synthetic road-test bag"),
    "fit": ("npts_roll.cli.fit", "identify stiffness and damping from a bag's measured spectra"),
    "monitor": ("npts_roll.cli.monitor", "watch the node's topics in the terminal"),
    "batch": ("npts_roll.cli.batch", "run a campaign of recordings on Dask: one table, one report"),
    "dashboard": ("npts_roll.cli.dashboard", "serve the node's topics to Foxglove and a live web page"),
    "trips": ("npts_roll.cli.trips", "list the trips in a node's journal, or write one trip's report"),
    "end-trip": ("npts_roll.cli.end_trip", "end the running node's trip (its trip/end service)"),
    "doctor": ("npts_roll.cli.doctor", "remove the Fast DDS shared-memory segments no living process owns"),
}


def _load(verb: str) -> tuple[Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], int]]:
    name = VERBS[verb][0]
    try:
        module = importlib.import_module(name)
    except ModuleNotFoundError as exc:
        if exc.name != name:
            raise
        raise NptsRollError(f"'{verb}' is not available in this version") from None
    suffix = verb.replace("-", "_")
    add = getattr(module, f"add_{suffix}_arguments", None) or module.add_arguments
    run = getattr(module, f"run_{suffix}", None) or module.run
    return add, run


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="npts-roll",
        description="Roll-plane whole-body vibration of a neonatal patient transport system, "
        "predicted from one floor IMU.",
    )
    sub = parser.add_subparsers(dest="verb", metavar="VERB", required=True)
    for verb, (_, help_text) in VERBS.items():
        sub.add_parser(verb, help=help_text, description=help_text, add_help=False)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    # Until the verb's module is imported, a signal is only remembered: raised inside the import
    # machinery, a KeyboardInterrupt is printed as a traceback or even swallowed ("Exception
    # ignored in ... _get_module_lock") and the command runs on.
    previous_int = signal.signal(signal.SIGINT, _remember)
    previous_term = signal.signal(signal.SIGTERM, _remember)
    args_list = list(sys.argv[1:] if argv is None else argv)
    verb = args_list[0] if args_list and args_list[0] in VERBS else ""
    try:
        return _main(verb, args_list)
    except KeyboardInterrupt as exc:
        return _interrupted(verb, exc)
    finally:
        _EARLY_SIGNALS.clear()
        signal.signal(signal.SIGTERM, previous_term)
        signal.signal(signal.SIGINT, previous_int)
        if argv is None:  # the command line of this process: it ends next
            _spare_final_collection()


def _spare_final_collection() -> None:
    """Let the interpreter's exit skip its garbage collection of everything the command created.

    At exit Python walks every object it tracks; numba's type system alone leaves ~100 k of them:
    0.3-1.8 s after an offline replay on a busy machine, 0.05 s frozen (``gc.freeze``, Python's
    ``gc`` docs). The outputs are written and closed by now, and the memory goes back to the OS
    in either case.
    """
    gc.freeze()


def _arm(verb: str, args: argparse.Namespace) -> None:
    """After start-up: signals raise (KeyboardInterrupt, Terminated), or go to rclpy's handlers."""
    owned = _owns_signals(verb, args)
    signal.signal(signal.SIGINT, signal.default_int_handler if owned else _raise_interrupt)
    signal.signal(signal.SIGTERM, signal.SIG_DFL if owned else _raise_interrupt)
    if _EARLY_SIGNALS:
        signum = _EARLY_SIGNALS[0]
        if signum == signal.SIGINT:
            raise KeyboardInterrupt
        raise Terminated(signum)


def _main(verb: str, args_list: list[str]) -> int:
    if not verb:
        build_parser().parse_args(args_list)  # prints usage / help and exits
        return 2
    try:
        add, run = _load(verb)
    except NptsRollError as exc:
        print(f"npts-roll {verb}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    verb_parser = argparse.ArgumentParser(prog=f"npts-roll {verb}", description=VERBS[verb][1])
    add(verb_parser)
    args = verb_parser.parse_args(args_list[1:])
    _arm(verb, args)
    try:
        return int(run(args) or 0)
    except NptsRollError as exc:
        print(f"npts-roll {verb}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except OSError as exc:
        # The machine's refusal (disk full, read-only, permission), not a bug: one line, as above.
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"npts-roll {verb}: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    code = main()
    # The outcome is decided: an interrupt now would only print a traceback from the interpreter.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    sys.exit(code)
