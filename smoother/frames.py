"""Reference frames: rotations from GCRF to TEME (SGP4's frame) and to an Earth-fixed frame.

Conventions (interface.md): the inertial frame is GCRF, times are UTC
``datetime64[ns]``. Every rotation here is returned as an ``(N, 3, 3)`` stack
of matrices ``M`` with ``v_target = M @ v_gcrf``.

The chain (Vallado et al. 2006, "Revisiting Spacetrack Report #3",
AIAA 2006-6753, sec. on TEME), built from ERFA (pyerfa, IAU 2006/2000A):

    GCRS -> true of date        ``pnm06a(tt)`` (frame bias, precession, nutation)
    true of date -> TEME        ``rz(gst06a(ut1, tt) - gmst82(ut1))`` (TEME's x axis
                                is the mean equinox measured along the true equator)
    TEME -> PEF (pseudo Earth-fixed)   ``rz(gmst82(ut1))``

What is neglected, and how much it costs:

- UT1 is taken equal to UTC (no IERS data, see ``smoother.times``):
  |UT1 - UTC| < 0.9 s rotates the Earth-fixed frame about the pole by at most
  13.5 arcsec (~0.4 km at 6900 km). It does not affect GCRF <-> TEME beyond
  ~1e-6 arcsec.
- Polar motion (|x_p|, |y_p| < ~0.6 arcsec, ~20 m at 7000 km) is neglected:
  the "Earth-fixed" frame is PEF, used as ITRF.
- The celestial-pole offsets (dX, dY ~ 0.2 mas) are neglected.
- The GCRS -> TEME matrix is computed on a 60-s grid of UTC (whole minutes,
  only the nodes bracketing a requested epoch) and interpolated linearly
  element by element, then re-orthonormalised. Measured against the direct
  ERFA value at random epochs of 2016, 2024 and 2026 (including across the
  2016-12-31 leap second): error below 3e-8 arcsec (tests/test_frames.py).
"""

from __future__ import annotations

import erfa
import numpy as np

from smoother.times import julian_date_tt, julian_date_utc

#: Spacing of the grid on which the precession-nutation matrix is evaluated, ns (60 s).
#: Chosen by measurement: linear interpolation over 60 s errs by < 3e-8 arcsec.
PN_GRID_STEP_NS = 60 * 10**9


def rot_z(angle_rad: np.ndarray) -> np.ndarray:
    """Rotation of the axes about z by ``angle_rad`` (ERFA's ``Rz``), shape (N, 3, 3).

    A positive angle turns the axes anticlockwise seen from +z, so a fixed
    vector's components turn clockwise: ``rot_z(a) @ [1, 0, 0] = [cos a, -sin a, 0]``.
    """
    a = np.atleast_1d(np.asarray(angle_rad, dtype=float))
    c, s = np.cos(a), np.sin(a)
    m = np.zeros(a.shape + (3, 3))
    m[..., 0, 0] = c
    m[..., 0, 1] = s
    m[..., 1, 0] = -s
    m[..., 1, 1] = c
    m[..., 2, 2] = 1.0
    return m


def _as_utc_ns(t_utc: np.ndarray) -> np.ndarray:
    """UTC instants as a 1-D ``datetime64[ns]`` array."""
    return np.atleast_1d(np.asarray(t_utc, dtype="datetime64[ns]")).ravel()


def gcrf_to_teme_direct(t_utc: np.ndarray) -> np.ndarray:
    """Rotation GCRF -> TEME evaluated with ERFA at every epoch (slow: ~0.1 ms an epoch).

    Reference for the interpolated ``gcrf_to_teme``; shape (N, 3, 3), UT1 = UTC.
    """
    t = _as_utc_ns(t_utc)
    ut1 = julian_date_utc(t)
    tt = julian_date_tt(t)
    pnm = erfa.pnm06a(*tt)
    equation_rad = erfa.gst06a(*ut1, *tt) - erfa.gmst82(*ut1)
    return rot_z(equation_rad) @ pnm


def _orthonormalise(m: np.ndarray) -> np.ndarray:
    """Nearest rotation matrices (polar decomposition by SVD) of a stack (N, 3, 3)."""
    u, _, vt = np.linalg.svd(m)
    return u @ vt


def gcrf_to_teme(t_utc: np.ndarray) -> np.ndarray:
    """Rotation matrices GCRF -> TEME at UTC instants, shape (N, 3, 3): ``v_teme = M @ v_gcrf``.

    ``t_utc``: (N,) ``datetime64`` (UTC). UT1 = UTC (see the module docstring).
    The matrix is computed with ERFA on a 60-s grid and interpolated linearly,
    then re-orthonormalised; interpolation error < 3e-8 arcsec (measured).
    """
    t = _as_utc_ns(t_utc)
    if t.size == 0:
        return np.zeros((0, 3, 3))
    t_ns = t.astype(np.int64)
    step = PN_GRID_STEP_NS
    # Only the grid nodes that bracket some epoch: dense arcs cost span/60 s
    # evaluations, sparse epochs over years at most 2 per epoch.
    below = t_ns // step
    nodes = np.unique(np.concatenate([below, below + 1]))
    m_nodes = gcrf_to_teme_direct((nodes * step).astype("datetime64[ns]"))
    index = np.searchsorted(nodes, below)
    weight = ((t_ns - below * step) / step)[:, None, None]
    m = (1.0 - weight) * m_nodes[index] + weight * m_nodes[index + 1]
    return _orthonormalise(m)


def gmst82_rad(t_utc: np.ndarray) -> np.ndarray:
    """Greenwich mean sidereal time (IAU 1982, ERFA ``gmst82``) at UTC instants, rad, (N,); UT1 = UTC."""
    return erfa.gmst82(*julian_date_utc(_as_utc_ns(t_utc)))


def teme_to_itrf(t_utc: np.ndarray) -> np.ndarray:
    """Rotation TEME -> Earth-fixed (PEF, polar motion neglected), shape (N, 3, 3); UT1 = UTC."""
    return rot_z(gmst82_rad(t_utc))


def gcrf_to_itrf(t_utc: np.ndarray) -> np.ndarray:
    """Rotation matrices GCRF -> Earth-fixed at UTC instants, shape (N, 3, 3): ``v_itrf = M @ v_gcrf``.

    Earth-fixed here is PEF: polar motion (< ~0.6 arcsec) and UT1 - UTC
    (< 0.9 s, i.e. < 13.5 arcsec about the pole) are neglected, see the module
    docstring. ``M = rz(gmst82(ut1)) @ gcrf_to_teme(t)``.
    """
    t = _as_utc_ns(t_utc)
    return teme_to_itrf(t) @ gcrf_to_teme(t)
