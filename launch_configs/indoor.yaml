# register_node parameters for indoor RGB-D fragments (3DMatch-like rooms, 5 cm voxel).
#   ros2 run deep_pe_ros register_node --ros-args --params-file indoor.yaml
# Every key must be a parameter the node declares: it refuses to start on unknown keys (typos).
register_node:
  ros__parameters:
    config: indoor            # preset: indoor | outdoor
    voxel_size: 0.05          # m
    delta: 0.4                # fraction of candidates the evaluator scores, (0, 1]
    k: 16                     # Deep-PE neighbours per point
    t: 0.0                    # m, Deep-PE neighbour threshold; 0 = 2 x voxel_size
    lambda: 0.5               # confidence below this = failure
    max_correspondences: 2500
    evaluator: deep_pe        # cc | mae | mse | fs_tcd | deep_pe
    weights: ""               # "" = shipped default weights
    device: auto              # auto | cpu | cuda
    pairing: synchronized     # synchronized | latest_target
    sync_slop: 0.05           # s
    publish_aligned_cloud: false
    reliable_qos: false       # true: reliable subscriptions instead of sensor-data (best effort)
