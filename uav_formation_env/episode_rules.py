"""The episode rules and accumulators of BatchedEnv: what every physics step and every decision counts.

After each physics step the compiled rules decide loss of separation, arrival (own goal, or the
formation rule around the arrived leader) and the time limit, and update the episode accumulators:
they run inside a decision's one compiled pass over its physics substeps,
``dynamics.decision_substeps`` (compiled code calls compiled code of its own module only, so the
rules' kernel and the arrays it rebuilds, :class:`RuleTotals`, :class:`StepArrays`,
:class:`DecisionArrays`, :class:`RuleParams`, are defined there and re-exported here). At the end of
each decision :func:`decision_accumulate` adds the return, formation error, effort and splits.
:class:`RuleTotals` and :class:`DecisionTotals` are the two halves of :class:`EpisodeArrays`,
allocated once per BatchedEnv. The arrays are passed to the kernels as plain tuples (numba types a
NamedTuple argument in Python, a plain tuple in C). Compiled loops over envs and UAVs; every compiled
function here calls only compiled functions of this file.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numba
import numpy as np

from .dynamics import DecisionArrays, RuleParams, RuleTotals, StepArrays

__all__ = ["END_REASONS", "EPISODE_FIELDS", "DecisionArrays", "DecisionTotals", "EpisodeArrays", "RuleParams",
           "RuleTotals", "StepArrays", "decision_accumulate", "decision_ends", "decision_start", "end_reason"]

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
    "fr_obs": ("BN", float, np.inf),
    "d0": ("BNN", float, None), "straight": ("BN", float, None), "d_goal": ("BN", float, None),
}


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
    # a plain tuple: numba types a NamedTuple argument in Python (about 0.3 us a value), a plain tuple in C
    _decision_accumulate(active0, ferr, effort, reward, t, dt, tuple(totals))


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
