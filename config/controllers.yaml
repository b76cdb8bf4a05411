# Controller gains (ROS 2 params file). Units in the key names; see docs/control/controllers.md.
/**:
  ros__parameters:
    controllers:
      td:                       # third-order tracking differentiator (eq. 7-8)
        form: cascade           # cascade (convergent) | printed (eq. 7, diverges)
        speed_m_s2: 1.0         # r, first fhan stage
        speed2_m_s3: 100.0      # r, second fhan stage
        filter_factor_s: 0.001  # h
        reengage_bandwidth_rad_s: 100.0  # after a stall: rejoin the reference through a triple pole here
      model_eso:                  # model-assisted ZOH ESO (ntsmc_adrc, ntsmc)
        gain_design: kalman         # kalman (noise-aware, below) | pole_placement (bandwidth_rad_s)
        disturbance_rate_m_s4: 1.0e+05    # kalman: rate of change of z4 (random walk, std rate*T per period)
        measurement_noise_m: 0.0        # kalman: sensor error std; 0 = the scenario's sensor
        min_measurement_noise_m: 1.0e-7 # kalman: never assume a better sensor than this
        bandwidth_rad_s: 4000.0     # pole_placement: all error poles at exp(-w_o T)
        current_estimator: true
        fal_alpha2: 1.0
        fal_alpha3: 1.0
        fal_alpha4: 1.0
        fal_delta_m: 1.0e-5
        measurement_limit_m: 1.0
        command_limit: 1.0
        valve_model: plant          # plant: the scenario plant's valve_natural_frequency_rad_s /
                                    # valve_damping (0: ideal valve) | ideal | explicit (below)
        valve_natural_frequency_rad_s: 0.0  # nominal w_v for valve_model explicit
        valve_damping: 0.7
        valve_bandwidth_rad_s: 1000.0       # w_o with a valve model (ideal valve: bandwidth_rad_s)
        valve_error_poles: bandwidth        # valve-state error poles: bandwidth | valve (own poles)
        sensor_delay_samples: 0     # known transducer delay (delay states); set it to the
                                    # sensor's delay_samples where that matters (ideal valve)
      discrete_ntsmc:             # discrete NTSMC law with -z4 (ntsmc_adrc)
        p: 5
        q: 3
        bandwidth_rad_s: 3556.0
        damping: 0.7
        linear_zone_m: 2.0e-5
        reaching_gain_1_s: 96.96
        switching_gain_m_s3: 0.0
        boundary_layer_m_s2: 0.05
        command_limit: 1.0
        compensate_disturbance: true
        valve_surface: plant        # with a valve model: resonance surface zeros at the plant's own
        valve_reaching_gain_1_s: 100.0     # K with a valve model (ideal valve: reaching_gain_1_s)
        valve_zero_frequency_rad_s: 2000.0 # extra surface-zero pair with a valve model
        valve_zero_damping: 0.7
      eso:                      # ntsmc_adrc_paper: fourth-order fal ESO (eq. 9-10), Euler
        bandwidth_rad_s: 600.0  # w_o: (s + w_o)^4
        input_gain_m_s3: 2.0e5  # b0 (plant b = 2.006e5 at p_l = 0)
        fal_alpha2: 0.5
        fal_alpha3: 0.25
        fal_alpha4: 0.125
        fal_delta_m: 1.0e-3
        fal_normalised: true
      ntsmc_adrc:               # ntsmc_adrc_paper: NTSMC law with -z4 compensation (eq. 11-12)
        p: 5
        q: 3
        bandwidth_rad_s: 150.0
        error_scale_m: 1.0e-4
        reaching_gain_1_s: 150.0
        switching_gain_m_s3: 0.5
        boundary_layer_m_s2: 0.05
        regularisation_m: 1.0e-6
        law: derived
      ntsmc:                    # the paper's NTSMC baseline on the ntsmc_adrc observer and law:
        p: 5                    # no -z4 compensation, sgn-like switching with gain M
        q: 3
        bandwidth_rad_s: 3415.0
        damping: 0.7
        linear_zone_m: 2.0e-5
        reaching_gain_1_s: 847.4
        switching_gain_m_s3: 1000.0
        boundary_layer_m_s2: 1.0e-9
        command_limit: 1.0
        compensate_disturbance: false
        valve_surface: plant        # with a valve model: resonance surface zeros at the plant's own
        valve_reaching_gain_1_s: 100.0     # K with a valve model (ideal valve: reaching_gain_1_s)
        valve_zero_frequency_rad_s: 2000.0 # extra surface-zero pair with a valve model
        valve_zero_damping: 0.7
      pid_ff:                   # industrial baseline: P(ID) + velocity feed-forward
        bandwidth_rad_s: 247.8
        integral_time_s: 0.0
        derivative_time_s: 0.0
        derivative_filter_s: 0.002
        velocity_gain_m_s: 0.02567
        feedforward: true
      ladrc:                    # linear ADRC, bandwidth-parameterised (rollservo_controller.ladrc)
        bandwidth_rad_s: 44.29  # w_c: gains from (s + w_c)^n
        observer_bandwidth_rad_s: 201.4  # w_o: LESO poles at exp(-w_o T)
        order: 1                # 1: x' = K_v u + f (measured best at 1 kHz); 3: x''' = b u + f
        model_assisted: false   # known alpha_i of the reduced eq. 5 model in LESO and law
        discretisation: zoh     # zoh (exact) | euler
        current_estimator: true
        input_gain_scale: 1.0
        command_limit: 1.0
      setpoint:                 # safety envelope of /rollservo/setpoint (docs/guide/rig.md "Safety envelope")
        min_position_m: -5.0e-3 # lowest accepted setpoint (also bounded by plant end stops)
        max_position_m: 5.0e-3  # highest accepted setpoint
        max_speed_m_s: 0.02     # the applied setpoint ramps no faster (valve limit 25.7 mm/s)
        max_rate_hz: 20.0       # setpoint messages accepted at most this often
