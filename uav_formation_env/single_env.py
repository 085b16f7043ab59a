"""Single-agent Gymnasium env ``uav_formation/SingleUAV-v0``: one UAV among moving obstacles.

The same BatchedEnv as the multi-agent adapters, with one UAV and 1 to 4 moving obstacles drawn
by the random encounter generator. Observation and action spaces as for one agent of the
ParallelEnv.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .actions import action_space, actions_from_levels, check_action
from .batch_env import BatchedEnv
from .config import EncounterConfig, EnvConfig
from .render import render_frame

#: Default encounters: one UAV, 1-4 obstacles, all moving (no static approach).
SINGLE_UAV_ENCOUNTER = EncounterConfig(n_uavs=(1, 1), n_obstacles=(1, 4),
                                       approach_weights=(0.25, 0.45, 0.1, 0.2, 0.0))


class SingleUAVEnv(gym.Env):
    """One UAV, moving obstacles: ``reset(seed=)`` draws an encounter, ``step(a)`` flies a decision."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, render_mode: str | None = None, config: EnvConfig | None = None,
                 encounter: EncounterConfig | None = None, labels: bool = True):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        enc = encounter or SINGLE_UAV_ENCOUNTER
        if enc.n_uavs != (1, 1):
            raise ValueError(f"EncounterConfig.n_uavs must be (1, 1) for SingleUAVEnv, got {enc.n_uavs}")
        self.core = BatchedEnv("random", 1, config, enc, labels=labels)
        self.render_mode = render_mode
        self.observation_space = spaces.Box(-1.0, 1.0, (self.core.layout.size,), np.float32)
        self.action_space = action_space(self.core.config)  # MultiDiscrete levels with config.action_bins
        self._done = True

    def reset(self, *, seed=None, options=None):
        """Draw an encounter (``options``: None or a dict, as :meth:`BatchedEnv.reset`).

        Raises:
            ValueError: ``seed`` not None or an integer >= 0, ``options`` not a dict or None, or a bad
                ``options["scenario"]``.
        """
        if seed is not None and not (isinstance(seed, (int, np.integer)) and not isinstance(seed, bool) and seed >= 0):
            raise ValueError(f"seed must be an integer >= 0 or None, got {seed!r}")
        super().reset(seed=None if seed is None else int(seed))  # Gymnasium takes only a Python int
        obs = self.core.reset(seeds=[seed], options=options)
        self._done = False
        return obs[0, 0], {"encounter": dict(self.core.scenarios[0].info)}

    def step(self, action):
        """One decision under ``action`` (2,), normalised to [-1, 1] (finite values outside are clipped), or
        with ``config.action_bins = n`` two integer levels in [0, n - 1].

        Raises:
            RuntimeError: before reset() or after the episode ended. ValueError: not 2 finite numbers
                (not 2 levels in range).
        """
        if self._done:
            raise RuntimeError("step() called before reset() or after the episode ended; call reset()")
        bins = self.core.config.action_bins
        a = check_action(action) if not bins else actions_from_levels(check_action(action), bins)
        obs, rew, term, trunc, info = self.core.step(a[None, None])
        self._done = bool(term[0, 0] or trunc[0, 0])
        out = {"reward_terms": {k: float(v[0, 0]) for k, v in info["reward_terms"].items()}}
        if info["episode_metrics"][0] is not None:
            out["is_success"] = info["episode_metrics"][0]["success"]
            out["episode_metrics"] = info["episode_metrics"][0]
        return obs[0, 0], float(rew[0, 0]), bool(term[0, 0]), bool(trunc[0, 0]), out

    def render(self):
        if self.render_mode == "rgb_array":
            # the state counts physics steps: the title gives the time in seconds, as the ParallelEnv's does
            t_s = self.core.state.t[0] * self.core.config.dynamics.dt
            return render_frame(self.core.state, 0, self.core.config.sensor.d_c, title=f"t = {t_s:.1f} s")
        return None
