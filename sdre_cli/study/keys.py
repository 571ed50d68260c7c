"""The declarations of the config's keys: type, bounds, default, unit and a one-line description.

Each key is declared once, here; from these declarations come the validation
(:mod:`sdre_cli.study.fields`), the README's configuration table and ``sdre schema``'s JSON Schema.
"""

from __future__ import annotations

import re

NAME_PATTERN = re.compile(r"[A-Za-z0-9._-]{1,100}")
"""Study, case and level names: 1 to 100 ASCII letters, digits, '.', '_', '-' (and not '.' or '..').
They become path components (``case=<name>``) and file names (``tables/<case>--<controller>.parquet``)."""

MIN_MOMENT_KG_M2 = 1e-6
"""Smallest principal moment of inertia (kg m^2)."""

MAX_MOMENT_KG_M2 = 1e9
"""Largest principal moment of inertia (kg m^2); also bounds every entry of the tensor."""

MAX_ALTITUDE_KM = 1e6
"""Highest orbit altitude (km)."""

MIN_HORIZON_S = 1e-3
"""Shortest horizon (s)."""

MAX_HORIZON_S = 1e12
"""Longest horizon (s); what a run's samples cost is judged by :mod:`sdre_cli.study.resources`."""

MAX_SAMPLES_PER_RUN = 10**12
"""Most output samples per run (``horizon_s / output_step_s``) a config may ask for at all."""

MIN_RTOL = 1e-14
"""Smallest relative tolerance: below about 50 ulp the step-size control cannot meet it."""

MIN_ATOL = 1e-20
"""Smallest absolute tolerance (in the state's units)."""

MAX_ATOL = 1.0
"""Largest absolute tolerance (in the state's units)."""

MAX_STEPS = 100_000_000
"""Largest ``simulation.max_steps`` (integrator steps, accepted plus rejected)."""

MAX_OMEGA_LIMIT_RAD_S = 1e3
"""Largest ``simulation.omega_limit_rad_s`` (rad/s)."""

MIN_WEIGHT = 1e-12
"""Smallest weight ``q1``, ``q2``, ``r``."""

MAX_WEIGHT = 1e12
"""Largest weight ``q1``, ``q2``, ``r``."""

MAX_RUNS = 2**31 - 2
"""Largest ``montecarlo.runs``: run numbers ``0..runs`` are stored as int32. Whether a study of that
size fits the machine is judged by :mod:`sdre_cli.study.resources`."""

MAX_BATCH_SIZE = 2**31 - 1
"""Largest ``montecarlo.batch_size`` (runs)."""

MAX_SEED = 2**128 - 1
"""Largest master seed: 128 bits, the entropy of a :class:`numpy.random.SeedSequence`."""

MAX_TORQUE_LIMIT_NM = 1e6
"""Largest ``actuator.torque_limit_Nm`` entry (N m)."""

MAX_INITIAL_ANGLE_DEG = 180.0
"""Largest ``levels[i].initial_angle_deg`` (deg): a principal angle beyond 180 deg is the same
attitude as a smaller one about the opposite axis."""

MAX_SWEEP_LEVELS = 1000
"""Most levels a ``montecarlo.sweep`` may generate."""
