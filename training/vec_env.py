"""SB3 VecEnv over the batched core: one row per (env, UAV), for parameter-shared training.

Encounter labels (margins at detection, avoidability) cost about 25 ms per reset, so they are off
by default here (``labels=True`` turns them on; suite entries carry theirs).

Every row is a real UAV: there are no padding rows. With ``scenario="random"`` env b flies
formations of one fixed size for its whole life, ``n_b = lo + b % (hi - lo + 1)`` over
``EncounterConfig.n_uavs = (lo, hi)`` (so with fewer envs than sizes only the smallest sizes
fly), and the VecEnv has ``sum_b n_b`` rows, env-major: rows ``offset_b .. offset_b + n_b - 1``
are UAVs 0 .. n_b - 1 of env b (``row_env``, ``row_uav``). A paper scenario or ScenarioConfig
gives every env its UAV count. Env b is seeded ``seed + b``.

A row's episode is its env's episode: ``done[r]`` is True once, in the step where the env's
episode ends, and the env resets in that same step. The rows then carry
``terminal_observation`` (the UAV's real last observation), ``TimeLimit.truncated``, SB3's
``episode`` summary (``r``: the UAV's return, ``l``: the row episode's length in decisions, the
figure VecMonitor and ``evaluate_policy`` count; ``t``: seconds), ``uav_decisions`` (the decisions
the UAV flew), ``is_success`` and ``episode_metrics``. A UAV that leaves before its env's episode
ends (arrival, or loss of separation with ``terminate_on_loss=False``) takes its last reward in
the step it leaves; until the env's episode ends its row returns reward 0, ``done=False`` and its
last real observation (VecNormalize's statistics see real observations), and its actions are
ignored. Its episode is terminated, never truncated. No SuperSuit.

A time-out is ``TimeLimit.truncated`` (SB3 bootstraps the value of its terminal observation) unless
``ObsConfig.time_feature`` is on: the observation then holds the time left, the limit is part of the
state, and a time-out is a real termination (``TimeLimit.truncated`` False, no bootstrap), so
``RewardConfig.timeout`` is the whole cost of it.
"""

from __future__ import annotations

import time

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv

from uav_formation_env._memory import keep_freed_memory
from uav_formation_env.actions import action_space, actions_from_levels
from uav_formation_env.batch_env import BatchedEnv
from uav_formation_env.config import EncounterConfig, EnvConfig


def _check_seed(seed):
    if seed is not None and not (isinstance(seed, (int, np.integer)) and not isinstance(seed, bool) and seed >= 0):
        raise ValueError(f"seed must be None or an integer >= 0, got {seed!r}")


def formation_sizes(n_envs: int, encounter: EncounterConfig) -> list[int]:
    """The fixed formation size of each of ``n_envs`` random envs: spread over ``encounter.n_uavs``."""
    lo, hi = (int(x) for x in encounter.n_uavs)
    return [lo + b % (hi - lo + 1) for b in range(n_envs)]


