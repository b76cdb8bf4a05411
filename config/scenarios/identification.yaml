# Identification: the cylinder held at 0 mm without load, excited by two multisines on
# disjoint lines, each periodic in 1 s:
# - the reference on 28 odd lines 1..199 Hz, 5 um / f[Hz] each (5 um at 1 Hz, 25 nm at 199 Hz);
# - the load force on 28 even lines 2..200 Hz, 5 kN each from 20 Hz and 100 kN / f[Hz] below
#   (50 kN at 2 Hz), where the loop is stiffest.
# The amplitudes keep the loop in its linear range: the position error stays below the
# NTSMC law's 20 um linear zone and inside the TD's. Unloaded, the valve's flow gain is the
# same on both sides of null; under a load the spool stands open against the leakage
# (u = 0.0097 at 2 MN) and a command swing past it meets the closing side's gain, 1.57
# times the opening side's (docs/control/frequency_response.md).
# Schroeder phases phi_k = -pi k (k - 1) / K keep the crest factor low. Each 1 s window after
# the 2 s settle holds whole periods of every line: `rollservo-bag freqresp` estimates the
# closed-loop responses on them (H1, Welch over the windows, rectangular window).
# Realism as strip_entry: 100 Hz servo valve, stroke limit 1.2 mm, null leakage, 1-sample
# sensor delay; sensor noise 0.1 um (no quantisation: a 1 um step would swamp the lines).
/**:
  ros__parameters:
    scenario:
      description: "Identification: multisines on reference (odd lines) and load (even lines), 1-200 Hz"
      duration_s: 18.0
      control_period_s: 0.001
      command_delay_periods: 1
      plant_substeps: 10
      plant_model: physical
      seed: 1
      settle_time_s: 2.0
      reference:
        kind: multisine
        offset_m: 0.0
        line_frequencies_hz: [1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31, 33, 35, 37,
                              43, 51, 63, 75, 91, 111, 135, 165, 199]
        line_amplitudes_m: [5.0e-6, 1.67e-6, 1.0e-6, 7.14e-7, 5.56e-7, 4.55e-7, 3.85e-7, 3.33e-7,
                            2.94e-7, 2.63e-7, 2.38e-7, 2.17e-7, 2.0e-7, 1.85e-7, 1.72e-7, 1.61e-7,
                            1.52e-7, 1.43e-7, 1.35e-7, 1.16e-7, 9.8e-8, 7.94e-8, 6.67e-8,
                            5.49e-8, 4.5e-8, 3.7e-8, 3.03e-8, 2.51e-8]
        line_phases_rad: [0.0, 6.0588, 5.61, 4.9368, 4.0392, 2.9172, 1.5708, 0.0, 4.488, 2.4684,
                          0.2244, 4.0392, 1.3464, 4.7124, 1.5708, 4.488, 0.8976, 3.366, 5.61,
                          1.3464, 3.1416, 4.7124, 6.0588, 0.8976, 1.7952, 2.4684, 2.9172, 3.1416]
      load:
        force_n: 0.0
        line_frequencies_hz: [2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30, 32, 34, 36,
                              38, 42, 52, 62, 76, 92, 112, 136, 164, 200]
        line_amplitudes_n: [5.0e4, 2.5e4, 1.67e4, 1.25e4, 1.0e4, 8.33e3, 7.14e3, 6.25e3,
                            5.56e3, 5.0e3, 5.0e3, 5.0e3, 5.0e3, 5.0e3, 5.0e3, 5.0e3, 5.0e3,
                            5.0e3, 5.0e3, 5.0e3, 5.0e3, 5.0e3, 5.0e3, 5.0e3, 5.0e3, 5.0e3,
                            5.0e3, 5.0e3]
        line_phases_rad: [0.0, 6.0588, 5.61, 4.9368, 4.0392, 2.9172, 1.5708, 0.0, 4.488, 2.4684,
                          0.2244, 4.0392, 1.3464, 4.7124, 1.5708, 4.488, 0.8976, 3.366, 5.61,
                          1.3464, 3.1416, 4.7124, 6.0588, 0.8976, 1.7952, 2.4684, 2.9172, 3.1416]
      sensor: {noise_std_m: 1.0e-7, quantisation_m: 0.0, delay_samples: 1}
    plant:
      spring_stiffness_n_per_m: 0.0
      valve_natural_frequency_rad_s: 628.3
      valve_damping: 0.7
      spool_stroke_limit_m: 1.2e-3
      valve_null_leakage_m5_per_n_s: 1.5e-12
      end_stop_min_m: -5.0e-3
      end_stop_max_m: 5.0e-3
