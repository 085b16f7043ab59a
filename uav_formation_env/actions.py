"""Normalised actions <-> Eq. (4) setpoints, in the modes of ``EnvConfig.action_mode``.

A learner acts per UAV in Box(-1, 1, (2,)), one entry per channel (heading, flight path). Either of
the first two modes maps an action to setpoints ``u = anchor + a * scale`` per channel, from the state
the policy sees:

* ``"rate"`` (default, the mission's action): normalised heading-rate and flight-path-rate
  commands, anchored at the observed attitude and re-anchored at every physics step of a decision
  (a held rate), ``scale = rate_limit * (tau + delay_s)``. Without delay
  ``scale = tau * rate_limit`` and the realised rate is ``a * rate_limit``. With a delay the extra
  ``rate_limit * delay_s`` covers how far the attitude can have moved since the snapshot, so any
  setpoint outside the range saturates the rate in both forms: the mapping back,
  ``a = clip(wrap(u - observed_angle) / scale, -1, 1)``, loses nothing and the expert flown
  through the environment reproduces the expert driving the core (a test).
* ``"setpoint"``: where to go relative to the mission. The anchor is the Eq. (23) setpoint
  ``u_nominal`` of the nominal guidance (:func:`~uav_formation_env.guidance.nominal_setpoints`,
  what the ``goal`` baseline flies) at the decision, ``u = u_nominal + a * max_offset``, held over
  the decision's physics steps as Eq. (4) flies a scripted policy's setpoints: a = 0 flies the
  ``goal`` policy exactly, and a scripted policy's setpoints within the range are flown exactly as
  it computed them. ``max_offset`` is 90 deg of heading and gamma_max of flight path (``scale``).
  Held, an action settles the attitude where Eq. (23)'s pull back to the nominal angles balances
  it: the heading at ``a * max_offset / (k tau)`` = ``a * 180`` deg from the nominal course (the
  goal for the leader, the slot for a follower), the flight path at ``2 a gamma_max`` from the
  nominal one. So every heading all round and every flight-path angle within +-gamma_max is a held
  action in [-1, 1] whatever the nominal angles: a teacher's plan to hold a heading is a label
  held through the manoeuvre, not a rate that falls to 0 once the turn is flown. (A range of 90
  deg of heading offset, half of it, clipped ``search``'s plans away from the course and cut its
  own success through the env from 0.90 to 0.53 on 30 validation entries: ``docs/learning.md``.)
  A teacher's setpoint maps back with ``a = clip(wrap(u - u_nominal) / scale, -1, 1)``; beyond
  the range (during a turn of more than 90 deg from u_nominal) the clipped setpoint still
  saturates the rate the same way.

* ``"residual"``: a correction to the paper's controller. The env's own
  :class:`~baselines.expert.CollisionConeExpert` (``BatchedEnv``'s ``reference_policy``) acts on the
  state the policy sees; the action applied is ``clip(expert_action + a, -1, 1)`` in the rate mode's
  terms (the mapping below is the rate mode's), so a = 0 flies the expert exactly (residual RL:
  PPO starts from the expert and learns only corrections). ``BatchedEnv.step`` adds it; the functions
  here take the applied action. With ``EnvConfig.residual_gate = "idle"`` it adds it only for UAVs whose
  expert is not avoiding (``batch_env.expert_avoiding``); the others apply the expert's action unchanged.

With ``EnvConfig.action_bins = n`` (odd, > 0) an agent acts in ``MultiDiscrete([n, n])`` instead:
level k of a channel is the action ``a = -1 + 2 k / (n - 1)`` (:func:`level_actions`; the middle
level is 0), which then means what it means in the mode above. The core stays continuous: the
adapters (ParallelEnv, VecEnv, single env) map levels with :func:`actions_from_levels`, learned
discrete policies with :func:`level_actions`, and a continuous label goes to its nearest level
with :func:`nearest_levels`.
"""

from __future__ import annotations

import math

import numpy as np
from gymnasium import spaces

from .config import EnvConfig
from .dynamics import rate_setpoints
from .geometry import clip, stack, wrap_angle
from .guidance import nominal_setpoints
from .state import WorldState

#: Largest heading setpoint offset from the nominal guidance's that a setpoint-mode action names [rad].
SETPOINT_HEADING_OFFSET = math.pi / 2


def action_scale(config: EnvConfig) -> np.ndarray:
    """(2,) setpoint range per unit action [rad]: ``rate_limit * (tau + delay_s)`` per channel in rate
    (and residual) mode, ``max_offset`` (90 deg of heading, gamma_max of flight path) in setpoint mode."""
    d = config.dynamics
    if config.action_mode == "setpoint":
        return np.array([SETPOINT_HEADING_OFFSET, d.gamma_max])
    return np.array([d.r_lim * (d.tau_psi + config.delay_s), d.q_lim * (d.tau_gamma + config.delay_s)])


