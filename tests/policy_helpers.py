"""Helpers of the policy tests (test_baselines.py, test_search.py): envs of given encounters, a
fly-to-the-end loop, a single-UAV scenario, a formation whose goal lies behind it, and a count of
turn-direction changes."""

import numpy as np

from baselines import available_policies, make_policy
from uav_formation_env import ScenarioConfig
from uav_formation_env.batch_env import BatchedEnv
from uav_formation_env.config import EncounterConfig
from uav_formation_env.formation import slot_offsets
from uav_formation_env.suites import base_config

#: Encounters whose obstacles start at the detection range, so avoidance starts at once.
NEAR = EncounterConfig(n_uavs=(2, 4), n_obstacles=(2, 4), start_range=(1.0, 1.1))


def policies():
    return [make_policy(name) for name in available_policies()]


def env_of(scenarios, max_uavs=None, max_obstacles=None):
    """A BatchedEnv holding one ScenarioConfig per env (suite decision interval, 0.5 s)."""
    env = BatchedEnv(scenarios[0], len(scenarios), base_config({}), labels=False, max_uavs=max_uavs,
                     max_obstacles=max_obstacles)
    env.reset(observe=False)
    for b, sc in enumerate(scenarios):
        env.reset(rows=[b], options={"scenario": sc}, observe=False)
    return env


def random_env(seeds, max_uavs=6, max_obstacles=8):
    env = BatchedEnv("random", len(seeds), base_config({}), encounter=NEAR, labels=False, max_uavs=max_uavs,
                     max_obstacles=max_obstacles)
    env.reset(seeds=list(seeds), observe=False)
    return env


def fly(policy, env, decisions=None):
    """Run ``policy`` on ``env`` to the end, or for exactly ``decisions`` decisions (ended envs stay
    frozen and keep being acted on).

    Returns: (metrics per env, actions (T, B, N, 2), psi_rate (T, B, N), psi (T, B, N)).
    """
    policy.reset(env, np.arange(env.n_envs))
    mets, acts, rates, psis = [None] * env.n_envs, [], [], []
    while env.active.any() if decisions is None else len(acts) < decisions:
        a = policy.act(env, None)
        acts.append(a)
        _, _, _, _, info = env.step(a, observe=False)
        rates.append(env.state.psi_rate.copy())
        psis.append(env.state.uav_psi.copy())
        for b, m in enumerate(info["episode_metrics"]):
            if m is not None:
                mets[b] = m
    return mets, np.array(acts), np.array(rates), np.array(psis)


def single(obs_pos, obs_vel=None, goal=(30000.0, 0.0, 0.0), t_end=900.0, name="crafted"):
    """One UAV at the origin flying +x toward ``goal``, among the given obstacles."""
    obs_pos = np.array(obs_pos, float).reshape(-1, 3)
    obs_vel = np.zeros_like(obs_pos) if obs_vel is None else np.array(obs_vel, float).reshape(-1, 3)
    return ScenarioConfig(name=name, uav_pos=np.zeros((1, 3)), uav_psi=np.zeros(1), uav_gamma=np.zeros(1),
                          obs_pos=obs_pos, obs_vel=obs_vel, goal=np.array(goal), slots=np.zeros((1, 3)),
                          t_end=t_end)


#: (shape, goal) of :func:`goal_behind` encounters whose nominal guidance loses friendly separation (measured:
#: the goal policy at 499-500 m).
GOAL_BEHIND = (("echelon_right", (-6000.0, 0.0)), ("echelon_right", (-3000.0, 3000.0)),
               ("line_abreast", (-5000.0, 0.0)))


def goal_behind(shape, goal, n=3, spacing=1300.0):
    """``n`` UAVs in ``shape`` flying +x with their goal at ``goal`` (x, y) behind them; the one obstacle
    is static and 127 km away (never detected)."""
    slots = slot_offsets(shape, n, spacing)
    return ScenarioConfig(name="goal_behind", uav_pos=slots, uav_psi=np.zeros(n), uav_gamma=np.zeros(n),
                          obs_pos=np.array([[90000.0, 90000.0, 0.0]]), obs_vel=np.zeros((1, 3)),
                          goal=np.array([*goal, 0.0]), slots=slots, t_end=600.0)


def sign_changes(rate, floor=1e-3):
    r = rate[np.abs(rate) > floor]
    return int(np.sum(np.sign(r[1:]) != np.sign(r[:-1])))
