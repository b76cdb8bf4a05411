# Mill disturbance: backup-roll eccentricity while the rolls are in contact. The cylinder
# holds its position against k = 2.5e9 N/m and F_L = 2 MN (started in equilibrium) while the
# roll force varies periodically at the roll rotation frequency with two harmonics:
# F_e = 100 kN cos(2 pi 2 t) + 30 kN cos(2 pi 4 t) + 10 kN cos(2 pi 6 t).
# Realism on: 100 Hz second-order servo valve, 1 um sensor quantisation, 1-sample delay.
/**:
  ros__parameters:
    scenario:
      description: "Roll eccentricity 2 Hz + 2 harmonics (100/30/10 kN) against k, F_L = 2 MN"
      duration_s: 10.0
      control_period_s: 0.001
      command_delay_periods: 1       # one period for transport + computation (the ROS rig)
      plant_substeps: 10
      plant_model: physical
      seed: 1
      settle_time_s: 2.0
      reference: {kind: constant, offset_m: 0.0}
      load:
        force_n: 2.0e6
        eccentricity_frequency_hz: 2.0
        eccentricity_amplitudes_n: [1.0e5, 3.0e4, 1.0e4]
      sensor: {noise_std_m: 0.0, quantisation_m: 1.0e-6, delay_samples: 1}
    plant:
      valve_natural_frequency_rad_s: 628.3
      valve_damping: 0.7
