# Parameters of the gabl_ros `localizer` node (loaded first; -p and --params-file override).
# Units: mm for the fusion threshold, seconds for periods. See gabl_ros/localizer.py for ranges.
/**:
  ros__parameters:
    # folder with anchor_encoder.onnx + frame_step.onnx ('' = the shipped real-time model)
    model: ""
    # the patient's prior bundle (.npz from `gabl prior build`), required
    prior: ""
    # sensor_msgs/Image input (rgb8, bgr8, mono8, rgba8, bgra8)
    image_topic: "/bronchoscope/image_raw"
    # sensor_msgs/CompressedImage input (jpeg, png)
    compressed_topic: "/bronchoscope/image_raw/compressed"
    # which image input to take: raw (image_topic), compressed (compressed_topic), or auto: whichever delivers, one at a time (a driver publishing both sends each frame twice; set raw or compressed to spare it the other)
    image_transport: "auto"
    # sensor_msgs/CameraInfo (checked against the model's camera)
    camera_info_topic: "/bronchoscope/camera_info"
    # geometry_msgs/PoseStamped output (metres)
    pose_topic: "/bronchoscope/pose"
    # PoseWithCovarianceStamped output
    pose_covariance_topic: "/bronchoscope/pose_with_covariance"
    # PoseWithCovarianceStamped input: a known pose of the scope in frame_id (a registration, with its covariance; all zeros: 1 mm and 1 deg): the next frame tracks from it ('' = none)
    initial_pose_topic: "/initialpose"
    # nav_msgs/Path output (the last path_length poses)
    path_topic: "/bronchoscope/path"
    # std_msgs/String output: the airway branch the scope is in
    branch_topic: "/bronchoscope/branch"
    # latched MarkerArray: centerline and anchors (once)
    markers_topic: "/bronchoscope/markers"
    # latched Marker: the current branch
    branch_marker_topic: "/bronchoscope/branch_marker"
    # diagnostic_msgs/DiagnosticArray output
    diagnostics_topic: "/diagnostics"
    # frame of the output poses (the CT / airway frame)
    frame_id: "ct"
    # child frame of the published TF ('' = each image's header.frame_id, or 'bronchoscope' when that is empty)
    camera_frame_id: ""
    # fusion threshold tau after a detection (mm) [0.0, 1000.0]
    fusion_base_mm: 8.0
    # tau grows by this per consecutive tracking step (mm) [0.0, 100.0]
    fusion_slope_mm: 2.0
    # Bayes filter over the anchor tree (false: the argmax anchor per frame; with photometric_weight 0 the model's own, the paper's detector)
    anchor_filter: true
    # anchor filter: geodesic motion per processed frame (mm) [0.01, 1000.0]
    anchor_filter_sigma_mm: 2.0
    # anchor filter: per-frame chance the scope is anywhere (recovery) [1e-06, 1.0]
    anchor_filter_jump_prob: 0.01
    # published covariance: add the anchor belief's spread about the detected position to the heads' variance (with anchor_filter; false: the heads' alone)
    covariance_spread: true
    # published covariance: multiply its translation block by this (calibration; 2 was the best on the validation airways) [0.001, 1000000.0]
    covariance_translation_scale: 2.0
    # published covariance: multiply its rotation block by this (calibration; 1.414 was the best on the validation airways) [0.001, 1000000.0]
    covariance_rotation_scale: 1.414
    # weight of the photometric match (the frame's shading against each anchor's depth map) added to the model's anchor logits (0 = off: the model alone) [0.0, 100.0]
    photometric_weight: 2.0
    # detected rotation: the selected anchor's, turned by the photometric match's roll (false: from the model's fine offset)
    photometric_roll: true
    # depth match (where the model folder has depth_net.onnx): the network's depth map against each anchor's, -d2 / tau added to the anchor logits (0 = off) [0.0, 1000000.0]
    depth_match_tau: 3.0
    # detected rotation: the selected anchor's, turned by the depth match's roll (false: the photometric match's)
    depth_match_roll: false
    # depth match: only on a prior with view sets (`gabl prior build --views`)
    depth_match_views_only: true
    # depth match: the share of the frame's and each anchor's mean depth offset left out of their distance (0: the whole difference; 1: the shape alone) [0.0, 1.0]
    depth_match_offset_invariance: 0.0
    # fit the depth network's depth to the prior's airway wall (where the model folder has depth_net.onnx and the prior its surface; `gabl prior add-surface` gives an older prior one)
    wall_align: true
    # wall alignment: the re-detected pose replaces the tracked one where its RMS residual is lower by this (mm) [0.0, 100.0]
    wall_align_switch_margin_mm: 0.3
    # wall alignment: depth beyond this is left out (mm) [1.0, 1000.0]
    wall_align_max_depth_mm: 100.0
    # wall alignment: move the previous output by the pose tracker's offset before its fit
    wall_align_predict_motion: false
    # wall alignment: a kept lock moves along its optical axis by this share of the re-detection's offset along it, where the re-detection lies in the same tube (0: off) [0.0, 1.0]
    wall_align_axis_gain: 0.0
    # onnxruntime intra-op threads [1, 64]
    threads: 2
    # image subscription reliability: best_effort (sensor data) or reliable
    qos_reliability: "best_effort"
    # image subscription queue depth [1, 1000]
    qos_depth: 5
    # frames waiting for the model: 1 = always the newest (live video; an older one is dropped), more = every frame in order while the node catches up (bag replay, offline runs; each waiting frame holds its image in memory) [1, 1000]
    frame_queue: 1
    # poses kept in the published path [1, 100000]
    path_length: 1000
    # how often the path is published, by image stamps (Hz; the camera's rate or more = with every pose); rclpy converts a long path pose by pose, slower than a model step [0.01, 1000.0]
    path_rate_hz: 2.0
    # also broadcast frame_id -> the camera frame (camera_frame_id) on /tf (needs tf2_ros)
    publish_tf: false
    # how often /diagnostics is published (s) [0.05, 60.0]
    diagnostics_period_s: 1.0
