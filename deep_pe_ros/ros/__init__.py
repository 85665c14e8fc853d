"""ROS 2 adapter: PointCloud2 codec, the ``register_node`` node and a demo publisher.

The algorithm library never imports rclpy; only this package does (and ``pointcloud2`` only needs
sensor_msgs for encoding).
"""
