"""Physical constants, each with its unit and source."""

from __future__ import annotations

#: Earth's gravitational parameter, m^3/s^2 (WGS-84 / IERS Conventions 2010, table 1.1).
MU_EARTH_M3_S2 = 3.986004418e14

#: Earth's equatorial radius, km (WGS-84).
R_EARTH_KM = 6378.137

#: Reference radius of the IGRF spherical-harmonic expansion, km (IGRF-14, Alken et al. 2025).
R_IGRF_KM = 6371.2

#: Astronomical unit, km (IAU 2012 Resolution B2).
AU_KM = 149597870.700

#: Mean radius of the Sun's photosphere, km (IAU 2015 Resolution B3 nominal solar radius).
R_SUN_KM = 695700.0

#: Nanotesla per tesla.
NT_PER_T = 1.0e9

#: Seconds per day.
DAY_S = 86400.0
