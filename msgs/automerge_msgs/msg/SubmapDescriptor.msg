# The place descriptor of one keyframe's sub-map, published by an agent on the
# shared topic /automerge/descriptors (reliable, transient-local QoS).

# stamp: the keyframe scan's header stamp; frame_id: the agent's odometry frame
# (e.g. "robot1/odom").
std_msgs/Header header

# The robot's id: its namespace without the leading slash (e.g. "robot1").
string agent_id

# The trajectory segment this keyframe belongs to. An agent starts a new segment
# when it (re)starts or when its odometry breaks; names are unique per agent
# (e.g. "robot1_0", "robot1_1"). The server merges segments, not agents.
string segment_id

# 0-based index of the keyframe within its segment; consecutive keyframes are
# about keyframe_spacing_m apart along the path.
uint32 keyframe_index

# Pose of the keyframe (sensor frame at the keyframe scan) in the segment's
# odometry frame: T_odom_keyframe.
geometry_msgs/Pose t_odom_keyframe

# Path length travelled in the segment from its first scan to this keyframe [m].
float64 distance_m

# Descriptor model: the registry name, and for a trained network also a digest of
# its weights (e.g. "bev_spectrum", "fused@3f1c9a0b27de"); a server only compares
# descriptors with equal model and dim.
string model
uint32 dim

# The descriptor itself: dim float32 values, unit L2 norm, when descriptor_encoding is
# DESCRIPTOR_FLOAT32; empty for the other encodings (the values are in descriptor_payload).
float32[] descriptor

# Yaw of the sub-map's principal direction in the keyframe frame [rad], or NaN
# when the model gives none. Helps the server fit transforms on straight roads.
float32 yaw_hint_rad

# Segment link: set on the first keyframe an agent sends of a segment that continues
# another segment of the same recording after the agent's odometry had to restart
# (the motion model bridged the break: too long on predictions, or a gap in the
# stamps); empty on every other keyframe. The server keeps the two segments in one
# cluster and joins them by a weak between-factor unless its overlaps contradict it.
# link_from_segment: the previous segment's id (same agent).
string link_from_segment

# Pose of this segment's odometry frame in link_from_segment's odometry frame, as the
# motion model predicts it; covariance row-major 6x6 in this segment's frame, order
# (x, y, z, rot x, rot y, rot z) as in geometry_msgs/PoseWithCovariance (diagonal).
# One element when link_from_segment is set, none otherwise: an optional field, so that
# the 344 bytes of a PoseWithCovariance travel only on the one keyframe that needs them
# (an empty sequence is 4 bytes). Until 2026-12-24 it was a plain PoseWithCovariance,
# sent empty on every keyframe.
geometry_msgs/PoseWithCovariance[<=1] link_t_prev_odom

# Wire format of the descriptor (automerge_core.link.wire): how a server tells the
# formats apart. 0 is the format from before encodings existed, so a message that never
# sets this field is read as it always was.
#   DESCRIPTOR_FLOAT32 (0): descriptor[] holds the dim float32 values; descriptor_payload
#     is empty (4 bytes per entry).
#   DESCRIPTOR_FLOAT16 (1): descriptor[] is empty; descriptor_payload holds dim
#     little-endian IEEE 754 half floats (2 * dim bytes).
#   DESCRIPTOR_INT8 (2): descriptor[] is empty; descriptor_payload holds a little-endian
#     float32 offset, a float32 scale and dim int8 codes (8 + dim bytes); entry i is
#     offset + scale * code[i], the codes -127..127 spanning the vector's min..max.
#   DESCRIPTOR_INT4 (3): descriptor[] is empty; descriptor_payload holds a little-endian
#     float32 offset, a float32 scale and ceil(dim / 2) bytes of 4-bit codes -7..7 (two's
#     complement nibbles; entry 2k in the low nibble of byte k, 2k + 1 in the high one; an
#     odd dim pads with a zero nibble). The codes quantize the square root: with
#     u = offset + scale * code[i], entry i is u * |u| (the codes span the min..max of
#     sign(v) * sqrt(|v|)), 8 + ceil(dim / 2) bytes.
# The server compares the decoded float32 values divided by their norm; a quantized
# vector must be unit within the quantization's own bound, anything else is rejected.
uint8 DESCRIPTOR_FLOAT32=0
uint8 DESCRIPTOR_FLOAT16=1
uint8 DESCRIPTOR_INT8=2
uint8 DESCRIPTOR_INT4=3
uint8 descriptor_encoding
uint8[] descriptor_payload

# Optional HMAC-SHA256 over the canonical encoding of the fields above, keyed by
# the agent's key from the server configuration; empty when authentication is off.
# descriptor_encoding and descriptor_payload are covered when the encoding is not
# DESCRIPTOR_FLOAT32; a float32 descriptor signs exactly as before encodings existed
# (automerge_core.link.auth).
uint8[] hmac
