"""The nominal guidance (spec 5.12, 5.7): goal tracking for the leader, slot keeping for the followers.

One definition for everything that flies "the mission": the expert when idle, the ``goal``,
``search``, ``apf`` and ``orca`` baselines, and the env's setpoint action mode, whose zero action
is this guidance's Eq. (23) setpoint.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import EnvConfig, check_positive
from .dynamics import goal_angles, guidance_command, slot_angles
from .state import WorldState

#: Gains of the nominal guidance's Eq. (23) [1/s] and its freeze radius [m]: ExpertConfig's defaults.
K_PSI, K_GAMMA, FREEZE_RADIUS = 1.0, 1.0, 500.0


@dataclass(frozen=True)
class NominalGains:
    """The Eq. (23) gains and the freeze radius every scripted policy's config carries (its base class).

    Attributes:
        k_psi, k_gamma: Eq. (23) heading and flight-path gains [1/s].
        freeze_radius: the nominal guidance holds the current angles within this horizontal
            distance of the own goal [m].

    Raises:
        ValueError: a gain or the radius not a finite number > 0, naming ``Class.field``.
    """

    k_psi: float = K_PSI
    k_gamma: float = K_GAMMA
    freeze_radius: float = FREEZE_RADIUS

    def __post_init__(self):
        check_positive(self, "k_psi", "k_gamma", "freeze_radius")


def eq23_setpoints(state: WorldState, psi_hat, gam_hat, gains: NominalGains, env_config: EnvConfig) -> np.ndarray:
    """(B, N, 2) Eq. (23) setpoints (u_psi, u_gamma) [rad] that fly the desired angles ``psi_hat``,
    ``gam_hat`` (B, N) [rad] from ``state`` (u_psi is not wrapped: Eq. 4 wraps the error)."""
    d = env_config.dynamics
    u_psi = guidance_command(state.uav_psi, psi_hat, gains.k_psi, d.tau_psi, wrap=True)
    u_gam = guidance_command(state.uav_gamma, gam_hat, gains.k_gamma, d.tau_gamma)
    return np.stack([u_psi, u_gam], axis=-1)


def nominal_guidance(state: WorldState, env_config: EnvConfig, freeze_radius: float):
    """Desired angles of the nominal guidance (spec 5.12, 5.7): what the expert flies when idle.

    The leader (first alive UAV) tracks its goal point, holding its angles within
    ``freeze_radius`` (horizontal) of it; followers track their slot ``L_ah`` ahead of the
    leader's heading frame (:func:`nominal_angles` on the state's arrays).

    Args:
        state: the world state the guidance sees.
        env_config: EnvConfig (gamma_max, formation lookahead).
        freeze_radius: commands freeze within this horizontal distance of the own goal [m].

    Returns:
        (psi_hat, gamma_hat), each (B, N) [rad].
    """
    lead = np.argmax(state.alive, axis=1)                           # formation leader: first alive
    offsets = state.slots - state.slots[np.arange(len(lead)), lead][:, None]
    return nominal_angles(state.uav_pos, state.uav_psi, state.uav_gamma, state.uav_goal, offsets, lead,
                          env_config.dynamics.gamma_max, env_config.formation.lookahead, freeze_radius)


def nominal_angles(pos, psi, gam, goal, offsets, lead, gamma_max, lookahead, freeze_radius):
    """The nominal guidance's desired angles on arrays with any leading axes (the UAV axis last), for the
    world state (spec 5.12, 5.7). Its two formulas are ``dynamics._goal_angles_at`` and ``_slot_angles_at``,
    which the search's compiled roll-outs call: one writing of each.

    Args:
        pos: (..., N, 3) positions [m]; psi, gam: (..., N) heading and flight-path angle [rad];
            goal: (..., N, 3) goal points [m] (all broadcast together over the leading axes).
        offsets: (..., N, 3) slot offsets from the leader's slot [m].
        lead: the leader's UAV index, an int (the same everywhere) or a (...,) int array.
        gamma_max [rad]; lookahead: the followers' L_ah [m]; freeze_radius [m] (0: never freeze).

    Returns:
        (psi_hat, gamma_hat), each (..., N) [rad].
    """
    n = psi.shape[-1]
    if n == 1:
        return _goal_angles(pos, psi, gam, goal, gamma_max, freeze_radius)
    # the goal angles of the leader only (the followers' are the slots'): trigonometry costs, even here
    if isinstance(lead, int):                  # a slice, not a gather: the forward model's leader is slot 0
        psi_l, gam_l, pos_l, goal_l = psi[..., lead:lead + 1], gam[..., lead:lead + 1], pos[..., lead:lead + 1, :], \
            goal[..., lead:lead + 1, :]
    else:
        lead = np.asarray(lead)[..., None]
        psi_l, gam_l = np.take_along_axis(psi, lead, -1), np.take_along_axis(gam, lead, -1)
        pos_l, goal_l = np.take_along_axis(pos, lead[..., None], -2), np.take_along_axis(goal, lead[..., None], -2)
    psi_g, gam_g = _goal_angles(pos_l, psi_l, gam_l, goal_l, gamma_max, freeze_radius)         # (..., 1)
    psi_f, gam_f = slot_angles(pos_l[..., 0, :], psi_l[..., 0], offsets, pos, lookahead, gamma_max)   # (..., N)
    follower = np.arange(n) != lead
    return np.where(follower, psi_f, psi_g), np.where(follower, gam_f, gam_g)


def _goal_angles(pos, psi, gam, goal, gamma_max, freeze_radius):
    """The angles toward the goal points, held within ``freeze_radius`` (horizontal) of them (..., N) [rad]."""
    psi_g, gam_g = goal_angles(pos, goal, gamma_max)
    if freeze_radius <= 0:
        return psi_g, gam_g
    to_goal = goal - pos
    near = np.hypot(to_goal[..., 0], to_goal[..., 1]) < freeze_radius
    return np.where(near, psi, psi_g), np.where(near, gam, gam_g)


def nominal_setpoints(state: WorldState, env_config: EnvConfig, k_psi: float = K_PSI, k_gamma: float = K_GAMMA,
                      freeze_radius: float = FREEZE_RADIUS) -> np.ndarray:
    """(B, N, 2) Eq. (23) setpoints (u_psi, u_gamma) [rad] of the nominal guidance from ``state``
    (u_psi is not wrapped: Eq. 4 wraps the error)."""
    psi_hat, gam_hat = nominal_guidance(state, env_config, freeze_radius)
    return eq23_setpoints(state, psi_hat, gam_hat, NominalGains(k_psi, k_gamma, freeze_radius), env_config)
