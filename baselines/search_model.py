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

from uav_formation_env.dynamics import RolloutPlan, RolloutState, search_rollouts, search_trajectories, velocity

#: Far-away coordinate for slots that take no part in a distance [m].
_FAR = 1e12


def gather(a, slot):
    """``a[p, slot[p, j]]`` for a (P, N, ...) array and (P, n) slot indices: (P, n, ...)."""
    return a[np.arange(len(slot))[:, None], slot]        # an index, not take_along_axis: a third of the time


def nearest(sep):
    """(..., M) distance to the nearest obstacle of per-obstacle separations ``sep`` (..., M, K) [m] (inf: none)."""
    return sep.min(-1, initial=np.inf)


def clears(sep, req):
    """(..., M) bool: ``sep`` (..., M, K) at or beyond its threshold ``req`` (:meth:`ForwardModel.requirement`)
    for every obstacle."""
    return (sep >= req).all(-1)


def watched(state, d_rg):
    """Shared detection (Eq. 2) and the envs the search and the shield fly forward.

    Returns:
        (det, watch): det (B, K), the obstacles some alive UAV of the env has within ``d_rg``; watch (B,), the
        envs with a detected obstacle or more than one UAV alive (a formation is watched in open sky too: split
        members rejoining, or followers whose slots swing round a new leader's heading, can cross on the nominal
        guidance far from any obstacle, docs/montecarlo.md).
    """
    alive = state.alive
    d = np.linalg.norm(state.obs_pos[:, None] - state.uav_pos[:, :, None], axis=-1)                   # (B,N,K)
    det = (state.obs_mask[:, None, :] & alive[:, :, None] & (d < d_rg)).any(1)
    return det, det.any(-1) | (alive.sum(-1) > 1)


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


