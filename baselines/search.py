"""Search over rate-limited manoeuvres: the reachability test (spec.md section 9) used as a policy.

At a decision, for every watched env (a detected obstacle, shared detection Eq. 2, or more than one UAV: below),
every UAV flies candidate manoeuvres forward against the constant-velocity obstacles and the other UAVs. A
candidate is a target of :func:`~uav_formation_env.reachability.manoeuvres` (a heading in 10 deg steps all round,
relative to the formation leader's goal direction, or a climb / dive to +-gamma_max, +-gamma_max / 2),
reached at the rate limits and held for one of ``hold_s`` seconds, then the nominal guidance
(the leader to its goal, the followers to their slots, spec 5.12); or the nominal guidance
alone; or the current plan. The choice, per env:

1. **Formation manoeuvre**: every UAV on the same candidate (the formation pass; for a heading, one absolute
   heading: the formation turns together). The cheapest that keeps every UAV beyond
   ``d_C (1 + sep_margin)`` from each obstacle (or, from one nearer already, never nearer to it than
   now) and every pair beyond ``friendly_margin x friendly_radius`` over the horizon.
2. **Split**: each UAV its own cheapest safe candidate (its largest separation if none is safe). The
   leader's is read from the formation pass (it follows no one); the followers' candidates are flown
   again behind the leader's chosen path (after its hold a follower tracks its slot around the leader,
   so a follower's candidate judged behind a leader on that same candidate is not the path it flies).
   A forward pass of the chosen paths checks them against each other, and in every pair that
   would come within the friendly margin, the UAV of lower priority (higher index) re-chooses
   with the other UAVs' chosen paths as moving obstacles (where no candidate is safe from both,
   the one with the largest worst margin above the loss lines, d_C and friendly_radius, each in
   units of its safety margin). Where that best effort comes within friendly_radius of its partner (a
   loss of separation), the partner moves too: a follower partner takes, with it, the cheapest pair of
   their candidates that keeps both safe; behind a leader partner the split is flown again behind the
   leader's other safe candidates, and the cheapest clean split is taken (``lead_alternatives``).
   Weighed when no formation manoeuvre is safe, or when the formation
   pass's own choices are cheaper than the best one by more than ``split_cost``; taken when it is still
   cheaper by ``split_cost`` and no re-choice gave up a UAV's obstacle margin, or when no formation
   manoeuvre is safe, unless a re-choice gave up a UAV's obstacle margin and some formation manoeuvre keeps a
   larger worst margin above the loss lines over the formation (that one is flown instead).

Cost: the mean distance of the UAVs to their goals at the end of the horizon [m] (0 once
arrived: a detour costs what it delays the arrival), plus ``switch_cost`` per UAV that changes
its committed side (left / right / up / down), minus ``keep_bonus`` for the current plan, so the
choice does not chatter and a re-plan does not keep restarting a hold.

Work is spent only where it is needed. A lone UAV with no detected obstacle flies the nominal guidance
(the :class:`~baselines.simple.GoalPolicy` commands) with no search. An env with a detected obstacle or
more than one UAV is watched: every ``replan_s`` (and at once on a new detection) a two-candidate pass
checks the nominal guidance and the current plan: the nominal guidance is flown if it is safe, the
current plan is kept if it is safe and younger than ``refresh_s``, and only otherwise is the full set
searched. A formation is watched in open sky too, for its friendly test: split members rejoining their
slots, or followers whose slots swing round with a new leader's heading, can cross on the nominal
guidance far from any obstacle (docs/montecarlo.md: 45 of 48 sampled friendly losses before).

The candidates are flown by the coarse forward model of :mod:`baselines.search_model`, one compiled
pass per env (``dynamics.search_rollouts``: the loops over time steps, candidates, UAVs and obstacles
are inside it); the choice is NumPy over (envs, UAVs, candidates). A UAV's roll-out of a candidate stops
once it comes nearer the obstacles than the candidate allows (``ForwardModel.fly_until``: its figures
are then not read, and where a fallback would read them every candidate is flown in full), a manoeuvre
held for less than the longest hold is not flown over the steps it shares with the same manoeuvre held
longest (its twin, :func:`_twins`; it takes the twin's state after them), and the re-choice flies every
candidate only for the UAVs that re-choose: the same choices, bit for bit, as flying everything.
The search covers only the envs being re-planned, their detected obstacles and the UAV slots alive in them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from uav_formation_env.config import check_nonnegative, check_positive, is_real
from uav_formation_env.geometry import wrap_angle
from uav_formation_env.guidance import NominalGains, eq23_setpoints
from uav_formation_env.reachability import manoeuvres

from .expert import nominal_guidance
from .policy import SetpointPolicy, config_or_default
from .search_model import clears, forward_model, gather, nearest, watched

#: Plan modes per env.
NOMINAL, FORMATION, SPLIT = 0, 1, 2
#: Candidate indices before the manoeuvre set: the nominal guidance, the current plan.
C_NOM, C_PREV = 0, 1
#: |heading deviation| below which a candidate counts as on course (no side) [rad].
_ON_COURSE = np.radians(5.0)


@dataclass(frozen=True)
class SearchConfig(NominalGains):
    """Parameters of :class:`SearchPolicy`.

    The defaults of the margins, holds and split cost were chosen by comparing a few variants on
    every fifth entry of ``encounters_v0`` (success 43 % -> 59 % there); ``refresh_s`` (8 s before)
    on the validation sets of ``benchmarks/validation.py`` (seeds 777 and 778: the same losses, 16 %
    less time; coarser headings or fewer holds lost more, docs/performance.md). The published
    suites played no part in the choice.

    Attributes:
        sep_margin: a candidate is safe when it keeps the obstacles beyond d_C (1 + sep_margin),
        friendly_margin: ... and every other UAV beyond friendly_margin x friendly_radius.
        keep_margin: the current plan stays safe while it keeps the obstacles beyond
            d_C (1 + keep_margin) (hysteresis: a plan is not dropped for a prediction that moved
            by a few metres).
        hold_s: how long a manoeuvre's target is held before the nominal guidance takes over [s]
            (``math.inf``: to the end of the horizon); rounded up to whole ``plan_dt`` steps, the
            forward model's time grid, so a fresh plan is flown as it was modelled.
        plan_dt: step of the forward simulation [s].
        horizon_min, horizon_max: the horizon is the latest closest approach of a detected
            obstacle to the UAVs' straight nominal course plus ``horizon_pad``, clipped to this
            range [s].
        horizon_pad: [s].
        replan_s: the nominal guidance and the current plan are checked this often [s].
        refresh_s: a plan that is still safe is searched again after this long [s].
        switch_cost: cost of a UAV changing its committed side [m of goal distance].
        keep_bonus: cost advantage of the current plan over a new one [m].
        split_cost: a split must be cheaper than the best formation manoeuvre by this much [m].
        heading_step_deg: heading step of the manoeuvre set [deg].
        lead_alternatives: where a split's follower is left with no candidate safe from both the obstacles
            and the others' paths, its best effort within friendly_radius of one (the leader, say, whom the split
            pass pins), the split is flown again behind this many of the leader's other cheapest safe candidates
            (0: never).
        noise_margin: under sensing noise every obstacle requirement grows by this many standard deviations of
            the obstacle's seen position (``BatchedEnv.obstacle_position_std``: the tracker's, or the raw noise's;
            nothing changes without noise). The UAV's own seen position is about as uncertain, so the seen
            distance's error is about sqrt(2) times that std: 2 stds are about 1.4 of the distance's; the
            velocity's error over the horizon is not counted. Chosen on validation draws (docs/sweeps.md).
        (and NominalGains' k_psi, k_gamma, freeze_radius: the nominal guidance's gains and freeze radius)
            (as the expert's).
    """

    sep_margin: float = 0.05
    keep_margin: float = 0.03
    friendly_margin: float = 2.0
    hold_s: tuple = (10.0, 20.0, 40.0, math.inf)
    plan_dt: float = 3.0
    horizon_min: float = 60.0
    horizon_max: float = 120.0
    horizon_pad: float = 30.0
    replan_s: float = 1.0
    refresh_s: float = 16.0
    switch_cost: float = 500.0
    keep_bonus: float = 500.0
    split_cost: float = 500.0
    heading_step_deg: float = 10.0
    lead_alternatives: int = 16
    noise_margin: float = 2.0

    def __post_init__(self):
        super().__post_init__()
        check_nonnegative(self, "sep_margin", "switch_cost", "keep_bonus", "split_cost", "horizon_pad", "noise_margin")
        if not (is_real(self.keep_margin) and 0 <= self.keep_margin <= self.sep_margin):
            raise ValueError(f"SearchConfig.keep_margin must be in [0, sep_margin = {self.sep_margin}], "
                             f"got {self.keep_margin!r}")
        check_positive(self, "plan_dt", "horizon_min", "replan_s", "refresh_s")
        la = self.lead_alternatives
        if not (isinstance(la, (int, np.integer)) and not isinstance(la, bool) and 0 <= la <= 1000):
            raise ValueError(f"SearchConfig.lead_alternatives must be an integer in [0, 1000], got {la!r}")
        if not (is_real(self.friendly_margin) and self.friendly_margin >= 1.0):
            raise ValueError(f"SearchConfig.friendly_margin must be a number >= 1, got {self.friendly_margin!r}")
        if not (is_real(self.horizon_max) and self.horizon_min <= self.horizon_max <= 3600.0):
            raise ValueError(f"SearchConfig.horizon_max must be in [horizon_min = {self.horizon_min}, 3600] s, "
                             f"got {self.horizon_max!r}")
        if not (is_real(self.heading_step_deg) and 1.0 <= self.heading_step_deg <= 90.0):
            raise ValueError(f"SearchConfig.heading_step_deg must be in [1, 90] deg, got {self.heading_step_deg!r}")
        h = self.hold_s
        if not (isinstance(h, tuple) and len(h) >= 1 and all(
                isinstance(x, (int, float)) and not isinstance(x, bool) and x > 0 and not math.isnan(x) for x in h)):
            raise ValueError(f"SearchConfig.hold_s must be a non-empty tuple of numbers > 0 (math.inf allowed), "
                             f"got {h!r}")


def _take(a, idx):
    """``a[p, i, idx[p, i]]`` for a (P, N, M, ...) array and (P, N) indices."""
    p, n = idx.shape
    return a[np.arange(p)[:, None], np.arange(n), idx]     # an index, not take_along_axis: a third of the time


class SearchPolicy(SetpointPolicy):
    """Manoeuvre search over the reachability test's forward simulation (name ``"search"``).

    See the module docstring. Stateful (plans, side commitments, detections): call
    :meth:`reset` after the env's reset.

    Args:
        config: a :class:`SearchConfig`.
    """

    name = "search"

    def __init__(self, config: SearchConfig | None = None):
        self.config = config_or_default(config, SearchConfig, "config")
        self._shape = None
        self._std = None     # (B, K) the std of the seen obstacle positions [m] (setpoints; None: no noise)
        self.counts = {"checked": 0, "searched": 0, "split": 0}   #: env re-plans by kind (diagnostics)
        self.info: dict = {}       #: the last full search: envs, UAV slots, choices, costs, separations

    # ------------------------------------------------------------------------------------------
    def reset(self, env, rows) -> None:
        ws = env.world_state
        b, n, k = ws.batch_size, ws.n_uavs, ws.n_obstacles
        if self._shape != (b, n, k) or self._env_config is not env.config:
            self._shape = (b, n, k)
            self._env_config = env.config
            self._mode = np.zeros(b, np.int64)
            self._target = np.zeros((b, n, 2))           # held (psi, gamma) setpoints [rad]
            self._hold_end = np.zeros((b, n))            # when a held target is released [s]
            self._own = np.ones((b, n), bool)            # UAV flies its nominal guidance
            self._side = np.zeros((b, n), np.int64)
            self._last = np.full(b, -(10 ** 9), np.int64)      # step of the last check
            self._searched = np.full(b, -np.inf)                # time of the last full search [s]
            self._det = np.zeros((b, k), bool)
            self.counts = dict.fromkeys(self.counts, 0)
            return
        rows = np.asarray(rows, dtype=int)
        self._mode[rows] = NOMINAL
        self._target[rows] = 0.0
        self._hold_end[rows] = 0.0
        self._own[rows] = True
        self._side[rows] = 0
        self._last[rows] = -(10 ** 9)
        self._searched[rows] = -np.inf
        self._det[rows] = False

    # ------------------------------------------------------------------------------------------
    def setpoints(self, env, state, only=None) -> np.ndarray:
        """(B, N, 2) setpoints [rad]; ``only``: (B,) bool, the envs that may be checked or searched at
        this call (default all); the others fly their current plans (a shield asks for the plans of
        the envs it overrides only, and the skipped envs are checked at once when next allowed)."""
        if self._shape != (state.batch_size, state.n_uavs, state.n_obstacles):
            raise RuntimeError("SearchPolicy.act: call reset(env, rows) after the env's reset")
        c, e = self.config, env.config
        dyn = e.dynamics
        self._std = env.obstacle_position_std     # under sensing noise: (B, K) [m]
        psi_nom, gam_nom = nominal_guidance(state, e, c.freeze_radius)
        u_nom = eq23_setpoints(state, psi_nom, gam_nom, c, e)
        alive = state.alive
        det, threat = watched(state, e.sensor.d_rg)     # a formation is watched in open sky too: its friendly test
        new = (det & ~self._det).any(-1)
        period = max(int(round(c.replan_s / dyn.dt)), 1)
        due = threat & (new | (state.t - self._last >= period))
        if only is not None:
            due &= only
        calm = ~threat                                  # nothing to meet: nominal, commitments dropped
        self._mode[calm] = NOMINAL
        self._own[calm] = True
        self._side[calm] = 0
        self._det = det
        now = state.t * dyn.dt
        self._own |= now[:, None] >= self._hold_end     # a released target: back to the nominal guidance
        rows = np.flatnonzero(due)
        if rows.size:
            self._last[rows] = state.t[rows]
            search = np.zeros(len(alive), bool)
            search[self._plan(state, rows, det[rows], new[rows], psi_nom[rows], gam_nom[rows], now[rows])] = True
            count = alive.sum(-1)
            for n_alive in np.unique(count[search]):   # at most N groups: no UAV slot is searched in vain
                rows = np.flatnonzero(search & (count == n_alive))
                self._plan(state, rows, det[rows], new[rows], psi_nom[rows], gam_nom[rows], now[rows], check=False)
        return np.where(self._own[..., None], u_nom, self._target)

    # ------------------------------------------------------------------------------------------
    def _plan(self, state, rows, det, new, psi_nom, gam_nom, now, check=True):
        """Check (``check``) or search the envs ``rows`` (P,). det: (P, K); new: (P,) a new
        detection; psi_nom, gam_nom: (P, N) nominal angles [rad]; now: (P,) [s].

        A check flies the nominal guidance and the current plan, takes the nominal guidance or
        keeps the plan where it may, and returns the envs that need a search. A search flies the
        whole candidate set and stores the plans.
        """
        c, e = self.config, self._env_config
        # each env's alive UAV slots, in order (searched envs have the same number alive)
        model, slot = forward_model(state, rows, det, psi_nom, gam_nom, e, c, self._std)
        s = model.s
        psi_nom, gam_nom = gather(psi_nom, slot), gather(gam_nom, slot)
        fr_safe = c.friendly_margin * e.episode.friendly_radius
        alive = s.alive
        tpsi, tgam, hold = self._candidates(psi_nom, gam_nom, alive, rows, slot, now, e.dynamics.gamma_max,
                                            full=not check)
        req = self._requirement(model, tpsi.shape[2])
        if check:
            return self._check(rows, model, tpsi, tgam, hold, req, fr_safe, new, now)
        self._search(rows, slot, model, tpsi, tgam, hold, req, fr_safe, psi_nom, gam_nom, now)

    def _requirement(self, model, n_cand):
        """(P, N, M, K) the separation every candidate must keep from each detected obstacle [m]:
        d_C (1 + sep_margin), the current plan (C_PREV) d_C (1 + keep_margin) (hysteresis), or, from an
        obstacle nearer already, never nearer than now (:meth:`ForwardModel.requirement`)."""
        d_c, c = self._env_config.sensor.d_c, self.config
        r = np.full(n_cand, d_c * (1.0 + c.sep_margin))
        r[C_PREV] = d_c * (1.0 + c.keep_margin)
        return model.requirement(r)

    def _check(self, rows, model, tpsi, tgam, hold, req, fr_safe, new, now):
        """The nominal guidance and the current plan of envs ``rows``; returns those to search."""
        c, alive = self.config, model.alive
        sep, fr, _, _ = model.fly_until(tpsi, tgam, hold, req)    # only clears(sep, req), fr >= fr_safe are read
        safe = ((clears(sep, req) & (fr >= fr_safe)) | ~alive[..., None]).all(1)           # (P,2)
        nominal = safe[:, C_NOM]
        keep = ~nominal & safe[:, C_PREV] & (self._mode[rows] != NOMINAL) & ~new & (
            now - self._searched[rows] < c.refresh_s)
        self.counts["checked"] += len(rows)
        r_nom = rows[nominal]
        self._mode[r_nom] = NOMINAL
        self._own[r_nom] = True
        self._side[r_nom] = 0
        return rows[~nominal & ~keep]

    def _search(self, rows, slot, model, tpsi, tgam, hold, req, fr_safe, psi_nom, gam_nom, now):
        """Fly every candidate for envs ``rows`` (P,) and store the chosen plans."""
        c, alive = self.config, model.alive
        self.counts["searched"] += len(rows)
        side = _side_code(tpsi, tgam, psi_nom, gam_nom)
        prev_side = gather(self._side[rows], slot)[..., None]
        switch = c.switch_cost * ((side != 0) & (prev_side != 0) & (side != prev_side))        # (P,N,M) [m]
        bonus = np.where(gather(self._own[rows], slot), 0.0, c.keep_bonus)                     # commitment
        choice, split, best_form, cost, sep = self._choose(model, tpsi, tgam, hold, req, fr_safe, switch, bonus)
        multi = split & (alive.sum(-1) > 1)
        self.counts["split"] += int(multi.sum())
        on_nom = (choice == C_NOM) | ~alive
        self._mode[rows] = np.where(multi, SPLIT, np.where(on_nom.all(-1), NOMINAL, FORMATION))
        r, cc = rows[:, None], slot
        self._own[r, cc] = on_nom
        self._target[r, cc] = np.stack([_take(tpsi, choice), _take(tgam, choice)], -1)
        self._hold_end[r, cc] = now[:, None] + _take(hold, choice)
        self._side[r, cc] = np.where(on_nom, 0, _take(side, choice))
        self._searched[rows] = now
        self.info = {"rows": rows, "slots": slot, "choice": choice, "split": split, "target": self._target[r, cc],
                     "hold": _take(hold, choice), "cost": _take(cost, choice), "sep": _take(sep, choice),
                     "best_formation_cost": best_form, "horizon": model.horizon}

    def _choose(self, model, tpsi, tgam, hold, req, fr_safe, switch, bonus):
        """The choice of :meth:`_search`: choice (P, N), split (P,), best formation cost (P,), and the cost and
        sep (P, N, M) the choice read (of a split env: its split pass's).

        1. The formation pass: every UAV of an env on the same candidate (a follower after its hold tracks its
           slot around the leader on that candidate). The formation manoeuvres are read from it, and the
           leader's own cheapest safe candidate (it follows no one).
        2. A split is weighed where no formation manoeuvre is safe, or where the formation pass's own choices
           are cheaper than the best formation manoeuvre by ``split_cost``: the followers' candidates are flown
           again behind the leader's own choice (the split pass), each follower takes its cheapest safe one
           there, and the split is taken if it is still cheaper (or no formation manoeuvre is safe), after the
           friendly re-choice (:func:`_resolve`) against the chosen paths of that pass. A split whose re-choice
           left a UAV below its obstacle requirement is not taken while a safe formation manoeuvre exists, nor,
           where none is safe, while a formation manoeuvre keeps a larger worst margin (:func:`_margin`) over
           the formation than the split's paths do: that one is flown instead.
        """
        c, alive = self.config, model.alive
        n_alive = np.maximum(alive.sum(-1), 1)
        twin = _twins(tpsi.shape[2], len(c.hold_s))
        flown = _Flown(model, tpsi, tgam, hold, req, twin=twin)
        ok, own, cost = flown.own_choice(req, switch, bonus)
        # 1. one candidate for the whole formation
        form_ok = (ok & ((flown.fr >= fr_safe) | ~alive[..., None])).all(1)                   # (P,M)
        form_cost = np.where(form_ok, cost.sum(1) / n_alive[:, None], np.inf)
        m_form = np.argmin(form_cost, axis=-1)
        best_form = form_cost[np.arange(len(tpsi)), m_form]
        # 2. split: each UAV its own cheapest safe candidate, else its largest separation
        split = ~np.isfinite(best_form)                 # no safe formation manoeuvre (or one UAV)
        multi = (alive.sum(-1) > 1) & (split | (_take(cost, own).sum(-1) / n_alive + c.split_cost < best_form))
        choice = np.where(split[:, None], own, m_form[:, None])
        sep = nearest(flown.sep)
        sub = np.flatnonzero(multi)
        if sub.size:
            pin = lambda a: _pinned(a, sub, own[sub, 0])          # every candidate's leader on its own choice
            behind = _Flown(model.take(sub), pin(tpsi), pin(tgam), pin(hold), pin(req), lead_of=flown.leader(sub),
                            twin=twin)
            ok_s, own_s, cost_s = behind.own_choice(req[sub], switch[sub], bonus[sub])     # own_s[:, 0] == lead
            resolved, stuck = _resolve(behind, own_s, ok_s, cost_s, fr_safe)
            if stuck.any() and c.lead_alternatives:
                _lead_yield(flown, behind, sub, stuck, (ok_s, resolved), (req, switch, bonus), fr_safe, c)
            # a resolved split that gave up a UAV's obstacle margin (a friendly conflict left it no candidate
            # safe from both, docs/shield.md, issue 13) is not taken while a safe formation manoeuvre exists, nor,
            # where none is safe, while a formation manoeuvre keeps a larger worst margin (flown instead)
            fin = np.isfinite(best_form[sub])
            lost = ~(_take(ok_s, resolved) | ~alive[sub]).all(-1)
            weigh = ~fin & lost
            form = np.zeros(len(sub), bool)
            if weigh.any():
                w = sub[weigh]
                flown.complete(np.isin(np.arange(len(tpsi)), w))  # every figure is read: flown in full
                behind.complete(weigh)
                cost[w] = flown.cost(switch, bonus)[w]
                m_best, form_margin = _best_margin(flown, w, fr_safe)
                paths = _together(behind.model.take(np.flatnonzero(weigh)),
                                  (a[weigh] for a in behind.plans), resolved[weigh])
                split_margin = _worst(_margin(model, _take(nearest(behind.sep[weigh]), resolved[weigh]), paths,
                                              fr_safe), alive[w])
                form[weigh] = form_margin > split_margin
                m_form[w] = np.where(form[weigh], m_best, m_form[w])
                sep = nearest(flown.sep)                          # completed above
            cost_s = behind.cost(switch[sub], bonus[sub])         # the re-choice may have flown envs in full
            take = ~fin & ~form | ~lost & (_take(cost_s, resolved).sum(-1) / n_alive[sub] + c.split_cost
                                           < best_form[sub])
            split[sub] = take
            choice[sub] = np.where(take[:, None], resolved, m_form[sub, None])
            sep[sub[take]], cost[sub[take]] = nearest(behind.sep[take]), cost_s[take]
        return choice, split, best_form, cost, sep

    def _candidates(self, psi_nom, gam_nom, alive, rows, slot, now, gamma_max, full=True):
        """Targets (P, N, M): heading, flight-path angle [rad] and hold [s] of every candidate.

        Order: the nominal guidance (hold 0), the current plan (its remaining hold), then (if
        ``full``) the manoeuvre set once per hold of ``hold_s``; headings from the leader's goal
        direction. With ascending ``hold_s`` (the default) the holds ascend after the first two, so
        the forward model's guidance, which runs up to the last candidate released, covers few held ones.
        """
        p, n = psi_nom.shape
        man = manoeuvres(gamma_max, self.config.heading_step_deg)
        turns = man[:, 1] == 0.0
        n_t, n_v = int(turns.sum()), int((~turns).sum())
        ref = psi_nom[np.arange(p), np.argmax(alive, 1)]
        own = gather(self._own[rows], slot)
        target = gather(self._target[rows], slot)
        prev_psi = np.where(own, psi_nom, target[..., 0])
        prev_gam = np.where(own, gam_nom, target[..., 1])
        prev_hold = np.where(own, 0.0, np.maximum(gather(self._hold_end[rows], slot) - now[:, None], 0.0))
        if not full:
            return np.stack([psi_nom, prev_psi], -1), np.stack([gam_nom, prev_gam], -1), \
                np.stack([np.zeros_like(prev_hold), prev_hold], -1)
        one_psi = np.concatenate([np.broadcast_to(wrap_angle(ref[:, None, None] + man[turns, 0]), (p, n, n_t)),
                                  np.repeat(psi_nom[..., None], n_v, -1)], -1)
        one_gam = np.concatenate([np.repeat(gam_nom[..., None], n_t, -1),
                                  np.broadcast_to(man[~turns, 1], (p, n, n_v))], -1)
        holds = np.ceil(np.asarray(self.config.hold_s, float) / self.config.plan_dt - 1e-9) * self.config.plan_dt
        k = len(holds)
        tpsi = np.concatenate([psi_nom[..., None], prev_psi[..., None], np.tile(one_psi, k)], -1)
        tgam = np.concatenate([gam_nom[..., None], prev_gam[..., None], np.tile(one_gam, k)], -1)
        hold = np.concatenate([np.zeros((p, n, 1)), prev_hold[..., None],
                               np.broadcast_to(np.repeat(holds, n_t + n_v), (p, n, k * (n_t + n_v)))], -1)
        return tpsi, tgam, hold


def _twins(n_cand, n_holds):
    """(M,) the twin of every candidate of :meth:`SearchPolicy._candidates` (``dynamics.search_rollouts``): a
    manoeuvre of an earlier hold flies its first steps as the same manoeuvre of the last hold (the longest, with
    ascending ``hold_s``); the nominal guidance, the current plan and the last hold's have none (-1)."""
    twin = np.full(n_cand, -1, np.int64)
    per = (n_cand - 2) // n_holds
    if n_cand > 2 and n_holds > 1:
        twin[2:2 + (n_holds - 1) * per] = 2 + (n_holds - 1) * per + np.tile(np.arange(per), n_holds - 1)
    return twin


def _side_code(tpsi, tgam, psi_nom, gam_nom):
    """Side of every candidate: +-1 left / right of the nominal heading, +-2 up / down, 0 on course."""
    dev = wrap_angle(tpsi - psi_nom[..., None])
    dgam = tgam - gam_nom[..., None]
    side = np.where(np.abs(dgam) > np.abs(dev), 2 * np.sign(dgam), np.where(np.abs(dev) > _ON_COURSE, np.sign(dev), 0))
    return side.astype(np.int64)


def _pinned(a, sub, lead):
    """``a[sub]`` (P', N, M) with the leader's (slot 0) row set to its candidate ``lead`` (P',) for every candidate."""
    out = a[sub]
    out[:, 0] = out[np.arange(len(sub)), 0, lead][:, None]
    return out


class _Flown:
    """Roll-out figures of candidates (P, N, M) for the choice (``ForwardModel.fly_until``'s), flown in full
    (:meth:`complete`) only for the envs where the choice reads a figure left out.

    ``lead_of``: the split pass (the leader pinned to its own choice): the formation pass's figures of each
    env's leader, read in place of this pass's own (the same path; that pass has them in full where needed).
    Whether a figure clears its threshold does not change when its env is completed (a roll-out stops only
    below it), so a choice already made from ``ok`` stands.
    """

    def __init__(self, model, tpsi, tgam, hold, req, lead_of=None, twin=None):
        self.model, self.plans, self.lead_of, self.twin = model, (tpsi, tgam, hold), lead_of, twin
        self.sep, self.fr, self.d_goal, self.exact = model.fly_until(tpsi, tgam, hold, req, twin)
        if lead_of is not None:
            self._lead()

    def _lead(self, envs=slice(None)):
        sep, d_goal, exact = self.lead_of
        self.sep[envs, 0], self.d_goal[envs, 0], self.exact[envs, 0] = sep[envs], d_goal[envs], exact[envs]

    def leader(self, sub):
        """The leader's figures of envs ``sub`` on every candidate: (sep, d_goal, exact), each (P', M)."""
        return self.sep[sub, 0], self.d_goal[sub, 0], self.exact[sub, 0]

    def complete(self, envs):
        """Fly the envs ``envs`` (P,) bool in full where a figure of theirs is not exact."""
        sub = np.flatnonzero(envs & ~self.exact.all((1, 2)))
        if sub.size:
            tpsi, tgam, hold = (a[sub] for a in self.plans)
            self.sep[sub], self.fr[sub], self.d_goal[sub] = self.model.take(sub).fly(tpsi, tgam, hold, self.twin)
            self.exact[sub] = True
            if self.lead_of is not None:
                self._lead(sub)

    def adopt(self, rows, other, src):
        """Take the figures, plans and leader figures of rows ``src`` of ``other`` (a pass over the same envs'
        models) into rows ``rows``."""
        for name in ("sep", "fr", "d_goal", "exact"):
            getattr(self, name)[rows] = getattr(other, name)[src]
        for mine, theirs in zip(self.plans + self.lead_of, other.plans + other.lead_of):
            mine[rows] = theirs[src]

    def cost(self, switch, bonus):
        """(P, N, M) [m]: the goal distance plus ``switch`` (P, N, M), minus ``bonus`` (P, N) for the current plan;
        0 for a UAV not alive (read where exact)."""
        cost = self.d_goal + switch
        cost[..., C_PREV] -= bonus
        return np.where(self.model.alive[..., None], cost, 0.0)

    def own_choice(self, req, switch, bonus):
        """Each UAV's own choice: ok (P, N, M), own (P, N), cost (P, N, M): the cheapest candidate above its
        req, else (stuck, its env flown in full) the one with the largest separation (:meth:`cost`)."""
        alive = self.model.alive
        ok = clears(self.sep, req) | ~alive[..., None]
        stuck = ~ok.any(-1)
        self.complete((stuck & ~self.exact.all(-1)).any(-1))
        cost = self.cost(switch, bonus)
        own = np.where(stuck, np.argmax(nearest(self.sep), axis=-1), np.argmin(np.where(ok, cost, np.inf), axis=-1))
        return ok, own, cost


def _resolve(flown, choice, ok, cost, fr_safe):
    """Split envs (the split pass ``flown``, a :class:`_Flown`): in every pair whose chosen paths come within
    ``fr_safe``, the UAV of lower priority (higher index) re-chooses with the others' chosen paths as moving
    obstacles. Returns the new choice (P, N)."""
    model, (tpsi, tgam, hold) = flown.model, flown.plans
    conf = np.flatnonzero((_together(model, flown.plans, choice) < fr_safe).any(-1))    # any conflict?
    if not conf.size:
        return choice, np.zeros(len(choice), bool)
    out, sub, plans, mine = choice.copy(), model.take(conf), (tpsi[conf], tgam[conf], hold[conf]), choice[conf]
    _, pair = sub.fly_against(*plans, mine, need=np.zeros(mine.shape, bool))             # the chosen paths
    alive, n = sub.alive, choice.shape[1]
    conflict = (pair < fr_safe) & alive[:, :, None] & alive[:, None, :]
    redo = (conflict & np.tril(np.ones((n, n), bool), k=-1)).any(-1)     # [i, j]: j < i has priority
    fr_other, _ = sub.fly_against(*plans, mine, need=redo)                                # the re-choosers'
    good = ok[conf] & (fr_other >= fr_safe)
    # best effort: the largest worst margin above the loss lines (_margin); it reads every sep: flown in full
    envs = np.zeros(len(choice), bool)
    envs[conf] = (redo & ~good.any(-1)).any(-1)
    flown.complete(envs)
    sep = nearest(flown.sep[conf])
    score = _margin(model, sep, fr_other, fr_safe)
    best = np.where(good.any(-1), np.argmin(np.where(good, cost[conf], np.inf), axis=-1), np.argmax(score, axis=-1))
    res = np.where(redo, best, mine)
    r_f = model.config.episode.friendly_radius
    boxed = redo & ~good.any(-1) & (np.take_along_axis(fr_other, res[..., None], -1)[..., 0] < r_f)
    stuck = np.zeros(len(choice), bool)
    if boxed.any():
        now = np.take_along_axis(score, res[..., None], -1)[..., 0]
        stuck[conf] = boxed.any(-1) & ~_give_way(sub, plans, res, boxed, pair, ok[conf], cost[conf], sep, now, fr_safe)
    out[conf] = res
    return out, stuck


def _lead_yield(flown, behind, sub, stuck, picked, inputs, fr_safe, c):
    """Split envs (rows ``stuck`` (P',) of the split pass ``behind`` over envs ``sub`` of the formation pass
    ``flown``) where a follower stayed boxed (:func:`_resolve`), its partner most likely the pinned leader: the
    split is flown again behind each of the leader's ``lead_alternatives`` cheapest other obstacle-safe
    candidates. Where one gives a split with every UAV above its obstacle requirement and every pair beyond
    ``fr_safe``, the cheapest such one replaces the env's split pass (``behind``'s rows, and ``picked``: the
    split pass's ok (P', N, M) and resolved choice (P', N), in place). inputs: req, switch, bonus of every env."""
    (ok_s, resolved), (req, switch, bonus) = picked, inputs
    model, (tpsi, tgam, hold) = flown.model, flown.plans
    rows = np.flatnonzero(stuck)
    e = sub[rows]
    ok = clears(flown.sep[e, 0], req[e, 0]) | ~model.alive[e, 0, None]                      # the leaders' (S, M)
    m = np.arange(tpsi.shape[2])
    alt = np.where(ok & flown.exact[e, 0] & (m != resolved[rows, 0][:, None]), flown.cost(switch, bonus)[e, 0], np.inf)
    top = np.argsort(alt, -1, kind="stable")[:, :c.lead_alternatives]
    g, q = np.nonzero(np.isfinite(np.take_along_axis(alt, top, -1)))
    if not g.size:
        return
    v, lead = e[g], top[g, q]
    pin = lambda a: _pinned(a, v, lead)
    lead_of = tuple(np.repeat(f[v, 0, lead][:, None], len(m), 1) for f in (flown.sep, flown.d_goal, flown.exact))
    other = _Flown(model.take(v), pin(tpsi), pin(tgam), pin(hold), pin(req), lead_of=lead_of, twin=flown.twin)
    ok2, own2, _ = other.own_choice(req[v], switch[v], bonus[v])
    own2[:, 0] = lead
    res2, stuck2 = _resolve(other, own2, ok2, other.cost(switch[v], bonus[v]), fr_safe)
    alive = model.alive[v]
    clean = ~stuck2 & (_take(ok2, res2) | ~alive).all(-1) & (
        (_together(other.model, other.plans, res2) >= fr_safe) | ~alive).all(-1)
    total = np.where(clean, _take(other.cost(switch[v], bonus[v]), res2).sum(-1), np.inf)
    win = _first_of_groups(g, total)
    win = win[np.isfinite(total[win])]
    into = rows[g[win]]
    behind.adopt(into, other, win)
    ok_s[into], resolved[into] = ok2[win], res2[win]


def _first_of_groups(g, key):
    """Rows (sorted by group) ``g`` (R,) and ``key`` (R,): the row of the least key of each group, in group order."""
    order = np.lexsort((key, g))
    return order[np.r_[True, g[order][1:] != g[order][:-1]]]


def _give_way(model, plans, choice, boxed, pair, ok, cost, sep, now, fr_safe):
    """Envs where a re-chooser (``boxed`` (P, N)) found no candidate safe from both the obstacles and the others'
    chosen paths, and its best effort comes within friendly_radius of another UAV: its nearest partner of higher
    priority (not the leader: the pass pins it) may move as well. Every obstacle-safe candidate a of the partner
    is flown with the others' chosen paths (``choice`` (P, N), updated in place), and the boxed UAV's candidates
    b against them. The cheapest pair (a, b) that keeps both safe from the obstacles and clear of every other
    path by ``fr_safe`` is taken, else the pair of the largest worst margin (:func:`_margin`) if it beats the
    boxed UAV's best effort ``now`` (P, N). pair: (P, N, N) the chosen paths' distances before the re-choice;
    sep: (P, N, M) each candidate's nearest obstacle (exact in the boxed envs). Returns (P,) bool: the envs
    given a safe pair."""
    tpsi, tgam, hold = plans
    alive, n = model.alive, choice.shape[1]
    solved = np.zeros(len(choice), bool)
    env = np.flatnonzero(boxed.any(-1))
    i = np.argmax(boxed[env], -1)                                                   # the first boxed UAV
    near = np.where(np.arange(n) < i[:, None], pair[env, i], np.inf)
    near[:, 0] = np.inf
    j = np.argmin(near, -1)                                                         # its nearest partner
    g, a = np.nonzero(ok[env, j] & (near[np.arange(len(env)), j] < fr_safe)[:, None])
    if not g.size:
        return solved
    e, r, ig, jg = env[g], np.arange(len(g)), i[g], j[g]
    mine = choice[e]
    mine[r, jg] = a
    need = np.zeros(mine.shape, bool)
    need[r, ig] = True
    sub = model.take(e)
    fr_all, pr = sub.fly_against(tpsi[e], tgam[e], hold[e], mine, need=need)
    fr_i = fr_all[r, ig]                                                            # (R, M)
    others = alive[e] & (np.arange(n) != ig[:, None]) & (np.arange(n) != jg[:, None])
    fr_j = np.where(others, pr[r, jg], np.inf).min(-1)                              # (R,)
    score = np.minimum(_margin(sub, sep[e, ig], fr_i, fr_safe), _margin(sub, np.inf, fr_j, fr_safe)[:, None])
    good = ok[e, ig] & (fr_i >= fr_safe) & (fr_j >= fr_safe)[:, None]
    has = np.zeros(len(env), bool)
    np.logical_or.at(has, g, good.any(-1))
    key = np.where(has[g][:, None], np.where(good, cost[e, jg, a][:, None] + cost[e, ig], np.inf), -score)
    win = _first_of_groups(g, key.min(-1))
    b, gw = key[win].argmin(-1), g[win]
    take = has[gw] | (score[win, b] > now[env[gw], i[gw]])
    win, b, gw = win[take], b[take], gw[take]
    choice[e[win], jg[win]], choice[e[win], ig[win]] = a[win], b
    solved[env[gw[has[gw]]]] = True
    return solved


def _together(model, plans, choice):
    """(P, N) each UAV's least distance to the others [m], every UAV flying its chosen candidate ``choice`` (P, N)
    of ``plans`` (tpsi, tgam, hold), each (P, N, M)."""
    pick = lambda a: np.take_along_axis(a, choice[..., None], 2)
    _, fr, _ = model.fly(*(pick(a) for a in plans))
    return fr[..., 0]


def _margin(model, sep, fr, fr_safe):
    """The margin above the loss lines (d_C from an obstacle, friendly_radius from a UAV) of separations ``sep``
    and ``fr`` [m] (same shape), each in units of its safety margin (d_C sep_margin, fr_safe - friendly_radius),
    the worse of the two; ratios to the thresholds would rank 2,850 m from an obstacle (a loss) above 900 m
    from a UAV (none) (validation entries 245, 250, docs/shield.md)."""
    d_c, r_f = model.config.sensor.d_c, model.config.episode.friendly_radius
    return np.minimum((sep - d_c) / max(d_c * model.search.sep_margin, 1.0), (fr - r_f) / max(fr_safe - r_f, 1.0))


def _worst(margin, alive):
    """(P, ...) the worst margin over the alive UAVs of ``margin`` (P, N, ...) and ``alive`` (P, N)."""
    alive = alive.reshape(alive.shape + (1,) * (margin.ndim - 2))
    return np.where(alive, margin, np.inf).min(1)


def _best_margin(flown, envs, fr_safe):
    """The formation manoeuvre of envs ``envs`` (P',) (the formation pass ``flown``, in full there) with the
    largest worst margin (:func:`_margin`) over the formation: (m (P',), margin (P',))."""
    margin = _worst(_margin(flown.model, nearest(flown.sep[envs]), flown.fr[envs], fr_safe), flown.model.alive[envs])
    m = np.argmax(margin, axis=-1)
    return m, margin[np.arange(len(envs)), m]
