# Parameters of the pcpnet_ros predictor node:
#   ros2 run pcpnet_ros predictor --ros-args --params-file config/predictor.yaml
# Fixed once the node runs (nobody on the network can swap the model; setting one to its current
# value succeeds, so `ros2 param load` of a `ros2 param dump` works): model_path,
# semantics, semantic_model_path, device, precision, network_threads, input_topic, output_qos_depth,
# labelling, semantic_encoding, diagnostics_period, ego_motion, kiss_icp_voxel_size,
# kiss_icp_point_stride, kiss_icp_speculate, odometry_topic, odometry_extrinsic, odometry_frame.
# Standard node parameters (use_sim_time, ...) are accepted as for any ROS 2 node.
pcpnet_predictor:
  ros__parameters:
    # TorchScript export (see README, "export_model"); empty = the model installed with the package
    # (pcpnet_default.pt, trained on simulated drives).
    model_path: ""
    # Label the predicted range images with a semantic segmentation network (false: no semantic
    # outputs, no label fields, no network loaded).
    semantics: true
    # The segmentation network (a RangeNet++ written by `export_model --rangenet DIR --out FILE`
    # or `train_semantic`); empty = the one installed with the package (rangenet_default.pt, a
    # SqueezeSegV2 reading range, x, y, z, trained on simulated labels). Its range-image geometry
    # must be the prediction model's.
    semantic_model_path: ""
    # cpu, cuda or cuda:N. A CUDA device on a machine without CUDA is an error at start-up.
    device: cpu
    # fp32; bf16 (CPUs with AMX, or CUDA); fp16 (CUDA only).
    precision: fp32
    # CPU threads of the networks' forward passes (0 .. 256); 0 = one per core but one (left to
    # the intake and KISS-ICP), at least one. On 2 cores at 10 Hz one thread predicted more
    # windows than two (benchmark node --processes measures it).
    network_threads: 0
    # PointCloud2 input (sensor-data QoS). KITTI bags use /kitti/velo/pointcloud; remap with
    # --ros-args -r /kitti/velo/pointcloud:=/your/points
    input_topic: /kitti/velo/pointcloud
    # future: step k is stamped last_stamp + k * scan_period; input: every step gets last_stamp.
    stamp_mode: future
    # The sensor's seconds between scans (0.01 .. 1.0), or 0 to estimate it from the stamps (the
    # median of the spacings near the smallest recent one: lost scans cannot inflate it). Future
    # stamps are last_stamp + k * scan_period in integer nanoseconds.
    scan_period: 0.0
    # A spacing above max_gap_factor * scan_period means scans were lost: the window restarts, so
    # it only ever holds consecutive scans (1.1 .. 10; 1.5 = halfway to one lost scan).
    max_gap_factor: 1.5
    # Clouds with more points (height * width) are refused as oversized.
    max_points: 2000000
    # History depth of the reliable output publishers (1 .. 5).
    output_qos_depth: 2
    # Output toggles; an output nobody subscribes to is never built, whatever its toggle.
    publish_clouds: true
    publish_range_images: true
    publish_semantics: true
    publish_labels: true
    # The clouds of labelled steps carry `label` (raw SemanticKITTI id) and `probability` fields.
    # Off by default: the clouds then wait for their labels, and on a CPU the segmentation
    # network sets the prediction rate. Otherwise the clouds go out as soon as predicted and a
    # labelling stage labels the newest prediction when it is free (skipping older ones). The
    # network runs only while someone receives a labelled output (semantics or label images, or
    # clouds here).
    cloud_labels: false
    # carried: label the newest observed scan once (its real remission for a five-channel
    # network) and carry each label to the predicted points that come from it (one network call
    # a window; needs ego-motion, else predicted); predicted: label each predicted range image
    # (one call per step, the paper's).
    labelling: carried
    # Probability images: 32FC (32FC<C>: float32 per class) or 8UC (8UC<C>: each probability
    # times 255, rounded, one byte: a quarter of the bytes, to within 1/510).
    semantic_encoding: 32FC
    # Predicted steps (1..F) the semantic model labels: each adds a network call.
    semantic_steps: [1, 2, 3, 4, 5]
    # Seconds between /diagnostics messages (0.1 .. 10).
    diagnostics_period: 1.0
    # Seconds between two log lines of the same cause (each rejection reason and fault kind,
    # resets, loss); repeats in between are counted into the next line (0.1 .. 600).
    warning_period: 5.0
    # Where each scan's pose (ego-motion) comes from; the node publishes the pose it used on
    # pcpnet/odometry (nav_msgs/Odometry, stamped with the scan, child frame the cloud's frame).
    #   kiss_icp: KISS-ICP odometry run on the scans themselves, each registered once on arrival.
    #     It starts over (the next pose the identity) on another frame_id, an earlier stamp (a bag
    #     that loops) or a pause of more than 10 scan periods. A scan it cannot register (too few
    #     points between 3 and 100 m, or a step of more than 5 m or 30 deg) is skipped
    #     (rejected_odometry_failed) and the window restarts (reset_odometry_failed).
    #   odometry_topic: nav_msgs/Odometry messages on odometry_topic (the robot's own, or
    #     KISS-ICP's ROS node), matched to each scan by stamp. A scan waits for its message; one
    #     still unmatched when odometry past its stamp came, or 3 newer scans wait behind it, is
    #     skipped (rejected_odometry_missing) and the window restarts (reset_odometry_failed).
    #   none: no ego-motion (the paper's model); a model that needs ego-motion refuses to start.
    ego_motion: kiss_icp
    # Metres: KISS-ICP's map voxel (0.1 .. 5; its own choice for a 64-beam car LiDAR is 1.0,
    # the one evaluate and train use; 1.5 registers about twice as fast, see README).
    kiss_icp_voxel_size: 1.0
    # KISS-ICP registers every n-th point of a scan (1 .. 16): 2 keeps the step errors of every
    # point on simulated drives and halves a KITTI scan's registration time (see README).
    kiss_icp_point_stride: 2
    # Where the constant-velocity guess held for the scan before, predict each window from its
    # newest scan's pose guessed at the last step's motion while KISS-ICP registers it: the
    # forecast is published once the registration confirms the guess (within 0.1 m and 0.5 deg),
    # else predicted again from the registered pose. false: every window waits for KISS-ICP.
    kiss_icp_speculate: true
    # frame_id of pcpnet/odometry with kiss_icp: the frame of the odometry's first scan. With
    # odometry_topic the messages keep the odometry's own frame_id.
    odometry_frame: pcpnet_odom
    # odometry_topic only: the topic, and the cloud's frame in the odometry's child frame
    # (x, y, z in metres, then the quaternion qx, qy, qz, qw): a scan's pose is the odometry
    # pose times this extrinsic.
    odometry_topic: /odom
    odometry_extrinsic: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
    # Seconds an odometry stamp may differ from its scan's (0 .. 0.05; the nearest one wins).
    odometry_stamp_tolerance: 0.005
    # Metres (0 .. 1): with a model conditioned on ego-motion, a window whose last step moved the
    # sensor less is a standing (or creeping) sensor's and is predicted as its newest scan
    # repeated, without the network (counted as windows_standing on /diagnostics); 0 = the
    # network on every window. 0.1 (1 m/s at 10 Hz): below it repeat-last beat the default.
    standing_step: 0.1
