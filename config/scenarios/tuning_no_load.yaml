# Tuning scenario (tools/tune.py), NOT an evaluation scenario: no load (k = 0, F_L = 0),
# a 0.8 mm sine at 2 rad/s (other amplitude and frequency than no_load_sine), a 40 kN
# disturbance force at 3 rad/s (phase 0.5 rad), 0.3 um position noise with its own seed.
/**:
  ros__parameters:
    scenario:
      description: "Tuning: no load, 0.8 mm sine at 2 rad/s, 40 kN at 3 rad/s, 0.3 um noise"
      duration_s: 5.0
      control_period_s: 0.001
      command_delay_periods: 1       # one period for transport + computation (the ROS rig)
      plant_substeps: 10
      plant_model: physical
      seed: 21
      settle_time_s: 1.5
      reference: {kind: sine, amplitude_m: 0.8e-3, angular_frequency_rad_s: 2.0}
      load: {force_n: 0.0, disturbance_amplitude_n: 40000.0, disturbance_angular_frequency_rad_s: 3.0, disturbance_phase_rad: 0.5}
      sensor: {noise_std_m: 0.3e-6, quantisation_m: 0.0}
    plant:
      spring_stiffness_n_per_m: 0.0
