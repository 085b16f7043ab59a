"""Direct reachability test of an encounter (spec.md section 9): the avoidability label.

From a state, every UAV flies each of a small set of rate-limited manoeuvres against the
constant-velocity obstacles: turn at the Eq. (4) rate limit to a fixed heading offset (10 deg
steps all round), or climb / dive to a flight-path angle, then hold. The best manoeuvre's minimum
distance decides the label: ``feasible`` when it clears d_C by a margin, ``no_simple_escape`` when no
single manoeuvre of the set reaches d_C, ``marginal`` in between. ``no_simple_escape`` is not
"infeasible": a closed loop that chains turns, holds, climbs and dives can do better (29 of the 85
entries encounters_v0 called ``infeasible`` were flown without a loss, 27 of them by ``search``), so
the v1 suites name the level for what it measures; the v0 files keep ``infeasible`` (V0_LABELS).
It is a batched forward simulation of the same dynamics as the core (no loop over envs, UAVs,
manoeuvres or obstacles; the loop is over time), exact for the model, and independent of the
margin S (which section 9 shows can be wrong).
"""

from __future__ import annotations

import numpy as np

from .dynamics import attitude_rates, euler_step

LABELS = ("feasible", "marginal", "no_simple_escape")
#: The names the v0 suites were written with (same levels; the third was called ``infeasible``).
V0_LABELS = ("feasible", "marginal", "infeasible")


def manoeuvres(gamma_max, heading_step_deg=10.0):
    """The manoeuvre set: (M, 2) targets (heading offset, flight-path angle) [rad].

    Heading offsets -180 .. +180 deg in ``heading_step_deg`` steps at level flight (the 0 offset
    is "hold": the no-avoidance counterfactual, at index :func:`hold_index`), then climbs and dives to +-gamma_max and
    +-gamma_max / 2 holding the heading.
    """
    offs = np.radians(np.arange(-180.0, 180.0 + 1e-9, heading_step_deg))
    turns = np.stack([offs, np.zeros_like(offs)], -1)
    g = np.array([gamma_max, -gamma_max, gamma_max / 2, -gamma_max / 2])
    return np.concatenate([turns, np.stack([np.zeros(4), g], -1)])


def hold_index(heading_step_deg=10.0) -> int:
    """Index of the hold (no-avoidance) manoeuvre in :func:`manoeuvres` of the same heading step."""
    return int(round(180.0 / heading_step_deg))


def best_separation(uav_pos, uav_psi, uav_gamma, uav_speed, obs_pos, obs_vel, obs_mask, dynamics,
                    horizon, dt=0.5, uav_mask=None):
    """Minimum obstacle distance of every manoeuvre, flown by every UAV independently.

    Args:
        uav_pos: (B, N, 3); uav_psi, uav_gamma, uav_speed: (B, N).
        obs_pos, obs_vel: (B, K, 3); obs_mask: (B, K) bool.
        dynamics: a DynamicsConfig (rate limits, time constants, gamma_max).
        horizon: seconds to fly; dt: step of the forward simulation [s].
        uav_mask: optional (B, N) bool, UAVs to test (others get +inf).

    Returns:
        (B, N, M) minimum distance to any real obstacle over the horizon [m]; manoeuvre order as
        in :func:`manoeuvres` (index :func:`hold_index` is the hold manoeuvre).
    """
    man = manoeuvres(dynamics.gamma_max)
    m = len(man)
    pos = np.repeat(uav_pos[:, :, None, :], m, axis=2)                   # (B,N,M,3)
    psi = np.repeat(uav_psi[:, :, None], m, axis=2)
    gam = np.repeat(uav_gamma[:, :, None], m, axis=2)
    speed = np.repeat(uav_speed[:, :, None], m, axis=2)
    target_psi = uav_psi[:, :, None] + man[:, 0]
    target_gam = np.broadcast_to(man[:, 1], gam.shape)
    opos = obs_pos[:, None, None, :, :]                                  # (B,1,1,K,3)
    ovel = obs_vel[:, None, None, :, :]
    valid = obs_mask[:, None, None, :]
    best = np.full(pos.shape[:3], np.inf)
    steps = int(np.ceil(horizon / dt))
    for s in range(steps + 1):
        d = np.sqrt(np.sum((opos + ovel * (s * dt) - pos[..., None, :]) ** 2, axis=-1))
        best = np.minimum(best, np.where(valid, d, np.inf).min(-1, initial=np.inf))
        psi_dot, gam_dot = attitude_rates(target_psi, target_gam, psi, gam, dynamics.tau_psi,
                                          dynamics.tau_gamma, dynamics.r_lim, dynamics.q_lim)
        pos, psi, gam, _ = euler_step(pos, psi, gam, speed, psi_dot, gam_dot, dt, dynamics.gamma_max)
    if uav_mask is not None:
        best = np.where(uav_mask[..., None], best, np.inf)
    return best


def label(best_min_distance, d_c, margin_frac=0.05):
    """Avoidability label index per row: 0 feasible, 1 marginal, 2 no_simple_escape (see LABELS).

    Args:
        best_min_distance: (...,) best minimum distance over the manoeuvres [m].
        d_c: collision radius; margin_frac: feasible needs ``> d_c * (1 + margin_frac)``.
    """
    return np.where(best_min_distance > d_c * (1 + margin_frac), 0,
                    np.where(best_min_distance > d_c, 1, 2))
