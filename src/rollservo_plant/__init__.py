"""Algorithms: the servo-cylinder plant (model, Table 1 parameters, loading, sensor).

Imports only `rollservo_core`. ``python -m rollservo_plant`` (``__main__``) starts its
ROS shell, `rollservo_msgs_util.nodes.plant`.
"""
