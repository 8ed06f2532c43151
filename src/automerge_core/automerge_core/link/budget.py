"""What a robot may send: a byte budget (token bucket) with descriptors before geometry.

On a thin link (Wi-Fi at the edge of its range, a shared cellular uplink) the agent,
not the network, must decide what goes first. An agent with a budget of
``bytes_per_s`` and ``burst_bytes`` queues every message it would publish and
releases them as the bucket allows:

1. place descriptors first, in the order they were made: they are small (about a
   kilobyte each) and they are what lets the server find overlaps at all;
2. keyframe geometry (sub-maps the server asked for, tens to hundreds of kilobytes)
   after, in the order of the requests: the server asks for the sub-maps of the
   verifications it expects most from first (automerge_core.server.verify).

A message waits until the bucket holds a positive balance and then goes whole, so
the balance may dip below zero by at most one message: the long-run rate is
``bytes_per_s`` and a burst is at most ``burst_bytes`` plus one message. Descriptors
are never dropped: what waits is sent later, so a budget delays results but does not
change them. A geometry request is a lease: the server asks again every
``geometry_request_timeout_s`` while it still needs the sub-map, and a waiting sub-map
not asked for within ``geometry_lease_s`` is dropped unsent (its overlap grew and the
verification wants other sub-maps, or it was verified without it): on a thin link
the bytes go to what the server wants now.

:class:`RateMeter` measures bytes per second over a sliding window, for the
diagnostics of the agent (sent) and the server (received).

Plain classes driven by a monotonic clock ``now_s`` (the tests use a simulated one).
"""

from __future__ import annotations

from collections import OrderedDict, deque
from collections.abc import Hashable
from dataclasses import dataclass
from typing import Any

from automerge_core.errors import ConfigError

__all__ = ["BudgetConfig", "SendBudget", "RateMeter", "DESCRIPTOR", "GEOMETRY"]

DESCRIPTOR, GEOMETRY = "descriptor", "geometry"
_KINDS = (DESCRIPTOR, GEOMETRY)  # release order


@dataclass
class BudgetConfig:
    """A robot's send budget.

    bytes_per_s: long-run rate of everything the agent sends to the server [bytes/s,
        serialized message size]; 0 for no budget (every message goes at once).
    burst_bytes: what may go at once after a quiet spell [bytes]: the bucket's size.
        A few sub-maps' worth, so that a verification's geometry arrives together.
    geometry_lease_s: a waiting sub-map the server has not asked for again within this
        long [s] is dropped unsent (> 2 x the server's geometry_request_timeout_s, 5 s by
        default, so that one lost request does not drop it; 0: never dropped).
    """

    bytes_per_s: float = 0.0
    burst_bytes: int = 1_000_000
    geometry_lease_s: float = 12.0

    def validate(self) -> None:
        if self.bytes_per_s < 0 or self.burst_bytes <= 0 or self.geometry_lease_s < 0:
            raise ConfigError("budget: bytes_per_s >= 0 (0: none), burst_bytes > 0 and geometry_lease_s >= 0 "
                              "required")

    @property
    def enabled(self) -> bool:
        return self.bytes_per_s > 0


class RateMeter:
    """Bytes per second over the last ``window_s`` seconds, and the total."""

    def __init__(self, window_s: float = 10.0) -> None:
        self.window_s = window_s
        self.total_b = 0
        self._events: deque[tuple[float, int]] = deque()
        self._in_window_b = 0

    def add(self, n_bytes: int, now_s: float) -> None:
        self.total_b += int(n_bytes)
        self._events.append((now_s, int(n_bytes)))
        self._in_window_b += int(n_bytes)
        self._expire(now_s)

    def rate_bps(self, now_s: float) -> float:
        self._expire(now_s)
        return self._in_window_b / self.window_s

    def _expire(self, now_s: float) -> None:
        while self._events and self._events[0][0] <= now_s - self.window_s:
            self._in_window_b -= self._events.popleft()[1]


class SendBudget:
    """The agent's send queue under a :class:`BudgetConfig` (see the module docstring).

    :meth:`offer` queues a message under a key (a message already waiting under the same
    key is not queued twice: a re-sent keyframe or a repeated request costs nothing
    while its first copy waits, and renews a sub-map's lease); :meth:`release` returns
    what may be sent now.
    """

    def __init__(self, config: BudgetConfig, now_s: float) -> None:
        config.validate()
        self.config = config
        self._tokens_b = float(config.burst_bytes)
        self._t_s = now_s
        # kind -> key -> [item, size_b, queued_s, last asked_s]
        self._queues: dict[str, OrderedDict[Hashable, list]] = {k: OrderedDict() for k in _KINDS}
        self.sent = {k: RateMeter() for k in _KINDS}
        self.counters = {"duplicates_dropped": 0, "geometry_expired": 0}
        self._max_wait_s = {k: 0.0 for k in _KINDS}

    def offer(self, kind: str, key: Hashable, item: Any, size_b: int, now_s: float) -> bool:
        """Queue ``item`` (``size_b`` bytes on the wire); False when ``key`` already waits."""
        queue = self._queues[kind]
        if key in queue:
            self.counters["duplicates_dropped"] += 1
            queue[key][3] = now_s
            return False
        queue[key] = [item, int(size_b), now_s, now_s]
        return True

    def release(self, now_s: float, everything: bool = False) -> list[tuple[str, Any]]:
        """(kind, item) to send now, descriptors first, each counted as sent; ``everything``:
        all that waits, whatever the bucket holds (a stopping agent loses nothing)."""
        self._refill(now_s)
        lease_s = self.config.geometry_lease_s
        if lease_s > 0 and not everything:
            geometry = self._queues[GEOMETRY]
            for key in [k for k, v in geometry.items() if now_s - v[3] > lease_s]:
                del geometry[key]
                self.counters["geometry_expired"] += 1
        out: list[tuple[str, Any]] = []
        for kind in _KINDS:
            queue = self._queues[kind]
            while queue and (everything or not self.config.enabled or self._tokens_b > 0):
                _, (item, size_b, queued_s, _) = queue.popitem(last=False)
                self._tokens_b -= size_b
                self.sent[kind].add(size_b, now_s)
                self._max_wait_s[kind] = max(self._max_wait_s[kind], now_s - queued_s)
                out.append((kind, item))
        return out

    def waiting(self, kind: str) -> int:
        return len(self._queues[kind])

    def waiting_bytes(self) -> int:
        return sum(v[1] for q in self._queues.values() for v in q.values())

    def oldest_wait_s(self, now_s: float) -> float:
        """How long the oldest waiting message has waited [s] (0 when none waits)."""
        first = [next(iter(q.values()))[2] for q in self._queues.values() if q]
        return max((now_s - t for t in first), default=0.0)

    @property
    def max_wait_s(self) -> float:
        """The longest any sent message waited in the queue [s]."""
        return max(self._max_wait_s.values())

    def max_wait_of(self, kind: str) -> float:
        """The longest a sent message of ``kind`` waited in the queue [s]: for descriptors,
        at most one sub-map's deficit at the budget's rate (they go first), whatever the
        geometry waiting behind them."""
        return self._max_wait_s[kind]

    def _refill(self, now_s: float) -> None:
        dt = max(0.0, now_s - self._t_s)
        self._t_s = now_s
        if self.config.enabled:
            self._tokens_b = min(float(self.config.burst_bytes), self._tokens_b + dt * self.config.bytes_per_s)