def setpoints_from_actions(actions, observed: WorldState, scale, config: EnvConfig) -> np.ndarray:
    """(B, N, 2) setpoints (u_psi, u_gamma) [rad] from normalised actions (B, N, 2) in [-1, 1] (clipped),
    with ``scale = action_scale(config)``."""
    a = clip(actions, -1.0, 1.0)
    if config.action_mode == "setpoint":
        u_nom = nominal_setpoints(observed, config)
        return stack([u_nom[..., 0] + a[..., 0] * scale[0], u_nom[..., 1] + a[..., 1] * scale[1]], -1)
    shape = observed.uav_psi.shape + (2,)
    a = np.asarray(a, dtype=np.float64)  # float32 actions: the same products (float32 -> float64 is exact)
    return rate_setpoints(observed.uav_psi, observed.uav_gamma, a if a.shape == shape else np.broadcast_to(a, shape),
                          np.asarray(scale, dtype=np.float64))


def commands_from_setpoints(u, observed: WorldState, scale, config: EnvConfig) -> np.ndarray:
    """(B, N, 2) normalised commands before the clip to [-1, 1]: how many action units the setpoints
    u (B, N, 2) lie from the anchor (rate mode: |c| > 1, the rate saturates; setpoint mode: |c| > 1,
    a target beyond max_offset from the nominal guidance's)."""
    if config.action_mode == "setpoint":
        u_nom = nominal_setpoints(observed, config)
        return stack([wrap_angle(u[..., 0] - u_nom[..., 0]) / scale[0], (u[..., 1] - u_nom[..., 1]) / scale[1]], -1)
    return stack([wrap_angle(u[..., 0] - observed.uav_psi) / scale[0],
                     (u[..., 1] - observed.uav_gamma) / scale[1]], -1)


def actions_from_setpoints(u, observed: WorldState, scale, config: EnvConfig) -> np.ndarray:
    """(B, N, 2) normalised actions that reproduce setpoints u (B, N, 2) from the observed state."""
    return clip(commands_from_setpoints(u, observed, scale, config), -1.0, 1.0)


def check_action(action, name: str = "action") -> np.ndarray:
    """``action`` as a (2,) float array, or a ValueError starting with ``name`` (e.g. "action of uav_0")
    unless it is 2 finite numbers (not numbers, ragged, an int beyond float, another shape, NaN or inf)."""
    try:
        a = np.asarray(action, dtype=float)
    except (ValueError, TypeError, OverflowError):
        raise ValueError(f"{name} must be 2 numbers, got {action!r}") from None
    if a.shape != (2,):
        raise ValueError(f"{name} must have shape (2,), got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} is not finite: {a.tolist()}")
    return a


def action_space(config: EnvConfig) -> spaces.Space:
    """One agent's action space: ``Box(-1, 1, (2,), float32)``, or ``MultiDiscrete([n, n])`` with
    ``config.action_bins = n``."""
    n = int(config.action_bins)
    return spaces.MultiDiscrete([n, n]) if n else spaces.Box(-1.0, 1.0, (2,), np.float32)


def level_actions(levels, n_bins: int) -> np.ndarray:
    """Normalised actions ``-1 + 2 k / (n_bins - 1)`` (float64, the shape of ``levels``) of integer
    levels k in [0, n_bins - 1] (not checked: see :func:`actions_from_levels`)."""
    return np.asarray(levels, dtype=np.float64) * (2.0 / (n_bins - 1)) - 1.0


def nearest_levels(actions, n_bins: int) -> np.ndarray:
    """int64 levels (the shape of ``actions``) whose :func:`level_actions` are nearest to the actions
    (clipped to [-1, 1] first, as the env clips what it executes; a tie goes to the even level)."""
    a = np.clip(np.asarray(actions, dtype=np.float64), -1.0, 1.0)
    return np.rint((a + 1.0) * ((n_bins - 1) / 2.0)).astype(np.int64)


def bad_levels(k: np.ndarray, n_bins: int) -> np.ndarray:
    """Bool mask (the shape of the numeric array ``k``): entries that are not an integer in [0, n_bins - 1]."""
    return (k < 0) | (k > n_bins - 1) | (k != np.floor(k))


def actions_from_levels(levels, n_bins: int, name: str = "action") -> np.ndarray:
    """Normalised actions (float64) of discrete levels (..., 2), after checking them.

    Raises:
        ValueError: starting with ``name`` unless every entry is an integer (an integer-valued
            float is accepted) in [0, n_bins - 1], naming the first bad value.
    """
    try:
        k = np.asarray(levels)
        valid = k.dtype.kind in "iu" or (k.dtype.kind == "f" and bool(np.isfinite(k).all()))
    except (ValueError, TypeError):
        valid = False
    if not valid or k.dtype.kind == "b":
        raise ValueError(f"{name} must be integer levels in [0, {n_bins - 1}] (action_bins = {n_bins}), "
                         f"got {levels!r}")
    bad = bad_levels(k, n_bins)
    if bad.any():
        raise ValueError(f"{name} must be integer levels in [0, {n_bins - 1}] (action_bins = {n_bins}), got "
                         f"{k[bad].ravel()[0].item()!r} in {k.tolist()}")
    return level_actions(k, n_bins)
