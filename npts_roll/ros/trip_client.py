"""Ending the node's trip from another process: the ``trip/end`` service (``std_srvs/srv/Trigger``).

What ``npts-roll end-trip`` and the dashboard's "End this trip" button call, so that a team whose
install has no ``ros2`` command (a plain venv of the PyPI rclpy) can still start the next patient's
record. :class:`TripEnder` owns an rclpy context of its own, a node and the one client, so it can
live beside another rclpy user in the same process (the dashboard's topic tap spins its own
context and is never touched). Calls are serialised; each waits at most ``timeout_s`` for the
service to be discovered and for its answer.

Ending a trip deletes nothing: the node closes the trip in its journal (reason ``ended on request
(trip/end)``) and the next answered sample starts a new one.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from std_srvs.srv import Trigger

from ..core.errors import NptsRollError
from ..io import topics
from .startup import joining


class TripEndUnavailable(NptsRollError):
    """No node answered on ``trip/end`` in time (not running, another namespace, DDS elsewhere)."""

    exit_code = 1


@dataclass(frozen=True)
class TripEndAnswer:
    """The node's answer: ``success`` False when it had no trip in progress."""

    service: str
    success: bool
    message: str


class TripEnder:
    """A ``std_srvs/Trigger`` client of one namespace's ``trip/end``, in its own rclpy context."""

    def __init__(self, namespace: str = "", *, ros_args: Sequence[str] = ()) -> None:
        self.service = topics.join_namespace(namespace, topics.TRIP_END)
        self._lock = threading.Lock()
        self._context = rclpy.Context()
        rclpy.init(args=["npts-roll", "--ros-args", *ros_args] if ros_args else None, context=self._context,
                   signal_handler_options=SignalHandlerOptions.NO)
        try:
            with joining("npts-roll end-trip"):  # a signal while DDS joins ends the process at once
                self._node = Node(f"npts_roll_trip_end_{os.getpid()}", context=self._context)
            self._client: Any = self._node.create_client(Trigger, self.service)
            self._executor = SingleThreadedExecutor(context=self._context)
            self._executor.add_node(self._node)
        except BaseException:
            self._context.try_shutdown()
            raise

    def end(self, timeout_s: float = 10.0) -> TripEndAnswer:
        """Ask the node to end its trip; :class:`TripEndUnavailable` when nothing answers in time."""
        with self._lock:
            if not self._client.wait_for_service(timeout_sec=timeout_s):
                raise TripEndUnavailable(f"no node offers {self.service} ({topics.TRIP_END_TYPE}) within "
                                         f"{timeout_s:g} s: is roll_node running in that namespace, with the same "
                                         "ROS_DOMAIN_ID?")
            future = self._client.call_async(Trigger.Request())
            self._executor.spin_until_future_complete(future, timeout_sec=timeout_s)
            if not future.done():
                future.cancel()
                raise TripEndUnavailable(f"{self.service} did not answer within {timeout_s:g} s; the trip may or "
                                         "may not have ended (see trip/current)")
            response = future.result()
            return TripEndAnswer(self.service, bool(response.success), str(response.message))

    def close(self) -> None:
        with self._lock:
            self._executor.shutdown(timeout_sec=1.0)
            self._node.destroy_node()
            self._context.try_shutdown()

    def __enter__(self) -> TripEnder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
