"""Collision-avoidance margin and envelope, Def. 3.4-3.5 and Eq. (26)-(36).

Pure and batched over any leading axes. ``phi`` is the unsigned detection angle in the plane of
the manoeuvre, ``w`` the relative speed in that plane, ``rate`` the angular-rate limit of the
plane (r_lim horizontal, q_lim vertical) in rad/s. See spec.md section 3 for why Fig. 6 is
Eq. (28) with sigma fixed, not Eq. (30). ``margin`` (Eq. 26) and ``entry_distance`` are the compiled ufuncs
of :mod:`~uav_formation_env.cone_kernels` (the cone analysis calls them there).
"""

from __future__ import annotations

import numpy as np

from .cone_kernels import EPS, cone_half_angle, entry_distance, margin

__all__ = ["entry_distance", "margin", "margin_at_detection", "required_clearance", "required_clearance_eq30"]


def margin_at_detection(d_rg, phi, w, rate, d_c):
    """Eq. (35) (horizontal, rate = r_lim) and Eq. (36) (vertical, rate = q_lim): S at D = d_RG."""
    return margin(np.broadcast_to(d_rg, np.shape(phi)), phi, w, rate, d_c)


def required_clearance(phi, sigma, w, rate, d_c):
    """Smallest detection distance satisfying Eq. (28) for a given turn sigma [m].

    Solves ``D cos(phi) - sqrt(d_C^2 - D^2 sin^2 phi) = |w| sigma / rate`` for D:
    ``D = c cos(phi) + sqrt(d_C^2 - c^2 sin^2 phi)`` with ``c = |w| sigma / rate``. This is the
    Fig. 6 envelope: d_C = 2,900 m, sigma = 20 deg, 10 deg/s and 400 m/s give 3,700 m head-on.
    """
    c = np.asarray(w, dtype=float) * np.asarray(sigma, dtype=float) / rate
    return c * np.cos(phi) + np.sqrt(np.maximum(d_c * d_c - (c * np.sin(phi)) ** 2, 0.0))


def required_clearance_eq30(phi, w, rate, d_c, iters=80):
    """Smallest D satisfying Eq. (30), sigma = asin(d_C/D) - phi from the geometry [m].

    ``S(D)`` of Eq. (26) increases with D on the collision-course range
    ``d_C < D < d_C / sin(phi)``, so the root is found by bisection (vectorised, fixed iteration
    count). With D = d_RG this is the detection range Eq. (35)/(36) require: 3,521 m for
    |w| = 112 m/s at 10 deg/s, 3,956 m at 5 deg/s, and 4,503.5 m for Fig. 6's 400 m/s.
    Returns NaN where phi >= pi/2 (no collision course).
    """
    phi = np.asarray(phi, dtype=float)
    shape = np.broadcast_shapes(phi.shape, np.shape(w), np.shape(rate))
    phi = np.broadcast_to(phi, shape)
    lo = np.full(shape, float(d_c))
    upper = np.where(np.sin(phi) > EPS, d_c / np.maximum(np.sin(phi), EPS), np.inf)
    hi = np.minimum(upper, d_c + 1e3 + 10.0 * np.asarray(w, dtype=float) * (np.pi / 2) / rate)
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        s = entry_distance(mid, phi, d_c) - w * (cone_half_angle(mid, d_c) - phi) / rate
        lo = np.where(s > 0, lo, mid)
        hi = np.where(s > 0, mid, hi)
    return np.where(phi < np.pi / 2, hi, np.nan)
