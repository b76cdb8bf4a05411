# Paper 4.1, Fig 8: no load, unit step read as a 1 mm step, same disturbance as no_load_sine.
/**:
  ros__parameters:
    scenario:
      description: "No load, 1 mm step at 0.5 s, 75 kN cos t disturbance (paper 4.1, Fig 8)"
      duration_s: 5.0
      control_period_s: 0.001
      command_delay_periods: 1       # one period for transport + computation (the ROS rig)
      plant_substeps: 10
      plant_model: physical
      seed: 1
      settle_time_s: 2.0
      reference: {kind: step, amplitude_m: 1.0e-3, step_time_s: 0.5}
      load: {force_n: 0.0, disturbance_amplitude_n: 75000.0, disturbance_angular_frequency_rad_s: 1.0}
      sensor: {noise_std_m: 0.0, quantisation_m: 0.0}
    plant:
      spring_stiffness_n_per_m: 0.0
