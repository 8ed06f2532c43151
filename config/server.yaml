# Parameters of the automerge_server node: every field of automerge_core.node_config.ServerNodeConfig
# (the node's own) and of automerge_core.server.merge_server.ServerConfig (with LcdConfig,
# RegistrationConfig, DistinctConfig, ClusteringConfig, BackendConfig, StoreConfig, AuthConfig), with their
# defaults; meaning and units in those classes' docstrings. `automerge merge --config` reads this
# file too; offline: automerge_core.node_config.load_node_parameters(path, "automerge_server").
/**/automerge_server:
  ros__parameters:
    # -- the node's own (ServerNodeConfig) --
    store_path: ""                    # SQLite keyframe store; empty: in memory (a restart loses all)
    out_dir: results/server           # where /automerge/save_results writes by default
    update_period_s: 1.0              # server updates (corrections, status, acks) [s]
    update_verify_budget_s: 1.0       # sub-map ICP per update [s]; the rest at the next tick (0: no limit)
    geometry_request_timeout_s: 5.0   # an unanswered geometry request is sent again [s]
    geometry_max_outstanding: 16      # sub-maps asked of one robot and not yet in; more wait, by gain (0: no limit)
    diagnostics_period_s: 2.0         # /automerge/diagnostics: per robot bytes/s received, ... [s]; 0: never
    map_frame_prefix: automerge/map_  # a cluster's map frame: this + its anchor segment's id
    map_period_s: 10.0                # /automerge/merged_map period [s] while subscribed; 0: never
    record_mcap: ""                   # write each update's snapshot to this MCAP file (Foxglove)
    view:                             # the Foxglove live view (automerge_core.view.foxglove)
      enabled: false                  # start a WebSocket server: Foxglove, "Open connection", ws://host:port
      host: 127.0.0.1                 # 127.0.0.1: this machine only; 0.0.0.0: every interface
      port: 8765
      map_voxel_m: 2.0                # the maps shown, downsampled [m]
      map_period_s: 10.0              # maps at most this often [s]; the rest every update
      max_closure_lines: 5000         # closure lines of each kind per snapshot
    # -- the server's (ServerConfig) --
    lcd:
      sequence_length: 7
      max_sequence_cost: 0.35
      max_relative_cost: 0.5
      min_cost_zscore: 3.0
      num_zones: 3
      max_zone_ratio: 2.0
      max_candidates: 1500
      edge_beta: 0.8
      edge_tolerance_m: 6.0
      min_edge_m: 10.0
      ransac_hypotheses: 400
      ransac_seed: 0
      rigid_tolerance_m: 8.0
      rigid_tolerance_per_m: 0.02
      rigid_hypotheses: 400
      min_inliers: 4
      min_overlap_m: 35.0
      directions_in_parallel: true
    registration:
      planar: true
      collinear_ratio: 0.05
      num_verify_pairs: 3
      min_valid_pairs: 2
      voxel_m: 1.0
      max_source_points: 6000
      correspondence_schedule_m:
      - 3.0
      - 1.5
      - 0.6
      iterations_per_scale: 10
      normal_neighbors: 10
      structure_normal_z_max: 0.7
      min_fitness: 0.3
      max_rmse_m: 0.3
      max_pair_disagreement_m: 1.5
      pair_disagreement_per_m: 0.02
      max_correction_m: 8.0
      max_correction_rad: 0.35
    distinct:                         # an overlap is held as ambiguous unless its alignment beats shifted ones
      enabled: true
      min_margin: 0.3                 # ... by this fraction of the pair's contrast
      min_shared_fraction: 0.5        # a shifted alignment keeps at least this fraction of the matches
      exclusion_widths: 2.0           # ... and lies this many half-widths of the chosen basin away
    clustering:
      c_w_m: 100.0
      epsilon: 0.0001
      self_weight: 1.0
      theta: 0.1
      kmeans_iterations: 100
      merge_back_ratio: 0.2
    backend:
      odom_sigma_m: 0.1
      odom_sigma_rad: 0.005
      closure_sigma_m: 0.3
      closure_sigma_rad: 0.02
      closure_sigma_z_m: 0.3          # a closure's height [m] (5: the city's ATE down, the small cities' up; docs/results.md)
      robust_kernel: cauchy
      robust_k: 1.0
      prior_sigma: 0.0001
      rebuild_iterations: 8
      relinearize_threshold: 0.01
      isam_extra_updates: 5
      live_extra_updates: 5           # at most, after a live (budgeted) update's step (1 left joining segments off)
      keyframes_per_variable: 4       # a pose variable every 4 keyframes (20 m); those between are interpolated
    store:
      synchronous: NORMAL
      keep_geometry: true
    auth:
      require_hmac: false
      keys_file: ''
    allowed_agents: []
    max_buffered_per_segment: 2000
    consistency_tolerance_m: 3.0
    max_consistency_rounds: 3
    ambiguity_ratio: 1.0
    max_factors_per_overlap: 10
    max_graph_overlaps_per_segment: 8
    max_verified_overlaps_per_segment: 16
    max_optimized_segments: 16
    matcher_idle_updates: 20
    reverify_growth: 0.25
    registration_workers: 1
