"""The simulated cameras' clear sky (companion/sim/camera.py adds the clouds): a gradient from a pale
horizon to a blue zenith, the sun's disc and halo; and its average over reflected rays whose
elevation the unresolved water slopes spread (Gauss-Hermite nodes). Map ENU unit rays, BGR in 0..1.
Numba kernels, one core: one loop over the rays, no temporaries."""

from __future__ import annotations

import math

import numba
import numpy as np

HORIZON_BGR = np.array([0.93, 0.88, 0.82], dtype=np.float32)
ZENITH_BGR = np.array([0.80, 0.52, 0.28], dtype=np.float32)


@numba.njit(cache=True, inline="always")
def _shade(out, p, w, x, y, z, sun):
    """Adds w times the clear-sky colour of the unit ray (x, y, z) to out[p]."""
    t = math.sqrt(min(max(z, 0.0), 1.0))
    cos_sun = x * sun[0] + y * sun[1] + z * sun[2]
    glow = 0.0
    if cos_sun > 0.9:
        glow = 0.35 * math.exp((cos_sun - 1.0) * 100.0) + (2.0 if cos_sun > 0.99998 else 0.0)
    for c in range(3):
        out[p, c] += w * (HORIZON_BGR[c] + (ZENITH_BGR[c] - HORIZON_BGR[c]) * t + glow)


@numba.njit(cache=True)
def clear_sky(dirs, sun):
    """(N, 3) float32 colour of the cloudless sky along unit rays dirs (N, 3); sun (3,) unit."""
    out = np.zeros((len(dirs), 3), np.float32)
    for p in range(len(dirs)):
        _shade(out, p, 1.0, dirs[p, 0], dirs[p, 1], dirs[p, 2], sun)
    return out


@numba.njit(cache=True, inline="always")
def _elevation(x, y, z):
    """Unit ray (x, y, z) as its horizontal unit vector and its elevation [rad]."""
    rho = max(math.hypot(x, y), 1e-9)
    return x / rho, y / rho, math.asin(min(max(z, -1.0), 1.0))


@numba.njit(cache=True, inline="always")
def _raised(ux, uy, el_rad, delta_rad):
    """The unit ray of horizontal direction (ux, uy) at elevation |el_rad + delta_rad| (folded at 0)."""
    el = abs(el_rad + delta_rad)
    c = math.cos(el)
    return ux * c, uy * c, math.sin(el)


@numba.njit(cache=True)
def tilt_elevation(dirs, delta_rad):
    """Upward unit rays (N, 3) float32 raised by delta_rad (N,) in elevation (folded at 0)."""
    out = np.empty((len(dirs), 3), np.float32)
    for p in range(len(dirs)):
        ux, uy, el = _elevation(dirs[p, 0], dirs[p, 1], dirs[p, 2])
        out[p, 0], out[p, 1], out[p, 2] = _raised(ux, uy, el, delta_rad[p])
    return out


@numba.njit(cache=True)
def clear_sky_spread(dirs, spread_rad, sun, nodes, weights):
    """(N, 3) float32 mean cloudless sky over the rays dirs (N, 3) raised in elevation by
    nodes * spread_rad (N,), weighted by weights (what tilt_elevation and clear_sky give, fused)."""
    out = np.zeros((len(dirs), 3), np.float32)
    for p in range(len(dirs)):
        ux, uy, el = _elevation(dirs[p, 0], dirs[p, 1], dirs[p, 2])
        for j in range(len(nodes)):
            x, y, z = _raised(ux, uy, el, nodes[j] * spread_rad[p])
            _shade(out, p, weights[j], x, y, z, sun)
    return out
