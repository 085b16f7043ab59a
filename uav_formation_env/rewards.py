"""Named reward terms (RewardConfig documents each); every weighted term is reported in info.

One compiled pass per decision (:func:`reward_terms`) writes every term and their sum; every compiled
function here calls only compiled functions of this file.
"""

from __future__ import annotations

from typing import NamedTuple

import numba
import numpy as np

from .config import EnvConfig

#: The reward terms, in the order of :func:`reward_terms`' rows.
TERMS = ("progress", "formation", "separation", "friendly", "control", "arrival", "collision", "expert_agreement",
         "timeout")


class RewardInputs(NamedTuple):
    """What the terms of one decision read, each (B, N) unless said (see :func:`reward_terms`).

    Attributes:
        progress_m [m]; formation_err [m]; formation_scale: (B, 1) [m]; d_obs_min, d_uav_min [m];
        effort; arrived, lost: bool; agreement: float64 (zeros without one); timed_out: bool.
    """

    progress_m: np.ndarray
    formation_err: np.ndarray
    formation_scale: np.ndarray
    d_obs_min: np.ndarray
    d_uav_min: np.ndarray
    effort: np.ndarray
    arrived: np.ndarray
    lost: np.ndarray
    agreement: np.ndarray
    timed_out: np.ndarray


class RewardWeights(NamedTuple):
    """The weights of ``RewardConfig`` and the constants of the terms, as floats.

    Attributes:
        w: the nine weights in ``TERMS`` order; per_decision: full-speed distance of a decision [m];
        warn, d_c, d_fs [m]; friendly_span: ``max(d_fs - friendly_radius, 1e-9)`` [m];
        agreement, timeout: whether those inputs are given (else their terms are 0).
    """

    w: tuple
    per_decision: float
    warn: float
    d_c: float
    d_fs: float
    friendly_span: float
    agreement: bool
    timeout: bool


@numba.njit(cache=True)
def _clip01(x):
    """``np.minimum(np.maximum(x, 0.0), 1.0)`` of a float, NaN kept (NumPy's rule: a NaN operand wins)."""
    x = x if (x >= 0.0 or x != x) else 0.0
    return x if (x <= 1.0 or x != x) else 1.0


@numba.njit(cache=True, error_model="numpy")  # x / 0 is inf or NaN, as in NumPy, not an exception
def _reward_terms(inputs_t, weights_t, active, terms, reward):
    x, p = RewardInputs(*inputs_t), RewardWeights(*weights_t)
    # the arrays as locals: each read of an array from a tuple in the loops would count a reference
    progress_m, formation_err, formation_scale = x.progress_m, x.formation_err, x.formation_scale
    d_obs_min, d_uav_min, effort, arrived, lost = x.d_obs_min, x.d_uav_min, x.effort, x.arrived, x.lost
    agreement, timed_out = x.agreement, x.timed_out
    w = p.w
    # the constants as NumPy's expressions computed them: the weight's sign first, then the product
    n_formation, n_separation, n_friendly = -w[1], -w[2], -w[3]
    n_control, n_collision, n_agreement, n_timeout = -w[4], -w[6], -w[7], -w[8]
    separation_span = p.warn - p.d_c
    n_env, n = active.shape
    t = np.empty(9)
    for b in range(n_env):
        for i in range(n):
            if not active[b, i]:  # a UAV not in its episode earns nothing
                for k in range(9):
                    terms[k, b, i] = 0.0
                reward[b, i] = 0.0
                continue
            e = formation_err[b, i] / formation_scale[b, 0]
            t[0] = w[0] * progress_m[b, i] / p.per_decision
            t[1] = n_formation * (e if (e <= 1.0 or e != e) else 1.0)
            t[2] = n_separation * _clip01((p.warn - d_obs_min[b, i]) / separation_span)
            t[3] = n_friendly * _clip01((p.d_fs - d_uav_min[b, i]) / p.friendly_span)
            t[4] = n_control * effort[b, i]
            t[5] = w[5] * (1.0 if arrived[b, i] else 0.0)
            t[6] = n_collision * (1.0 if lost[b, i] else 0.0)
            t[7] = n_agreement * agreement[b, i] if p.agreement else 0.0
            t[8] = n_timeout * (1.0 if timed_out[b, i] else 0.0) if p.timeout else 0.0
            r = 0.0  # in TERMS order, as Python's sum over the rows adds them
            for k in range(9):
                terms[k, b, i] = t[k]
                r += t[k]
            reward[b, i] = r


