"""The Sun: its geocentric position in GCRF and the Earth's shadow on the satellite.

Conventions (interface.md): times UTC ``datetime64[ns]``, inertial frame GCRF, km.

The Sun's position is the geometric one, minus ERFA's ``epv00`` heliocentric
Earth position (accuracy vs JPL DE405 over 1900-2100: 4.6 km, i.e. 0.006
arcsec, per the ERFA/SOFA documentation). ``epv00`` works in BCRS axes;
BCRS and GCRS axes are both aligned with the ICRS, so they are used as GCRF
axes as they are (the relativistic difference of lengths, ~1e-8, is
below epv00's accuracy). Neglected:
annual aberration and light time, which displace the apparent Sun by
~20.5 arcsec (0.0057 deg) along the ecliptic; irrelevant for shadow
geometry and sun-pointing of a detector.
"""

from __future__ import annotations

import erfa
import numpy as np

from smoother.constants import AU_KM, R_EARTH_KM, R_SUN_KM
from smoother.times import add_seconds, julian_date_tt


#: Spacing of the grid on which ``epv00`` is evaluated and interpolated, ns (1 h).
#: ``epv00`` costs ~25 us a call; cubic interpolation over 1 h errs by < 1 cm (tests/test_sun.py).
SUN_GRID_STEP_NS = 3600 * 10**9


def sun_position_direct_gcrf_km(t_utc: np.ndarray) -> np.ndarray:
    """Geometric geocentric Sun, GCRF, km, (N, 3), from ``epv00`` at every instant (slow reference)."""
    t = np.atleast_1d(np.asarray(t_utc, dtype="datetime64[ns]")).ravel()
    earth_heliocentric, _ = erfa.epv00(*julian_date_tt(t))
    return -np.asarray(earth_heliocentric["p"]) * AU_KM


def sun_position_gcrf_km(t_utc: np.ndarray) -> np.ndarray:
    """Geometric geocentric position of the Sun at UTC instants ``t_utc`` (N,), GCRF, km, (N, 3).

    ``epv00`` on an hourly grid (whole UTC hours) and four-point cubic
    Lagrange interpolation between: interpolation error < 1 cm.
    """
    t = np.atleast_1d(np.asarray(t_utc, dtype="datetime64[ns]")).ravel()
    if t.size == 0:
        return np.zeros((0, 3))
    t_ns = t.astype(np.int64)
    step = SUN_GRID_STEP_NS
    # Four-point (cubic) Lagrange interpolation on the nodes k-1 .. k+2 around
    # each epoch; only those nodes are evaluated, so sparse epochs stay cheap.
    below = t_ns // step
    offsets = np.arange(-1, 3)
    nodes = np.unique((below[:, None] + offsets[None, :]).ravel())
    s_nodes = sun_position_direct_gcrf_km((nodes * step).astype("datetime64[ns]"))
    index = np.searchsorted(nodes, below - 1)[:, None] + (offsets + 1)[None, :]  # (N, 4)
    x = ((t_ns - below * step) / step)[:, None]  # in [0, 1), nodes at -1, 0, 1, 2
    weights = np.ones((t.size, 4))
    for j, xj in enumerate(offsets):
        for k, xk in enumerate(offsets):
            if j != k:
                weights[:, j] *= (x[:, 0] - xk) / (xj - xk)
    return np.einsum("nj,nji->ni", weights, s_nodes[index])


def sun_direction_gcrf(t_utc: np.ndarray) -> np.ndarray:
    """Unit vectors from the Earth's centre to the Sun at UTC instants (N,), GCRF, (N, 3)."""
    s = sun_position_gcrf_km(t_utc)
    return s / np.linalg.norm(s, axis=1, keepdims=True)


def _angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between rows of a and b (N, 3), rad; atan2 form, accurate at 0 and pi."""
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.einsum("ni,ni->n", a, b))


def eclipse_fraction(r_gcrf_km: np.ndarray, sun_gcrf_km: np.ndarray) -> np.ndarray:
    """Fraction of the Sun's disk hidden by the Earth, seen from the satellite, (N,), in [0, 1].

    ``r_gcrf_km`` (N, 3) satellite positions; ``sun_gcrf_km`` (N, 3) or (3,)
    geocentric Sun positions, km. 0 is sunlit, 1 umbra, between penumbra.
    Conical shadow of a spherical Earth (radius ``R_EARTH_KM``) and Sun
    (``R_SUN_KM``), computed as the overlap of the two apparent disks
    (Montenbruck & Gill 2000, *Satellite Orbits*, sec. 3.4.2), so the
    penumbra's darkening is the hidden area, without limb darkening.
    Neglected: oblateness (shadow edge moves by up to ~20 km) and the
    atmosphere (refraction and absorption widen the shadow by ~1-2 s of
    orbit each side).
    """
    r = np.atleast_2d(np.asarray(r_gcrf_km, dtype=float))
    s = np.broadcast_to(np.asarray(sun_gcrf_km, dtype=float), r.shape)
    to_sun = s - r
    d_sun = np.linalg.norm(to_sun, axis=1)
    d_earth = np.linalg.norm(r, axis=1)
    a = np.arcsin(np.clip(R_SUN_KM / d_sun, 0.0, 1.0))  # apparent radius of the Sun
    b = np.arcsin(np.clip(R_EARTH_KM / d_earth, 0.0, 1.0))  # apparent radius of the Earth
    c = _angle_between(-r, to_sun)  # separation of the two disk centres

    fraction = np.zeros(r.shape[0])
    total = c <= b - a
    annular = c <= a - b
    partial = (c < a + b) & ~total & ~annular
    fraction[total] = 1.0
    fraction[annular] = (b[annular] / a[annular]) ** 2
    if np.any(partial):
        ap, bp, cp = a[partial], b[partial], c[partial]
        x = (cp * cp + ap * ap - bp * bp) / (2.0 * cp)
        y = np.sqrt(np.maximum(ap * ap - x * x, 0.0))
        area = (
            ap * ap * np.arccos(np.clip(x / ap, -1.0, 1.0))
            + bp * bp * np.arccos(np.clip((cp - x) / bp, -1.0, 1.0))
            - cp * y
        )
        fraction[partial] = np.clip(area / (np.pi * ap * ap), 0.0, 1.0)
    return fraction


def in_eclipse(r_gcrf_km: np.ndarray, sun_gcrf_km: np.ndarray) -> np.ndarray:
    """True where more than half of the Sun's disk is hidden by the Earth (N,) bool; see ``eclipse_fraction``."""
    return eclipse_fraction(r_gcrf_km, sun_gcrf_km) > 0.5


def sun_and_light(epoch0: np.datetime64, t_s: np.ndarray, r_gcrf_km: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sun unit vector (M, 3), GCRF, and illumination 1 − eclipse fraction (M,) at ``t_s`` (M,) s after ``epoch0``."""
    sun_km = sun_position_gcrf_km(add_seconds(epoch0, np.asarray(t_s, dtype=float)))
    lit = 1.0 - eclipse_fraction(np.asarray(r_gcrf_km, dtype=float), sun_km)
    return sun_km / np.linalg.norm(sun_km, axis=1, keepdims=True), lit
