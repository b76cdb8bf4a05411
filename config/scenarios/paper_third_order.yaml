# Paper preset: no_load_sine on the third-order form of eq. 5 (a3 multiplying x3).
/**:
  ros__parameters:
    scenario:
      description: "no_load_sine on the paper's third-order model (eq. 5)"
      duration_s: 10.0
      command_delay_periods: 1       # one period for transport + computation (the ROS rig)
      plant_model: third_order
      reference: {kind: sine, amplitude_m: 1.0e-3, angular_frequency_rad_s: 1.0}
      load: {force_n: 0.0, disturbance_amplitude_n: 75000.0, disturbance_angular_frequency_rad_s: 1.0}
    plant:
      spring_stiffness_n_per_m: 0.0
