"""Named reward terms (RewardConfig documents each); every weighted term is reported in info."""

from __future__ import annotations

import numpy as np

from .config import EnvConfig
from .geometry import clip, stack

#: The reward terms, in the order of :func:`reward_terms`' rows.
TERMS = ("progress", "formation", "separation", "friendly", "control", "arrival", "collision", "expert_agreement",
         "timeout")


def reward_terms(config: EnvConfig, *, progress_m, formation_err, formation_scale, d_obs_min,
                 d_uav_min, effort, arrived, lost, agreement=None, timed_out=None) -> np.ndarray:
    """Weighted reward terms per UAV, (len(TERMS), B, N) float64, one row per term of ``TERMS``.

    Args:
        progress_m: (B, N) metres closed on the own goal over the decision.
        formation_err: (B, N) distance from the own slot [m]; formation_scale: (B, 1) spacing [m].
        d_obs_min, d_uav_min: (B, N) nearest obstacle / UAV distance [m] (inf if none).
        effort: (B, N) mean squared normalised action; arrived, lost: (B, N) bool events.
        agreement: (B, N) mean squared action difference from the expert, or None.
        timed_out: (B, N) bool, the UAVs whose episode the time limit ended in this decision, or None (none).
    """
    w, d = config.reward, config.dynamics
    d_c, d_fs = config.sensor.d_c, config.formation.d_fs
    fr = config.episode.friendly_radius
    per_decision = d.speed * d.dt * config.decision_interval
    warn = w.warn_factor * d_c
    return stack([
        w.progress * progress_m / per_decision,
        -w.formation * np.minimum(formation_err / formation_scale, 1.0),
        -w.separation * clip((warn - d_obs_min) / (warn - d_c), 0.0, 1.0),
        -w.friendly * clip((d_fs - d_uav_min) / max(d_fs - fr, 1e-9), 0.0, 1.0),
        -w.control * effort,
        w.arrival * arrived,
        -w.collision * lost,
        -w.expert_agreement * agreement if agreement is not None else np.zeros(np.shape(progress_m)),
        -w.timeout * timed_out if timed_out is not None else np.zeros(np.shape(progress_m)),
    ]).astype(np.float64, copy=False)
