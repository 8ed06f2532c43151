# An agent's answer to a KeyframeGeometryRequest: one keyframe's downsampled
# sub-map, in the keyframe frame. Published on /automerge/geometry.

# stamp: the keyframe scan's stamp; frame_id: the keyframe (sensor) frame.
std_msgs/Header header
string agent_id
string segment_id
uint32 keyframe_index

# Points x, y, z (float32) in the keyframe frame, when encoding is GEOMETRY_POINTCLOUD2;
# an empty cloud (width 0, no data) otherwise.
sensor_msgs/PointCloud2 points

# Wire format of the points (automerge_core.link.wire): how a server tells the formats
# apart. 0 is the format from before encodings existed.
#   GEOMETRY_POINTCLOUD2 (0): the points are in `points` (12 bytes per point); payload
#     is empty.
#   GEOMETRY_INT16_ZSTD (1): `points` is empty; payload holds the points quantized in the
#     keyframe frame: a 20-byte little-endian header (uint32 count, float32 resolution
#     [m], 3 x int32 origin in units of the resolution) and one zstd frame of 6 * count
#     bytes: per axis (x, y, z), the differences of consecutive points' int16 codes
#     (modulo 2^16, zigzag-coded), as a plane of low bytes then a plane of high bytes.
#     Point k is (origin + code_k) * resolution: within half a resolution step (10 cm by
#     default, so 5 cm) of the agent's point per axis; about 1.8 bytes per point at
#     10 cm, 2.2 at 5 cm, 3.1 at 1 cm. The resolution is in each payload: a server reads
#     any step.
uint8 GEOMETRY_POINTCLOUD2=0
uint8 GEOMETRY_INT16_ZSTD=1
uint8 encoding
uint8[] payload
