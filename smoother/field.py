"""Geomagnetic field: the IGRF-14 main field at satellite positions, in GCRF or Earth-fixed axes.

Conventions (interface.md): nT, times UTC ``datetime64[ns]``, inertial frame GCRF.

The model is IGRF-14 (Alken et al. 2025), degree 13, read from the
coefficient file bundled with ppigrf (``IGRF14.shc``, 1900-2030, the last
five years from the secular-variation forecast) with ppigrf's own reader
and Legendre functions. The Gauss coefficients are interpolated linearly in
time per point, as ppigrf does between its 5-yearly models, so the cost is
linear in the number of points (ppigrf's ``igrf`` would build a
dates x positions grid). Positions are geocentric (r, colatitude, east
longitude) in the Earth-fixed frame of ``smoother.frames.gcrf_to_itrf``
(PEF: polar motion and UT1 - UTC neglected, < 14 arcsec about the pole).

The field is singular in its east component exactly on the geographic poles
(division by sin(colatitude)); orbits pass them at a distance.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from ppigrf import ppigrf as _ppigrf

from smoother.constants import R_IGRF_KM
from smoother.frames import gcrf_to_itrf
from smoother.times import format_utc

#: Points per chunk: bounds the (chunk x 104) work arrays to ~7 MB each.
CHUNK_POINTS = 8192


@dataclass(frozen=True)
class _Coefficients:
    """IGRF Gauss coefficients on their model epochs.

    epochs_ns (K,) int64 UTC ns since 1970; g_nT, h_nT (K, J); n, m (J,)
    degree and order of each column (h is 0 where m = 0).
    """

    epochs_ns: np.ndarray
    g_nT: np.ndarray
    h_nT: np.ndarray
    n: np.ndarray
    m: np.ndarray
    keys: tuple


@lru_cache(maxsize=1)
def _igrf14() -> _Coefficients:
    """Read ppigrf's bundled IGRF-14 coefficients once."""
    g, h = _ppigrf.read_shc(_ppigrf.shc_fn_igrf14)
    keys = tuple(g.columns)
    n, m = np.array(keys).T
    epochs_ns = np.asarray(g.index.values, dtype="datetime64[ns]").astype(np.int64)
    return _Coefficients(
        epochs_ns=epochs_ns,
        g_nT=np.asarray(g.values, dtype=float),
        h_nT=np.asarray(h.values, dtype=float),
        n=n.astype(float),
        m=m.astype(float),
        keys=keys,
    )


def igrf_validity() -> tuple[np.datetime64, np.datetime64]:
    """First and last epoch (UTC ``datetime64[ns]``) the IGRF-14 coefficient file covers."""
    c = _igrf14()
    return np.datetime64(int(c.epochs_ns[0]), "ns"), np.datetime64(int(c.epochs_ns[-1]), "ns")


