# yaml-language-server: $schema=../schema/sdre-config.schema.json
# The golden study guarded by `sdre regress` (CI): the paper's four cases,
# one uncertainty level, a handful of runs, a coarser output step.
# Regenerate its stored results with `sdre regress --update`.
name: regression

spacecraft:
  inertia_kg_m2:
    - [ 9.8194, -0.0721, -0.2893]
    - [-0.0721,  9.7030, -0.1011]
    - [-0.2893, -0.1011,  9.7309]

orbit:
  altitude_km: 686

initial_state:
  sigma: [0.3333, -0.3333, -0.3333]
  omega_deg_s: [0, 0, 0]

simulation:
  horizon_s: 3000
  output_step_s: 20

breakpoints:
  sigma: [-1, 0, 1]
  omega_deg_s: [-5, 0, 5]

cases:
  - {name: case1, q1: 0.1,   q2: 1.0e-6, r: 1}
  - {name: case2, q1: 0.1,   q2: 1.0e-6, r: 1000}
  - {name: case3, q1: 0.001, q2: 1.0e-6, r: 1}
  - {name: case4, q1: 0.001, q2: 1.0e-6, r: 1000}

requirements:
  torque_limit_Nm: 0.02
  settle_threshold_deg: 1
  settling_time_max_s: 1000

analysis:
  poles: all   # the golden set guards the per-run closed-loop columns as well

montecarlo:
  runs: 4
  seed: 20100601
  levels:
    - {name: 20pct, mode: principal, percent: 20, axis_angle_deg: 10}
