# yaml-language-server: $schema=../schema/sdre-config.schema.json
# The study of Doruk, "SDRE Based Attitude Control Using Modified Rodriguez
# Parameters": four weight cases (Table 1), each repeated under inertia
# uncertainty. Units are in the key names; omega keys are deg/s.
#
# sweep: how far does each case stay robust? The paper's four cases under a
# robustness sweep of the inertia uncertainty from 0 to 50 % in steps of 5 %
# (axis misalignment 0.5 deg per percent), with the actuator limited to the
# advisory 0.02 N m and the gravity-gradient torque in the truth plant. The
# report gives, per case, the largest level at which the 95 % Wilson lower bound
# of the fraction of runs meeting the requirements is at least 0.95.
# Output: 4 cases x 11 levels x 201 runs x 3001 samples, about 2.3 GB uncompressed.
name: sweep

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
  torque_limit_Nm: 0.02     # N m, every body axis: the advisory limit as a hard one (torque clipped)

environment:
  gravity_gradient: true    # truth plant only; the controller does not model it

requirements:
  torque_limit_Nm: 0.02     # met by construction under the actuator limit
  settle_threshold_deg: 1
  settling_time_max_s: 1000
  # Final pointing at 3000 s. It must be tighter than the 1 deg settling threshold
  # (a run that settles is already below 1 deg to the end, so 1 deg would add
  # nothing), and it is what the gravity gradient tests: the controller has no
  # integral action, so the truth plant's gravity-gradient torque
  # (3 n^2 |o3 x I o3|, about 1e-6 N m with this inertia's products) leaves a
  # steady offset tau / K_sigma of order 0.01 to 0.1 deg for these weights.
  # 0.25 deg keeps a margin above that offset while asking for 4x better pointing
  # than the settling threshold.
  final_angle_max_deg: 0.25

montecarlo:
  runs: 200                 # perturbed runs per level, plus the nominal run 0
  seed: 20100601
  sweep:
    mode: principal
    percent: [0, 5, 10, 15, 20, 25, 30, 35, 40, 45, 50]
    axis_angle_deg_per_percent: 0.5   # 5 deg at 10 %, as paper.yaml's 10pct level
