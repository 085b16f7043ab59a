"""Named reward terms (RewardConfig documents each); every weighted term is reported in info."""

from __future__ import annotations

import numpy as np

from .config import EnvConfig


def reward_terms(config: EnvConfig, *, progress_m, formation_err, formation_scale, d_obs_min,
                 d_uav_min, effort, arrived, lost, agreement=None) -> dict[str, np.ndarray]:
    """Weighted reward terms per UAV, each (B, N).

    Args:
        progress_m: (B, N) metres closed on the own goal over the decision.
        formation_err: (B, N) distance from the own slot [m]; formation_scale: (B, 1) spacing [m].
        d_obs_min, d_uav_min: (B, N) nearest obstacle / UAV distance [m] (inf if none).
        effort: (B, N) mean squared normalised action; arrived, lost: (B, N) bool events.
        agreement: (B, N) mean squared action difference from the expert, or None.
    """
    w, d = config.reward, config.dynamics
    d_c, d_fs = config.sensor.d_c, config.formation.d_fs
    fr = config.episode.friendly_radius
    per_decision = d.speed * d.dt * config.decision_interval
    warn = w.warn_factor * d_c
    terms = {
        "progress": w.progress * progress_m / per_decision,
        "formation": -w.formation * np.minimum(formation_err / formation_scale, 1.0),
        "separation": -w.separation * np.clip((warn - d_obs_min) / (warn - d_c), 0.0, 1.0),
        "friendly": -w.friendly * np.clip((d_fs - d_uav_min) / max(d_fs - fr, 1e-9), 0.0, 1.0),
        "control": -w.control * effort,
        "arrival": w.arrival * arrived,
        "collision": -w.collision * lost,
        "expert_agreement": (-w.expert_agreement * agreement if agreement is not None
                             else np.zeros_like(progress_m)),
    }
    return {k: v.astype(np.float64, copy=False) for k, v in terms.items()}
