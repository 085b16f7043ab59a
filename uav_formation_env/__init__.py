"""uav-formation-env: the collision-cone formation guidance of Seo, Kim, Kim and Tsourdos as a
batched simulation core (and, on top of it, multi-agent RL environments)."""

from .config import DynamicsConfig, EnvConfig, FormationConfig, ScenarioConfig, SensorConfig
from .core import FormationSim, Transition, separations
from .scenarios import SCENARIOS, make_scenario, scenario_names
from .state import WorldState, initial_state


def parallel_env(*args, **kwargs):
    """PettingZoo ParallelEnv; see :func:`uav_formation_env.pettingzoo_env.parallel_env`."""
    from .pettingzoo_env import parallel_env as make

    return make(*args, **kwargs)


def env(*args, **kwargs):
    """PettingZoo AEC env; see :func:`uav_formation_env.pettingzoo_env.env`."""
    from .pettingzoo_env import env as make

    return make(*args, **kwargs)

def _register():
    import gymnasium

    if "uav_formation/SingleUAV-v0" not in gymnasium.registry:
        gymnasium.register(id="uav_formation/SingleUAV-v0", entry_point="uav_formation_env.single_env:SingleUAVEnv")


_register()

__all__ = [
           "SCENARIOS",
           "DynamicsConfig",
           "EnvConfig",
           "FormationConfig",
           "FormationSim",
           "ScenarioConfig",
           "SensorConfig",
           "Transition",
           "WorldState",
           "initial_state",
           "make_scenario",
           "scenario_names",
           "separations",
]
__version__ = "0.1.0"
