# Hydraulic servo cylinder of the rolling mill: paper Table 1 in SI units (ROS 2 params file).
# Units are in the key names. spool_max_m is our valve model (u in [-1, 1] -> x_v = u * spool_max_m);
# Table 1's k_sv = 0.01 m^3/(V s) is a flow gain and is not used (see docs/control/paper.md, the errata).
/**:
  ros__parameters:
    plant:
      viscous_damping_n_s_per_m: 2.25e6   # B_p
      bulk_modulus_pa: 7.0e8              # beta_e
      supply_pressure_pa: 3.8e7           # p_s
      return_pressure_pa: 0.0             # p_r
      oil_density_kg_per_m3: 850.0        # rho
      piston_area_m2: 0.1256              # A_p
      leakage_m5_per_n_s: 5.0e-16         # C_t
      mass_kg: 1500.0                     # m
      spring_stiffness_n_per_m: 2.5e9     # k (loaded case; no-load scenarios set 0)
      discharge_coefficient: 0.61         # C_d
      area_gradient_m: 0.025              # w
      volume_m3: 3.768e-3                 # V
      spool_max_m: 1.0e-3                 # x_v,max at |u| = 1
