"""What the service and its dispatcher measure about themselves, in seconds.

A :class:`Histogram` of the VOA engine's call times and :class:`LatencyWindow` latency windows
(belief → VOA, belief → decision, decision → first COMMAND_ACK).  Any thread observes into
them; a reader takes a consistent :meth:`~Histogram.snapshot`.  They know nothing of
Prometheus: the API (``coordinator/api/app.py``) turns snapshots into its samples.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

#: Histogram buckets of one robot's VOA computation, in seconds.
BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
#: A latency summary keeps this many of the most recent samples for its quantiles.
LATENCY_SAMPLES = 100_000
#: The quantiles ``/metrics`` reports of every summary.
QUANTILES = (0.5, 0.9, 0.99, 0.999)


@dataclass(frozen=True)
class HistogramSnapshot:
    """Cumulative ``counts[i]`` of observations ≤ ``buckets[i]`` s; ``total`` and ``sum`` (s)
    over all of them, taken together."""

    buckets: tuple[float, ...]
    counts: tuple[int, ...]
    total: int
    sum: float


@dataclass(frozen=True)
class WindowSnapshot:
    """``values[i]``: the nearest-rank ``quantiles[i]`` of the kept samples (s, NaN when there
    are none); ``total`` and ``sum`` (s) over every observation, taken together."""

    quantiles: tuple[float, ...]
    values: tuple[float, ...]
    total: int
    sum: float


@dataclass
class Histogram:
    """Counts of observations per bucket (cumulative, as Prometheus reads them)."""

    buckets: tuple[float, ...] = BUCKETS
    counts: list[int] = field(default_factory=lambda: [0] * len(BUCKETS))
    total: int = 0
    sum: float = 0.0
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def observe(self, seconds: float) -> None:
        with self._lock:
            self.total += 1
            self.sum += seconds
            for i, b in enumerate(self.buckets):
                if seconds <= b:
                    self.counts[i] += 1

    def snapshot(self) -> HistogramSnapshot:
        with self._lock:
            return HistogramSnapshot(self.buckets, tuple(self.counts), self.total, self.sum)


class LatencyWindow:
    """Quantiles over the most recent ``size`` observations (``LATENCY_SAMPLES``); count and
    sum over all of them (a Prometheus summary)."""

    def __init__(self, size: int = LATENCY_SAMPLES) -> None:
        if size < 1:
            raise ValueError("a latency window keeps at least one sample")
        # A ring of float64 written in full now: a deque of Python floats grew by ~32 bytes a
        # sample until it was full (~3 MB a window, half an hour of a 50-robot fleet's
        # beliefs), which a soak reads as a leak; this one is all resident from the start.
        self._ring = np.full(size, np.nan)
        self._next = 0
        self.total = 0
        self.sum = 0.0
        self._lock = threading.Lock()

    def observe(self, seconds: float) -> None:
        with self._lock:
            self.total += 1
            self.sum += seconds
            self._ring[self._next] = seconds
            self._next = (self._next + 1) % self._ring.size

    def quantiles(self, qs: tuple[float, ...]) -> list[float]:
        """Nearest-rank quantiles of the kept samples (NaN when there are none)."""
        return list(self.snapshot(qs).values)

    def snapshot(self, qs: tuple[float, ...] = QUANTILES) -> WindowSnapshot:
        # Sort outside the lock: observers (the VOA and decision threads) wait only for the
        # copy, not for sorting up to LATENCY_SAMPLES values.
        with self._lock:
            kept = min(self.total, self._ring.size)  # written from slot 0, wrapping when full
            data, total, total_sum = self._ring[:kept].copy(), self.total, self.sum
        data.sort()
        values = tuple(float(v) for v in nearest_rank(data, qs))
        return WindowSnapshot(qs, values, total, total_sum)


def nearest_rank(
    data: Sequence[float] | npt.NDArray[np.float64], qs: tuple[float, ...]
) -> tuple[float, ...]:
    """The nearest-rank quantiles of sorted ``data``: for each q in ``qs`` the k-th smallest,
    k = q·n rounded half up and clamped to 1..n; NaN for every q when ``data`` is empty."""
    n = len(data)
    if not n:
        return tuple(float("nan") for _ in qs)
    return tuple(data[min(n - 1, max(0, int(q * n + 0.5) - 1))] for q in qs)
