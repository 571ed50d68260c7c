"""Circular reference orbit."""

from __future__ import annotations

import math

MU_EARTH_M3_S2 = 3.986004418e14
"""Earth's gravitational parameter (m^3/s^2, WGS-84)."""

R_EARTH_M = 6378137.0
"""Earth's equatorial radius (m, WGS-84)."""


def mean_motion(altitude_m: float, mu_m3_s2: float = MU_EARTH_M3_S2, r_body_m: float = R_EARTH_M) -> float:
    """Mean motion ``n = sqrt(mu / a^3)`` (rad/s) of a circular orbit.

    The orbit frame then rotates relative to inertial space with
    ``omega_io^o = [0, -n, 0]`` (``y_o`` is minus the orbit normal).

    Parameters
    ----------
    altitude_m : float
        Altitude above ``r_body_m`` (m).
    mu_m3_s2 : float
        Gravitational parameter (m^3/s^2).
    r_body_m : float
        Radius of the central body (m).
    """
    a = r_body_m + altitude_m
    return math.sqrt(mu_m3_s2 / a**3)
