"""One policy protocol for every controller: the evaluator, DAgger and the CLI drive them alike.

A policy acts on a :class:`~uav_formation_env.batch_env.BatchedEnv` (B envs, N UAV slots):

* ``reset(env, rows)``: a new episode started in the envs ``rows`` (an int array); forget them.
* ``act(env, obs) -> (B, N, 2)``: normalised actions in [-1, 1] for every env and UAV slot, from
  ``obs`` (B, N, obs_dim), the observation the env returned, or from ``env.world_state`` (the
  state the policy may see: delayed by ``delay_s``). Rows of UAVs that are not active are ignored.

Scripted policies (the expert, search, goal, apf, orca) read ``env.world_state`` (Assumption 2:
lossless communication); learned policies read only ``obs``. Actions are the env's own
interface, so a policy that works here works in the ParallelEnv and the VecEnv too.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Protocol, runtime_checkable

import numpy as np

from .expert import CollisionConeExpert, ExpertConfig


def config_or_default(config, cls, field: str = "config"):
    """``config`` if it is a ``cls``, ``cls()`` if it is None; else a ValueError naming the field."""
    if config is None:
        return cls()
    if not isinstance(config, cls):
        raise ValueError(f"{field} must be a{'n' if cls.__name__[0] in 'AEIOU' else ''} {cls.__name__} or None, "
                         f"got {type(config).__name__}")
    return config


@runtime_checkable
class Policy(Protocol):
    """What the evaluator, DAgger and the CLI need from a controller."""

    name: str

    def reset(self, env, rows: np.ndarray) -> None: ...

    def act(self, env, obs: np.ndarray) -> np.ndarray: ...


class SetpointPolicy(ABC):
    """Base of scripted policies that compute Eq. (4) setpoints ``u`` (B, N, 2) from the world state.

    Subclasses implement ``setpoints(env, state)``; the base maps them to normalised actions with
    the env's own action scale (lossless: the rate saturates beyond the range anyway).
    """

    name = "setpoint"

    def reset(self, env, rows) -> None:  # noqa: B027 (stateless by default; stateful ones override it)
        pass

    @abstractmethod
    def setpoints(self, env, state) -> np.ndarray:
        """(B, N, 2) setpoints (u_psi, u_gamma) [rad] from the world state the policy sees."""

    def commands(self, env, obs) -> np.ndarray:
        """(B, N, 2) normalised commands before the clip to [-1, 1] (|c| > 1: the rate saturates;
        imitation learns from these, see ``training.imitation.collect``)."""
        ws = env.world_state
        return env.commands_from_setpoints(self.setpoints(env, ws), ws)

    def act(self, env, obs) -> np.ndarray:
        return np.clip(self.commands(env, obs), -1.0, 1.0)


class ExpertPolicy(SetpointPolicy):
    """The paper's controller (:class:`CollisionConeExpert`) behind the policy protocol."""

    name = "expert"

    def __init__(self, expert_config: ExpertConfig | None = None):
        self.expert_config = expert_config or ExpertConfig()
        self.expert: CollisionConeExpert | None = None

    def reset(self, env, rows) -> None:
        ws = env.world_state
        if self.expert is None or self.expert.env_config is not env.config:
            self.expert = CollisionConeExpert(env.config, self.expert_config)
            self.expert.reset(ws)
        else:
            self.expert.reset(ws, rows=rows)

    def setpoints(self, env, state) -> np.ndarray:
        if self.expert is None:
            raise RuntimeError("ExpertPolicy.act: call reset(env, rows) after the env's reset")
        return self.expert.act(state)
