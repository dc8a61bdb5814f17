"""What a controller server counts while it runs: sessions, steps, errors, latencies."""

from __future__ import annotations

import math
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from tmaze.serve.wire import ErrorCode


class LatencyHistogram:
    """Durations in log-spaced bins, so a server running for days keeps a fixed-size record.

    Bins span 1 µs to 100 s with ``bins_per_decade`` per factor of ten (50: each bin is
    4.7 % wide); a percentile is reported as the upper edge of the bin it falls in, so it
    never understates. Durations outside the span go to the first / last bin.
    """

    LOW = 1e-6  # [s]
    DECADES = 8

    def __init__(self, bins_per_decade: int = 50) -> None:
        self.per_decade = bins_per_decade
        self.counts = np.zeros(self.DECADES * bins_per_decade, dtype=np.int64)
        self.total = 0.0  # [s]
        self.max = 0.0  # [s]

    @property
    def n(self) -> int:
        """How many durations were added."""
        return int(self.counts.sum())

    def add(self, seconds: float) -> None:
        """Record one duration [s]."""
        if seconds > self.LOW:
            k = int(math.log10(seconds / self.LOW) * self.per_decade)
            self.counts[min(k, len(self.counts) - 1)] += 1
        else:
            self.counts[0] += 1
        self.total += seconds
        self.max = max(self.max, seconds)

    def percentile(self, q: float) -> float:
        """Upper bin edge [s] below which ``q`` percent of the durations fall (NaN if empty)."""
        n = self.n
        if n == 0:
            return float("nan")
        k = int(np.searchsorted(np.cumsum(self.counts), math.ceil(q / 100 * n)))
        return min(self.LOW * 10 ** ((k + 1) / self.per_decade), self.max)

    def mean(self) -> float:
        """Mean duration [s] (NaN if empty)."""
        n = self.n
        return self.total / n if n else float("nan")


@dataclass
class ServerStats:
    """Counters of one server's life.

    ``latency`` is the server-side time of a STEP request, from its last byte received to
    its reply handed to the kernel; ``engine`` the part of it spent in the session engine
    (one call per batch of waiting requests).
    """

    started: float = field(default_factory=time.monotonic)
    connections: int = 0
    connections_evicted: int = 0  # closed without HELLO to make room for a newer connection
    hello_timeouts: int = 0  # closed without HELLO at serve.hello_timeout_s
    sessions_opened: int = 0
    sessions_closed: int = 0
    sessions_expired: int = 0
    sessions_dropped: int = 0  # freed because their connection went away
    sessions_peak: int = 0
    requests: int = 0
    step_requests: int = 0
    robot_steps: int = 0
    batches: int = 0  # engine calls; < step_requests when several requests wait together
    errors: Counter = field(default_factory=Counter)
    latency: LatencyHistogram = field(default_factory=LatencyHistogram)
    engine: LatencyHistogram = field(default_factory=LatencyHistogram)

    def error(self, code: ErrorCode) -> None:
        """Count one error reply."""
        self.errors[ErrorCode(code).name.lower()] += 1

    def metrics(self) -> dict[str, float]:
        """Flat MLflow metrics: counters, ``uptime_s``, ``robot_steps_per_s``, step latency
        percentiles ``latency_p50_ms`` … ``latency_max_ms``, engine time per batch
        ``engine_mean_ms`` and per robot-step ``engine_per_robot_step_us``, and
        ``errors`` / ``error_<code>``."""
        uptime = time.monotonic() - self.started
        out: dict[str, float] = {
            "uptime_s": uptime,
            "connections": self.connections,
            "connections_evicted": self.connections_evicted,
            "hello_timeouts": self.hello_timeouts,
            "sessions_opened": self.sessions_opened,
            "sessions_closed": self.sessions_closed,
            "sessions_expired": self.sessions_expired,
            "sessions_dropped": self.sessions_dropped,
            "sessions_peak": self.sessions_peak,
            "requests": self.requests,
            "step_requests": self.step_requests,
            "robot_steps": self.robot_steps,
            "batches": self.batches,
            "robot_steps_per_s": self.robot_steps / uptime if uptime > 0 else 0.0,
            "errors": sum(self.errors.values()),
        }
        out.update({f"error_{name}": n for name, n in sorted(self.errors.items())})
        if self.latency.n:
            for q in (50, 90, 99):
                out[f"latency_p{q}_ms"] = 1e3 * self.latency.percentile(q)
            out["latency_mean_ms"] = 1e3 * self.latency.mean()
            out["latency_max_ms"] = 1e3 * self.latency.max
        if self.engine.n:
            out["engine_mean_ms"] = 1e3 * self.engine.mean()
            out["engine_per_robot_step_us"] = 1e6 * self.engine.total / max(self.robot_steps, 1)
        return out
