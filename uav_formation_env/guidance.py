"""The nominal guidance (spec 5.12, 5.7): goal tracking for the leader, slot keeping for the followers.

One definition for everything that flies "the mission": the expert when idle, the ``goal``,
``search``, ``apf`` and ``orca`` baselines, and the env's setpoint action mode, whose zero action
is this guidance's Eq. (23) setpoint.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import EnvConfig, check_positive
from .dynamics import NominalInputs, NominalOutputs, NominalParams, eq23_command, nominal_cells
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
    """(..., B, N, 2) Eq. (23) setpoints (u_psi, u_gamma) [rad] that fly the desired angles ``psi_hat``,
    ``gam_hat`` (..., B, N) [rad] from ``state`` (u_psi is not wrapped: Eq. 4 wraps the error); two calls of the
    compiled ufunc :func:`~uav_formation_env.dynamics.eq23_command`, written in place."""
    d = env_config.dynamics
    psi_hat, gam_hat = np.asarray(psi_hat, dtype=float), np.asarray(gam_hat, dtype=float)
    out = np.empty(np.broadcast_shapes(state.uav_psi.shape, psi_hat.shape, gam_hat.shape) + (2,))
    eq23_command(state.uav_psi, psi_hat, gains.k_psi * d.tau_psi, True, out=out[..., 0])
    eq23_command(state.uav_gamma, gam_hat, gains.k_gamma * d.tau_gamma, False, out=out[..., 1])
    return out


def _state_cells(state: WorldState, env_config: EnvConfig, freeze_radius: float, k_tau=None, velocities=False):
    """:func:`~uav_formation_env.dynamics.nominal_cells` on the state's (B, N) arrays: the leader the first alive
    UAV, the offsets from its slot; with ``k_tau`` the Eq. (23) setpoints, with ``velocities`` the nominal and
    the current velocity. Returns its :class:`~uav_formation_env.dynamics.NominalOutputs`."""
    b, n = state.uav_psi.shape
    rows = lambda m, c: np.empty((m, n, c))  # noqa: E731
    inp = NominalInputs(state.uav_pos, state.uav_psi, state.uav_gamma, state.uav_speed, state.uav_goal, state.slots,
                        state.alive, np.empty(0, np.int64))
    params = NominalParams(float(env_config.dynamics.gamma_max), float(env_config.formation.lookahead),
                           float(freeze_radius), True, True, (1.0, 1.0) if k_tau is None else k_tau)
    out = NominalOutputs(np.empty(b, np.int64), np.empty((b, n)), np.empty((b, n)), rows(0 if k_tau is None else b, 2),
                         rows(b if velocities else 0, 3), rows(b if velocities else 0, 3))
    nominal_cells(inp, params, out)
    return out


def nominal_guidance(state: WorldState, env_config: EnvConfig, freeze_radius: float):
    """Desired angles of the nominal guidance (spec 5.12, 5.7): what the expert flies when idle.

    The leader (first alive UAV) tracks its goal point, holding its angles within
    ``freeze_radius`` (horizontal) of it; followers track their slot ``L_ah`` ahead of the
    leader's heading frame (one compiled pass, :func:`~uav_formation_env.dynamics.nominal_cells`; the values of
    :func:`nominal_angles` on the state's arrays).

    Args:
        state: the world state the guidance sees.
        env_config: EnvConfig (gamma_max, formation lookahead).
        freeze_radius: commands freeze within this horizontal distance of the own goal [m].

    Returns:
        (psi_hat, gamma_hat), each (B, N) [rad].
    """
    out = _state_cells(state, env_config, freeze_radius)
    return out.psi, out.gamma


def nominal_flight(state: WorldState, env_config: EnvConfig, freeze_radius: float):
    """:func:`nominal_guidance` with the velocities, in the same pass: (psi_hat, gamma_hat) (B, N) [rad], the
    velocity they give at the current speed and the current velocity (Eq. 3), each (B, N, 3) [m/s]."""
    out = _state_cells(state, env_config, freeze_radius, velocities=True)
    return out.psi, out.gamma, out.vel_nom, out.vel


def nominal_angles(pos, psi, gam, goal, offsets, lead, gamma_max, lookahead, freeze_radius):
    """The nominal guidance's desired angles on arrays with any leading axes (the UAV axis last), for the
    world state (spec 5.12, 5.7): :func:`~uav_formation_env.dynamics.nominal_cells` on the rows. Its two formulas
    are ``dynamics._goal_angles_at`` and ``_slot_angles_at``, which the search's compiled roll-outs call: one
    writing of each.

    Args:
        pos: (..., N, 3) positions [m]; psi, gam: (..., N) heading and flight-path angle [rad];
            goal: (..., N, 3) goal points [m] (all broadcast together over the leading axes).
        offsets: (..., N, 3) slot offsets from the leader's slot [m].
        lead: the leader's UAV index, an int (the same everywhere) or a (...,) int array.
        gamma_max [rad]; lookahead: the followers' L_ah [m]; freeze_radius [m] (0: never freeze).

    Returns:
        (psi_hat, gamma_hat), each (..., N) [rad].

    Raises:
        ValueError: a leader index outside [0, N), naming ``lead``.
    """
    pos, psi, gam, goal, offsets = (np.asarray(x, dtype=float) for x in (pos, psi, gam, goal, offsets))
    n = psi.shape[-1]
    lead = np.asarray(lead, dtype=np.int64)
    shape = np.broadcast_shapes(pos.shape[:-2], psi.shape[:-1], gam.shape[:-1], goal.shape[:-2], offsets.shape[:-2],
                                lead.shape)
    if lead.size and (lead.min() < 0 or lead.max() >= n):
        raise ValueError(f"nominal_angles: lead must be UAV indices in [0, {n}), got {lead.min()} .. {lead.max()}")
    m = int(np.prod(shape))
    rows = lambda x, tail: np.ascontiguousarray(np.broadcast_to(x, shape + tail).reshape((m,) + tail))  # noqa: E731
    inp = NominalInputs(rows(pos, (n, 3)), rows(psi, (n,)), rows(gam, (n,)), np.empty((m, n)), rows(goal, (n, 3)),
                        rows(offsets, (n, 3)), np.empty((m, n), np.bool_), rows(lead, ()))
    out = NominalOutputs(np.empty(m, np.int64), np.empty((m, n)), np.empty((m, n)), np.empty((0, n, 2)),
                         np.empty((0, n, 3)), np.empty((0, n, 3)))
    nominal_cells(inp, NominalParams(float(gamma_max), float(lookahead), float(freeze_radius), False, False,
                                     (1.0, 1.0)), out)
    return out.psi.reshape(shape + (n,)), out.gamma.reshape(shape + (n,))


def nominal_setpoints(state: WorldState, env_config: EnvConfig, k_psi: float = K_PSI, k_gamma: float = K_GAMMA,
                      freeze_radius: float = FREEZE_RADIUS) -> np.ndarray:
    """(B, N, 2) Eq. (23) setpoints (u_psi, u_gamma) [rad] of the nominal guidance from ``state``
    (u_psi is not wrapped: Eq. 4 wraps the error), in one compiled pass."""
    g, d = NominalGains(k_psi, k_gamma, freeze_radius), env_config.dynamics    # checks the gains
    return _state_cells(state, env_config, g.freeze_radius, (g.k_psi * d.tau_psi, g.k_gamma * d.tau_gamma)).u
