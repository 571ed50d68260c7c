# benchmarks/million.yaml: the paper's study at 10^6 runs, metrics only (issue #21 point 4).
# 4 cases x 2 levels x (1 nominal + 125,000 perturbed) = 1,000,008 runs; no trajectory is kept,
# so the study writes only runs.parquet (about 100 MB). Make it, then time its report:
#   sdre montecarlo benchmarks/million.yaml --out /tmp/million --jobs 2
#   python benchmarks/bench_report.py /tmp/million --against main
# The report must take at most 30 s at a peak RSS of at most 1 GB (the issue's target).
name: million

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

requirements:
  torque_limit_Nm: 0.02     # Kaplan's advisory limit, quoted by the paper
  settle_threshold_deg: 1
  settling_time_max_s: 1000

montecarlo:
  runs: 125000              # perturbed runs per scenario, plus the nominal run 0
  trajectories: none        # metrics only: runs.parquet has every run
  seed: 20100601
  levels:
    - {name: 10pct, mode: principal, percent: 10, axis_angle_deg: 5}
    - {name: 20pct, mode: principal, percent: 20, axis_angle_deg: 10}
