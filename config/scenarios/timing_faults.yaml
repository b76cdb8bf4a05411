# load_noise on a loaded host, reproducibly: 5 % of valve commands one period late and 1 % of
# position samples never reaching the controller (seeded, rollservo_sim.faults; the same faults
# offline, in lockstep and in real time).
/**:
  ros__parameters:
    scenario:
      description: "load_noise with 5 % late commands and 1 % missed samples (offline)"
      duration_s: 10.0
      control_period_s: 0.001
      command_delay_periods: 1       # one period for transport + computation (the ROS rig)
      plant_substeps: 10
      plant_model: physical
      seed: 1
      settle_time_s: 2.0
      reference: {kind: sine, amplitude_m: 0.5e-3, angular_frequency_rad_s: 1.0}
      load: {force_n: 2.0e6, disturbance_amplitude_n: 11937.0, disturbance_angular_frequency_rad_s: 6.283185307179586}
      sensor: {noise_std_m: 1.0e-6, quantisation_m: 0.0}
      timing: {late_command_fraction: 0.05, late_command_max_periods: 1, missed_sample_fraction: 0.01}
