# The parameters rollservo starts the pd plugins at (a ROS 2 params file, the form of
# rollservo's config/controllers.yaml). A user's params file or a scenario overrides
# them; over ROS they are live: ros2 param set /rollservo_controller controllers.pd.bandwidth_rad_s 150.0
/**:
  ros__parameters:
    controllers:
      pd:
        bandwidth_rad_s: 200.0      # loop crossover; K_p = bandwidth / K_v
        derivative_time_s: 0.0      # T_d; 0 disables the derivative
        derivative_filter_s: 0.002  # T_f of the derivative's first-order filter
        velocity_gain_m_s: 0.02567  # K_v: piston speed per unit command
        feedforward: true           # add the aim's rate / K_v
      pd_compiled:                  # the same law, compiled
        bandwidth_rad_s: 200.0      # loop crossover; K_p = bandwidth / K_v
        derivative_time_s: 0.0      # T_d; 0 disables the derivative
        derivative_filter_s: 0.002  # T_f of the derivative's first-order filter
        velocity_gain_m_s: 0.02567  # K_v: piston speed per unit command
        feedforward: true           # add the aim's rate / K_v
