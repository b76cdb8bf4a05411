"""Algorithms: TDs, observers, NTSMC laws, linear ADRC and the controllers on one
interface, setpoint envelope, references.

Imports `rollservo_core` and `rollservo_plant`. ``python -m rollservo_controller``
(``__main__``) starts its ROS shell, `rollservo_msgs_util.nodes.controller`.
"""
