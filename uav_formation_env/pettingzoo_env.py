"""PettingZoo ParallelEnv over the batched core (B = 1). Dicts exist only at this edge."""

from __future__ import annotations

import collections
import dataclasses
import functools

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec_wrapper
from pettingzoo.utils.wrappers import OrderEnforcingWrapper

from .actions import action_space, actions_from_levels, bad_levels, check_action
from .batch_env import BatchedEnv
from .config import EncounterConfig, EnvConfig
from .render import render_frame


class UAVFormationParallelEnv(ParallelEnv):
    """UAV formation flight with collision avoidance, one agent per UAV.

    Actions: ``Box(-1, 1, (2,))`` per UAV, normalised heading-rate and flight-path-rate commands
    (see :mod:`uav_formation_env.actions`; finite values outside [-1, 1] are clipped, NaN or inf
    raise ``ValueError``); with ``config.action_bins = n``, ``MultiDiscrete([n, n])`` levels (a level
    that is not an integer in [0, n - 1] raises ``ValueError``). Observations: the ego-centric
    vector of :class:`ObsLayout` (``env.layout``). A time-out is a truncation, or with
    ``ObsConfig.time_feature`` (the time left observed) a termination.
    ``reset(seed=, options={"scenario": name | "random" | ScenarioConfig})``.
    ``state()`` is the global state for centralised critics. The expert acts from
    ``env.world_state`` (Assumption 2).

    ``n_uavs`` (``scenario="random"`` only) fixes the formation size of every random encounter, so
    that ``possible_agents`` are exactly the agents present at each reset: the form that TorchRL's
    ``PettingZooWrapper`` needs (its reset reads an observation of every possible agent). It
    replaces the ``n_uavs`` range of ``encounter``.

    ``step`` takes an action for every live agent; actions for possible agents that already left
    the episode are ignored (as ``pettingzoo.utils.aec_to_parallel`` does), names outside
    ``possible_agents`` are refused.

    Raises:
        ValueError: (constructor) a bad argument, e.g. a paper scenario name with a config of another
            encounter (``parallel_env("paper_iv_b", config=make_scenario("unit_vertical"))``).
    """

    metadata = {"name": "uav_formation_v0", "render_modes": ["rgb_array", "human"], "render_fps": 10,
                "is_parallelizable": True}

    def __init__(self, scenario="random", config: EnvConfig | None = None, render_mode: str | None = None,
                 encounter: EncounterConfig | None = None, labels: bool = True, n_uavs: int | None = None):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, "
                             f"got {render_mode!r}")
        if n_uavs is not None:
            if not (isinstance(scenario, str) and scenario == "random"):
                raise ValueError(f"n_uavs applies to scenario='random' only; it must be None for scenario "
                                 f"{getattr(scenario, 'name', scenario)!r}")
            if not (isinstance(n_uavs, (int, np.integer)) and not isinstance(n_uavs, bool) and 1 <= n_uavs <= 6):
                raise ValueError(f"n_uavs must be None or an integer in [1, 6], got {n_uavs!r}")
            encounter = dataclasses.replace(encounter or EncounterConfig(), n_uavs=(int(n_uavs), int(n_uavs)))
        self.core = BatchedEnv(scenario, 1, config, encounter, labels=labels)
        self.render_mode = render_mode
        self.possible_agents = [f"uav_{i}" for i in range(self.core.n_max)]
        self.agent_name_mapping = {a: i for i, a in enumerate(self.possible_agents)}
        self.agents: list[str] = []
        self._obs_space = spaces.Box(-1.0, 1.0, (self.core.layout.size,), np.float32)
        self._act_space = action_space(self.core.config)
        self.state_space = spaces.Box(-1.0, 1.0, (7 * (self.core.n_max + self.core.k_max),), np.float32)
        self._trail: collections.deque = collections.deque()
        self._ended = True

    @property
    def config(self) -> EnvConfig:
        return self.core.config

    @property
    def layout(self):
        return self.core.layout

    @property
    def world_state(self):
        """The WorldState the policy (and the expert) sees: ``delay_s`` old."""
        return self.core.world_state

    @property
    def scenario(self):
        """The ScenarioConfig of the current episode (its ``info`` carries the encounter labels)."""
        return self.core.scenarios[0]

    @functools.cache  # noqa: B019  (one space object per agent, as PettingZoo asks)
    def observation_space(self, agent):
        return self._obs_space

    @functools.cache  # noqa: B019
    def action_space(self, agent):
        return self._act_space

    def reset(self, seed=None, options=None):
        """Start an episode; ``options``: None or a dict, e.g. ``{"scenario": name}``.

        Raises:
            ValueError: ``seed`` not None or an integer >= 0, ``options`` not a dict or None, or a bad
                ``options["scenario"]``.
        """
        obs = self.core.reset(seeds=[seed], options=options)[0]
        alive = self.core.active[0]
        self.agents = [a for a, i in self.agent_name_mapping.items() if alive[i]]
        self._trail = collections.deque([self.core.state.uav_pos[0].copy()], maxlen=2000)  # for render()
        self._ended = False
        return ({a: obs[self.agent_name_mapping[a]] for a in self.agents},
                {a: {} for a in self.agents})

    def step(self, actions):
        if self._ended or not self.agents:
            raise RuntimeError("step() called before reset() or after the episode ended; call reset()")
        if not isinstance(actions, dict):
            raise ValueError(f"actions must be a dict {{agent: action}}, got {type(actions).__name__}")
        agents, idx = self.agents, self.agent_name_mapping
        if not actions.keys() >= set(agents) or not actions.keys() <= idx.keys():
            # names of departed possible agents are fine: clients such as TorchRL act for every possible agent
            unknown, missing = set(actions) - idx.keys(), set(agents) - set(actions)
            raise ValueError(f"actions must have every live agent {agents} and no name outside possible_agents; "
                             f"unknown {sorted(map(str, unknown))}, missing {sorted(missing)}")
        try:
            acts = np.array([actions[a] for a in agents], dtype=float)
        except (ValueError, TypeError, OverflowError):  # ragged or not numbers: find the agent below
            acts = None
        bins = self.core.config.action_bins
        if acts is None or acts.shape != (len(agents), 2) or not np.isfinite(acts).all() or (
                bins and bad_levels(acts, bins).any()):
            for agent in agents:  # name the first bad one
                _check_action(agent, actions[agent], bins)
            acts = np.array([np.asarray(actions[a], dtype=float) for a in agents])  # each one is valid
        if bins:
            acts = actions_from_levels(acts, bins)
        rows = [idx[a] for a in agents]
        arr = np.zeros((1, self.core.n_max, 2))
        arr[0, rows] = acts
        obs, rew, term, trunc, info = self.core.step(arr)
        metrics = info["episode_metrics"][0]
        names = list(info["reward_terms"])
        terms = list(zip(*(v[0].tolist() for v in info["reward_terms"].values())))  # per UAV, Python floats
        d_obs, d_uav = info["d_obs_min"][0].tolist(), info["d_uav_min"][0].tolist()
        rew, term, trunc = rew[0].tolist(), term[0].tolist(), trunc[0].tolist()
        infos = {a: {"reward_terms": dict(zip(names, terms[i])), "d_obs_min": d_obs[i], "d_uav_min": d_uav[i]}
                 for a, i in zip(agents, rows)}
        if metrics is not None:
            for a in agents:
                infos[a]["is_success"] = metrics["success"]
                infos[a]["episode_metrics"] = metrics
        obs = obs[0]
        out = ({a: obs[i] for a, i in zip(agents, rows)}, {a: rew[i] for a, i in zip(agents, rows)},
               {a: term[i] for a, i in zip(agents, rows)}, {a: trunc[i] for a, i in zip(agents, rows)}, infos)
        self.agents = [a for a, i in zip(agents, rows) if not (term[i] or trunc[i])]
        self._ended = not self.agents
        if self.render_mode is not None:
            self._trail.append(self.core.state.uav_pos[0].copy())
            if self.render_mode == "human":
                self.render()
        return out

    def state(self) -> np.ndarray:
        """Global state (7 per UAV slot, 7 per obstacle slot) in the world frame, in [-1, 1]:
        UAV position / (10 d_RG), cos psi, sin psi, gamma / gamma_max, alive; obstacle position /
        (10 d_RG), velocity / v_ref, real."""
        st = self.core.state
        scale = 10 * self.config.sensor.d_rg
        uav = np.concatenate([st.uav_pos[0] / scale, np.cos(st.uav_psi[0])[:, None], np.sin(st.uav_psi[0])[:, None],
                              (st.uav_gamma[0] / self.config.dynamics.gamma_max)[:, None], st.alive[0][:, None]], -1)
        obs = np.concatenate([st.obs_pos[0] / scale, st.obs_vel[0] / self.config.dynamics.speed,
                              st.obs_mask[0][:, None]], -1)
        return np.clip(np.concatenate([uav.ravel(), obs.ravel()]), -1, 1).astype(np.float32)

    def render(self):
        if self.render_mode is None:
            return None
        if self.core.state is None:
            raise RuntimeError("render() before reset()")
        frame = render_frame(self.core.state, 0, self.config.sensor.d_c, list(self._trail),
                             title=f"{self.scenario.name}  t = {self.core.state.t[0] * self.config.dynamics.dt:.1f} s")
        if self.render_mode == "rgb_array":
            return frame
        import matplotlib.pyplot as plt

        plt.figure("uav_formation_v0")
        plt.clf()
        plt.imshow(frame)
        plt.axis("off")
        plt.pause(1.0 / self.metadata["render_fps"])
        return None

    def close(self):
        if self.render_mode == "human":
            import matplotlib.pyplot as plt

            plt.close("uav_formation_v0")


