# yaml-language-server: $schema=../schema/sdre-config.schema.json
# Table refinement: case 2 of the paper flown with gain tables of 3, 5 and 7
# breakpoints per axis (3^6 = 729, 5^6 = 15,625 and 7^6 = 117,649 points) and
# with the exact pointwise SDRE (sdre-online) as the reference, on the same
# 21 spacecraft of the 10 % level. The grids span sigma in [-1, 1] and
# omega in [-5, 5] deg/s on every axis, as in paper eq. 23.
name: refinement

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

cases:                      # paper Table 1, case 2 only
  - {name: case2, q1: 0.1,   q2: 1.0e-6, r: 1000}

requirements:
  torque_limit_Nm: 0.02     # Kaplan's advisory limit, quoted by the paper
  settle_threshold_deg: 1
  settling_time_max_s: 1000

controllers:
  - {name: table3, kind: sdre-table}     # the study's breakpoints above (the paper's grid)
  - name: table5
    kind: sdre-table
    breakpoints: {sigma: [-1, -0.5, 0, 0.5, 1], omega_deg_s: [-5, -2.5, 0, 2.5, 5]}
  - name: table7
    kind: sdre-table
    breakpoints:
      sigma: [-1, -0.6667, -0.3333, 0, 0.3333, 0.6667, 1]
      omega_deg_s: [-5, -3.3333, -1.6667, 0, 1.6667, 3.3333, 5]
  - sdre-online

montecarlo:
  runs: 20
  seed: 20100601
  levels:
    - {name: 10pct, mode: principal, percent: 10, axis_angle_deg: 5}
