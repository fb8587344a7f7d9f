"""Environment of the spacecraft along an arc: orbit, model field, Sun and shadow, in GCRF.

Conventions (interface.md): times are seconds ``t_s`` since ``epoch0`` (UTC);
vectors in GCRF; field in nT. The pieces come from ``smoother.orbit``
(SGP4), ``smoother.field`` (IGRF-14), ``smoother.sun`` (ERFA ``epv00`` and a
conical shadow); see those modules for what each neglects.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import CubicSpline

from smoother.field import _igrf_gcrf_with
from smoother.frames import gcrf_to_teme, teme_to_itrf
from smoother.orbit import Tle, _propagate_gcrf_with
from smoother.sun import eclipse_fraction, sun_position_gcrf_km
from smoother.times import add_seconds


@dataclass(frozen=True)
class Environment:
    """Orbit, model field, Sun direction and shadow at the times ``epoch0 + t_s``.

    Fields (N samples, ``t_s`` increasing):
      epoch0       UTC ``datetime64[ns]``, origin of ``t_s``
      t_s          (N,) s since ``epoch0``
      r_gcrf_km    (N, 3) satellite position, GCRF, km
      v_gcrf_km_s  (N, 3) satellite velocity, GCRF, km/s
      b_gcrf_nT    (N, 3) IGRF-14 model field at the satellite, GCRF, nT
      sun_gcrf     (N, 3) unit vector Earth -> Sun, GCRF
      eclipse      (N,) fraction of the Sun's disk hidden by the Earth, 0 sunlit .. 1 umbra
    """

    epoch0: np.datetime64
    t_s: np.ndarray
    r_gcrf_km: np.ndarray
    v_gcrf_km_s: np.ndarray
    b_gcrf_nT: np.ndarray
    sun_gcrf: np.ndarray
    eclipse: np.ndarray
    #: the cubic splines of r, v and b, built on first use: a 24-h arc's 8640 samples take ~1.3 ms a spline,
    #: and the windows interpolate ~14 times a window (~1.6 s of a day's run rebuilding them, from a profile)
    _splines: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self):
        n = np.shape(self.t_s)
        if len(n) != 1:
            raise ValueError(f"expected t_s of shape (N,), got {np.shape(self.t_s)}")
        for name in ("r_gcrf_km", "v_gcrf_km_s", "b_gcrf_nT", "sun_gcrf"):
            if np.shape(getattr(self, name)) != (n[0], 3):
                raise ValueError(f"expected {name} of shape ({n[0]}, 3), got {np.shape(getattr(self, name))}")
        if np.shape(self.eclipse) != n:
            raise ValueError(f"expected eclipse of shape ({n[0]},), got {np.shape(self.eclipse)}")

    def interpolate(self, t_s: np.ndarray) -> Environment:
        """The environment at other times ``t_s`` (M,) s since ``epoch0``, inside this one's span.

        Cubic splines for r, v and b (from a 10-s sampling of the 95-min
        orbit: measured errors 3 mm, 3e-9 km/s, 4e-4 nT); linear and
        renormalised for the Sun direction; linear for the eclipse fraction
        (coarse at the ~8-s shadow edges: sample finely there if it matters). Raises ValueError outside
        [t_s[0], t_s[-1]] (no extrapolation).
        """
        t_new = np.atleast_1d(np.asarray(t_s, dtype=float))
        lo, hi = self.t_s[0], self.t_s[-1]
        if t_new.size and (t_new.min() < lo or t_new.max() > hi):
            raise ValueError(
                f"expected times within [{lo:g}, {hi:g}] s of the environment, got [{t_new.min():g}, {t_new.max():g}] s"
            )

        def cubic(name):
            if name not in self._splines:
                self._splines[name] = CubicSpline(self.t_s, getattr(self, name), axis=0)
            return self._splines[name](t_new)

        sun = np.stack([np.interp(t_new, self.t_s, self.sun_gcrf[:, i]) for i in range(3)], axis=1)
        sun /= np.linalg.norm(sun, axis=1, keepdims=True)
        return Environment(
            epoch0=self.epoch0,
            t_s=t_new,
            r_gcrf_km=cubic("r_gcrf_km"),
            v_gcrf_km_s=cubic("v_gcrf_km_s"),
            b_gcrf_nT=cubic("b_gcrf_nT"),
            sun_gcrf=sun,
            eclipse=np.interp(t_new, self.t_s, self.eclipse),
        )


def environment_at(tle: Tle, epoch0: np.datetime64, t_s: np.ndarray) -> Environment:
    """Compute the environment at ``epoch0 + t_s`` (UTC; ``t_s`` (N,) s, increasing) from a TLE.

    Raises ``TleError`` if SGP4 fails at any time, ValueError outside IGRF-14's years.
    """
    t_s = np.atleast_1d(np.asarray(t_s, dtype=float))
    if t_s.ndim != 1 or (t_s.size > 1 and np.any(np.diff(t_s) <= 0)):
        raise ValueError("expected t_s as a 1-D array of strictly increasing seconds")
    epoch0 = np.datetime64(epoch0, "ns")
    t_utc = add_seconds(epoch0, t_s)
    m_teme = gcrf_to_teme(t_utc)
    r_gcrf_km, v_gcrf_km_s = _propagate_gcrf_with(tle, t_utc, m_teme)
    b_gcrf_nT = _igrf_gcrf_with(t_utc, r_gcrf_km, teme_to_itrf(t_utc) @ m_teme)
    sun_gcrf_km = sun_position_gcrf_km(t_utc)
    return Environment(
        epoch0=epoch0,
        t_s=t_s,
        r_gcrf_km=r_gcrf_km,
        v_gcrf_km_s=v_gcrf_km_s,
        b_gcrf_nT=b_gcrf_nT,
        sun_gcrf=sun_gcrf_km / np.linalg.norm(sun_gcrf_km, axis=1, keepdims=True),
        eclipse=eclipse_fraction(r_gcrf_km, sun_gcrf_km),
    )
