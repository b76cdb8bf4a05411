"""rollservo's configuration as package data (installed as ``rollservo_config``): the plant
(Table 1), the controllers' gains, every scenario and the DDS profiles, as ROS 2 params-file
YAML. Found with ``importlib.resources`` (`rollservo_core.config.CONFIG_DIR`)."""
