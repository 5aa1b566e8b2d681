# Parameters of zipmvs_node (zipmvs_ros/ros/params.py declares and validates each one).
#   zipmvs-node --ros-args --params-file config/zipmvs.yaml -p model.device:=cuda
# `/**:` matches the node whatever its name or namespace. Floats must be written with a decimal
# point (1.0, not 1). Only points.stride and points.min_confidence can change at run time.
/**:
  ros__parameters:
    # geometry_msgs/PoseStamped, geometry_msgs/PoseWithCovarianceStamped or nav_msgs/Odometry,
    # read as world_T_body (the header frame is the world frame of the points).
    pose_type: "PoseStamped"
    # Fixed body -> camera optical frame extrinsic (identity: the pose is the optical frame's).
    # With tf: `ros2 run tf2_ros tf2_echo base_link camera_optical_frame` prints these numbers.
    body_T_camera:
      xyz: [0.0, 0.0, 0.0]            # metres
      quat_xyzw: [0.0, 0.0, 0.0, 1.0] # camera looking along body +x: [-0.5, 0.5, -0.5, 0.5]
    sync:
      pose_tolerance_s: 0.5   # largest gap between the two poses interpolated at an image stamp
      max_pending: 10         # images waiting for their pose
      max_wait_s: 1.0         # then they are dropped (wall time)
      reset_after: 3          # older stamps in a row that restart the buffers; a single one is dropped
    pose_jump:
      # consecutive poses faster than this are a discontinuity (SLAM relocalised, map reset):
      # keyframes, waiting images and every estimate restart. 0 turns a test off.
      max_speed_mps: 200.0
      max_angular_speed_dps: 1000.0
    input:
      max_pixels: 25000000    # larger images / CameraInfo (H x W) are dropped before any allocation
    image:
      mono16_max: 65535       # mono16 value shown as white (4095 for a 12-bit sensor)
      transport: "raw"        # or "compressed": CompressedImage (jpeg/png) on <image>/compressed
    input_qos:
      reliability: "best_effort"  # best_effort matches reliable and best-effort publishers
      depth: 5
    output_qos:
      reliability: "reliable"
      depth: 2
    keyframes:
      max_size: 8
      min_translation_ratio: 0.05  # camera motion / scene depth that makes a keyframe
      min_rotation_deg: 5.0
      eviction: "oldest"           # or "redundant" for orbits / revisits
      pace_max_scale: 2.0          # keyframes faster than inferences: thresholds grow up to 2x (1.0: off)
    views:
      n_views: 5          # reference + up to 4 sources
      min_sources: 1      # keyframes with fewer usable sources give no depth
      min_score: 0.001    # sources scoring at or below this are not used
      selection: "buffer" # buffer: pose distance near 8 % of the scene depth; score: MVSNet's angle score
      future_keyframes: 0 # wait for this many later keyframes so sources come from both sides (+latency)
      future_wait_s: 3.0  # longest wait for them (s)
    depth:
      # auto: each inference's range is triangulated from ORB features of the keyframe and its
      # sources with the poses (no network involved); without enough points, the range of the last
      # depth maps; before any, [min, max]. fixed: always [min, max]. maps: from the last maps only.
      mode: "auto"
      min: 0.1            # metres: the envelope (auto / maps) or the range (fixed)
      max: 1000.0
      margin: 0.2             # widening of the range from the last maps
      history: 3
      low_percentile: 2.0
      high_percentile: 98.0
      min_confidence: 0.3
      saturation_fraction: 0.1  # share of confident pixels at a bound that counts as saturated
      features:
        max_features: 1000
        min_points: 15
        min_parallax_deg: 0.5
        margin: 0.5       # near bound: 2nd percentile / (1 + margin)
        far_margin: 0.5   # far bound: 98th percentile x (1 + far_margin)
    model:
      weights: ""         # empty: the shipped weights (zipmvs_ros/weights/)
      device: "cpu"       # cuda, cuda:1, ...
      dtype: "fp32"       # fp16 / bf16 on CUDA
      max_memory_mb: 2048.0  # the largest inference size predicted to fit is used
      inference_hw: [0, 0]   # [H, W] to fix the size; [0, 0]: the memory planner decides
      max_dim: 0             # planner: cap of the long side; 0: the image size
      plan_image_hw: [480, 640]  # image size the start-up memory check assumes
      num_threads: 0         # torch CPU threads; 0: torch's default
      measure_memory: false  # measure every CPU inference's peak (slow); CUDA always measures
    points:
      enabled: true
      stride: 1
      min_confidence: 0.5
    map:
      enabled: false
      voxel_size: 0.05     # metres
      max_voxels: 200000
      min_consistent: 1
      geo_pixel: 1.0
      geo_depth: 0.01
      publish_every: 1
    diagnostics:
      period_s: 1.0
      silence_s: 5.0       # no depth this long while inputs arrive: warn with the reason
      stale_s: 3.0         # an input that was arriving and then not for this long: WARN (stale)
    log_throttle_s: 5.0
