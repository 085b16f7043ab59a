"""Normalised actions <-> Eq. (4) setpoints.

A learner acts per UAV in Box(-1, 1, (2,)): normalised heading-rate and flight-path-rate commands.
They map to setpoints anchored at the attitude the policy observed,
``u = observed_angle + a * scale`` with ``scale = rate_limit * (tau + delay_s)``. Without delay
``scale = tau * rate_limit`` and the realised rate is ``a * rate_limit``. With a delay the extra
``rate_limit * delay_s`` covers how far the attitude can have moved since the snapshot, so any
setpoint outside the range saturates the rate in both forms: the mapping back,
``a = clip(wrap(u - observed_angle) / scale, -1, 1)``, loses nothing and the expert flown
through the environment reproduces the expert driving the core (a test).
"""

from __future__ import annotations

import numpy as np

from .config import EnvConfig
from .geometry import clip, stack, wrap_angle
from .state import WorldState


def action_scale(config: EnvConfig) -> np.ndarray:
    """(2,) setpoint range per unit action [rad]: rate_limit * (tau + delay_s) per channel."""
    d = config.dynamics
    return np.array([d.r_lim * (d.tau_psi + config.delay_s), d.q_lim * (d.tau_gamma + config.delay_s)])


def setpoints_from_actions(actions, observed: WorldState, scale) -> np.ndarray:
    """(B, N, 2) setpoints (u_psi, u_gamma) from normalised actions in [-1, 1]."""
    a = clip(actions, -1.0, 1.0)
    return stack([wrap_angle(observed.uav_psi + a[..., 0] * scale[0]),
                     observed.uav_gamma + a[..., 1] * scale[1]], -1)


def commands_from_setpoints(u, observed: WorldState, scale) -> np.ndarray:
    """(B, N, 2) normalised commands before the clip to [-1, 1]: how many action units the
    setpoints u (B, N, 2) lie from the observed attitude (|c| > 1: the rate saturates)."""
    return stack([wrap_angle(u[..., 0] - observed.uav_psi) / scale[0],
                     (u[..., 1] - observed.uav_gamma) / scale[1]], -1)


def actions_from_setpoints(u, observed: WorldState, scale) -> np.ndarray:
    """(B, N, 2) normalised actions that reproduce setpoints u (B, N, 2) from the observed state."""
    return clip(commands_from_setpoints(u, observed, scale), -1.0, 1.0)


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
