"""The merge server: keyframes of every agent in, clusters and corrections out.

    Keyframe (descriptor, pose)  ->  lcd           difference matrix, sequence matching,
                                                   k-means zones, RANSAC edge consistency
                                 ->  registration  rough transform, sub-map ICP (geometry on request)
                                 ->  clustering    overlap weights, spectral clustering
                                 ->  backend       GTSAM pose graph per cluster
                                 ->  MergeResult   clusters, T_map_odom per segment, the ledger

``store`` keeps all of it on disk (a restart loses nothing); ``merge_server``
composes the stages (:class:`MergeServer`).
"""

from automerge_core._lazy import lazy_exports

__all__ = ["ClosureRecord", "MergeResult", "MergeServer", "OverlapRecord", "ServerConfig"]
__getattr__ = lazy_exports(__name__, {name: "merge_server" for name in __all__})
