"""The agent: one robot's sensor stream in, keyframes out.

    Scan (PointCloud2) + ImuSample  ->  odometry   KISS-ICP, deskewing, gravity-aligned tilt
                                    ->  submap     keyframe every 5 m, dense local map, sub-maps
                                    ->  descriptor (automerge_core.descriptor) of each sub-map
                                    ->  Keyframe   pose T_odom_keyframe, descriptor, sub-map

:class:`AgentPipeline` (module ``pipeline``) composes the stages; the ROS node and
the offline job drive it one message at a time, in the order
:class:`automerge_core.link.sync.SensorSync` gives.
"""

from automerge_core._lazy import lazy_exports

__all__ = ["AgentConfig", "AgentPipeline", "DescriptorConfig", "SanityConfig", "SubmapCacheConfig",
           "run_agent_on_bag", "run_agent_on_scans", "segment_name"]
__getattr__ = lazy_exports(__name__, {name: "pipeline" for name in __all__})
