"""ROS shells of rollservo (the top layer): node shells (`nodes`), topics, nodes' main,
launcher (`rig`), bags, reports."""

MAX_DOMAIN_ID = 232
"""Highest ROS_DOMAIN_ID Fast DDS's default port mapping allows (7400 + 250 d + ...)."""
