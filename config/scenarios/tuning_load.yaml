# Tuning scenario (tools/tune.py), NOT an evaluation scenario: rolls in contact
# (k = 2.5e9 N/m), F_L = 1.5 MN (start in equilibrium), a 0.3 mm sine at 3 rad/s,
# a 15 kN disturbance force at 2 Hz, 1 um position noise with its own seed.
/**:
  ros__parameters:
    scenario:
      description: "Tuning: loaded (k = 2.5e9 N/m, F_L = 1.5 MN), 0.3 mm sine at 3 rad/s, 15 kN at 2 Hz, 1 um noise"
      duration_s: 5.0
      control_period_s: 0.001
      command_delay_periods: 1       # one period for transport + computation (the ROS rig)
      plant_substeps: 10
      plant_model: physical
      seed: 22
      settle_time_s: 1.5
      reference: {kind: sine, amplitude_m: 0.3e-3, angular_frequency_rad_s: 3.0}
      load: {force_n: 1.5e6, disturbance_amplitude_n: 15000.0, disturbance_angular_frequency_rad_s: 12.566370614359172}
      sensor: {noise_std_m: 1.0e-6, quantisation_m: 0.0}
