"""The episode rules and accumulators of BatchedEnv: what every physics step and every decision counts.

After each physics step the compiled rules (:func:`physics_step_rules`) decide loss of separation,
arrival (own goal, or the formation rule around the arrived leader) and the time limit, and update
the episode accumulators; at the end of each decision :func:`decision_accumulate` adds the return,
formation error, effort and splits. The arrays are NamedTuples (:class:`RuleTotals`,
:class:`DecisionTotals`, the two halves of :class:`EpisodeArrays`, allocated once per BatchedEnv;
:class:`StepArrays`, :class:`DecisionArrays`, :class:`RuleParams`), passed to the kernels as plain
tuples (numba types a NamedTuple argument in Python, a plain tuple in C). Compiled loops over envs
and UAVs; every compiled function here calls only compiled functions of this file.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numba
import numpy as np

from .formation import slot_positions

#: Why an episode ended (``episode_metrics["end_reason"]``), see :func:`end_reason`.
END_REASONS = ("arrived", "obstacle_loss", "friendly_loss", "timeout")


def end_reason(success: bool, lost_obstacle: bool, lost_friendly: bool) -> str:
    """Why an episode ended: a loss beats the arrival of other UAVs, and an obstacle loss beats a
    friendly one (with ``terminate_on_loss``, the default, the first loss ends the episode, so both
    kinds only meet when they happen in the same physics step); no loss and not every UAV arrived
    is a time-out."""
    if lost_obstacle:
        return "obstacle_loss"
    if lost_friendly:
        return "friendly_loss"
    return "arrived" if success else "timeout"


#: The episode arrays: name -> (shape, dtype, value at reset; None: the encounter's, set at reset). Shapes:
#: "BN" (B, N), "B" (B,), "B1" (B, 1) (broadcast against (B, N)), "BNN" (B, N, N), "BN3" (B, N, 3).
EPISODE_FIELDS = {
    "min_obs": ("BN", float, np.inf), "min_uav": ("BN", float, np.inf), "lost_obs": ("BN", bool, False),
    "lost_fr": ("BN", bool, False), "arrived": ("BN", bool, False), "arrive_t": ("BN", float, np.inf),
    "path": ("BN", float, 0), "sat": ("BN", float, 0), "sat_n": ("BN", float, 0), "end_t": ("B", np.int64, 0),
    "real": ("BN", bool, None), "slot_tol": ("B", float, None), "limit": ("B", np.int64, None),
    "ferr_sum": ("BN", float, 0), "ferr_max": ("BN", float, 0), "ferr_n": ("BN", float, 0),
    "effort_sum": ("BN", float, 0), "effort_n": ("BN", float, 0), "split_now": ("BN", bool, False),
    "split_ever": ("BN", bool, False), "split_t0": ("BN", float, 0), "rejoin_sum": ("BN", float, 0),
    "rejoin_n": ("BN", float, 0), "ep_return": ("BN", float, 0), "ep_len": ("BN", np.int64, 0),
    "formation": ("B1", bool, None), "scale": ("B1", float, None),
    "slot_goal": ("BN3", float, 0), "slot_lead": ("B", np.int64, -1), "slot_new": ("B", bool, False),
    "d0": ("BNN", float, None), "straight": ("BN", float, None), "d_goal": ("BN", float, None),
}


class RuleTotals(NamedTuple):
    """The episode arrays the rules after every physics step read and update, per UAV (B, N) unless said.

    Attributes:
        min_obs, min_uav: nearest obstacle, UAV so far [m]; lost_obs, lost_fr: lost separation to
        an obstacle, a UAV; arrived, arrive_t: arrived, and when [s]; path: flown length [m]; sat,
        sat_n: physics steps with a saturated rate, and steps flown; end_t: (B,) the step the
        episode ended; real: the env's real UAVs; slot_tol: (B,) slot radius of the formation
        rule [m]; limit: (B,) time limit [steps]; slot_goal: (B, N, 3) the slots around the arrived
        leader [m], slot_lead: (B,) that leader (-1: none arrived yet), slot_new: (B,) it arrived in
        this physics step (its slots due).
    """

    min_obs: np.ndarray
    min_uav: np.ndarray
    lost_obs: np.ndarray
    lost_fr: np.ndarray
    arrived: np.ndarray
    arrive_t: np.ndarray
    path: np.ndarray
    sat: np.ndarray
    sat_n: np.ndarray
    end_t: np.ndarray
    real: np.ndarray
    slot_tol: np.ndarray
    limit: np.ndarray
    slot_goal: np.ndarray
    slot_lead: np.ndarray
    slot_new: np.ndarray


class DecisionTotals(NamedTuple):
    """The episode arrays the end of every decision updates, per UAV (B, N) unless said.

    Attributes:
        ferr_sum, ferr_max, ferr_n: shape error sum, max [m] and count (followers of a formation);
        effort_sum, effort_n: control effort sum and decisions flown; split_now, split_ever,
        split_t0: split now, ever, and since when [s]; rejoin_sum, rejoin_n: rejoin time sum [s]
        and count; ep_return, ep_len: return and length in decisions; formation: (B, 1) more than
        one real UAV; scale: (B, 1) the nearest slot spacing [m] (1000 for one UAV).
    """

    ferr_sum: np.ndarray
    ferr_max: np.ndarray
    ferr_n: np.ndarray
    effort_sum: np.ndarray
    effort_n: np.ndarray
    split_now: np.ndarray
    split_ever: np.ndarray
    split_t0: np.ndarray
    rejoin_sum: np.ndarray
    rejoin_n: np.ndarray
    ep_return: np.ndarray
    ep_len: np.ndarray
    formation: np.ndarray
    scale: np.ndarray


def _zeros(names, b: int, n: int) -> dict:
    shapes = {"BN": (b, n), "B": (b,), "B1": (b, 1), "BNN": (b, n, n), "BN3": (b, n, 3)}
    return {name: np.zeros(shapes[EPISODE_FIELDS[name][0]], EPISODE_FIELDS[name][1]) for name in names}


@dataclass(frozen=True)
class EpisodeArrays:
    """Every env's episode accumulators and encounter constants: allocated once per BatchedEnv and
    reset in place, env by env, at its reset (shapes, dtypes and reset values in ``EPISODE_FIELDS``).

    Attributes:
        rules: what the compiled rules after every physics step update; decision: what the end of
            every decision updates (each kernel unboxes only its own arrays).
        d0: (B, N, N) slot distances [m]; straight: (B, N) distance to the goal at reset, at least
            1 m; d_goal: (B, N) distance to the goal after the last decision [m].
    """

    rules: RuleTotals
    decision: DecisionTotals
    d0: np.ndarray
    straight: np.ndarray
    d_goal: np.ndarray

    @classmethod
    def allocate(cls, b: int, n: int) -> EpisodeArrays:
        """Zeroed arrays for B envs of N UAVs (every env's reset fills its rows)."""
        return cls(rules=RuleTotals(**_zeros(RuleTotals._fields, b, n)),
                   decision=DecisionTotals(**_zeros(DecisionTotals._fields, b, n)),
                   **_zeros(("d0", "straight", "d_goal"), b, n))

    def named(self) -> dict[str, np.ndarray]:
        """Every array by its name in ``EPISODE_FIELDS`` (for resets and tests, not the per-step path)."""
        return {**self.rules._asdict(), **self.decision._asdict(), "d0": self.d0, "straight": self.straight,
                "d_goal": self.d_goal}


class StepArrays(NamedTuple):
    """What the episode rules read after one physics step (the arrays themselves, no copies).

    Attributes:
        d_obs, d_uav: (B, N, K), (B, N, N) separations of the new state (inf where not counted) [m];
        alive: (B, N) the UAVs in their episode before the step; d_goal: (B, N) their distances to
        their goals after it [m]; speed, psi_rate, gamma_rate: (B, N), t: (B,), pos: (B, N, 3),
        psi: (B, N): the new state's; slots: (B, N, 3) slot offsets [m].
    """

    d_obs: np.ndarray
    d_uav: np.ndarray
    alive: np.ndarray
    d_goal: np.ndarray
    speed: np.ndarray
    psi_rate: np.ndarray
    gamma_rate: np.ndarray
    t: np.ndarray
    pos: np.ndarray
    psi: np.ndarray
    slots: np.ndarray


class DecisionArrays(NamedTuple):
    """One decision's running values, new every decision (``step`` returns them in info).

    Attributes:
        running: (B,) envs still in their episode; d_obs_min, d_uav_min: (B, N) nearest separations
        in the decision [m]; arrived, lost: (B, N) UAVs that arrived, lost separation in it;
        timeout: (B,) envs that reached their time limit.
    """

    running: np.ndarray
    d_obs_min: np.ndarray
    d_uav_min: np.ndarray
    arrived: np.ndarray
    lost: np.ndarray
    timeout: np.ndarray


class RuleParams(NamedTuple):
    """The episode rules' constants, built once per BatchedEnv from its config.

    Attributes:
        d_c: obstacle separation [m]; friendly_radius, goal_radius [m]; r_sat, q_sat: rates counted
        as saturated [rad/s]; dt [s]; terminate_on_loss; formation_rule: the ``formation`` arrival
        rule is on.
    """

    d_c: float
    friendly_radius: float
    goal_radius: float
    r_sat: float
    q_sat: float
    dt: float
    terminate_on_loss: bool
    formation_rule: bool


def physics_step_rules(step: StepArrays, totals: RuleTotals, dec: DecisionArrays, params: RuleParams,
                       still: np.ndarray) -> bool:
    """The episode rules after one physics step, for every env and UAV (compiled loops).

    Updates in place the per-UAV episode accumulators ``totals`` and the decision's running values
    ``dec``, and writes ``still`` (B, N), the UAVs that stay in their episode. Loss of separation:
    an obstacle nearer than d_C or a UAV nearer than the friendly radius (with ``terminate_on_loss``
    it ends the episode for the whole formation); arrival: within the goal radius, or (formation
    rule) once the leader (the first real UAV still in the episode or arrived) has arrived, within
    ``slot_tol`` of its slot ``formation.slot_positions`` around the leader; timeout at the limit.

    The leader stays frozen where it arrived, so its followers' slots are computed once, in the
    physics step it arrives: the kernel leaves those envs' ends undecided (``totals.slot_new``), the
    slots go into ``totals.slot_goal`` and a second pass over those envs only decides them.

    Returns:
        whether any env is still running.
    """
    # numba types a NamedTuple argument in Python (about 0.3 us a value) and a plain tuple in C
    step_t, totals_t, dec_t, params_t = tuple(step), tuple(totals), tuple(dec), tuple(params)
    any_running, slots_due = _physics_step_rules(step_t, totals_t, dec_t, params_t, still, False)
    if slots_due:  # a formation leader arrived in this step (once an episode)
        rows = np.flatnonzero(totals.slot_new)
        lead = totals.slot_lead[rows]
        totals.slot_goal[rows] = slot_positions(step.pos[rows, lead], step.psi[rows, lead],
                                                step.slots[rows] - step.slots[rows, lead][:, None])
        any_running, _ = _physics_step_rules(step_t, totals_t, dec_t, params_t, still, True)
    return any_running


@numba.njit(cache=True)
def _physics_step_rules(step_t, totals_t, dec_t, params_t, still, finish):
    """The rules of :func:`physics_step_rules`; with ``finish``, only the envs ``slot_new`` are decided,
    their slots in ``slot_goal`` (what is counted per step is not counted again). Returns (any env still
    running, any env ``slot_new``)."""
    st, acc, dec, p = StepArrays(*step_t), RuleTotals(*totals_t), DecisionArrays(*dec_t), RuleParams(*params_t)
    # the arrays as locals: each read of an array from a tuple in the loops would count a reference
    d_obs, d_uav, alive, d_goal, t = st.d_obs, st.d_uav, st.alive, st.d_goal, st.t
    speed, psi_rate, gamma_rate, pos = st.speed, st.psi_rate, st.gamma_rate, st.pos
    min_obs, min_uav, lost_obs, lost_fr, path = acc.min_obs, acc.min_uav, acc.lost_obs, acc.lost_fr, acc.path
    sat, sat_n, arrive_t, arrived_ep, end_t, limit = acc.sat, acc.sat_n, acc.arrive_t, acc.arrived, acc.end_t, acc.limit
    real, slot_tol, slot_goal, slot_lead, slot_new = acc.real, acc.slot_tol, acc.slot_goal, acc.slot_lead, acc.slot_new
    running, d_obs_min, d_uav_min, arrived, lost, timeout = (dec.running, dec.d_obs_min, dec.d_uav_min, dec.arrived,
                                                             dec.lost, dec.timeout)
    n_env, n = alive.shape
    loss, here = np.empty(n, np.bool_), np.empty(n, np.bool_)
    any_running, any_new = False, False
    for b in range(n_env):
        if finish and not slot_new[b]:
            any_running |= running[b]
            continue
        any_loss = False
        for i in range(n):
            near_obs = np.inf
            for k in range(d_obs.shape[2]):
                near_obs = min(near_obs, d_obs[b, i, k])
            near_uav = np.inf
            for j in range(n):
                near_uav = min(near_uav, d_uav[b, i, j])
            d_obs_min[b, i] = min(d_obs_min[b, i], near_obs)
            d_uav_min[b, i] = min(d_uav_min[b, i], near_uav)
            a = alive[b, i]
            lo, lf = a and near_obs < p.d_c, a and near_uav < p.friendly_radius
            lost_obs[b, i] |= lo
            lost_fr[b, i] |= lf
            min_obs[b, i] = min(min_obs[b, i], near_obs)  # inf when not alive
            min_uav[b, i] = min(min_uav[b, i], near_uav)
            if not finish:  # the sums (the rest is the same when the finishing pass does it again)
                path[b, i] += speed[b, i] * (p.dt if a else 0.0)
                if a and (abs(psi_rate[b, i]) >= p.r_sat or abs(gamma_rate[b, i]) >= p.q_sat):
                    sat[b, i] += 1.0
                if a:
                    sat_n[b, i] += 1.0
            here[i] = a and d_goal[b, i] < p.goal_radius
            if here[i]:
                arrive_t[b, i] = t[b] * p.dt
                arrived_ep[b, i] = True
                arrived[b, i] = True
            loss[i] = lo or lf
            lost[b, i] |= loss[i]
            any_loss |= loss[i]
        lead = -1  # the formation rule's leader: the first real UAV still flying or arrived
        for i in range(n if p.formation_rule else 0):
            if real[b, i] and (alive[b, i] or arrived_ep[b, i]):
                lead = i
                break
        if lead >= 0 and arrived_ep[b, lead]:
            if slot_lead[b] < 0:  # it arrived now: its followers' slots first (physics_step_rules)
                slot_lead[b], slot_new[b], any_new = lead, True, True
                continue
            slot_new[b] = False
            # every UAV within slot_tol of its slot around the leader arrives too
            tol2 = slot_tol[b] * slot_tol[b]
            for i in range(n):
                if alive[b, i] and not here[i]:
                    dx, dy, dz = slot_goal[b, i, 0] - pos[b, i, 0], slot_goal[b, i, 1] - pos[b, i, 1], \
                        slot_goal[b, i, 2] - pos[b, i, 2]
                    if dx * dx + dy * dy + dz * dz < tol2:
                        here[i] = True
                        arrive_t[b, i] = t[b] * p.dt
                        arrived_ep[b, i] = True
                        arrived[b, i] = True
        timeout[b] |= running[b] and t[b] >= limit[b]
        was_running, running[b] = running[b], False
        for i in range(n):
            leave = here[i] or loss[i] or (p.terminate_on_loss and any_loss and alive[b, i])
            still[b, i] = alive[b, i] and not (leave or timeout[b])
            running[b] |= still[b, i]
        if was_running and not running[b]:
            end_t[b] = t[b]
        any_running |= running[b]
    return any_running, any_new


def decision_start(actions: np.ndarray, active0: np.ndarray):
    """The actions a decision applies and its fresh running values, in one compiled pass.

    Args:
        actions: (B, N, 2) float64; active0: (B, N) bool, the UAVs in their episode.

    Returns:
        (a, dec, bad): ``a`` (B, N, 2), the actions clipped to [-1, 1] (``np.clip``'s values), 0 for the
        UAVs not in their episode; ``dec`` the :class:`DecisionArrays` at the decision's start (running:
        the envs with a UAV in its episode; minima inf; events False); ``bad`` (env, UAV) of the first UAV
        in its episode (in C order) whose action is not finite, else None (then ``a`` and ``dec`` are None).
    """
    a, running, d_obs_min, d_uav_min, arrived, lost, timeout, b, i = _decision_start(actions, active0)
    if b >= 0:
        return None, None, (b, i)
    return a, DecisionArrays(running, d_obs_min, d_uav_min, arrived, lost, timeout), None


@numba.njit(cache=True)
def _decision_start(actions, active0):
    n_env, n = active0.shape
    a = np.empty((n_env, n, 2))
    running = np.zeros(n_env, np.bool_)
    d_obs_min, d_uav_min = np.full((n_env, n), np.inf), np.full((n_env, n), np.inf)
    arrived, lost, timeout = np.zeros((n_env, n), np.bool_), np.zeros((n_env, n), np.bool_), np.zeros(n_env, np.bool_)
    for b in range(n_env):
        for i in range(n):
            act = active0[b, i]
            running[b] |= act
            for c in range(2):
                x = actions[b, i, c]
                if not act:  # a UAV not in its episode may send anything
                    x = 0.0
                elif not np.isfinite(x):
                    return a, running, d_obs_min, d_uav_min, arrived, lost, timeout, b, i
                x = x if x >= -1.0 else -1.0  # the finite values of np.minimum(np.maximum(x, -1), 1)
                a[b, i, c] = x if x <= 1.0 else 1.0
    return a, running, d_obs_min, d_uav_min, arrived, lost, timeout, -1, -1


@numba.njit(cache=True)
def decision_ends(active0, alive, arrived, lost, timeout, actions, terminate_on_loss):
    """(terminated, truncated, lost, effort), each (B, N), at the end of a decision.

    A UAV that left its episode terminated when it arrived, lost separation (its own or, with
    ``terminate_on_loss``, the formation's) or left before the time limit; else it was truncated.
    ``lost``: the UAVs that take the collision penalty; ``effort``: the mean squared action.
    """
    n_env, n = alive.shape
    terminated, truncated = np.zeros((n_env, n), np.bool_), np.zeros((n_env, n), np.bool_)
    lost_all, effort = np.empty((n_env, n), np.bool_), np.empty((n_env, n))
    for b in range(n_env):
        env_lost = False
        for i in range(n):
            env_lost |= lost[b, i]
        env_lost &= terminate_on_loss
        for i in range(n):
            if active0[b, i] and not alive[b, i]:
                terminated[b, i] = arrived[b, i] or lost[b, i] or env_lost or not timeout[b]
                truncated[b, i] = not terminated[b, i]
            lost_all[b, i] = lost[b, i] or (env_lost and active0[b, i])
            a0, a1 = actions[b, i, 0], actions[b, i, 1]
            effort[b, i] = 0.5 * (a0 * a0 + a1 * a1)
    return terminated, truncated, lost_all, effort


def decision_accumulate(active0, ferr, effort, reward, t, dt, totals: DecisionTotals) -> None:
    """Per-decision accumulators, per UAV, in place in ``totals``: return and length, formation error
    and effort (followers of a formation only for the error), and splits: a follower splits when its
    shape error exceeds half the slot spacing and rejoins below a fifth of it.

    Args:
        active0: (B, N) the UAVs in their episode at the decision's start; ferr, effort, reward:
            (B, N) its shape errors [m], efforts and rewards; t: (B,) the step count after it; dt [s].
    """
    _decision_accumulate(active0, ferr, effort, reward, t, dt, tuple(totals))  # a plain tuple: see physics_step_rules


@numba.njit(cache=True)
def _decision_accumulate(active0, ferr, effort, reward, t, dt, totals_t):
    acc = DecisionTotals(*totals_t)
    # the arrays as locals: each read of an array from a tuple in the loops would count a reference
    formation, scale, ep_return, ep_len = acc.formation, acc.scale, acc.ep_return, acc.ep_len
    ferr_sum, ferr_n, ferr_max = acc.ferr_sum, acc.ferr_n, acc.ferr_max
    effort_sum, effort_n, split_now, split_ever = acc.effort_sum, acc.effort_n, acc.split_now, acc.split_ever
    split_t0, rejoin_sum, rejoin_n = acc.split_t0, acc.rejoin_sum, acc.rejoin_n
    n_env, n = active0.shape
    for b in range(n_env):
        t_now = t[b] * dt
        for i in range(n):
            act = active0[b, i]
            ep_return[b, i] += reward[b, i]
            ep_len[b, i] += act
            follower = act and formation[b, 0]
            e = ferr[b, i] if follower else 0.0
            ferr_sum[b, i] += e
            ferr_n[b, i] += follower
            ferr_max[b, i] = max(ferr_max[b, i], e)
            effort_sum[b, i] += effort[b, i]
            effort_n[b, i] += act
            split = split_now[b, i]
            start = follower and not split and ferr[b, i] > 0.5 * scale[b, 0]
            back = split and act and ferr[b, i] < 0.2 * scale[b, 0]
            if start:
                split_t0[b, i] = t_now
            if back:
                rejoin_sum[b, i] += t_now - split_t0[b, i]
                rejoin_n[b, i] += 1.0
            split_now[b, i] = (split or start) and not back
            split_ever[b, i] |= start
