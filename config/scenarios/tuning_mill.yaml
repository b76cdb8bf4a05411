# Tuning scenario (tools/tune.py), NOT an evaluation scenario: rolls in contact
# (k = 2.5e9 N/m, F_L = 1.8 MN, start in equilibrium) with the plant's realism options on
# (100 Hz second-order servo valve, 1 um sensor quantisation, one-sample delay) so that tuned
# gains stay robust to them; a 0.2 mm sine at 4 rad/s, roll-force harmonics at 1.5 Hz
# (60 kN + 20 kN at 3 Hz, other than roll_eccentricity's 2 Hz), 0.5 um noise, own seed.
/**:
  ros__parameters:
    scenario:
      description: "Tuning: loaded, 100 Hz valve, 1 um quantisation, 1-sample delay, 0.2 mm sine at 4 rad/s, 1.5 Hz roll force"
      duration_s: 5.0
      control_period_s: 0.001
      command_delay_periods: 1       # one period for transport + computation (the ROS rig)
      plant_substeps: 10
      plant_model: physical
      seed: 23
      settle_time_s: 1.5
      reference: {kind: sine, amplitude_m: 0.2e-3, angular_frequency_rad_s: 4.0}
      load:
        force_n: 1.8e6
        eccentricity_frequency_hz: 1.5
        eccentricity_amplitudes_n: [6.0e4, 2.0e4]
      sensor: {noise_std_m: 0.5e-6, quantisation_m: 1.0e-6, delay_samples: 1}
    plant:
      valve_natural_frequency_rad_s: 628.3
      valve_damping: 0.7
