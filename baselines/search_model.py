"""The coarse forward model of the manoeuvre search (and of the shield's checks): P envs flown ahead.

The model is the core's (Eq. 3-4 under the rate and flight-path limits) on a coarse step: each
step turns toward the target by at most ``r_lim dt`` (the rate-saturated first-order loop without
its 0.5 s tail, so a coarse step cannot overshoot) and moves along the mid-step direction; a UAV
within goal_radius of its goal has arrived and leaves. A held target is the Eq. (4) setpoint
itself, so at the suites' 0.5 s decision interval (= tau) the env realises exactly the modelled
turn. After its hold a candidate flies the nominal guidance (spec 5.12). Single precision, plain
ufuncs; why it does not call ``dynamics`` and ``formation`` is in docs/layout.md.

:func:`forward_model` compacts the envs being planned to their alive UAV slots and detected
obstacles; :class:`ForwardModel` flies candidates (P, N, M) against the obstacles
(:meth:`ForwardModel.fly`) and against the other UAVs' chosen paths (:meth:`ForwardModel.fly_against`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

#: Far-away coordinate for slots that take no part in a distance [m].
_FAR = 1e12


def gather(a, slot):
    """``a[p, slot[p, j]]`` for a (P, N, ...) array and (P, n) slot indices: (P, n, ...)."""
    return np.take_along_axis(a, slot.reshape(slot.shape + (1,) * (a.ndim - 2)), axis=1)


def _horizon(s, obs_pos, obs_vel, valid, psi_nom, gam_nom, c):
    """(P,) horizon: the latest closest approach of a detected obstacle to a UAV flying its
    nominal guidance in a straight line, plus the pad [s] (``c``: the SearchConfig). It rests on
    the nominal course, not the current one, so a manoeuvre in progress does not move it."""
    cg = np.cos(gam_nom)
    vel = s.uav_speed[..., None] * np.stack([cg * np.cos(psi_nom), cg * np.sin(psi_nom), np.sin(gam_nom)], -1)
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

        A candidate holds (tpsi, tgam) for ``hold`` seconds, then flies the nominal guidance:
        the leader (first alive slot) to its goal, a follower to its slot ``lookahead`` ahead of
        the leader on the same candidate (spec 5.12). Single precision: positions to a few mm.
        Written with plain ufuncs: at these array sizes numpy's Python-level wrappers would cost
        as much as the arithmetic.
        """
        dyn, dt, s, e = self.config.dynamics, self.dt, self.s, self.config
        f32 = lambda a: np.asarray(a, np.float32)
        mini, maxi = np.minimum, np.maximum
        g_r2 = np.float32(e.episode.goal_radius ** 2)
        p, n, m = tpsi.shape
        rep = lambda a: np.repeat(f32(a)[:, :, None], m, axis=2)
        x, y, z = (rep(s.uav_pos[..., i]) for i in range(3))
        psi, gam = rep(s.uav_psi), rep(s.uav_gamma)
        tpsi, tgam, hold = f32(tpsi), f32(tgam), f32(hold)
        step = f32(s.uav_speed * dt)[..., None]
        gx, gy, gz = (f32(s.uav_goal[..., i])[..., None] for i in range(3))
        lead = np.argmax(s.alive, axis=1)
        rows = np.arange(p)
        off = f32(s.slots - s.slots[rows, lead][:, None])                       # slots from the leader
        look = np.float32(e.formation.lookahead)
        fwd, left, up = off[..., 0][..., None] + look, off[..., 1][..., None], off[..., 2][..., None]
        follower = (np.arange(n)[None] != lead[:, None])[..., None]
        here = np.broadcast_to(self.alive[..., None], tpsi.shape).copy()       # alive and not arrived
        r_max, q_max, g_max = (np.float32(v) for v in (dyn.r_lim * dt, dyn.q_lim * dt, dyn.gamma_max))
        two_pi, half = np.float32(2 * np.pi), np.float32(0.5)
        horizon = self.horizon[:, None, None] + 1e-9
        for k in range(1, int(np.ceil(self.horizon.max() / dt - 1e-9)) + 1):
            # where the nominal guidance aims: the goal (leader), the slot's lookahead point (followers)
            ex, ey, ez = gx - x, gy - y, gz - z
            dh = np.hypot(ex, ey)
            if n > 1:
                xl, yl, zl, pl = x[rows, lead][:, None], y[rows, lead][:, None], z[rows, lead][:, None], \
                    psi[rows, lead][:, None]                                          # (P,1,M)
                cl, sl = np.cos(pl), np.sin(pl)
                ex = np.where(follower, xl + cl * fwd - sl * left - x, ex)
                ey = np.where(follower, yl + sl * fwd + cl * left - y, ey)
                ez = np.where(follower, zl + up - z, ez)
                dh = np.where(follower, look, dh)
            held = (k - 1) * dt < hold
            t_psi = np.where(held, tpsi, np.arctan2(ey, ex))
            t_gam = np.where(held, tgam, mini(maxi(np.arctan2(ez, dh), -g_max), g_max))
            err = t_psi - psi
            err -= two_pi * np.rint(err / two_pi)                           # wrapped heading error
            dpsi = mini(maxi(err, -r_max), r_max)
            new_gam = mini(maxi(gam + mini(maxi(t_gam - gam, -q_max), q_max), -g_max), g_max)
            mp, mg = psi + half * dpsi, half * (gam + new_gam)
            sh = step * here
            h = sh * np.cos(mg)
            x, y, z = x + h * np.cos(mp), y + h * np.sin(mp), z + sh * np.sin(mg)
            psi, gam = psi + dpsi, new_gam
            here &= (gx - x) ** 2 + (gy - y) ** 2 + (gz - z) ** 2 >= g_r2
            yield k, k * dt <= horizon, (x, y, z), here

    def fly(self, tpsi, tgam, hold):
        """Fly every (UAV, candidate) (P, N, M) forward.

        Returns:
            sep: (P, N, M) minimum distance to the detected obstacles over (0, horizon] [m];
            fr: (P, N, M) minimum distance to any other UAV flying the same candidate [m];
            d_goal: (P, N, M) distance to the own goal at the end of the horizon, 0 once arrived [m].
        """
        p, n, m = tpsi.shape
        sep2 = np.full((p, n, m), np.inf, np.float32)
        fr2 = np.full((p, n, m), np.inf, np.float32)
        d_goal = np.zeros((p, n, m), np.float32)
        last = np.ceil(self.horizon / self.dt - 1e-9).astype(int)[:, None, None]
        diag = np.eye(n, dtype=bool)[:, None, :, None]                                  # (Nj,1,Ni,1)
        o = np.where(self.valid[..., None], self.obs_pos, _FAR).astype(np.float32).transpose(1, 0, 2)  # (K,P,3)
        ov = self.obs_vel.astype(np.float32).transpose(1, 0, 2)
        o0 = [o[..., i][:, :, None, None] for i in range(3)]                             # (K,P,1,1)
        v0 = [ov[..., i][:, :, None, None] for i in range(3)]
        g = [self.s.uav_goal[..., i][..., None].astype(np.float32) for i in range(3)]
        for k, within, (x, y, z), here in self._steps(tpsi, tgam, hold):
            live = within & here
            if self.obs_pos.shape[1]:
                t = np.float32(k * self.dt)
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
        return np.sqrt(sep2).astype(float), np.sqrt(fr2).astype(float), d_goal.astype(float)

    def fly_against(self, tpsi, tgam, hold, choice):
        """Every (UAV, candidate) against the other UAVs on their chosen candidates (P, N).

        Returns:
            fr_other: (P, N, M) minimum distance to any other UAV on its chosen path [m];
            pair: (P, N, N) minimum distance between the chosen paths of each pair [m].
        """
        p, n, m = tpsi.shape
        fr2 = np.full((p, n, m), np.inf, np.float32)
        pair2 = np.full((p, n, n), np.inf, np.float32)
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
        return np.sqrt(fr2).astype(float), np.sqrt(pair2).astype(float)
