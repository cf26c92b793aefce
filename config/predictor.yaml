# Parameters of the pcpnet_ros predictor node:
#   ros2 run pcpnet_ros predictor --ros-args --params-file config/predictor.yaml
# Read-only once the node runs (nobody on the network can swap the model): model_path,
# semantic_model_path, device, precision, input_topic, output_qos_depth, diagnostics_period.
pcpnet_predictor:
  ros__parameters:
    # TorchScript export (see README, "export_model"); empty = the model installed with the package
    # (until trained weights ship, an UNTRAINED placeholder: it runs, its predictions mean nothing).
    model_path: ""
    # Semantic segmentation model; empty = none (semantic outputs are not published).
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
    # Seconds between scans, used until it can be measured from the input stamps (0.01 .. 1.0).
    scan_period: 0.1
    # The window of past scans resets after a gap longer than max_gap_factor * scan_period.
    max_gap_factor: 3.0
    # History depth of the reliable output publishers (1 .. 5).
    output_qos_depth: 2
    # Output toggles; an output nobody subscribes to is never built, whatever its toggle.
    publish_clouds: true
    publish_range_images: true
    publish_semantics: true
    publish_labels: true
    # Seconds between /diagnostics messages (0.1 .. 10).
    diagnostics_period: 1.0
