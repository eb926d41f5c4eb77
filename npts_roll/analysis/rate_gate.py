"""Hold the first pushes of a stream until its rate can be estimated, then pass them on in order.

The node's :class:`~npts_roll.analysis.monitoring.Monitor` and a trip's
:class:`~npts_roll.analysis.trip.TripExposure` need the sample rate before they can build their
filters and spectra; when none is given, both estimate it from exactly the first
:data:`RATE_ESTIMATE_SAMPLES` stamps (:func:`~npts_roll.core.rate.estimate_rate_hz`), however the
stream was chunked, so the node (fed per timer tick) and an offline run (fed one block) agree to
the bit. :class:`RateGate` is that rule and the hand-over after it, written once.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Final, Generic, TypeVar

import numpy as np

from ..core.rate import RateEstimate, estimate_rate_hz

#: Samples used to estimate the rate when none is given.
RATE_ESTIMATE_SAMPLES: Final = 64

T = TypeVar("T")


class RateGate(Generic[T]):
    """Pushes (anything with stamps) wait here until :data:`RATE_ESTIMATE_SAMPLES` stamps are seen, then go to ``feed``.

    :meth:`push` keeps each push until the rate can be estimated; then ``on_rate(rate)`` is called
    once, and every kept push is fed in order, and every later one straight away. ``rate_known``:
    the owner was given its rate, so nothing waits and ``on_rate`` is never called. An ``on_rate``
    that raises leaves the gate shut (the kept pushes are dropped; the next ones wait again).
    """

    def __init__(self, stamps_of: Callable[[T], np.ndarray], *, feed: Callable[[T], None],
                 on_rate: Callable[[RateEstimate], None], rate_known: bool = False) -> None:
        self._stamps_of = stamps_of
        self._feed = feed
        self._on_rate = on_rate
        self._open = rate_known
        self._pending: list[T] = []

    def push(self, item: T) -> None:
        """``feed(item)`` once the rate is known; until then keep it (see the class)."""
        if self._open:
            self._feed(item)
            return
        ready = self.offer(item)
        if ready is None:
            return
        rate, pending = ready
        self._on_rate(rate)
        self._open = True
        for p in pending:
            self._feed(p)

    def offer(self, item: T) -> tuple[RateEstimate, list[T]] | None:
        """Keep ``item``; None while too few stamps are seen, else the rate and every kept item, in order."""
        self._pending.append(item)
        stamps = np.concatenate([self._stamps_of(p) for p in self._pending])
        if stamps.size < RATE_ESTIMATE_SAMPLES:
            return None
        pending, self._pending = self._pending, []
        return estimate_rate_hz(stamps[:RATE_ESTIMATE_SAMPLES]), pending
