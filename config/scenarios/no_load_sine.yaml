# Paper 4.1, Figs 6-7: no load (k = 0, F_L = 0), x_d = sin t read as millimetres,
# d(t) = 50 sin t m/s^3 applied as the force F_d = (m * 50 / 1) cos t = 75 kN cos t.
/**:
  ros__parameters:
    scenario:
      description: "No load, 1 mm sine at 1 rad/s, 75 kN cos t disturbance (paper 4.1)"
      duration_s: 10.0
      control_period_s: 0.001
      command_delay_periods: 1       # one period for transport + computation (the ROS rig)
      plant_substeps: 10
      plant_model: physical
      seed: 1
      settle_time_s: 2.0
      reference: {kind: sine, amplitude_m: 1.0e-3, angular_frequency_rad_s: 1.0}
      load: {force_n: 0.0, disturbance_amplitude_n: 75000.0, disturbance_angular_frequency_rad_s: 1.0}
      sensor: {noise_std_m: 0.0, quantisation_m: 0.0}
    plant:
      spring_stiffness_n_per_m: 0.0
