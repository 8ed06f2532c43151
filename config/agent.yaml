# Parameters of the automerge_agent node: every field of automerge_core.node_config.AgentNodeConfig
# (the node's own: queues, sensor sync, re-sending, signing) and of
# automerge_core.agent.pipeline.AgentConfig (the pipeline's), with their defaults; each field's
# meaning and units are in those classes' docstrings. `automerge merge --config config/agent.yaml`
# reads this file too; offline: automerge_core.node_config.load_node_parameters(path, "automerge_agent").
/**/automerge_agent:
  ros__parameters:
    # -- the node's own (AgentNodeConfig) --
    agent_id: ""                 # empty: the namespace ('/' -> '_'); names the segments and topics
    sensors_reliable: false      # true for a bag player (nothing lost, keyframes equal `automerge merge`'s)
    points_queue_depth: 50       # best-effort scan queue [messages]
    imu_queue_depth: 1000        # best-effort IMU queue [messages]
    imu_poll_period_s: 0.05      # IMU samples taken from their queue this often [s], all at once
    idle_flush_s: 3.0            # wall time without a scan or IMU sample [s] before pending sub-maps are sent
    warn_period_s: 5.0           # at most one warning per reason per this many seconds
    sync:                        # scans and IMU merged in stamp order (automerge_core.link.sync)
      expect_imu: true           # the first scan waits imu_silence_wall_s for a first IMU sample
      imu_silence_s: 0.5         # scans this far [s, sensor time] ahead of the newest IMU stamp...
      imu_silence_wall_s: 3.0    # ...and no IMU arrival for this long [s, wall]: the IMU is silent
      imu_max_lag_s: 30.0        # IMU stamps this far behind while arriving: another clock [s]
      max_lookahead_s: 0.5       # cap on a scan's sweep duration [s]
      shed_load: true            # best-effort sensors only: skip every other scan while lagging
      max_lag_s: 1.0             # lag behind the sensor [s] beyond which scans are shed (not while the odometry recovers)
      max_waiting_scans: 100     # backlog bound [scans]: past it the most closely spaced waiting scan is shed
    outbox:                      # re-sending of unacknowledged keyframes (automerge_core.link.outbox)
      resend_after_s: 5.0
      resend_batch: 200
    budget:                      # what this robot may send (automerge_core.link.budget): descriptors first
      bytes_per_s: 0.0           # long-run rate [bytes/s, serialized]; 0: no budget
      burst_bytes: 1000000       # what may go at once after a quiet spell [bytes]
      geometry_lease_s: 12.0     # a waiting sub-map not asked for again this long [s] is dropped unsent
    auth:
      keys_file: ""              # secure profile: sign descriptors with this robot's key
    wire:                        # what goes on the wire (automerge_core.link.wire); the server reads every encoding
      descriptor_encoding: int8      # int8 (1 B per entry + 8), int4 (half a byte + 8), float16 (2 B), float32 (4 B: the old format)
      geometry_encoding: int16_zstd  # int16_zstd (about 1.8 B per point at 10 cm) or pointcloud2 (12 B: the old format)
      geometry_resolution_m: 0.1     # quantization step of the geometry [m]: a point moves 5 cm at most per axis
      zstd_level: 3
    # -- the pipeline's (AgentConfig) --
    odometry:
      max_range_m: 100.0
      min_range_m: 1.0
      deskew: true
      deskew_reference_s: 0.0
      voxel_size_m: 1.0
      max_points_per_voxel: 20
      max_num_iterations: 500
      convergence_criterion: 0.0001
      max_num_threads: 0
      initial_threshold_m: 2.0
      min_motion_th_m: 0.1
      vehicle: car                # plausibility limits: car, ground_robot or handheld (automerge_core.agent.odometry)
      max_speed_mps: 0.0          # 0.0: the vehicle profile's (car: 50 m/s)
      max_rotation_rate_radps: 0.0  # 0.0: the profile's (car: 1.5 rad/s)
      max_accel_mps2: 0.0         # 0.0: the profile's (car: 10 m/s^2)
      accel_slack_mps: 3.0
      keep_chain: true            # an implausible registration is re-registered or predicted, not restarted
      retry_max_correspondence_m: 0.5
      fitness_radius_m: 0.5
      keep_fitness_ratio: 0.8
      min_fitness: 0.5
      degeneracy_ratio: 0.0         # > 0: solution remapping along degenerate directions (off)
      max_unfit_s: 1.0
      max_predicted_s: 3.0
      link_speed_sigma_mps: 1.0
      link_max_gap_s: 10.0
      ground_vehicle_motion: true
    gravity:
      mode: auto
      imu_time_constant_s: 10.0
      imu_initial_weight: 3.0
      imu_accel_gate_mps2: 2.0
      imu_gyro_gate_radps: 1.0
      imu_gyro_tilt: true
      imu_rotation_rpy_deg: [0.0, 0.0, 0.0]  # IMU axes in the point cloud frame [deg]; write floats (180.0): ROS types them
      imu_max_age_s: 1.0
      ground_distance_constant_m: 300.0
      ground_min_radius_m: 3.0
      ground_max_radius_m: 25.0
      ground_max_tilt_deg: 10.0
    keyframe:
      spacing_m: 5.0
      travel_chord_m: 5.0
    submap:
      radius_m: 50.0
      voxel_m: 0.5
      extract_after_m: 50.0
      max_map_voxels: 2000000
      max_scan_range_m: 100.0
      wire_voxel_m: 1.0
      wire_max_points: 8000
    descriptor:
      model: bev_spectrum
    store:
      max_entries: 2000
      max_bytes: 268435456
    sanity:
      min_points: 100
      max_point_range_m: 1000.0
      max_absurd_fraction: 0.5
      max_gap_s: 1.0
      max_backwards_scans: 20
