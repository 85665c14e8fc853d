# register_node parameters for outdoor LiDAR (KITTI-like streets, 30 cm voxel), scan-to-map use:
# every scan is registered against the newest (possibly latched) map on target_cloud.
#   ros2 run deep_pe_ros register_node --ros-args --params-file outdoor.yaml
# Every key must be a parameter the node declares: it refuses to start on unknown keys (typos).
register_node:
  ros__parameters:
    config: outdoor           # preset: indoor | outdoor
    voxel_size: 0.3           # m
    delta: 0.4                # fraction of candidates the evaluator scores, (0, 1]
    k: 16                     # Deep-PE neighbours per point
    t: 0.0                    # m, Deep-PE neighbour threshold; 0 = 2 x voxel_size
    lambda: 0.5               # confidence below this = failure
    max_correspondences: 2500
    evaluator: deep_pe        # cc | mae | mse | fs_tcd | deep_pe
    weights: ""               # "" = shipped default weights
    device: auto              # auto | cpu | cuda
    pairing: latest_target    # synchronized | latest_target
    sync_slop: 0.05           # s (synchronized pairing only)
    publish_aligned_cloud: false
    reliable_qos: false       # true: reliable subscriptions instead of sensor-data (best effort)
