"""Sensor-to-command latency: from a sample's arrival at the service to the drive command that
first used it.

The bus stamps each sample with ``time.monotonic()`` in its Zenoh callback (SensorInbox.put); a
tick takes the newest sample of each channel, and when that tick's drive command is published the
age of each sample it took first is recorded here. What the car feels is this delay plus the
sensor's own (exposure, transfer) and the actuation's, which the service cannot see.

The recorder keeps a histogram per channel, not the samples: constant memory over a 30-minute
soak or a day on the car, percentiles to 2 % (bins grow geometrically from 10 us).
"""

from __future__ import annotations

import math
import threading

import numpy as np

_FIRST_S = 1e-5  # upper edge of the first bin; below it everything counts as 10 us
_GROWTH = 1.02  # each bin 2 % wider than the last
_BINS = int(math.ceil(math.log(100.0 / _FIRST_S) / math.log(_GROWTH))) + 1  # up to 100 s, then the last bin
_LOG_GROWTH = math.log(_GROWTH)
_EDGES = _FIRST_S * _GROWTH ** np.arange(_BINS)  # upper edge of each bin, seconds


class LatencyRecorder:
    """Per-channel histograms of latencies in seconds; thread-safe, so a status query from Zenoh's
    thread may read while the tick records."""

    def __init__(self):
        self._lock = threading.Lock()
        self._counts: dict[str, list[int]] = {}  # a list: a numpy element's += cost 1 us a record
        self._max: dict[str, float] = {}

    def record(self, channel: str, seconds: float) -> None:
        with self._lock:
            self._record(channel, seconds)

    def _record(self, channel: str, seconds: float) -> None:
        """Under the lock."""
        k = 0 if seconds <= _FIRST_S else min(int(math.log(seconds / _FIRST_S) / _LOG_GROWTH) + 1, _BINS - 1)
        counts = self._counts.get(channel)
        if counts is None:
            counts = self._counts[channel] = [0] * _BINS
            self._max[channel] = 0.0
        counts[k] += 1
        if seconds > self._max[channel]:
            self._max[channel] = seconds

    def used(self, arrivals: dict[str, float], now: float) -> None:
        """The tick's drive command went out at ``now`` (monotonic): ``arrivals`` are the samples
        it took first, channel -> arrival time."""
        if not arrivals:
            return
        with self._lock:  # once a tick, not once a channel
            for channel, arrived in arrivals.items():
                self._record(channel, max(now - arrived, 0.0))

    def summary(self) -> dict[str, dict[str, float]]:
        """channel -> count and p50/p90/p99/max in ms (a percentile is its bin's upper edge)."""
        out = {}
        with self._lock:
            items = [(ch, np.array(c, dtype=np.int64), self._max[ch]) for ch, c in self._counts.items()]
        for channel, counts, worst in items:
            n = int(counts.sum())
            cum = np.cumsum(counts)
            row = {"count": n}
            for name, q in (("p50_ms", 0.5), ("p90_ms", 0.9), ("p99_ms", 0.99)):
                k = int(np.searchsorted(cum, q * n))  # the bin holding the q-th sample
                row[name] = round(1000.0 * min(float(_EDGES[k]), worst), 3)
            row["max_ms"] = round(1000.0 * worst, 3)
            out[channel] = row
        return out
