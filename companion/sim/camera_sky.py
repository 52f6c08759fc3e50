"""The simulated cameras' clear sky (companion/sim/camera.py adds the clouds): a gradient from a pale
horizon to a blue zenith, the sun's disc and halo; and its average over reflected rays whose
elevation the unresolved water slopes spread (Gauss-Hermite nodes). Map ENU unit rays, BGR in 0..1.
Numba kernels on one core, their inner loops branch-free so that they vectorise."""

from __future__ import annotations

import math

import numba
import numpy as np

from companion.sim.world import branchless_exp_neg, branchless_sin

HORIZON_BGR = np.array([0.93, 0.88, 0.82], dtype=np.float32)
ZENITH_BGR = np.array([0.80, 0.52, 0.28], dtype=np.float32)


@numba.njit(cache=True, fastmath=True, inline="always")
def _glow(cos_sun):
    """The sun's halo and disc added to all channels at cos(angle to the sun); branch-free."""
    halo = 0.35 * branchless_exp_neg((1.0 - cos_sun) * 100.0) + (2.0 if cos_sun > 0.99998 else 0.0)
    return halo if cos_sun > 0.9 else 0.0


@numba.njit(cache=True, inline="always")
def _gradient(z):
    """Horizon (0) to zenith (1) weight of a ray with vertical component z."""
    return math.sqrt(min(max(z, 0.0), 1.0))


@numba.njit(cache=True)
def _colour(t, glow):
    """(N, 3) float32 sky colour from the gradient weight t (N,) and the glow (N,), weighted sums
    of them included (weights summing to 1)."""
    out = np.empty((len(t), 3), np.float32)
    for p in range(len(t)):
        for c in range(3):
            out[p, c] = HORIZON_BGR[c] + (ZENITH_BGR[c] - HORIZON_BGR[c]) * t[p] + glow[p]
    return out


@numba.njit(cache=True, fastmath=True)
def clear_sky(dirs, sun):
    """(N, 3) float32 colour of the cloudless sky along unit rays dirs (N, 3); sun (3,) unit."""
    t, glow = np.empty(len(dirs)), np.empty(len(dirs))
    for p in range(len(dirs)):
        t[p] = _gradient(dirs[p, 2])
        glow[p] = _glow(dirs[p, 0] * sun[0] + dirs[p, 1] * sun[1] + dirs[p, 2] * sun[2])
    return _colour(t, glow)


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


@numba.njit(cache=True, fastmath=True)
def clear_sky_spread(dirs, spread_rad, sun, nodes, weights):
    """(N, 3) float32 mean cloudless sky over the rays dirs (N, 3) raised in elevation by
    nodes * spread_rad (N,), weighted by weights summing to 1 (what tilt_elevation and clear_sky
    give, fused)."""
    n = len(dirs)
    ux, uy, el0 = np.empty(n), np.empty(n), np.empty(n)
    for p in range(n):
        ux[p], uy[p], el0[p] = _elevation(dirs[p, 0], dirs[p, 1], dirs[p, 2])
    t, glow = np.zeros(n), np.zeros(n)
    for j in range(len(nodes)):
        for p in range(n):
            el = abs(el0[p] + nodes[j] * spread_rad[p])
            z = branchless_sin(el)
            t[p] += weights[j] * _gradient(z)
            cos_sun = (ux[p] * sun[0] + uy[p] * sun[1]) * branchless_sin(el + 0.5 * np.pi) + z * sun[2]
            glow[p] += weights[j] * _glow(cos_sun)
    return _colour(t, glow)
