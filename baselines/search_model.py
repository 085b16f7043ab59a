"""The coarse forward model of the manoeuvre search (and of the shield's checks): P envs flown ahead.

The model is the core's equations on a coarse step of plan_dt: Eq. (4) under the rate and
flight-path limits at tau = plan_dt (``dynamics.heading_rate``, ``flight_path_rate``: each step
turns toward the target by at most ``r_lim dt``, the rate-saturated first-order loop without its
0.5 s tail, so a coarse step cannot overshoot), an Eq. (3) ``dynamics.velocity`` step along the
mid-step angles, and a UAV within goal_radius of its goal has arrived and leaves. A held target
is the Eq. (4) setpoint itself, so at the suites' 0.5 s decision interval (= tau) the env
realises exactly the modelled turn. After its hold a candidate flies the nominal guidance
(``guidance.nominal_angles``, spec 5.12). Float64, as the core.

:func:`forward_model` compacts the envs being planned to their alive UAV slots and detected
obstacles; :class:`ForwardModel` flies candidates (P, N, M) against the obstacles
(:meth:`ForwardModel.fly`) and against the other UAVs' chosen paths (:meth:`ForwardModel.fly_against`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from uav_formation_env.dynamics import coarse_step, velocity
from uav_formation_env.guidance import nominal_angles

#: Far-away coordinate for slots that take no part in a distance [m].
_FAR = 1e12


def gather(a, slot):
    """``a[p, slot[p, j]]`` for a (P, N, ...) array and (P, n) slot indices: (P, n, ...)."""
    return np.take_along_axis(a, slot.reshape(slot.shape + (1,) * (a.ndim - 2)), axis=1)


def _horizon(s, obs_pos, obs_vel, valid, psi_nom, gam_nom, c):
    """(P,) horizon: the latest closest approach of a detected obstacle to a UAV flying its
    nominal guidance in a straight line, plus the pad [s] (``c``: the SearchConfig). It rests on
    the nominal course, not the current one, so a manoeuvre in progress does not move it."""
    vel = velocity(s.uav_speed, psi_nom, gam_nom)                             # (P,N,3), Eq. 3
    r = obs_pos[:, None] - s.uav_pos[:, :, None]                            # (P,N,K,3)
    w = obs_vel[:, None] - vel[:, :, None]
    t = np.sum(-r * w, -1) / np.maximum(np.sum(w * w, -1), 1e-9)
    t = np.where(valid[:, None, :] & s.alive[..., None], np.clip(t, 0.0, None), 0.0)
    return np.clip(t.max(axis=(1, 2), initial=0.0) + c.horizon_pad, c.horizon_min, c.horizon_max)


def forward_model(state, rows, det, psi_nom, gam_nom, env_config, config):
    """The forward model of envs ``rows`` (P,): their alive UAV slots and detected obstacles, compacted.

    Args:
        state: the WorldState of all B envs; det: (P, K) detected obstacles of the envs ``rows``;
        psi_nom, gam_nom: (P, N) nominal angles [rad] of those envs; env_config: the EnvConfig;
        config: the SearchConfig (plan step, horizon).

    Returns:
        (model, slot): a :class:`ForwardModel` over the compacted state and ``slot`` (P, n), the UAV
        slot of every compacted column (the alive ones first, in order; gather per-UAV arrays
        with it, ``gather``).
    """
    s = state.take(rows)
    n_alive = int(s.alive.sum(-1).max())
    slot = np.argsort(~s.alive, axis=1, kind="stable")[:, :n_alive]                  # (P,n)
    s = dataclasses.replace(s, **{f: gather(getattr(s, f), slot) for f in _UAV_FIELDS}, history=(),
                            validate=False)
    psi_nom, gam_nom = gather(psi_nom, slot), gather(gam_nom, slot)
    kd = int(det.sum(-1).max())                      # the detected obstacles only, compacted
    order = np.argsort(~det, axis=1, kind="stable")[:, :kd]
    obs_pos = np.take_along_axis(s.obs_pos, order[..., None], 1)
    obs_vel = np.take_along_axis(s.obs_vel, order[..., None], 1)
    valid = np.take_along_axis(det, order, 1)
    horizon = _horizon(s, obs_pos, obs_vel, valid, psi_nom, gam_nom, config)
    return ForwardModel(s, env_config, obs_pos, obs_vel, valid, horizon, config), slot


#: WorldState fields with a UAV axis (compacted to the alive slots for the search).
_UAV_FIELDS = ("uav_pos", "uav_psi", "uav_gamma", "uav_speed", "psi_rate", "gamma_rate", "slots", "uav_goal",
               "alive")


class ForwardModel:
    """The coarse forward model of P envs: compacted state, detected obstacles, horizons (P,).

    Positions are kept per component, and the minima over obstacles and over other UAVs run
    over a leading axis (elementwise minima of whole blocks, not reductions of a tiny axis).
    """

    def __init__(self, s, config, obs_pos, obs_vel, valid, horizon, search_config):
        self.s, self.config, self.search = s, config, search_config
        self.obs_pos, self.obs_vel, self.valid, self.horizon = obs_pos, obs_vel, valid, horizon
        self.alive = s.alive
        self.dt = search_config.plan_dt

    def obstacle_distance(self):
        """(P, N) distance of every UAV to its nearest detected obstacle now [m] (inf: none)."""
        d = np.linalg.norm(self.obs_pos[:, None] - self.s.uav_pos[:, :, None], axis=-1)
        return np.where(self.valid[:, None, :], d, np.inf).min(-1, initial=np.inf)

    def take(self, sub):
        return ForwardModel(self.s.take(sub), self.config, self.obs_pos[sub], self.obs_vel[sub], self.valid[sub],
                      self.horizon[sub], self.search)

    def _steps(self, tpsi, tgam, hold):
        """Yield (k, within (P,1,1), (x, y, z) (P,N,M) each, here (P,N,M)) per forward step.

        A candidate holds (tpsi, tgam) for ``hold`` seconds, then flies the nominal guidance
        (``guidance.nominal_angles`` without its freeze: a UAV leaves at goal_radius), the leader
        (slot 0, the first alive) to its goal, a follower to its slot ``lookahead`` ahead of the
        leader on the same candidate (spec 5.12). A step is ``dynamics.coarse_step``: the core's
        Eq. (4) at tau = plan_dt and an Eq. (3) step along the mid-step angles.
        The step runs on (P, M, N) arrays, the guidance's layout (UAV axis last, contiguous).
        """
        dyn, dt, s, e = self.config.dynamics, self.dt, self.s, self.config
        g_r2, g_max = e.episode.goal_radius ** 2, dyn.gamma_max
        limits = (dyn.r_lim, dyn.q_lim, g_max)
        p, n, m = tpsi.shape
        tpsi, tgam, hold = (np.ascontiguousarray(a.transpose(0, 2, 1)) for a in (tpsi, tgam, hold))   # (P,M,N)
        rep = lambda a: np.repeat(a[:, None], m, axis=1)
        pos, psi, gam = rep(s.uav_pos), rep(s.uav_psi), rep(s.uav_gamma)                       # (P,M,N,...)
        speed, goal = s.uav_speed[:, None], s.uav_goal[:, None]
        # slot offsets from the leader; forward_model compacts the alive UAVs first, so slot 0 leads
        offsets = (s.slots - s.slots[:, :1])[:, None]
        here = np.broadcast_to(self.alive[:, None], tpsi.shape).copy()         # alive and not arrived
        horizon = self.horizon[:, None, None] + 1e-9
        released = hold.min(axis=(0, 2))                    # (M,) when a candidate's first UAV is released [s]
        for k in range(1, int(np.ceil(self.horizon.max() / dt - 1e-9)) + 1):
            held = (k - 1) * dt < hold
            t_psi, t_gam = tpsi, tgam
            # the guidance on the candidates up to the last one released by now (views, no gathers: the
            # search orders its candidates by hold), not on all: its trigonometry is a third of the step
            free = np.flatnonzero(released <= (k - 1) * dt)
            c = int(free[-1]) + 1 if free.size else 0
            if c:
                psi_hat, gam_hat = nominal_angles(pos[:, :c], psi[:, :c], gam[:, :c], goal, offsets, 0, g_max,
                                                  e.formation.lookahead, 0.0)
                t_psi, t_gam = tpsi.copy(), tgam.copy()
                t_psi[:, :c] = np.where(held[:, :c], tpsi[:, :c], psi_hat)
                t_gam[:, :c] = np.where(held[:, :c], tgam[:, :c], gam_hat)
            coarse_step(pos, psi, gam, speed, (t_psi, t_gam), here, dt, limits)
            d = goal - pos
            here &= d[..., 0] ** 2 + d[..., 1] ** 2 + d[..., 2] ** 2 >= g_r2
            x, y, z = (np.ascontiguousarray(pos[..., i].transpose(0, 2, 1)) for i in range(3))
            yield k, k * dt <= horizon, (x, y, z), here.transpose(0, 2, 1)

    def fly(self, tpsi, tgam, hold):
        """Fly every (UAV, candidate) (P, N, M) forward.

        Returns:
            sep: (P, N, M) minimum distance to the detected obstacles over (0, horizon] [m];
            fr: (P, N, M) minimum distance to any other UAV flying the same candidate [m];
            d_goal: (P, N, M) distance to the own goal at the end of the horizon, 0 once arrived [m].
        """
        p, n, m = tpsi.shape
        sep2 = np.full((p, n, m), np.inf)
        fr2 = np.full((p, n, m), np.inf)
        d_goal = np.zeros((p, n, m))
        last = np.ceil(self.horizon / self.dt - 1e-9).astype(int)[:, None, None]
        diag = np.eye(n, dtype=bool)[:, None, :, None]                                  # (Nj,1,Ni,1)
        o = np.where(self.valid[..., None], self.obs_pos, _FAR).transpose(1, 0, 2)  # (K,P,3)
        ov = self.obs_vel.transpose(1, 0, 2)
        o0 = [o[..., i][:, :, None, None] for i in range(3)]                             # (K,P,1,1)
        v0 = [ov[..., i][:, :, None, None] for i in range(3)]
        g = [self.s.uav_goal[..., i][..., None] for i in range(3)]
        for k, within, (x, y, z), here in self._steps(tpsi, tgam, hold):
            live = within & here
            if self.obs_pos.shape[1]:
                t = k * self.dt
                d2 = ((o0[0] + v0[0] * t - x) ** 2 + (o0[1] + v0[1] * t - y) ** 2
                      + (o0[2] + v0[2] * t - z) ** 2).min(0)
                sep2 = np.where(live, np.minimum(sep2, d2), sep2)
            if n > 1:   # UAV j on the same candidate; j = i, or j gone, is far
                xj, yj, zj = (np.where(here, a, _FAR).transpose(1, 0, 2)[:, :, None, :] for a in (x, y, z))
                du2 = np.where(diag, np.inf, (xj - x) ** 2 + (yj - y) ** 2 + (zj - z) ** 2).min(0)
                fr2 = np.where(live, np.minimum(fr2, du2), fr2)
            if (k == last).any():
                dist = np.sqrt((g[0] - x) ** 2 + (g[1] - y) ** 2 + (g[2] - z) ** 2)
                d_goal = np.where(k == last, np.where(here, dist, 0), d_goal)
        return np.sqrt(sep2), np.sqrt(fr2), d_goal

    def fly_against(self, tpsi, tgam, hold, choice):
        """Every (UAV, candidate) against the other UAVs on their chosen candidates (P, N).

        Returns:
            fr_other: (P, N, M) minimum distance to any other UAV on its chosen path [m];
            pair: (P, N, N) minimum distance between the chosen paths of each pair [m].
        """
        p, n, m = tpsi.shape
        fr2 = np.full((p, n, m), np.inf)
        pair2 = np.full((p, n, n), np.inf)
        diag = np.eye(n, dtype=bool)
        pi, ni = np.arange(p)[:, None], np.arange(n)[None]
        for _, within, (x, y, z), here in self._steps(tpsi, tgam, hold):
            h_c = here[pi, ni, choice]                                                   # (P,N)
            c = [np.where(h_c, a[pi, ni, choice], _FAR) for a in (x, y, z)]             # chosen paths (P,N)
            cj = [a.T[:, :, None, None] for a in c]                                      # (Nj,P,1,1)
            d2 = (cj[0] - x) ** 2 + (cj[1] - y) ** 2 + (cj[2] - z) ** 2                   # (Nj,P,Ni,M)
            d2 = np.where(diag[:, None, :, None], np.inf, d2).min(0)
            fr2 = np.where(within & here, np.minimum(fr2, d2), fr2)
            dc2 = (c[0][:, :, None] - c[0][:, None]) ** 2 + (c[1][:, :, None] - c[1][:, None]) ** 2 \
                + (c[2][:, :, None] - c[2][:, None]) ** 2
            pair2 = np.where(within & ~diag, np.minimum(pair2, dc2), pair2)
        return np.sqrt(fr2), np.sqrt(pair2)