def _coefficients_at(t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gauss coefficients (g, h), each (N, J) nT, linearly interpolated in time at ``t_ns`` (N,)."""
    c = _igrf14()
    k = np.clip(np.searchsorted(c.epochs_ns, t_ns, side="right") - 1, 0, c.epochs_ns.size - 2)
    w = ((t_ns - c.epochs_ns[k]) / (c.epochs_ns[k + 1] - c.epochs_ns[k]))[:, None]
    g = (1.0 - w) * c.g_nT[k] + w * c.g_nT[k + 1]
    h = (1.0 - w) * c.h_nT[k] + w * c.h_nT[k + 1]
    return g, h


def igrf_spherical_nT(
    t_utc: np.ndarray, r_km: np.ndarray, colat_deg: np.ndarray, lon_deg: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """IGRF-14 in geocentric spherical components at one point per epoch.

    All inputs (N,): UTC ``datetime64``, radius km, colatitude deg, east
    longitude deg (Earth-fixed). Returns (b_radial_nT, b_south_nT, b_east_nT),
    each (N,), the same quantities as ppigrf's ``igrf_gc`` diagonal.
    """
    c = _igrf14()
    t_ns = np.atleast_1d(np.asarray(t_utc, dtype="datetime64[ns]")).astype(np.int64)
    r_km, colat_deg, lon_deg = (np.atleast_1d(np.asarray(x, dtype=float)) for x in (r_km, colat_deg, lon_deg))
    if np.any(t_ns < c.epochs_ns[0]) or np.any(t_ns > c.epochs_ns[-1]):
        first, last = igrf_validity()
        got = np.array([t_ns.min(), t_ns.max()]).astype("datetime64[ns]")
        raise ValueError(
            f"IGRF-14 covers {format_utc(first)} .. {format_utc(last)}; got times {format_utc(got[0])} .. {format_utc(got[1])}"
        )
    g, h = _coefficients_at(t_ns)
    p, dp = _ppigrf.get_legendre(colat_deg, c.keys)  # (N, J), Schmidt semi-normalised
    n, m = c.n[None, :], c.m[None, :]
    ratio = (R_IGRF_KM / r_km)[:, None] ** (n + 2)
    lon_rad = np.radians(lon_deg)[:, None]
    cos_mlon, sin_mlon = np.cos(m * lon_rad), np.sin(m * lon_rad)
    gc_hs = g * cos_mlon + h * sin_mlon
    b_radial_nT = np.sum(ratio * (n + 1) * p * gc_hs, axis=1)
    b_south_nT = -np.sum(ratio * dp * gc_hs, axis=1)
    b_east_nT = -np.sum(ratio * m * p * (h * cos_mlon - g * sin_mlon), axis=1) / np.sin(np.radians(colat_deg))
    return b_radial_nT, b_south_nT, b_east_nT


def _igrf_itrf_chunk(t_utc: np.ndarray, r_itrf_km: np.ndarray) -> np.ndarray:
    x, y, z = r_itrf_km.T
    r_km = np.sqrt(x * x + y * y + z * z)
    colat = np.arccos(np.clip(z / r_km, -1.0, 1.0))
    lon = np.arctan2(y, x)
    b_r, b_th, b_ph = igrf_spherical_nT(t_utc, r_km, np.degrees(colat), np.degrees(lon))
    st, ct, sp, cp = np.sin(colat), np.cos(colat), np.sin(lon), np.cos(lon)
    return np.stack(
        [
            b_r * st * cp + b_th * ct * cp - b_ph * sp,
            b_r * st * sp + b_th * ct * sp + b_ph * cp,
            b_r * ct - b_th * st,
        ],
        axis=1,
    )


def igrf_itrf_nT(t_utc: np.ndarray, r_itrf_km: np.ndarray) -> np.ndarray:
    """IGRF-14 main field in Earth-fixed Cartesian axes, nT, (N, 3).

    ``t_utc`` (N,) UTC ``datetime64``; ``r_itrf_km`` (N, 3) Earth-fixed
    positions, km. Cost linear in N, computed in chunks of ``CHUNK_POINTS``.
    Raises ValueError outside the coefficient file's years (1900-2030).
    """
    t = np.atleast_1d(np.asarray(t_utc, dtype="datetime64[ns]")).ravel()
    r = np.atleast_2d(np.asarray(r_itrf_km, dtype=float))
    if r.shape != (t.size, 3):
        raise ValueError(f"expected r_itrf_km of shape ({t.size}, 3) for {t.size} times, got {r.shape}")
    out = np.empty((t.size, 3))
    for i in range(0, t.size, CHUNK_POINTS):
        out[i : i + CHUNK_POINTS] = _igrf_itrf_chunk(t[i : i + CHUNK_POINTS], r[i : i + CHUNK_POINTS])
    return out


def igrf_gcrf_nT(t_utc: np.ndarray, r_gcrf_km: np.ndarray) -> np.ndarray:
    """IGRF-14 main field at GCRF positions, in GCRF axes, nT, (N, 3).

    ``t_utc`` (N,) UTC ``datetime64``; ``r_gcrf_km`` (N, 3). Rotated to the
    Earth-fixed frame with ``frames.gcrf_to_itrf``, evaluated there, and
    rotated back.
    """
    t = np.atleast_1d(np.asarray(t_utc, dtype="datetime64[ns]")).ravel()
    r = np.atleast_2d(np.asarray(r_gcrf_km, dtype=float))
    if r.shape != (t.size, 3):
        raise ValueError(f"expected r_gcrf_km of shape ({t.size}, 3) for {t.size} times, got {r.shape}")
    return _igrf_gcrf_with(t, r, gcrf_to_itrf(t))


def _igrf_gcrf_with(t: np.ndarray, r: np.ndarray, m: np.ndarray) -> np.ndarray:
    """``igrf_gcrf_nT`` with the GCRF -> Earth-fixed matrices ``m`` (N, 3, 3) already computed."""
    b_itrf_nT = igrf_itrf_nT(t, np.einsum("nij,nj->ni", m, r))
    return np.einsum("nji,nj->ni", m, b_itrf_nT)
