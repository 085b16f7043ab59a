"""SB3 VecEnv over the batched core: one row per (env, UAV), for parameter-shared training.

Encounter labels (margins at detection, avoidability) cost about 25 ms per reset, so they are off
by default here (``labels=True`` turns them on; suite entries carry theirs).

Row ``b * N + i`` is UAV i of env b (N = the env's UAV slots). Env b is seeded ``seed + b``.
An env resets in the same step its last agent leaves; the rows then carry
``terminal_observation`` and ``TimeLimit.truncated`` in their infos (and SB3's ``episode``
summary with ``is_success`` and ``episode_metrics``). A UAV that leaves before the others
(arrival, or loss of separation with ``terminate_on_loss=False``) and padding rows of smaller
formations are *inactive*: they return a zero observation, reward 0 and ``done=True`` on every
step until their env resets, so no value is bootstrapped through them. No SuperSuit.
"""

from __future__ import annotations

import time

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv

from uav_formation_env._memory import keep_freed_memory
from uav_formation_env.batch_env import BatchedEnv
from uav_formation_env.config import EncounterConfig, EnvConfig


class FormationVecEnv(VecEnv):
    """SB3 VecEnv with ``n_envs * N`` rows over one :class:`BatchedEnv`."""

    render_mode = None

    def __init__(self, scenario="random", n_envs: int = 8, seed: int | None = None,
                 config: EnvConfig | None = None, encounter: EncounterConfig | None = None,
                 labels: bool = False, reference_policy=None):
        keep_freed_memory()  # large per-step temporaries reuse heap memory (see _memory.py)
        self.core = BatchedEnv(scenario, n_envs, config, encounter, labels=labels,
                               reference_policy=reference_policy)
        self.n_uavs = self.core.n_max
        obs_space = spaces.Box(-1.0, 1.0, (self.core.layout.size,), np.float32)
        act_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        super().__init__(n_envs * self.n_uavs, obs_space, act_space)
        self._seed_base = seed
        self._actions = None
        self._t0 = np.full(n_envs, time.time())

    # -- seeding and reset ----------------------------------------------------------------------
    def seed(self, seed: int | None = None):
        """Seed env b with ``seed + b`` at the next reset; returns the per-row seeds."""
        self._seed_base = seed
        return [None if seed is None else seed + r // self.n_uavs for r in range(self.num_envs)]

    def reset(self):
        b = self.core.n_envs
        seeds = None if self._seed_base is None else [self._seed_base + i for i in range(b)]
        self._seed_base = None  # seeds apply once, as in SB3
        obs = self.core.reset(seeds=seeds)
        self._t0[:] = time.time()
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return self._flat(obs)

    def _flat(self, obs):
        """(rows, obs_dim) view of the core's fresh float32 observations, zeroed in place where the
        UAV is not active."""
        obs[~self.core.active] = 0.0
        return obs.reshape(self.num_envs, -1)

    # -- stepping -------------------------------------------------------------------------------
    def step_async(self, actions):
        a = np.asarray(actions, dtype=float)
        if a.shape != (self.num_envs, 2):
            raise ValueError(f"actions must have shape ({self.num_envs}, 2), one row per (env, UAV), got {a.shape}")
        if not np.isfinite(a).all():  # rows not in an episode may hold anything
            bad = ~np.isfinite(a).all(-1) & self.core.active.reshape(-1)
            if bad.any():
                r = int(np.flatnonzero(bad)[0])
                raise ValueError(f"action of row {r} (env {r // self.n_uavs}, UAV {r % self.n_uavs}) is not "
                                 f"finite: {a[r].tolist()}")
        self._actions = a

    def step_wait(self):
        if self._actions is None:
            raise RuntimeError("step_wait() without step_async()")
        a = self._actions.reshape(self.core.n_envs, self.n_uavs, 2)
        self._actions = None
        active0 = self.core.active.copy()
        _, rew, term, trunc, info = self.core.step(a, observe=False)  # rows not in an episode are ignored
        n = self.n_uavs
        done_agent = term | trunc
        ended = info["ended"].tolist()
        # last observations of the agents that ended (the ended envs' before the same-step reset)
        final = self.core.observe(rows=ended, mask=active0[ended]) if ended else None
        stats = {b: self.core.episode_stats(b) for b in ended}
        t_ep = time.time() - self._t0
        if ended:  # the env's generator stream continues
            self.core.reset(rows=ended, observe=False)
            self._t0[ended] = time.time()
        mask = active0.copy()               # agents that just left keep a real last observation
        mask[ended] = self.core.active[ended]
        obs = self.core.observe(mask=mask)
        where_ended = {b: j for j, b in enumerate(ended)}
        rewards = np.where(active0, rew, 0.0).reshape(-1).astype(np.float32)
        dones = (~active0 | done_agent).reshape(-1)
        zero = np.zeros(self.observation_space.shape, np.float32)
        infos = [{"inactive": True, "terminal_observation": zero} if off else {}  # rows not in an episode
                 for off in (~active0).reshape(-1).tolist()]
        for b, i in np.argwhere(done_agent):  # rows whose agent ended now
            r = b * n + i
            ret, length = stats[b] if b in stats else self.core.episode_stats(b)
            infos[r]["terminal_observation"] = final[where_ended[b], i] if b in where_ended else obs[b, i].copy()
            infos[r]["TimeLimit.truncated"] = bool(trunc[b, i] and not term[b, i])
            infos[r]["episode"] = {"r": float(ret[i]), "l": int(length[i]), "t": round(float(t_ep[b]), 6)}
        for b in ended:
            for i in range(n):
                infos[b * n + i]["is_success"] = info["episode_metrics"][b]["success"]
                infos[b * n + i]["episode_metrics"] = info["episode_metrics"][b]
        return self._flat(obs), rewards, dones, infos

    # -- VecEnv plumbing ------------------------------------------------------------------------
    def close(self):
        return None

    def get_attr(self, attr_name, indices=None):
        return [getattr(self, attr_name)] * len(self._get_indices(indices))

    def set_attr(self, attr_name, value, indices=None):
        setattr(self, attr_name, value)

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
    """SB3 VecEnv with ``n_envs`` envs x N UAV rows; env b seeded ``seed + b``."""
    env = FormationVecEnv(scenario, n_envs, seed=None, **kwargs)
    env.seed(seed)
    return env
