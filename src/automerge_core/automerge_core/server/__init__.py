"""The merge server: keyframes of every agent in, clusters and corrections out.

    Keyframe (descriptor, pose)  ->  lcd           difference matrix, sequence matching,
                                                   k-means zones, RANSAC edge consistency
                                 ->  verify        rough transform, sub-map ICP (registration;
                                                   geometry on request)
                                 ->  consistency   overlap weights, spectral clustering (clustering),
                                                   pose graphs (graph, backend: GTSAM per cluster),
                                                   contradicted overlaps dropped
                                 ->  records       MergeResult: clusters, T_map_odom per segment, the ledger

``store`` keeps all of it on disk (a restart loses nothing); ``segments`` holds the
keyframes in arrays; ``merge_server`` composes the stages (:class:`MergeServer`);
``loop.serve`` feeds a server keyframes and answers its geometry requests without a network.
"""

from automerge_core._lazy import lazy_exports

__all__ = ["ClosureRecord", "MergeResult", "MergeServer", "OverlapRecord", "ServerConfig", "serve"]
__getattr__ = lazy_exports(__name__, {"ClosureRecord": "records", "MergeResult": "records",
                                      "MergeServer": "merge_server", "OverlapRecord": "records",
                                      "ServerConfig": "merge_server", "serve": "loop"})
