"""Point-mass UAV dynamics, Eq. (3)-(6), first-order attitude loop Eq. (4) and guidance Eq. (23).

Pure, batched over any leading axes. Angles in rad, rates in rad/s, distances in m.
"""

from __future__ import annotations

import numpy as np

from .geometry import clip, stack, wrap_angle


def velocity(speed, psi, gamma, axis=-1):
    """Inertial velocity, Eq. (3), with Eq. (5)-(6): v_H = v cos(gamma), v_V = v sin(gamma).

    Args:
        speed, psi, gamma: (...,) ground speed [m/s], heading and flight-path angle [rad].
        axis: where the components go in the result (0: component-first, as env-last code uses).

    Returns:
        (..., 3) velocity [m/s] (the 3 on ``axis``).
    """
    v_h = speed * np.cos(gamma)
    return stack([v_h * np.cos(psi), v_h * np.sin(psi), speed * np.sin(gamma)], axis=axis)


def attitude_rates(u_psi, u_gamma, psi, gamma, tau_psi, tau_gamma, r_lim, q_lim):
    """Heading and flight-path-angle rates of Eq. (4) under the rate limits (spec 5.1).

    ``psi_dot = clip(wrap(u_psi - psi) / tau_psi, +-r_lim)`` and
    ``gamma_dot = clip((u_gamma - gamma) / tau_gamma, +-q_lim)``. The heading error is wrapped
    (Eq. 4 is written on raw angles). The limits are on the realised rates, the ones the
    envelope of Eq. (27), (31) and (34) assumes.

    Returns:
        (psi_dot, gamma_dot), each (...,) [rad/s].
    """
    psi_dot = clip(wrap_angle(u_psi - psi) / tau_psi, -r_lim, r_lim)
    gamma_dot = clip((u_gamma - gamma) / tau_gamma, -q_lim, q_lim)
    return psi_dot, gamma_dot


def euler_step(pos, psi, gamma, speed, psi_dot, gamma_dot, dt, gamma_max):
    """One explicit Euler step of Eq. (3)-(4) with the flight-path-angle limit.

    Returns:
        (pos, psi, gamma, gamma_dot): new position (..., 3), heading wrapped to [-pi, pi),
        gamma clipped to [-gamma_max, gamma_max], and the realised gamma rate after that clip.
    """
    new_pos = pos + velocity(speed, psi, gamma) * dt
    new_psi = wrap_angle(psi + psi_dot * dt)
    new_gamma = clip(gamma + gamma_dot * dt, -gamma_max, gamma_max)
    return new_pos, new_psi, new_gamma, (new_gamma - gamma) / dt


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
