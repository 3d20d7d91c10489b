"""rclpy adapters: topics and QoS, the parameter bridge, messages, diagnostics, processes, the controller node."""
