"""The agent's outbox: keyframes sent, acknowledged by the server, re-sent; segments renamed.

Nothing is lost on a lossy link: a keyframe the server has not acknowledged
``resend_after_s`` before its latest sign of life (an ack, or a status: a
server that holds nothing of this agent sends it no ack) is due again (the
server drops duplicates); while the server is silent nothing is re-sent (it
gets the publisher's transient-local history when it comes back).

A restarted robot never writes into a segment the server holds from its earlier
run: the acks name those ids (with the stamp of their keyframe 0), the pipeline
skips them (:meth:`SegmentNamer.reserve_segment_ids`), and a segment already
sent under such an id is moved to a fresh one and sent again.

Plain class, driven by the node with a monotonic clock ``now_s`` (the tests use
a simulated one); it publishes nothing itself: every method returns the
keyframes to publish, and :meth:`Outbox.mark_sent` records each publication.
"""

from __future__ import annotations

import bisect
import dataclasses
import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Protocol

from automerge_core.errors import ConfigError
from automerge_core.link.segment_ids import segment_index
from automerge_core.types import Keyframe

__all__ = ["OutboxConfig", "Outbox", "SegmentNamer"]

log = logging.getLogger(__name__)


@dataclass
class OutboxConfig:
    """Re-sending of unacknowledged keyframes.

    resend_after_s: a keyframe published this long [s] before the server's latest
        sign of life and still not acknowledged is published again (> 0; several
        update periods of the server, so a keyframe on its way is not sent twice).
    resend_batch: at most this many re-sends per call of :meth:`Outbox.due` (a
        server back after a long outage gets its backlog in slices, >= 1).
    """

    resend_after_s: float = 5.0
    resend_batch: int = 200

    def validate(self) -> None:
        if self.resend_after_s <= 0 or self.resend_batch < 1:
            raise ConfigError("outbox: resend_after_s > 0 and resend_batch >= 1 required")


class SegmentNamer(Protocol):
    """What the outbox needs of the agent pipeline: its segment ids."""

    agent_id: str
    segments: list[str]

    def reserve_segment_ids(self, segment_ids: Iterable[str]) -> None: ...

    def rename_segment(self, segment_id: str) -> str: ...


