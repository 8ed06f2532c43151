"""AutoMerge: city-scale LiDAR map merging without GPS or a shared start.

A pure library: nothing in this package imports rclpy or any ROS message
package. The ROS nodes in ``automerge_ros`` adapt messages to the numpy
interfaces defined here. The subpackages follow the data flow::

    agent/       scans + IMU -> odometry -> keyframes (pose, sub-map, descriptor)
    descriptor/  sub-map -> place descriptor (fused network, Scan Context, BEV spectrum)
    link/        what crosses the network: sensor sync, outbox, segment ids, validation, auth
    server/      keyframes of every agent -> overlaps -> clusters -> pose graphs -> corrections
    offline/     bags -> agents -> server -> outputs, without ROS
    io/          formats (PointCloud2 layouts, rosbag2, KITTI, PLY, TUM)
    eval/        metrics against ground truth, reports, plots
    sim/         the synthetic city and LiDAR simulator
    cli/         the offline `automerge` subcommands
    testing/     synthetic worlds with known answers, for tests and benches

Shared basics sit at the top: ``types`` (Scan, ImuSample, Keyframe), ``geometry``
(SE(3) helpers), ``config`` (dataclass <-> dict/YAML/ROS parameters), ``errors``
(one exception base), ``node_config`` (the nodes' own parameters), ``heap``.
"""

from automerge_core import _moved

__version__ = "0.1.0"
__all__ = ["__version__"]

_moved.install()
