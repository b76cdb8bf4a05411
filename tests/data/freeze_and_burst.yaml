# load_noise with a 100 ms controller freeze at 1.5 s and a 3-period latency burst at 2 s:
# the lockstep controller catches up as offline (tests/test_lockstep.py).
/**:
  ros__parameters:
    scenario:
      description: "load_noise with a 100 ms controller freeze at 1.5 s and a 3-period latency burst at 2 s (tests)"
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
      timing: {controller_freeze_s: 0.1, controller_freeze_at_s: 1.5, latency_burst_s: 0.05, latency_burst_periods: 3, latency_burst_at_s: 2.0}
