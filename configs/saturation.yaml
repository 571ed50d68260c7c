# yaml-language-server: $schema=../schema/sdre-config.schema.json
# The study of Doruk, "SDRE Based Attitude Control Using Modified Rodriguez
# Parameters": four weight cases (Table 1), each repeated under inertia
# uncertainty. Units are in the key names; omega keys are deg/s.
#
# saturation: the paper's study with the actuator limited to the advisory 0.02 N m
# per axis (the applied torque is clipped; the controller does not know of it), so
# the torque requirement is met by construction and pass/fail rests on settling.
name: saturation

spacecraft:
  # Paper eq. 11 layout: the matrix entries as written (Ixy = -0.0721 is entry (1,2)).
  inertia_kg_m2:
    - [ 9.8194, -0.0721, -0.2893]
    - [-0.0721,  9.7030, -0.1011]
    - [-0.2893, -0.1011,  9.7309]

orbit:
  altitude_km: 686          # the paper gives none; see README

initial_state:
  sigma: [0.3333, -0.3333, -0.3333]   # 3-2-1 Euler (yaw, pitch, roll) = (-90, 0, 90) deg
  omega_deg_s: [0, 0, 0]

simulation:
  horizon_s: 3000
  output_step_s: 1

breakpoints:                # paper eq. 23, the same on each of the three axes
  sigma: [-1, 0, 1]
  omega_deg_s: [-5, 0, 5]

cases:                      # paper Table 1
  - {name: case1, q1: 0.1,   q2: 1.0e-6, r: 1}
  - {name: case2, q1: 0.1,   q2: 1.0e-6, r: 1000}
  - {name: case3, q1: 0.001, q2: 1.0e-6, r: 1}
  - {name: case4, q1: 0.001, q2: 1.0e-6, r: 1000}

actuator:
  torque_limit_Nm: 0.02     # N m, every body axis: Kaplan's advisory limit, now a hard one

requirements:
  torque_limit_Nm: 0.02     # Kaplan's advisory limit, quoted by the paper
  settle_threshold_deg: 1
  settling_time_max_s: 1000

montecarlo:
  runs: 100                 # perturbed runs per scenario, plus the nominal run 0
  seed: 20100601
  levels:
    - {name: 10pct, mode: principal, percent: 10, axis_angle_deg: 5}
    - {name: 20pct, mode: principal, percent: 20, axis_angle_deg: 10}
