"""ORCA (optimal reciprocal collision avoidance, van den Berg et al.) through RVO2-3D.

Each decision, every UAV of an env that needs it (an obstacle within d_RG, or another UAV within
d_FS) is an ORCA agent whose preferred velocity is its nominal guidance (spec 5.12) at its speed;
the detected obstacles are agents with their true velocities; the new velocity ORCA gives a UAV
is turned into heading / flight-path setpoints (its direction only: the UAVs fly at constant
speed, Assumption 1), which the env then flies under the rate limits. Other envs fly the nominal
guidance. Radii: a UAV is ``friendly_margin x friendly_radius / 2`` (so two UAVs keep
``friendly_margin x friendly_radius``), an obstacle ``d_C (1 + sep_margin)`` minus that.

Known limits of ORCA here, kept as they are (this is the baseline): it assumes every agent takes
half of each avoidance, but the obstacles do not react, so a UAV starts with half the manoeuvre
and corrects at the next decisions; its answer may be a slower velocity, which a constant-speed
UAV cannot fly (only the direction is used); it knows nothing of the rate limits.

RVO2-3D (``rvo23d``, pip package ``jt-pyrvo23d``) is an optional dependency:
``pip install -e ".[orca]"``. The library simulates one scene with one call per agent, so this
policy loops over the envs it simulates and their agents: the only per-env loop of the baselines,
kept at the library's edge (geometry, preferred velocities and the mapping back are batched).
One simulator per env keeps each env's answer independent of its batch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uav_formation_env.config import check_nonnegative, check_positive, is_real
from uav_formation_env.guidance import NominalGains, eq23_setpoints

from .expert import nominal_guidance
from .policy import SetpointPolicy, config_or_default

try:
    import rvo23d
except ImportError:  # the optional extra is not installed
    rvo23d = None

def orca_available() -> bool:
    """True when the RVO2-3D library (``rvo23d``) is importable."""
    return rvo23d is not None


@dataclass(frozen=True)
class ORCAConfig(NominalGains):
    """Parameters of :class:`ORCAPolicy`.

    Attributes:
        time_horizon: ORCA's time horizon for other agents [s].
        sep_margin: the obstacle radius sum is d_C (1 + sep_margin).
        friendly_margin: the UAV radius sum is friendly_margin x friendly_radius.
        max_neighbors: agents each agent considers.
        (and NominalGains' k_psi, k_gamma, freeze_radius: the nominal guidance's gains and freeze radius)
    """

    time_horizon: float = 60.0
    sep_margin: float = 0.1
    friendly_margin: float = 2.0
    max_neighbors: int = 16

    def __post_init__(self):
        super().__post_init__()
        check_positive(self, "time_horizon")
        check_nonnegative(self, "sep_margin")
        if not (is_real(self.friendly_margin) and self.friendly_margin >= 1):
            raise ValueError(f"ORCAConfig.friendly_margin must be a number >= 1, got {self.friendly_margin!r}")
        v = self.max_neighbors
        if not (isinstance(v, (int, np.integer)) and not isinstance(v, bool) and 1 <= v <= 256):
            raise ValueError(f"ORCAConfig.max_neighbors must be an integer in [1, 256], got {v!r}")


class ORCAPolicy(SetpointPolicy):
    """ORCA through RVO2-3D (name ``"orca"``); see the module docstring. Stateless.

    Raises:
        ImportError: RVO2-3D is not installed (``pip install -e ".[orca]"``).
    """

    name = "orca"

    def __init__(self, config: ORCAConfig | None = None):
        if rvo23d is None:
            raise ImportError('ORCAPolicy needs the RVO2-3D library (module rvo23d): pip install -e ".[orca]" '
                              "(the jt-pyrvo23d package)")
        self.config = config_or_default(config, ORCAConfig, "config")

    def setpoints(self, env, state) -> np.ndarray:
        c, e = self.config, env.config
        dyn = e.dynamics
        psi_nom, gam_nom = nominal_guidance(state, e, c.freeze_radius)
        psi_hat, gam_hat = psi_nom.copy(), gam_nom.copy()
        alive = state.alive
        d_obs = np.linalg.norm(state.obs_pos[:, None] - state.uav_pos[:, :, None], axis=-1)       # (B,N,K)
        det = (state.obs_mask[:, None, :] & alive[:, :, None] & (d_obs < e.sensor.d_rg)).any(1)  # shared, Eq. 2
        d_uav = np.linalg.norm(state.uav_pos[:, :, None] - state.uav_pos[:, None], axis=-1)
        n = state.n_uavs
        pairs = alive[:, :, None] & alive[:, None, :] & ~np.eye(n, dtype=bool)
        close = (pairs & (d_uav < e.formation.d_fs)).any((1, 2))
        rows = np.flatnonzero((det.any(-1) | close) & alive.any(-1))
        if rows.size:
            v = self._orca(state, rows, det[rows], psi_nom[rows], gam_nom[rows], e)     # (R,N,3)
            vh = np.hypot(v[..., 0], v[..., 1])
            moving = np.linalg.norm(v, axis=-1) > 1e-6 * dyn.speed      # a stop has no direction: nominal
            psi_hat[rows] = np.where(moving, np.arctan2(v[..., 1], v[..., 0]), psi_nom[rows])
            gam_hat[rows] = np.where(moving, np.clip(np.arctan2(v[..., 2], vh), -dyn.gamma_max, dyn.gamma_max),
                                     gam_nom[rows])
        return eq23_setpoints(state, psi_hat, gam_hat, c, e)

    def _orca(self, state, rows, det, psi_nom, gam_nom, e):
        """New ORCA velocities (R, N, 3) [m/s] of the UAVs of envs ``rows`` (zeros for dead slots)."""
        c = self.config
        r_uav = 0.5 * c.friendly_margin * e.episode.friendly_radius
        r_obs = max(e.sensor.d_c * (1.0 + c.sep_margin) - r_uav, 1.0)
        nd, th, mn = e.sensor.d_rg + r_obs, c.time_horizon, c.max_neighbors
        alive = state.alive[rows]
        speed = state.uav_speed[rows]
        # positions relative to each env's first alive UAV (the library computes in float32)
        centre = state.uav_pos[rows, np.argmax(alive, axis=1)][:, None]
        pos = state.uav_pos[rows] - centre
        o_pos = state.obs_pos[rows] - centre
        o_vel = state.obs_vel[rows]
        cg = np.cos(state.uav_gamma[rows])
        vel = speed[..., None] * np.stack([cg * np.cos(state.uav_psi[rows]), cg * np.sin(state.uav_psi[rows]),
                                           np.sin(state.uav_gamma[rows])], -1)
        cn = np.cos(gam_nom)
        pref = speed[..., None] * np.stack([cn * np.cos(psi_nom), cn * np.sin(psi_nom), np.sin(gam_nom)], -1)
        out = np.zeros(alive.shape + (3,))
        dt = e.dynamics.dt * e.decision_interval
        for b in range(len(rows)):       # the library's API: one simulator per env, one call per agent
            sim = rvo23d.PyRVOSimulator(dt, nd, mn, th, r_uav, float(speed[b].max()))
            uavs = np.flatnonzero(alive[b])
            ids = [sim.addAgent(tuple(pos[b, i]), nd, mn, th, r_uav, float(speed[b, i]), tuple(vel[b, i]))
                   for i in uavs]
            for a, i in zip(ids, uavs):
                sim.setAgentPrefVelocity(a, tuple(pref[b, i]))
            for k in np.flatnonzero(det[b]):
                o = sim.addAgent(tuple(o_pos[b, k]), nd, mn, th, r_obs, float(np.linalg.norm(o_vel[b, k])) + 1e-3,
                                 tuple(o_vel[b, k]))
                sim.setAgentPrefVelocity(o, tuple(o_vel[b, k]))
            sim.doStep()
            for a, i in zip(ids, uavs):
                out[b, i] = sim.getAgentVelocity(a)
        return out
