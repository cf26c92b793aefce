# Parameters of the pcpnet_ros predictor node:
#   ros2 run pcpnet_ros predictor --ros-args --params-file config/predictor.yaml
# Fixed once the node runs (nobody on the network can swap the model; setting one to its current
# value succeeds, so `ros2 param load` of a `ros2 param dump` works): model_path,
# semantics, semantic_model_path, device, precision, input_topic, output_qos_depth,
# diagnostics_period.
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
    # range-only SqueezeSegV2 trained on simulated labels). Its range-image geometry must be the
    # prediction model's.
    semantic_model_path: ""
    # cpu, cuda or cuda:N. A CUDA device on a machine without CUDA is an error at start-up.
    device: cpu
    # fp32; bf16 (CPUs with AMX, or CUDA); fp16 (CUDA only).
    precision: fp32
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
    # Off by default: a cloud subscriber then makes the node label every window, and on a CPU the
    # segmentation network sets the prediction rate. The network runs only while someone
    # receives a labelled output (semantics or label images, or clouds here).
    cloud_labels: false
    # Predicted steps (1..F) the semantic model labels: each adds a network call.
    semantic_steps: [1, 2, 3, 4, 5]
    # Seconds between /diagnostics messages (0.1 .. 10).
    diagnostics_period: 1.0
    # Seconds between two log lines of the same cause (each rejection reason and fault kind,
    # resets, loss); repeats in between are counted into the next line (0.1 .. 600).
    warning_period: 5.0
