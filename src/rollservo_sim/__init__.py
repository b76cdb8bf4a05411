"""Simulation layer: scenarios, seeded timing faults, the closed loop (`loop`), the
offline simulator, the Monte-Carlo sweep, tuning, metrics and plots.

Imports `rollservo_core`, `rollservo_plant` and `rollservo_controller`; no ROS.
"""
