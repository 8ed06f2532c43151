"""The serve loop without a network: keyframes in, updates, geometry requests answered.

What the server node does over ROS (descriptors arrive, a timer updates, the
requested sub-maps come back), as one function over keyframes in memory and a
lookup of their sub-maps: the offline merge, the restart tests and the replays of
the fault benchmarks all run it.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import TYPE_CHECKING

import numpy as np

from automerge_core.types import Keyframe

if TYPE_CHECKING:
    from automerge_core.server.merge_server import MergeResult, MergeServer

__all__ = ["serve"]

Geometry = Callable[[str, int], "np.ndarray | None"]
Event = Callable[[str, int, bool], None]


def serve(server: MergeServer, keyframes: Iterable[Keyframe], geometry: Geometry | None, *,
          update_every: int = 0, update_after_rejected: bool = True, max_rounds: int = 10,
          verify_budget_s: float = 0.0,
          on_event: Event | None = None, on_result: Callable[[MergeResult], None] | None = None) -> MergeResult:
    """Feed ``keyframes`` to ``server`` in order and return the result once no geometry is
    needed (or after ``max_rounds`` more updates).

    geometry: (segment_id, index) -> the keyframe's sub-map, or None when it is not held
        (the server then stops waiting for it); None: requests are not answered (the
        sub-maps cannot be fetched any more).
    update_every: update() after every this many keyframes, and answer the requests
        (0: only at the end); update_after_rejected: also when the keyframe on the
        schedule was not accepted (a duplicate, as a restarted node's timer does).
    on_event: called with ("kf", k, accepted) after the k-th keyframe, ("update", k,
        False) before its scheduled update and ("updated", k, False) after the answers.
    on_result: called with the result of every update (a recording of the merge as it grew).
    verify_budget_s: the registration budget of the scheduled updates (MergeServer.update;
        0: none), as a live server node runs them; the updates after the last keyframe have
        none, so the result is that of a one-shot merge.
    """

    def update(budget_s: float = 0.0) -> MergeResult:
        result = server.update(budget_s)
        if on_result is not None:
            on_result(result)
        return result


    def answer() -> None:
        if geometry is not None:
            for seg, idx in server.needed_geometry():
                server.add_geometry(seg, idx, geometry(seg, idx))

    for k, kf in enumerate(keyframes):
        accepted = server.add_keyframe(kf)
        if on_event is not None:
            on_event("kf", k, accepted)
        if update_every and k % update_every == update_every - 1 and (accepted or update_after_rejected):
            if on_event is not None:
                on_event("update", k, False)
            update(verify_budget_s)
            answer()
            if on_event is not None:
                on_event("updated", k, False)
    result = update()
    for _ in range(max_rounds):
        if not server.needed_geometry():
            break
        answer()
        result = update()
    return result
