"""The search policy (baselines/search.py): avoidance, commitment, formation keeping."""

import numpy as np
from policy_helpers import env_of, fly, random_env, sign_changes, single

from baselines import ExpertConfig
from baselines.policy import ExpertPolicy
from baselines.search import SearchPolicy
from baselines.simple import GoalPolicy
from uav_formation_env import ScenarioConfig
from uav_formation_env.formation import slot_offsets
from uav_formation_env.suites import base_config


def test_search_avoids_a_faster_crossing_obstacle_the_expert_loses():
    """Spec section 9's failure: an obstacle at 1.5 x the UAV's speed crossing from the left onto
    the UAV's path. The expert's tangent law loses separation; the search keeps more than d_C
    and reaches the goal."""
    v, t_c = 56.0, 110.0
    vel = np.array([0.0, -1.5 * v, 0.0])
    sc = single(np.array([v * t_c, 0.0, 0.0]) - vel * t_c, vel, goal=(20000.0, 0.0, 0.0), t_end=500.0)
    d_c = base_config({}).sensor.d_c
    exp, _, _, _ = fly(ExpertPolicy(), env_of([sc]))
    srch, _, _, _ = fly(SearchPolicy(), env_of([sc]))
    assert exp[0]["separation_loss_obstacle"] == 1 and exp[0]["min_separation_obstacle_m"] < d_c
    assert srch[0]["success"] and srch[0]["min_separation_obstacle_m"] > d_c


def test_search_commits_to_its_manoeuvres():
    """Over 150 s of 8 encounters with 2-4 obstacles each, the search's turn rate reverses far
    less often than the spec-5 expert's, whose most-demanding-obstacle rule chatters (measured: 3.1
    against 12.4 reversals per UAV, at most 12); the expert's side latch and joint escape (issue 12)
    chatter less than spec 5 too (measured: 1.0)."""
    seeds = list(range(100, 108))
    counts = {}
    for name, policy in (("search", SearchPolicy()), ("spec", ExpertPolicy(ExpertConfig.paper())),
                         ("expert", ExpertPolicy())):
        env = random_env(seeds)
        real = [(b, i) for b in range(len(seeds)) for i in range(env.scenarios[b].n_uavs)]
        _, _, rate, _ = fly(policy, env, decisions=300)
        counts[name] = np.array([sign_changes(rate[:, b, i]) for b, i in real])
    assert counts["search"].mean() < 0.5 * counts["spec"].mean()
    assert counts["expert"].mean() < 0.5 * counts["spec"].mean()
    assert counts["search"].max() <= 25


def test_search_keeps_the_formation_apart_and_flies_nominal_when_calm():
    """A 3-UAV triangle meeting a head-on obstacle: no loss of separation (obstacle or friendly)
    and, before anything is detected, exactly the GoalPolicy's actions."""
    slots = slot_offsets("triangle", 3, 1800.0)
    sc = ScenarioConfig(name="triangle_head_on", uav_pos=slots, uav_psi=np.zeros(3), uav_gamma=np.zeros(3),
                        obs_pos=np.array([[16000.0, 300.0, 0.0]]), obs_vel=np.array([[-56.0, 0.0, 0.0]]),
                        goal=np.array([25000.0, 0.0, 0.0]), slots=slots, t_end=600.0)
    env = env_of([sc])
    srch, goal = SearchPolicy(), GoalPolicy()
    srch.reset(env, np.arange(1))
    d_rg = env.config.sensor.d_rg
    while env.active.any():
        a = srch.act(env, None)
        ws = env.world_state
        if np.linalg.norm(ws.obs_pos[0, 0] - ws.uav_pos[0], axis=-1).min() >= d_rg:
            np.testing.assert_array_equal(a, goal.act(env, None))
        _, _, _, _, info = env.step(a, observe=False)
    m = info["episode_metrics"][0]
    assert m["success"] and m["separation_loss_obstacle"] == 0 and m["separation_loss_friendly"] == 0
    assert m["min_separation_obstacle_m"] > env.config.sensor.d_c
    assert srch.counts["searched"] > 0
