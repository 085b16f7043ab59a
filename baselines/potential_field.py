"""A classic artificial potential field (Khatib 1986) for the formation: the baseline the paper
argues against (local minima, oscillation).

Per UAV the desired velocity direction is the sum of

* an attraction of unit size toward the nominal guidance direction (spec 5.12: the own goal for
  the leader, the slot's lookahead point for a follower; a conic well, so its size does not grow
  with the goal distance),
* a repulsion from every detected obstacle (within d_RG), along the line of sight away from it,
  of size ``eta * (1/x - 1) / x**2`` where ``x = (d - d_C) / rho_0`` is the clearance beyond the
  collision radius over the influence clearance ``rho_0``: Khatib's gradient
  ``eta_K (1/rho - 1/rho_0) / rho**2`` with the gain made dimensionless, ``eta = eta_K / rho_0**3``,
* the same repulsion from every other alive UAV, with the friendly radius in place of d_C.

It is positional (obstacle velocities are ignored, as in the classic field). The direction is
turned into heading / flight-path setpoints through the Eq. (23) guidance law; the env applies
the rate limits. Stateless and batched over (B, N, K); no Python loop.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uav_formation_env.config import check_nonnegative, is_real
from uav_formation_env.guidance import NominalGains, eq23_setpoints

from .expert import nominal_guidance
from .policy import SetpointPolicy, config_or_default

#: Smallest clearance fraction x used in the repulsion (inside the collision radius it saturates).
_X_MIN = 1e-2


@dataclass(frozen=True)
class APFConfig(NominalGains):
    """Parameters of :class:`PotentialFieldPolicy`.

    Attributes:
        eta: obstacle repulsion gain (dimensionless; the repulsion equals the unit attraction at
            x = 0.5 for eta = 0.25).
        influence_frac: obstacle influence clearance rho_0 as a fraction of d_RG - d_C (1: the
            field starts at the sensor range).
        eta_uav: repulsion gain between UAVs (dimensionless, as ``eta``).
        uav_influence_frac: UAV influence clearance as a fraction of d_FS - friendly_radius.
        (and NominalGains' k_psi, k_gamma, freeze_radius: the attraction holds the current angles
        within freeze_radius of the own goal, as the expert's nominal guidance does)
    """

    eta: float = 0.25
    influence_frac: float = 1.0
    eta_uav: float = 0.25
    uav_influence_frac: float = 1.0

    def __post_init__(self):
        super().__post_init__()
        check_nonnegative(self, "eta", "eta_uav")
        for name in ("influence_frac", "uav_influence_frac"):
            v = getattr(self, name)
            if not (is_real(v) and 0 < v <= 1):
                raise ValueError(f"APFConfig.{name} must be a number in (0, 1], got {v!r}")


def khatib_repulsion(dist, radius, influence, eta):
    """Size of the Khatib repulsion at distance ``dist`` (any shape) [dimensionless].

    ``eta * (1/x - 1) / x**2`` with ``x = (dist - radius) / influence`` clipped to
    [_X_MIN, 1]: 0 at and beyond ``radius + influence``, saturated inside ``radius``.
    """
    x = np.clip((dist - radius) / influence, _X_MIN, 1.0)
    return eta * (1.0 / x - 1.0) / (x * x)


def _away(delta, dist):
    """Unit vectors along ``delta`` (..., 3) of length ``dist`` (...,); zero where dist is 0."""
    return delta / np.where(dist > 0, dist, 1.0)[..., None]


class PotentialFieldPolicy(SetpointPolicy):
    """Classic artificial potential field (name ``"apf"``); see the module docstring.

    Args:
        config: an :class:`APFConfig`.
    """

    name = "apf"

    def __init__(self, config: APFConfig | None = None):
        self.config = config_or_default(config, APFConfig, "config")

    def field(self, env, state) -> np.ndarray:
        """(B, N, 3) resultant of the attraction and the repulsions (world frame)."""
        c, e = self.config, env.config
        d_c, d_rg = e.sensor.d_c, e.sensor.d_rg
        psi_nom, gam_nom = nominal_guidance(state, e, c.freeze_radius)
        cg = np.cos(gam_nom)
        force = np.stack([cg * np.cos(psi_nom), cg * np.sin(psi_nom), np.sin(gam_nom)], -1)
        # obstacles: r points from the obstacle to the UAV
        r = state.uav_pos[:, :, None, :] - state.obs_pos[:, None, :, :]            # (B,N,K,3)
        d = np.linalg.norm(r, axis=-1)
        seen = state.obs_mask[:, None, :] & (d < d_rg)                               # Eq. (2)
        mag = np.where(seen, khatib_repulsion(d, d_c, c.influence_frac * (d_rg - d_c), c.eta), 0.0)
        force = force + np.sum(mag[..., None] * _away(r, d), axis=2)
        # other UAVs, with the friendly radius as the collision radius
        fr, d_fs = e.episode.friendly_radius, e.formation.d_fs
        r = state.uav_pos[:, :, None, :] - state.uav_pos[:, None, :, :]            # (B,N,N,3)
        d = np.linalg.norm(r, axis=-1)
        n = state.n_uavs
        other = state.alive[:, None, :] & ~np.eye(n, dtype=bool)
        mag = np.where(other, khatib_repulsion(d, fr, c.uav_influence_frac * (d_fs - fr), c.eta_uav), 0.0)
        return force + np.sum(mag[..., None] * _away(r, d), axis=2)

    def setpoints(self, env, state) -> np.ndarray:
        c, dyn = self.config, env.config.dynamics
        f = self.field(env, state)
        fh = np.hypot(f[..., 0], f[..., 1])
        still = np.linalg.norm(f, axis=-1) < 1e-9       # an exact balance: hold the attitude
        psi_hat = np.where(still, state.uav_psi, np.arctan2(f[..., 1], f[..., 0]))
        gam_hat = np.where(still, state.uav_gamma,
                           np.clip(np.arctan2(f[..., 2], fh), -dyn.gamma_max, dyn.gamma_max))
        return eq23_setpoints(state, psi_hat, gam_hat, c, env.config)
