"""The paper's scenarios by name (spec.md section 7, our reconstruction of Table II).

``make_scenario(name, **overrides)`` returns an :class:`EnvConfig`; any field of the config or of
its sub-configs can be overridden by name, e.g. ``make_scenario("paper_iv_b", d_rg=5550.0)``.
"""

from __future__ import annotations

import math

import numpy as np

from .config import DynamicsConfig, EnvConfig, ScenarioConfig
from .formation import slot_offsets

GOAL = (30000.0, 0.0, 0.0)

#: One line per scenario: what it reproduces.
SCENARIOS = {
    "paper_iv_b": "S1, Sec. IV-B, Fig. 11-15: head-on and crossing moving obstacles, 1,800 m",
    "paper_right_front": "S2, Fig. 16: right-frontward obstacle at 56 m/s, 1,800 m",
    "paper_left_back": "S3, Fig. 17: left-backward (overtaking) obstacle at 84 m/s, 1,800 m",
    "paper_delay_1_5": "S4, Sec. IV-C, Fig. 18a/19: S3 with a 1.5 s command delay",
    "paper_delay_3_0": "S5, Sec. IV-C, Fig. 18b/20: S3 with a 3.0 s command delay",
    "paper_iv_d": "S6, Sec. IV-D, Fig. 21-25: formation split, 3,600 m spacing",
    "paper_iv_d_1800": "S6b, Sec. IV-D: formation split, 1,800 m reading",
    "paper_keep_1800": "S7, Sec. IV-D comparison: formation keeping (S1 without obstacle 2)",
    "unit_vertical": "S8: single UAV, static obstacle, vertical plane (r_lim 0.5 deg/s)",
    "unit_head_on_tie": "S9: single UAV, exactly head-on 56 m/s obstacle, right-turn tie rule",
}

_S3_OBS = ([[-6837.5, 6929.6, 0.0]], [[80.383, -24.383, 0.0]])
_TABLE = {  # name: (formation spacing or None for one UAV, obstacle positions, velocities, delay)
    "paper_iv_b": (1800.0, [[14000, 1200, 0], [8000, -9000, 0]], [[-56, 0, 0], [0, 56, 0]], 0.0),
    "paper_right_front": (1800.0, [[10330.0, -5386.7, 0]], [[-28.0, 48.497, 0]], 0.0),
    "paper_left_back": (1800.0, *_S3_OBS, 0.0),
    "paper_delay_1_5": (1800.0, *_S3_OBS, 1.5),
    "paper_delay_3_0": (1800.0, *_S3_OBS, 3.0),
    "paper_iv_d": (3600.0, [[14000, 900, 0]], [[-56, 0, 0]], 0.0),
    "paper_iv_d_1800": (1800.0, [[14000, 450, 0]], [[-56, 0, 0]], 0.0),
    "paper_keep_1800": (1800.0, [[14000, 1200, 0]], [[-56, 0, 0]], 0.0),
    "unit_vertical": (None, [[12000, 0, 0]], [[0, 0, 0]], 0.0),
    "unit_head_on_tie": (None, [[14000, 0, 0]], [[-56, 0, 0]], 0.0),
}


def scenario_names():
    """Names accepted by :func:`make_scenario`, in the spec's order."""
    return list(SCENARIOS)


def make_scenario(name: str, **overrides) -> EnvConfig:
    """The named paper scenario with spec section 2 parameters, optionally overridden.

    Raises:
        ValueError: unknown name or override field, or an invalid parameter value.
    """
    if name not in _TABLE:
        raise ValueError(f"unknown scenario {name!r}; expected one of {scenario_names()}")
    spacing, obs_pos, obs_vel, delay = _TABLE[name]
    if spacing is None:
        slots = slot_offsets("single", 1, 1.0)
    else:
        slots = slot_offsets("triangle", 3, spacing)
    n = len(slots)
    scenario = ScenarioConfig(
        name=name, uav_pos=slots.copy(), uav_psi=np.zeros(n), uav_gamma=np.zeros(n),
        obs_pos=np.array(obs_pos, float), obs_vel=np.array(obs_vel, float),
        goal=np.array(GOAL), slots=slots)
    dyn = DynamicsConfig()
    if name == "unit_vertical":
        dyn = DynamicsConfig(r_lim=math.radians(0.5), gamma_max=math.radians(40.0))
    return EnvConfig(scenario=scenario, dynamics=dyn, delay_s=delay).replace(**overrides)
