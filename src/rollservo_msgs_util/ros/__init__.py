"""The ROS plumbing of the rig's processes: topic names, types and QoS (`topics`),
JointState CDR conversion (`convert`), /diagnostics messages and loop statistics
(`diagnostics`), ROS parameters of the configuration sections (`ros_params`), real-time
threads and their watchdog (`realtime`), the launcher's lifeline and command token
(`lifeline`). Imports no other subpackage of `rollservo_msgs_util`.
"""
