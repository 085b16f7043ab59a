"""Point-mass UAV dynamics, Eq. (3)-(6), first-order attitude loop Eq. (4) and guidance Eq. (23).

Pure, batched over any leading axes. Angles in rad, rates in rad/s, distances in m.
"""

from __future__ import annotations

import numba
import numpy as np

from .geometry import wrap_angle


@numba.njit(cache=True)
def _velocity(speed, psi, gamma):
    """Eq. (3) with Eq. (5)-(6) for one UAV: (v_x, v_y, v_z) = (v_H cos psi, v_H sin psi, v sin gamma),
    v_H = v cos gamma."""
    v_h = speed * np.cos(gamma)
    return v_h * np.cos(psi), v_h * np.sin(psi), speed * np.sin(gamma)


@numba.njit(cache=True)
def _velocities(speed, psi, gamma, out):
    for j in range(speed.size):
        out[j, 0], out[j, 1], out[j, 2] = _velocity(speed[j], psi[j], gamma[j])


def velocity(speed, psi, gamma):
    """Inertial velocity, Eq. (3), with Eq. (5)-(6): v_H = v cos(gamma), v_V = v sin(gamma).

    Args:
        speed, psi, gamma: (...,) ground speed [m/s], heading and flight-path angle [rad]
            (broadcast together).

    Returns:
        (..., 3) velocity [m/s].
    """
    s, p, g = np.broadcast_arrays(*(np.asarray(x, dtype=float) for x in (speed, psi, gamma)))
    out = np.empty(s.shape + (3,))
    _velocities(s.ravel(), p.ravel(), g.ravel(), out.reshape(-1, 3))
    return out


@numba.vectorize(["float64(float64, float64, float64, float64)"], cache=True)
def heading_rate(u_psi, psi, tau_psi, r_lim):
    """Heading rate of Eq. (4) under the rate limit (spec 5.1), a ufunc [rad/s]:
    ``clip(wrap(u_psi - psi) / tau_psi, +-r_lim)``. The error is wrapped (Eq. 4 is written on raw
    angles)."""
    return np.minimum(np.maximum(wrap_angle(u_psi - psi) / tau_psi, -r_lim), r_lim)


@numba.vectorize(["float64(float64, float64, float64, float64)"], cache=True)
def flight_path_rate(u_gamma, gamma, tau_gamma, q_lim):
    """Flight-path-angle rate of Eq. (4) under the rate limit, a ufunc [rad/s]:
    ``clip((u_gamma - gamma) / tau_gamma, +-q_lim)``."""
    return np.minimum(np.maximum((u_gamma - gamma) / tau_gamma, -q_lim), q_lim)


def attitude_rates(u_psi, u_gamma, psi, gamma, tau_psi, tau_gamma, r_lim, q_lim):
    """Heading and flight-path-angle rates of Eq. (4) under the rate limits (spec 5.1).

    ``psi_dot = clip(wrap(u_psi - psi) / tau_psi, +-r_lim)`` and
    ``gamma_dot = clip((u_gamma - gamma) / tau_gamma, +-q_lim)``. The limits are on the realised
    rates, the ones the envelope of Eq. (27), (31) and (34) assumes.

    Returns:
        (psi_dot, gamma_dot), each (...,) [rad/s].
    """
    return heading_rate(u_psi, psi, tau_psi, r_lim), flight_path_rate(u_gamma, gamma, tau_gamma, q_lim)


@numba.njit(cache=True)
def _euler(x, y, z, psi, gamma, speed, psi_dot, gamma_dot, dt, gamma_max):
    """One UAV's explicit Euler step of Eq. (3)-(4); see :func:`euler_step`."""
    vx, vy, vz = _velocity(speed, psi, gamma)
    new_gamma = np.minimum(np.maximum(gamma + gamma_dot * dt, -gamma_max), gamma_max)
    return (x + vx * dt, y + vy * dt, z + vz * dt, wrap_angle(psi + psi_dot * dt), new_gamma,
            (new_gamma - gamma) / dt)


@numba.guvectorize(["void(f8[:], f8, f8, f8, f8, f8, f8, f8, f8[:], f8[:], f8[:], f8[:])"],
                   "(c),(),(),(),(),(),(),()->(c),(),(),()", cache=True)
def _euler_gufunc(pos, psi, gamma, speed, psi_dot, gamma_dot, dt, gamma_max, pos_o, psi_o, gamma_o, rate_o):
    pos_o[0], pos_o[1], pos_o[2], psi_o[0], gamma_o[0], rate_o[0] = _euler(
        pos[0], pos[1], pos[2], psi, gamma, speed, psi_dot, gamma_dot, dt, gamma_max)


def euler_step(pos, psi, gamma, speed, psi_dot, gamma_dot, dt, gamma_max):
    """One explicit Euler step of Eq. (3)-(4) with the flight-path-angle limit.

    Args:
        pos: (..., 3) position [m]; psi, gamma, speed, psi_dot, gamma_dot: (...,); dt [s] and
            gamma_max [rad] (all broadcast together).

    Returns:
        (pos, psi, gamma, gamma_dot): new position (..., 3), heading wrapped to [-pi, pi),
        gamma clipped to [-gamma_max, gamma_max], and the realised gamma rate after that clip.
    """
    return _euler_gufunc(pos, psi, gamma, speed, psi_dot, gamma_dot, dt, gamma_max)


def guidance_command(angle, angle_hat, k, tau, wrap=False):
    """Lyapunov guidance law, Eq. (23): ``u = x - k tau (x - x_hat)``.

    With Eq. (4) it gives ``x_dot = -k (x - x_hat)`` and Eq. (25)'s ``V_dot <= 0``. That holds only
    for a constant x_hat and no rate saturation; with the rate limits and a moving x_hat the law
    is a saturated first-order tracker, nothing stronger (spec A14).

    Args:
        angle, angle_hat: (...,) current and desired angle [rad].
        k: gain > 0 [1/s]; tau: time constant of Eq. (4) [s].
        wrap: wrap the error (headings) or not (flight-path angles).
    """
    err = angle - angle_hat
    if wrap:
        err = wrap_angle(err)
    return angle - k * tau * err
