"""What a person sees of a merge: Foxglove channels, live (WebSocket) or recorded (MCAP).

    MergeResult + the server's sub-maps  ->  foxglove  one snapshot per server update:
                                                       maps, trajectories, loop closures,
                                                       robots' poses, the merge status

:class:`automerge_core.view.foxglove.MergeView` writes the channels to a Foxglove
context; :func:`~automerge_core.view.foxglove.record` adds an MCAP file to it
(``results.mcap`` of `automerge merge` and the demo) and
:func:`~automerge_core.view.foxglove.serve_live` a WebSocket server (the server node's
live view, off by default). foxglove-sdk is imported only here.
"""
