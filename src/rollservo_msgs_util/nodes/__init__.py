"""ROS 2 node shells: `plant` and `controller`, each around its half of
`rollservo_sim.loop`. Started as ``python -m rollservo_plant`` and
``python -m rollservo_controller`` (those packages' ``__main__``).
"""