#: the dtypes of RewardInputs' fields
_INPUT_DTYPES = (np.dtype(np.float64),) * 6 + (np.dtype(bool),) * 2 + (np.dtype(np.float64), np.dtype(bool))
#: [(config, its weights)] of the last call: a BatchedEnv asks every decision with the same config
_last_weights: list = [None]


def _config_weights(config: EnvConfig) -> tuple:
    """The first six fields of :class:`RewardWeights` for ``config`` (a frozen EnvConfig), as a plain tuple."""
    last = _last_weights[0]  # read once: another thread may put its own config's in the meantime
    if last is None or last[0] is not config:
        w, d = config.reward, config.dynamics
        d_c, d_fs = config.sensor.d_c, config.formation.d_fs
        last = config, (tuple([float(getattr(w, name)) for name in TERMS]), d.speed * d.dt * config.decision_interval,
                        w.warn_factor * d_c, d_c, d_fs, max(d_fs - config.episode.friendly_radius, 1e-9))
        _last_weights[0] = last
    return last[1]


def reward_terms(config: EnvConfig, active, *, progress_m, formation_err, formation_scale, d_obs_min,
                 d_uav_min, effort, arrived, lost, agreement=None, timed_out=None):
    """Weighted reward terms per UAV and their sum, 0 for the UAVs not ``active``.

    The terms: ``progress * progress_m / per_decision`` (``per_decision``: speed * dt * decision_interval),
    ``-formation * min(formation_err / formation_scale, 1)``,
    ``-separation * clip((warn - d_obs_min) / (warn - d_C), 0, 1)`` (``warn = warn_factor * d_C``),
    ``-friendly * clip((d_fs - d_uav_min) / max(d_fs - friendly_radius, 1e-9), 0, 1)``, ``-control * effort``,
    ``arrival * arrived``, ``-collision * lost``, ``-expert_agreement * agreement`` and ``-timeout * timed_out``.

    Args:
        active: (B, N) bool, the UAVs in their episode at the decision's start.
        progress_m: (B, N) metres closed on the own goal over the decision.
        formation_err: (B, N) distance from the own slot [m]; formation_scale: (B, 1) spacing [m].
        d_obs_min, d_uav_min: (B, N) nearest obstacle / UAV distance [m] (inf if none).
        effort: (B, N) mean squared normalised action; arrived, lost: (B, N) bool events.
        agreement: (B, N) mean squared action difference from the expert, or None.
        timed_out: (B, N) bool, the UAVs whose episode the time limit ended in this decision, or None (none).

    Returns:
        (terms, reward): (len(TERMS), B, N) float64, one row per term of ``TERMS``, and (B, N) float64,
        the rows added in order.
    """
    weights = _config_weights(config) + (agreement is not None, timed_out is not None)  # RewardWeights' fields
    active = np.asarray(active)
    shape = active.shape
    none = np.zeros(shape) if agreement is None or timed_out is None else None
    inputs = (progress_m, formation_err, formation_scale, d_obs_min, d_uav_min, effort, arrived, lost,
              none if agreement is None else agreement, none.astype(bool) if timed_out is None else timed_out)
    want = (shape,) * 2 + (shape[:1] + (1,),) + (shape,) * 7
    try:  # the compiled pass indexes them without bounds checks
        ok = (active.dtype == np.bool_ and tuple([x.shape for x in inputs]) == want
              and tuple([x.dtype for x in inputs]) == _INPUT_DTYPES)
    except AttributeError:  # not an array
        ok = False
    if not ok:
        for name, x, s, t in zip(RewardInputs._fields, inputs, want, _INPUT_DTYPES):
            if np.shape(x) != s or np.asarray(x).dtype != t:
                raise ValueError(f"reward_terms: {name} must be a {t} array of shape {s} (active's {shape}), "
                                 f"got {np.asarray(x).dtype} {np.shape(x)}")
        raise ValueError(f"reward_terms: active must be a bool array, got {active.dtype}")
    terms, reward = np.empty((len(TERMS),) + shape), np.empty(shape)
    _reward_terms(inputs, weights, active, terms, reward)
    return terms, reward