def parallel_env(scenario="random", config: EnvConfig | None = None, render_mode: str | None = None,
                 **kwargs) -> UAVFormationParallelEnv:
    """The PettingZoo ParallelEnv (see :class:`UAVFormationParallelEnv`); ``parallel_env("random", n_uavs=3)``
    is the random scenario at a fixed formation size, for clients that need every possible agent at reset."""
    return UAVFormationParallelEnv(scenario=scenario, config=config, render_mode=render_mode, **kwargs)


def _check_action(agent, action, bins: int = 0) -> None:
    """ValueError naming ``agent`` unless ``action`` is 2 finite numbers, with ``bins`` > 0 two integer
    levels in [0, bins - 1] (the ParallelEnv's rule)."""
    a = check_action(action, f"action of {agent}")
    if bins:
        actions_from_levels(a, bins, f"action of {agent}")


class _ParallelToAEC(parallel_to_aec_wrapper):
    """PettingZoo's parallel-to-AEC conversion, checking each action when its agent gives it.

    The stock wrapper stores an action before the ParallelEnv sees it, so a rejected action stayed
    stored and every later step failed until ``reset()``. Here a rejected action raises before it is
    stored: the env is as it was and the same agent acts again.
    """

    def step(self, action):
        """Give the action of ``agent_selection`` (None for an agent that has left).

        Raises:
            ValueError: the action is not 2 finite numbers (not 2 levels in range); nothing changes.
        """
        agent = self.agent_selection
        if not (self.terminations[agent] or self.truncations[agent]):
            _check_action(agent, action, self.env.core.config.action_bins)
        super().step(action)


def env(scenario="random", config: EnvConfig | None = None, render_mode: str | None = None, **kwargs):
    """The AEC form of :func:`parallel_env`, as ``pettingzoo.utils.parallel_to_aec`` makes it.

    Raises:
        ValueError: as :func:`parallel_env` (constructor), ``reset`` and, for a rejected action, ``step``,
            after which the env is unchanged and the same agent acts again. PettingZoo's order
            enforcement raises AssertionError for ``step`` before ``reset``.
    """
    return OrderEnforcingWrapper(_ParallelToAEC(parallel_env(scenario, config, render_mode, **kwargs)))
