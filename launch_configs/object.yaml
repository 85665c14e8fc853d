# register_node parameters for range scans of one object (turntable / hand-held scanner, 2 mm voxel):
# the indoor pipeline at the object's scale, with the indoor Deep-PE weights and the object trust head
# (calibrated on generated object scans).
#   ros2 run deep_pe_ros register_node --ros-args --params-file object.yaml
# Every key must be a parameter the node declares: it refuses to start on unknown keys (typos).
/**:                           # any node name and namespace (renamed or namespaced instances too)
  ros__parameters:
    config: object            # preset: indoor | outdoor | object
    voxel_size: 0.002         # m
    delta: 0.4                # fraction of candidates the evaluator scores, (0, 1]
    shortlist_prescore: cc    # what ranks the candidates for the delta shortlist: cc | msac | nms
    shortlist_raw_top: 0      # the raw network's top m join the shortlist (0 = off; scores every candidate)
    k: 16                     # Deep-PE neighbours per point
    t: 0.0                    # m, Deep-PE neighbour threshold; 0 = 2 x voxel_size
    lambda: 0.5               # confidence below this = failure
    max_correspondences: 2500
    features: fpfh            # matching descriptor: fpfh | learned | fpfh+learned (docs/design.md)
    descriptor_weights: ""    # "" = the shipped learned descriptor
    candidate_sources: sc2pcr  # sc2pcr first, then any of kiss_matcher, ransac, sc2pcr_r3 (comma-separated)
    icp_iters: 20             # final point-to-plane ICP of the chosen pose (0 = off)
    icp_distance: 0.0         # m, its correspondence distance; 0 = 1 x voxel_size
    evaluator: deep_pe        # cc | mae | mse | fs_tcd | fsv | deep_pe
    weights: ""               # "" = shipped default weights
    calibration: auto         # trust head: auto (fitted for the weights) | none (raw network) | file.trust.json
    device: auto              # auto | cpu | cuda
    count_gemm: auto          # auto (fastest on this machine) | int8 | float32 | sparse: identical counts
    deep_pe_workers: 0        # CPU threads sharing Deep-PE scoring (0 = auto, 1 = serial)
    blas_threads: 0           # numpy's BLAS threads during a pair (0 = auto: one; -1 = as it is): same results
    # free-space test (fsv evaluator, visibility models, max_violation); the camera is at the cloud
    # frame origin unless sensor_pose [x, y, z, roll, pitch, yaw] says otherwise. E.g. a 640x480 depth
    # camera: sensor_model: pinhole, sensor_width: 640, sensor_height: 480, sensor_fx: 615.0, sensor_fy: 615.0
    sensor_model: none        # none | pinhole | spherical | auto
    sensor_width: 0           # px (pinhole) / azimuth bins (spherical; 0 = 360/h_res)
    sensor_height: 0          # px (pinhole) / beams (spherical)
    sensor_fx: 0.0            # px; 0 = from sensor_hfov_deg
    sensor_fy: 0.0
    sensor_cx: -1.0           # px; < 0 = image centre
    sensor_cy: -1.0
    sensor_hfov_deg: 0.0      # pinhole (instead of fx) / spherical horizontal FoV (0 = 360)
    sensor_vfov_deg: 0.0
    sensor_v_min_deg: -24.9   # spherical lowest / highest beam elevation
    sensor_v_max_deg: 2.0
    sensor_h_res_deg: 0.0     # spherical azimuth step
    sensor_min_range: 0.0
    sensor_max_range: 0.0     # m, 0 = unlimited
    sensor_pose: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]   # x y z roll pitch yaw of the sensor in the cloud frame
    visibility_margin_factor: 2.0   # 'clearly in front' = beyond this many voxels
    visibility_window: 2      # range image keeps the nearest return in a (2w+1)^2 window
    visibility_symmetric: true   # also test the target against the source's range image
    fsv_weight: 100.0         # fsv score = ln(CC) - fsv_weight x violation
    max_violation: 0.05       # fail poses with a larger free-space violation share (0 = off)
    free_space_rerank: 4      # with a sensor: test the 4 most confident candidates' violation
    free_space_screen: false  # opt-in: drop candidates above max_violation before the trust head
    screen_margin_factor: 6.0 # ... 'in front' beyond 6 voxels (candidates are unrefined)
    parallel_scanner_fallback: false  # ... no sensor model: a parallel scanner along z, either sense
    pairing: synchronized     # synchronized | latest_target
    sync_slop: 0.05           # s
    publish_aligned_cloud: false
    reliable_qos: false       # true: reliable subscriptions instead of sensor-data (best effort)
