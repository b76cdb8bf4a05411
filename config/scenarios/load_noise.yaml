# Paper 4.2, Figs 9-10: rolls in contact, k = 2.5e9 N/m, F_L = 2 MN, start in equilibrium.
# A 1 mm sine is infeasible against k (needs 94 % of p_s), so 0.5 mm. d(t) = 50 sin(2 pi t)
# m/s^3 applied as F_d = (m * 50 / (2 pi)) cos(2 pi t) = 11.94 kN cos(2 pi t).
# "Random noise" is position-measurement noise, 1 um standard deviation, seeded.
/**:
  ros__parameters:
    scenario:
      description: "Loaded (k = 2.5e9 N/m, F_L = 2 MN), 0.5 mm sine, 1 um noise (paper 4.2)"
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