class FormationVecEnv(VecEnv):
    """SB3 VecEnv with one row per real UAV over one :class:`BatchedEnv` (see the module docstring)."""

    render_mode = None

    def __init__(self, scenario="random", n_envs: int = 8, seed: int | None = None,
                 config: EnvConfig | None = None, encounter: EncounterConfig | None = None,
                 labels: bool = False, reference_policy=None):
        _check_seed(seed)
        keep_freed_memory()  # large per-step temporaries reuse heap memory (see _memory.py)
        if isinstance(scenario, str) and scenario == "random" and isinstance(n_envs, (int, np.integer)) \
                and n_envs >= 1 and (encounter is None or isinstance(encounter, EncounterConfig)):
            sizes = formation_sizes(int(n_envs), encounter or EncounterConfig())
            self.core = BatchedEnv(scenario, n_envs, config, encounter, labels=labels, max_uavs=max(sizes),
                                   reference_policy=reference_policy, env_n_uavs=sizes)
        else:  # BatchedEnv validates the arguments and names the bad one
            self.core = BatchedEnv(scenario, n_envs, config, encounter, labels=labels,
                                   reference_policy=reference_policy)
            sizes = [self.core.n_max] * self.core.n_envs
        self.sizes = np.asarray(sizes, dtype=np.int64)
        #: (R,) env and UAV slot of every row; ``_flat``: the row's index in the core's (B * N_max) arrays
        self.row_env = np.repeat(np.arange(len(sizes)), self.sizes)
        self.offsets = np.concatenate([[0], np.cumsum(self.sizes)[:-1]])
        self.row_uav = np.arange(len(self.row_env)) - self.offsets[self.row_env]
        self._flat = self.row_env * self.core.n_max + self.row_uav
        self._all_rows = bool((self.sizes == self.core.n_max).all())  # no padding inside the core: rows are views
        obs_space = spaces.Box(-1.0, 1.0, (self.core.layout.size,), np.float32)
        act_space = action_space(self.core.config)  # a Box, or MultiDiscrete levels with config.action_bins
        self._bins = int(self.core.config.action_bins)
        super().__init__(len(self.row_env), obs_space, act_space)
        self._seed_base = seed
        self._actions = None
        self._last_obs = None
        self._t0 = np.full(self.core.n_envs, time.time())

    # -- seeding and reset ----------------------------------------------------------------------
    def seed(self, seed: int | None = None):
        """Seed env b with ``seed + b`` at the next reset; returns the per-row seeds."""
        _check_seed(seed)
        self._seed_base = seed
        return [None if seed is None else seed + int(b) for b in self.row_env]

    def reset(self):
        b = self.core.n_envs
        seeds = None if self._seed_base is None else [self._seed_base + i for i in range(b)]
        self._seed_base = None  # seeds apply once, as in SB3
        obs = self._rows(self.core.reset(seeds=seeds, options=self._env_options()))
        self._reset_options()  # options apply once, as in SB3
        self._last_obs = np.zeros_like(obs)  # row r's last real observation, written when its UAV leaves
        self._t0[:] = time.time()
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return obs

    def _env_options(self) -> list[dict]:
        """The reset options of each env from :meth:`set_options`' per-row list (SB3 keeps it in
        ``_options``); the rows of one env share its episode, so they must carry the same options.

        Raises:
            ValueError: two rows of one env with different options, naming the env and its rows.
        """
        opts = self._options
        if len(opts) != self.num_envs:
            raise ValueError(f"set_options: expected one dict per row ({self.num_envs}), got {len(opts)}")
        out = [opts[r] for r in self.offsets]
        for b, first in enumerate(self.offsets):
            rows = range(first, first + int(self.sizes[b]))
            if any(opts[r] != out[b] for r in rows):
                raise ValueError(f"set_options: rows {rows.start}-{rows.stop - 1} are the UAVs of env {b} and share "
                                 f"one episode, so they need the same options; got {[opts[r] for r in rows]}")
        return out

    def _rows(self, a: np.ndarray) -> np.ndarray:
        """(R, ...) rows of a core array (B, N_max, ...) (a view when every env fills N_max, else a copy)."""
        flat = a.reshape((-1,) + a.shape[2:])
        return flat if self._all_rows else flat[self._flat]

    # -- stepping -------------------------------------------------------------------------------
    def step_async(self, actions):
        """Actions (R, 2): normalised (Box), or integer levels with ``action_bins`` (rows whose UAV has
        left may hold anything)."""
        if self._bins:
            actions = self._levels_to_actions(actions)
        a = np.asarray(actions, dtype=float)
        if a.shape != (self.num_envs, 2):
            raise ValueError(f"actions must have shape ({self.num_envs}, 2), one row per (env, UAV), got {a.shape}")
        if self._last_obs is None:
            raise RuntimeError("call reset() before step()")
        if not np.isfinite(a).all():  # rows whose UAV has left may hold anything
            bad = ~np.isfinite(a).all(-1) & self._rows(self.core.active)
            if bad.any():
                r = int(np.flatnonzero(bad)[0])
                raise ValueError(f"action of row {r} (env {self.row_env[r]}, UAV {self.row_uav[r]}) is not "
                                 f"finite: {a[r].tolist()}")
        self._actions = a

    def _levels_to_actions(self, levels) -> np.ndarray:
        """(R, 2) normalised actions of integer levels (R, 2); the live rows' levels are checked."""
        k = np.asarray(levels)
        if k.shape != (self.num_envs, 2):
            raise ValueError(f"actions must have shape ({self.num_envs}, 2), one row per (env, UAV), got {k.shape}")
        live = self._rows(self.core.active)
        a = np.zeros((self.num_envs, 2))
        a[live] = actions_from_levels(k[live], self._bins, "actions (levels) of the live rows")
        return a

    def step_wait(self):
        if self._actions is None:
            raise RuntimeError("step_wait() without step_async()")
        core = self.core
        if self._all_rows:
            a = self._actions
        else:
            a = np.zeros((core.n_envs * core.n_max, 2))
            a[self._flat] = self._actions
        self._actions = None
        active0 = core.active.copy()
        _, rew, term, trunc, info = core.step(a.reshape(core.n_envs, core.n_max, 2), observe=False)
        ended = info["ended"].tolist()
        # last observations of the agents in the ended envs (before the same-step reset)
        final = core.observe(rows=ended, mask=active0[ended]) if ended else None
        stats = {b: core.episode_stats(b) for b in ended}
        t_ep = time.time() - self._t0
        if ended:  # the env's generator stream continues
            core.reset(rows=ended, observe=False)
            self._t0[ended] = time.time()
        mask = active0.copy()               # agents that just left keep a real last observation
        mask[ended] = core.active[ended]
        obs = self._rows(core.observe(mask=mask))
        env_ended = np.zeros(core.n_envs, bool)
        env_ended[ended] = True
        dones = env_ended[self.row_env]
        live0 = self._rows(active0)
        waiting = ~live0 & ~dones  # left earlier, their env still running: their last real observation
        if waiting.any():
            np.copyto(obs, self._last_obs, where=waiting[:, None])
        left = live0 & ~self._rows(core.active) & ~dones  # left now: keep the real last observation
        if left.any():
            self._last_obs[left] = obs[left]
        rewards = self._rows(rew).astype(np.float32)  # 0 where the UAV was not in its episode
        infos = [{} for _ in range(self.num_envs)]
        for j, b in enumerate(ended):  # the rows of the envs whose episode ended now
            ret, length = stats[b]
            metrics = info["episode_metrics"][b]
            n_b, off = int(self.sizes[b]), int(self.offsets[b])
            env_len = int(length[:n_b].max())  # the last UAV to leave flew the whole episode
            for i in range(n_b):
                flying = bool(active0[b, i])
                infos[off + i] = {
                    "terminal_observation": final[j, i] if flying else self._last_obs[off + i].copy(),
                    "TimeLimit.truncated": flying and bool(trunc[b, i] and not term[b, i]),
                    "episode": {"r": float(ret[i]), "l": env_len, "t": round(float(t_ep[b]), 6)},
                    "uav_decisions": int(length[i]),
                    "is_success": metrics["success"], "episode_metrics": metrics}
        return obs, rewards, dones, infos

    # -- VecEnv plumbing: every row's env is the one core ------------------------------------------
    def close(self):
        return None

    def get_attr(self, attr_name, indices=None):
        return [getattr(self.core, attr_name)] * len(self._get_indices(indices))

    def set_attr(self, attr_name, value, indices=None):
        setattr(self.core, attr_name, value)

    def env_method(self, method_name, *method_args, indices=None, **method_kwargs):
        result = getattr(self.core, method_name)(*method_args, **method_kwargs)
        return [result] * len(self._get_indices(indices))

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False] * len(self._get_indices(indices))

    def _get_indices(self, indices):
        if indices is None:
            return range(self.num_envs)
        return [indices] if isinstance(indices, int) else list(indices)


def make_vec_env(scenario="random", n_envs: int = 8, seed: int | None = None, **kwargs) -> FormationVecEnv:
    """SB3 VecEnv with one row per UAV of ``n_envs`` envs; env b seeded ``seed + b`` (see the module docstring).

    Raises:
        ValueError: ``seed`` not None or an integer >= 0, or a bad env argument.
    """
    _check_seed(seed)
    env = FormationVecEnv(scenario, n_envs, seed=None, **kwargs)
    env.seed(seed)
    return env
