"""What the service and its dispatcher measure about themselves, in seconds.

A :class:`Histogram` of the VOA engine's call times and :class:`LatencyWindow` latency windows
(belief → VOA, belief → decision, decision → first COMMAND_ACK).  Any thread observes into
them; a reader takes a consistent :meth:`~Histogram.snapshot`.  They know nothing of
Prometheus: the API (``coordinator/api/app.py``) turns snapshots into its samples.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass, field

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


@dataclass
class LatencyWindow:
    """Quantiles over the most recent ``LATENCY_SAMPLES`` observations; count and sum over
    all of them (a Prometheus summary)."""

    samples: deque[float] = field(default_factory=lambda: deque(maxlen=LATENCY_SAMPLES))
    total: int = 0
    sum: float = 0.0
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def observe(self, seconds: float) -> None:
        with self._lock:
            self.total += 1
            self.sum += seconds
            self.samples.append(seconds)

    def quantiles(self, qs: tuple[float, ...]) -> list[float]:
        """Nearest-rank quantiles of the kept samples (NaN when there are none)."""
        return list(self.snapshot(qs).values)

    def snapshot(self, qs: tuple[float, ...] = QUANTILES) -> WindowSnapshot:
        # Sort outside the lock: observers (the VOA and decision threads) wait only for the
        # copy, not for sorting up to LATENCY_SAMPLES values.
        with self._lock:
            data, total, total_sum = list(self.samples), self.total, self.sum
        data.sort()
        return WindowSnapshot(qs, nearest_rank(data, qs), total, total_sum)


def nearest_rank(data: list[float], qs: tuple[float, ...]) -> tuple[float, ...]:
    """The nearest-rank quantiles of sorted ``data``: for each q in ``qs`` the k-th smallest,
    k = q·n rounded half up and clamped to 1..n; NaN for every q when ``data`` is empty."""
    n = len(data)
    if not n:
        return tuple(float("nan") for _ in qs)
    return tuple(data[min(n - 1, max(0, int(q * n + 0.5) - 1))] for q in qs)
