# Strip entry: at 1 s the strip enters the roll bite. The load force steps 0 -> 2 MN and the
# spring jumps from 0 to the mill modulus 2.5e9 N/m while the cylinder holds its position.
# Realism on: 100 Hz servo valve, spool stroke limit 1.2 mm, valve null leakage
# (1.5e-12 m^5/(N s), about 1.9 l/min at 21 MPa), 1 um quantisation, 1-sample delay,
# end stops at -5 mm / +5 mm.
/**:
  ros__parameters:
    scenario:
      description: "Strip entry at 1 s: F_L 0 -> 2 MN, k 0 -> 2.5e9 N/m, holding position"
      duration_s: 3.0
      control_period_s: 0.001
      command_delay_periods: 1       # one period for transport + computation (the ROS rig)
      plant_substeps: 10
      plant_model: physical
      seed: 1
      settle_time_s: 2.0             # steady hold 1 s after entry; the dip is its own metric
      reference: {kind: constant, offset_m: 0.0}
      load:
        force_n: 0.0
        force_after_step_n: 2.0e6
        spring_after_step_n_per_m: 2.5e9
        step_time_s: 1.0
      sensor: {noise_std_m: 0.0, quantisation_m: 1.0e-6, delay_samples: 1}
    plant:
      spring_stiffness_n_per_m: 0.0
      valve_natural_frequency_rad_s: 628.3
      valve_damping: 0.7
      spool_stroke_limit_m: 1.2e-3
      valve_null_leakage_m5_per_n_s: 1.5e-12
      end_stop_min_m: -5.0e-3
      end_stop_max_m: 5.0e-3