def forward_model(state, rows, det, psi_nom, gam_nom, env_config, config, obs_std=None):
    """The forward model of envs ``rows`` (P,): their alive UAV slots and detected obstacles, compacted.

    Args:
        state: the WorldState of all B envs; det: (P, K) detected obstacles of the envs ``rows``;
        psi_nom, gam_nom: (P, N) nominal angles [rad] of those envs; env_config: the EnvConfig;
        config: the SearchConfig (plan step, horizon, noise margin).
        obs_std: None, or (B, K) the std of each obstacle slot's seen position [m] (``BatchedEnv.
            obstacle_position_std``): the requirements grow by ``config.noise_margin`` of it.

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
    std = None if obs_std is None or config.noise_margin == 0 else np.take_along_axis(obs_std[rows], order, 1)
    return ForwardModel(s, env_config, obs_pos, obs_vel, valid, horizon, config, std), slot


#: WorldState fields with a UAV axis (compacted to the alive slots for the search).
_UAV_FIELDS = ("uav_pos", "uav_psi", "uav_gamma", "uav_speed", "psi_rate", "gamma_rate", "slots", "uav_goal",
               "alive")


class ForwardModel:
    """The coarse forward model of P envs: compacted state, detected obstacles, horizons (P,).

    The roll-outs are one compiled pass per env (``dynamics.search_rollouts``, next to the
    coarse step and the scalar functions it calls): no NumPy call per forward step.
    """

    def __init__(self, s, config, obs_pos, obs_vel, valid, horizon, search_config, obs_std=None):
        self.s, self.config, self.search, self.obs_std = s, config, search_config, obs_std
        self.obs_pos, self.obs_vel, self.valid, self.horizon = obs_pos, obs_vel, valid, horizon
        self.alive = s.alive
        self.dt = search_config.plan_dt

    def obstacle_distances(self):
        """(P, N, K) distance of every UAV to every detected obstacle now [m] (inf: a slot not detected)."""
        d = np.linalg.norm(self.obs_pos[:, None] - self.s.uav_pos[:, :, None], axis=-1)
        return np.where(self.valid[:, None, :], d, np.inf)

    def requirement(self, r):
        """(P, N, M, K) thresholds per obstacle of separations ``r`` [m] ((M,) or (P, N, M)): ``r`` from each
        detected obstacle, or, from one nearer already, never nearer than now. A requirement per obstacle,
        not per UAV: a UAV near one obstacle (a failed UAV beside it, say) may not close on another to that
        distance. Under sensing noise (``obs_std``) ``r`` grows by ``noise_margin`` stds of each obstacle's seen
        position (a margin against its error). Read with :func:`clears`."""
        r = np.asarray(r, float)[..., None]
        if self.obs_std is not None:
            r = r + self.search.noise_margin * self.obs_std[:, None, None, :]
        return np.minimum(r, self.obstacle_distances()[:, :, None, :])

    def take(self, sub):
        return ForwardModel(self.s.take(sub), self.config, self.obs_pos[sub], self.obs_vel[sub], self.valid[sub],
                            self.horizon[sub], self.search, None if self.obs_std is None else self.obs_std[sub])

    def _arrays(self, tpsi, tgam, hold):
        """(RolloutState, RolloutPlan) of candidates (P, N, M) from this model (dynamics.search_rollouts).

        A candidate holds (tpsi, tgam) for ``hold`` seconds, then flies the nominal guidance
        (``guidance.nominal_angles`` without its freeze: a UAV leaves at goal_radius), the leader
        (slot 0, the first alive) to its goal, a follower to its slot ``lookahead`` ahead of the
        leader on the same candidate (spec 5.12). A step is ``dynamics.coarse_step``'s: the core's
        Eq. (4) at tau = plan_dt and an Eq. (3) step along the mid-step angles.
        """
        dyn, s, e = self.config.dynamics, self.s, self.config
        f64 = lambda a: np.ascontiguousarray(a, dtype=float)
        # slot offsets from the leader; forward_model compacts the alive UAVs first, so slot 0 leads
        state = RolloutState(f64(s.uav_pos), f64(s.uav_psi), f64(s.uav_gamma), f64(s.uav_speed), f64(s.uav_goal),
                             f64(s.slots - s.slots[:, :1]), np.ascontiguousarray(self.alive, dtype=bool),
                             f64(np.where(self.valid[..., None], self.obs_pos, _FAR)), f64(self.obs_vel))
        last = np.ceil(self.horizon / self.dt - 1e-9).astype(np.int64)
        params = (float(self.dt), float(dyn.r_lim), float(dyn.q_lim), float(dyn.gamma_max),
                  float(e.episode.goal_radius ** 2), float(e.formation.lookahead), _FAR)
        plan = RolloutPlan(f64(tpsi), f64(tgam), f64(hold), f64(self.horizon + 1e-9), last, params)
        return state, plan

    def _rollouts(self, tpsi, tgam, hold, choice=None, req=None, twin=None):
        return search_rollouts(*self._arrays(tpsi, tgam, hold), choice, req, twin=twin)

    def trajectories(self, tpsi, tgam, hold):
        """The paths of candidates (P, N, M): positions (P, S, N, M, 3) [m] and still-flying masks (P, S, N, M)
        after each forward step k = 1..S (an env's steps past its horizon: nan, False)."""
        pos, here = search_trajectories(*self._arrays(tpsi, tgam, hold))
        return pos.transpose(0, 1, 3, 2, 4), here.transpose(0, 1, 3, 2)

    def fly(self, tpsi, tgam, hold, twin=None):
        """Fly every (UAV, candidate) (P, N, M) forward (``twin``: see ``dynamics.search_rollouts``; it saves
        work, the figures are the same).

        Returns:
            sep: (P, N, M, K) minimum distance to each detected obstacle over (0, horizon] [m] (:func:`nearest`,
            :func:`clears`);
            fr: (P, N, M) minimum distance to any other UAV flying the same candidate [m];
            d_goal: (P, N, M) distance to the own goal at the end of the horizon, 0 once arrived [m].
        """
        sep2, fr2, d_goal = self._rollouts(tpsi, tgam, hold, twin=twin)
        return np.sqrt(sep2), np.sqrt(fr2), d_goal

    def fly_until(self, tpsi, tgam, hold, req, twin=None):
        """:meth:`fly` for a caller that reads a UAV's figures of a candidate only while ``clears(sep, req)``.

        Args:
            req: (P, N, M, K) separations per obstacle [m] (:meth:`requirement`): a UAV whose distance to some
                obstacle falls below its req is flown no further.

        Returns:
            (sep, fr, d_goal, exact): as :meth:`fly` where ``exact`` (P, N, M) is true; elsewhere sep holds the
            minima so far (one below its req) and d_goal is unknown. ``fr`` of a candidate is :meth:`fly`'s where every
            alive UAV is ``exact`` (``dynamics.search_rollouts`` with ``req``).
        """
        sep2, fr2, d_goal, exact = self._rollouts(tpsi, tgam, hold, req=np.ascontiguousarray(req, dtype=float),
                                                  twin=twin)
        return np.sqrt(sep2), np.sqrt(fr2), d_goal, exact

    def fly_against(self, tpsi, tgam, hold, choice, need=None):
        """Every (UAV, candidate) against the other UAVs on their chosen candidates (P, N).

        ``need``: (P, N) bool, the UAVs whose fr_other is wanted (default all); the others' stay inf.

        Returns:
            fr_other: (P, N, M) minimum distance to any other UAV on its chosen path [m];
            pair: (P, N, N) minimum distance between the chosen paths of each pair [m].
        """
        fr2, pair2 = search_rollouts(*self._arrays(tpsi, tgam, hold), choice, need=need)
        return np.sqrt(fr2), np.sqrt(pair2)
