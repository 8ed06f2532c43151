"""QoS profiles of the AutoMerge topics, named by what they must guarantee."""

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

__all__ = ["SENSOR", "PLAYBACK", "sensor", "DESCRIPTORS", "CORRECTIONS", "STATUS", "GEOMETRY", "TF"]

# Raw LiDAR / IMU: best effort, shallow (drivers publish this way).
SENSOR = qos_profile_sensor_data


# Bag playback: reliable and keep-all, so a slow reader throttles the player instead
# of losing scans; serves best-effort (sensor QoS) readers as well.
PLAYBACK = QoSProfile(
    history=HistoryPolicy.KEEP_ALL,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)


def sensor(depth: int) -> QoSProfile:
    """Sensor-data QoS (best effort, volatile) with a queue of ``depth`` messages."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=max(1, int(depth)),
        reliability=ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.VOLATILE,
    )

# Descriptors: a server that joins late must still get every keyframe, so the
# publisher keeps a deep transient-local history (20,000 keyframes = 100 km at
# 5 m, a few MB of descriptors). Acknowledgements close the gap beyond it.
DESCRIPTORS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=20000,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)

# Corrections and status: only the latest matters, also for late joiners.
CORRECTIONS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
STATUS = CORRECTIONS

# Geometry requests and answers: reliable, volatile; the server re-asks on loss.
GEOMETRY = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=100,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)

# /tf: what tf2_ros's broadcaster and listener use (reliable, volatile, depth 100).
TF = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=100,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
