"""The no-avoidance counterfactual: the expert's nominal guidance and nothing else.

:class:`GoalPolicy` flies goal tracking (leader) and slot keeping (followers) exactly as the
collision-cone expert does when no obstacle is a threat (spec.md 5.12 and 5.7): the same
:func:`~uav_formation_env.guidance.nominal_guidance` and the same Eq. (23) guidance law, with no cones,
no sharing and no friendly-collision rule. Without obstacles it reproduces the expert; with
obstacles it flies straight through them, the baseline every avoider is measured against.
"""

from __future__ import annotations

import numpy as np

from uav_formation_env import guidance

from .expert import ExpertConfig
from .policy import SetpointPolicy, config_or_default


def nominal_setpoints(state, env_config, expert_config: ExpertConfig) -> np.ndarray:
    """Eq. (23) setpoints (B, N, 2) [rad] of the nominal guidance (spec 5.12) from ``state``, with the
    gains and freeze radius of ``expert_config``."""
    return guidance.nominal_setpoints(state, env_config, expert_config.k_psi, expert_config.k_gamma,
                                      expert_config.freeze_radius)


class GoalPolicy(SetpointPolicy):
    """Goal tracking and formation keeping with no avoidance (name ``"goal"``); stateless.

    Args:
        expert_config: the gains (k_psi, k_gamma) and freeze radius it shares with the expert.
    """

    name = "goal"

    def __init__(self, expert_config: ExpertConfig | None = None):
        self.expert_config = config_or_default(expert_config, ExpertConfig, "expert_config")

    def setpoints(self, env, state) -> np.ndarray:
        return nominal_setpoints(state, env.config, self.expert_config)