class Outbox:
    """Keyframes of one agent on their way to the server (see the module docstring).

    ``keyframes[segment]``: the keyframes sent, without their sub-maps, sorted by
    index (the node draws its global path from them). ``counters``: "resent",
    "segments_renamed".
    """

    def __init__(self, config: OutboxConfig, namer: SegmentNamer) -> None:
        config.validate()
        self.config = config
        self.namer = namer
        self.keyframes: dict[str, list[Keyframe]] = {}
        self.counters = {"resent": 0, "segments_renamed": 0}
        self.renamed: list[tuple[str, str]] = []  # (old, new), for the node's log
        self._sent_at: dict[tuple[str, int], float] = {}  # last publication of the unacknowledged
        self._acked: dict[str, int] = {}  # segment -> contiguous keyframes the server holds
        self._server_seen_s: float | None = None
        self._last_ack_s: float | None = None

    # ------------------------------------------------------------------ sending
    def add(self, keyframes: Sequence[Keyframe]) -> list[Keyframe]:
        """New keyframes of the pipeline: kept (without sub-maps) and returned to publish."""
        out = []
        for kf in keyframes:
            kf = dataclasses.replace(kf, submap=None)
            mine = self.keyframes.setdefault(kf.segment_id, [])
            if mine and mine[-1].index >= kf.index:
                raise ValueError(f"keyframe {kf.segment_id}:{kf.index} after {mine[-1].index}: indices must grow")
            mine.append(kf)
            out.append(kf)
        return out

    def mark_sent(self, kf: Keyframe, now_s: float) -> None:
        """Record a publication (for re-sending)."""
        self._sent_at[(kf.segment_id, kf.index)] = now_s

    def due(self, now_s: float) -> list[Keyframe]:
        """Keyframes to publish again: sent ``resend_after_s`` before the server last spoke
        and not acknowledged (at most ``resend_batch``); none before the server spoke."""
        if self._server_seen_s is None:
            return []
        horizon = self._server_seen_s - self.config.resend_after_s
        out = [kf for seg, kfs in self.keyframes.items() for kf in kfs[self._first_unacked(seg):]
               if self._sent_at.get((seg, kf.index), float("-inf")) < horizon][: self.config.resend_batch]
        self.counters["resent"] += len(out)
        return out

    # ------------------------------------------------------------------ from the server
    def server_alive(self, now_s: float) -> None:
        """A sign of life of the server that is not an ack (its status)."""
        self._server_seen_s = now_s

    def on_ack(self, segment_ids: Sequence[str], held: Sequence[int], first_stamp_ns: Sequence[int],
               now_s: float) -> list[Keyframe]:
        """The server's latest ack is the whole truth: a segment it leaves out is not held (a
        server that lost its store gets everything again). Returns the keyframes to publish
        (those of segments moved to a fresh id)."""
        self._server_seen_s = self._last_ack_s = now_s
        before, self._acked = self._acked, {}
        acked = [(seg, n, first) for seg, n, first in zip(segment_ids, held, first_stamp_ns)
                 if segment_index(seg, self.namer.agent_id) is not None]  # this agent's ids only
        # the ids the server holds are never started again, and a move goes past all of them
        self.namer.reserve_segment_ids([seg for seg, _, _ in acked])
        out: list[Keyframe] = []
        for seg, n_held, first_stamp in acked:
            mine = self.keyframes.get(seg)
            if mine:
                if first_stamp and mine[0].index == 0 and mine[0].stamp_ns != int(first_stamp):
                    out += self._move(seg)  # the server holds this id from an earlier run
                    continue
                self._acked[seg] = int(n_held)
                start = bisect.bisect_left(mine, before.get(seg, 0), key=lambda k: k.index)
                for kf in mine[start:self._first_unacked(seg)]:
                    self._sent_at.pop((seg, kf.index), None)  # newly acknowledged: no more re-sends
                continue
            if seg in self.namer.segments:  # an earlier run's id, started under it, nothing sent yet
                out += self._move(seg)
        return out

    # ------------------------------------------------------------------ state
    def unacked(self) -> int:
        return sum(len(kfs) - self._first_unacked(seg) for seg, kfs in self.keyframes.items())

    def sent(self) -> int:
        return sum(map(len, self.keyframes.values()))

    def since_ack_s(self, now_s: float) -> float | None:
        """Seconds since the last ack (None before the first)."""
        return None if self._last_ack_s is None else now_s - self._last_ack_s

    def find(self, segment_id: str, index: int) -> Keyframe | None:
        mine = self.keyframes.get(segment_id, [])
        k = bisect.bisect_left(mine, index, key=lambda kf: kf.index)
        return mine[k] if k < len(mine) and mine[k].index == index else None

    def _first_unacked(self, seg: str) -> int:
        """Position in ``keyframes[seg]`` of the first keyframe the server lacks."""
        return bisect.bisect_left(self.keyframes.get(seg, []), self._acked.get(seg, 0), key=lambda kf: kf.index)

    def _move(self, seg: str) -> list[Keyframe]:
        new = self.namer.rename_segment(seg)
        self.counters["segments_renamed"] += 1
        self.renamed.append((seg, new))
        log.warning("segment id %r is held by the server from an earlier run: this run's data moves to %r", seg, new)
        moved = [dataclasses.replace(kf, segment_id=new) for kf in self.keyframes.pop(seg, [])]
        for kf in moved:
            self._sent_at.pop((seg, kf.index), None)  # the old id is never acknowledged: no entry may stay
        self._acked.pop(seg, None)
        if moved:
            self.keyframes[new] = moved
        return moved
