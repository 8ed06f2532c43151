"""Offline: a folder of bags -> one agent pipeline per bag -> the merge server -> outputs.

The same stages as the live system, called directly without ROS: what the server
node would request over the network is answered from the keyframes in memory
(:func:`serve_offline`), so every live result can be reproduced from the bags.
"""

from automerge_core._lazy import lazy_exports

__all__ = ["MergeJob", "build_outputs", "cluster_map", "load_merge_config", "load_wire_config", "serve_offline"]
__getattr__ = lazy_exports(__name__, {name: "merge" for name in __all__})
