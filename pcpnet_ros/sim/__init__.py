"""Drive simulator: a ray-cast Velodyne HDL-64E in procedural streets, written as KITTI Odometry.

Modules, one concern each: `labels` (the SemanticKITTI class table), `primitives` (upright boxes,
cylinders and ellipsoids as arrays), `streets` (road grid and city blocks), `scenes` (scene knobs,
presets and per-drive variety), `drive` (ego route and speed profile), `traffic` (moving cars,
cyclists, pedestrians), `sensor` (HDL-64E beams, self-occlusion, noise and dropouts), `raycast`
(vectorised ray casting), `simulator` (one sweep per scan, datasets), `writer` (KITTI layout),
`realism` (comparison with real scans), `speed` (throughput). The console script is
`pcpnet_ros.cli.simulate`.
"""
