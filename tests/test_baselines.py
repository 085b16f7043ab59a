"""Scripted baselines behind the policy protocol: contracts, the no-avoidance equivalence, APF's
local minimum, search against a faster crossing obstacle, and the registry."""

import math

import numpy as np
import pytest
from policy_helpers import env_of, fly, policies, random_env, sign_changes, single

import baselines
from baselines import POLICY_NAMES, available_policies, make_policy
from baselines.expert import ExpertConfig
from baselines.orca import ORCAConfig
from baselines.policy import ExpertPolicy, Policy
from baselines.potential_field import APFConfig, PotentialFieldPolicy
from baselines.search import SearchConfig, SearchPolicy
from baselines.simple import GoalPolicy
from uav_formation_env import ScenarioConfig
from uav_formation_env.batch_env import BatchedEnv
from uav_formation_env.formation import slot_offsets
from uav_formation_env.suites import base_config

# ------------------------------------------------------------------------------------------------
# protocol contract


@pytest.mark.parametrize("policy", policies(), ids=lambda p: p.name)
def test_protocol_contract_with_padding_and_inactive_uavs(policy):
    """(B, N, 2) finite actions in [-1, 1] for B = 3 envs padded to 6 UAVs and 8 obstacles, through
    detections and ended episodes (their rows are inactive; acting on them stays valid)."""
    assert isinstance(policy, Policy) and policy.name in POLICY_NAMES
    env = random_env([3, 4, 5])
    assert not env.active[:, 4:].any()                  # padding slots: at most 4 UAVs here
    _, acts, _, _ = fly(policy, env, decisions=120)
    assert acts.shape == (120, 3, 6, 2)
    assert np.isfinite(acts).all() and (np.abs(acts) <= 1.0).all()
    assert (np.abs(acts) > 0.5).any()          # it steers (every encounter here is a threat)


@pytest.mark.parametrize("policy", policies(), ids=lambda p: p.name)
def test_reset_of_a_subset_restarts_only_those_envs(policy):
    """After 60 decisions, env 1 is reset: its actions then equal a fresh run of its scenario,
    and env 0 goes on exactly as if nothing had happened."""
    ref = random_env([11, 12])
    scs = list(ref.scenarios)
    _, ref_acts, _, _ = fly(policy, ref, decisions=100)
    env = env_of(scs, max_uavs=6, max_obstacles=8)
    policy.reset(env, np.arange(2))
    acts = []
    for t in range(100):
        if t == 60:
            env.reset(rows=[1], options={"scenario": scs[1]}, observe=False)
            policy.reset(env, np.array([1]))
        acts.append(policy.act(env, None))
        env.step(acts[-1], observe=False)
    acts = np.array(acts)
    np.testing.assert_array_equal(acts[:, 0], ref_acts[:, 0])
    np.testing.assert_array_equal(acts[60:, 1], ref_acts[:40, 1])


@pytest.mark.parametrize("policy", policies(), ids=lambda p: p.name)
def test_deterministic_and_independent_of_the_batch(policy):
    """The same encounters give the same actions twice, and an env's actions do not depend on the
    other envs of its batch or on the padding (env 2 alone, unpadded, acts the same)."""
    _, a1, _, _ = fly(policy, random_env([21, 22, 23]), decisions=80)
    _, a2, _, _ = fly(policy, random_env([21, 22, 23]), decisions=80)
    np.testing.assert_array_equal(a1, a2)
    sc = random_env([21, 22, 23]).scenarios[2]
    _, alone, _, _ = fly(policy, env_of([sc]), decisions=80)
    n, t = sc.n_uavs, len(alone)
    np.testing.assert_allclose(alone[:, 0], a1[:t, 2, :n], atol=1e-9)


# ------------------------------------------------------------------------------------------------
# GoalPolicy: the no-avoidance counterfactual


def test_goal_policy_equals_the_expert_without_obstacles():
    """A 4-UAV V with no obstacle: the expert's actions and GoalPolicy's are identical at every
    decision of the whole episode, which succeeds."""
    slots = slot_offsets("v", 4, 1800.0)
    sc = ScenarioConfig(name="no_obstacles", uav_pos=slots + [0.0, 300.0, 0.0], uav_psi=np.full(4, 0.2),
                        uav_gamma=np.zeros(4), obs_pos=np.zeros((0, 3)), obs_vel=np.zeros((0, 3)),
                        goal=np.array([15000.0, 2000.0, 300.0]), slots=slots, t_end=500.0)
    env = env_of([sc])
    expert, goal = ExpertPolicy(), GoalPolicy()
    expert.reset(env, np.arange(1))
    goal.reset(env, np.arange(1))
    steps = 0
    while env.active.any():
        a = expert.act(env, None)
        np.testing.assert_array_equal(goal.act(env, None), a)
        _, _, _, _, info = env.step(a, observe=False)
        steps += 1
    assert steps > 400 and info["episode_metrics"][0]["success"]


def test_goal_policy_flies_straight_through_paper_iv_b():
    env = BatchedEnv("paper_iv_b", 1, labels=False)
    env.reset(observe=False)
    mets, acts, _, _ = fly(GoalPolicy(), env)
    m = mets[0]
    assert m["separation_loss_obstacle"] > 0 and m["min_separation_obstacle_m"] < env.config.sensor.d_c
    assert not m["success"] and m["episode_length_s"] < 150.0   # lost at the head-on obstacle


# ------------------------------------------------------------------------------------------------
# APF: what the classic field does on crafted encounters


def test_apf_is_trapped_before_a_passable_gap_and_wobbles_through_a_wider_one():
    """Two static obstacles 3,300 m either side of the goal line (a gap the straight path clears,
    3,300 m > d_C): the field's symmetric minimum in front of the gap traps APF, which circles at
    the rate limit for the rest of the episode; at 4,000 m it passes but its turn rate keeps
    reversing. The expert flies straight through both. With one obstacle dead ahead, APF turns
    about (the attraction and repulsion cancel on the goal line) and detours far longer."""
    scs = [single([[12000.0, 3300.0, 0.0], [12000.0, -3300.0, 0.0]]),
           single([[12000.0, 4000.0, 0.0], [12000.0, -4000.0, 0.0]]),
           single([[12000.0, 0.0, 0.0]])]
    apf, apf_acts, apf_rate, apf_psi = fly(PotentialFieldPolicy(), env_of(scs))
    exp, _, exp_rate, exp_psi = fly(ExpertPolicy(), env_of(scs))
    # the narrow gap: a trap, about 20 full circles, no arrival
    assert not apf[0]["success"] and apf[0]["episode_length_s"] == 900.0
    assert apf[0]["separation_loss_obstacle"] == 0 and apf[0]["rate_saturation_fraction"] > 0.7
    assert np.abs(np.diff(np.unwrap(apf_psi[:, 0, 0]))).sum() > 10 * 2 * np.pi
    assert exp[0]["success"] and exp[0]["min_separation_obstacle_m"] > 3299.0
    assert sign_changes(exp_rate[:, 0, 0]) == 0
    # the wider gap: through, but wobbling
    assert apf[1]["success"] and sign_changes(apf_rate[:, 1, 0]) >= 6
    assert exp[1]["success"] and sign_changes(exp_rate[:, 1, 0]) == 0
    # dead ahead: APF turns about (heading beyond 90 deg off the goal direction), the expert does not
    assert np.abs(apf_psi[:, 2, 0]).max() > np.pi / 2 > np.abs(exp_psi[:, 2, 0]).max()
    assert apf[2]["time_to_goal_s"] > exp[2]["time_to_goal_s"] + 30.0


# ------------------------------------------------------------------------------------------------
# search


# ------------------------------------------------------------------------------------------------
# registry and configuration errors


def test_registry():
    assert POLICY_NAMES == ("expert", "search", "goal", "apf", "orca")
    avail = available_policies()
    assert set(avail) <= set(POLICY_NAMES) and {"expert", "search", "goal", "apf"} <= set(avail)
    assert ("orca" in avail) == baselines.orca.orca_available()
    for name in avail:
        p = make_policy(name)
        assert p.name == name and isinstance(p, Policy)
    assert make_policy("search", config=SearchConfig(replan_s=2.0)).config.replan_s == 2.0
    with pytest.raises(ValueError, match="unknown policy 'ppo'.*'expert', 'search', 'goal', 'apf', 'orca'"):
        make_policy("ppo")
    with pytest.raises(ValueError, match="bad arguments for policy 'apf'"):
        make_policy("apf", gain=2.0)
    with pytest.raises(ValueError, match="config must be a SearchConfig"):
        make_policy("search", config=APFConfig())


def test_orca_without_its_library(monkeypatch):
    monkeypatch.setattr(baselines.orca, "rvo23d", None)
    assert "orca" not in available_policies()
    with pytest.raises(ImportError, match=r'pip install -e "\.\[orca\]"'):
        make_policy("orca")


@pytest.mark.parametrize("cls, field, value, message", [
    (APFConfig, "eta", -1.0, r"APFConfig.eta must be a finite number >= 0"),
    (APFConfig, "influence_frac", 1.5, r"APFConfig.influence_frac must be a number in \(0, 1\]"),
    (APFConfig, "k_psi", math.nan, r"APFConfig.k_psi must be a finite number > 0"),
    (SearchConfig, "plan_dt", 0.0, r"SearchConfig.plan_dt must be a finite number > 0"),
    (SearchConfig, "hold_s", (), r"SearchConfig.hold_s must be a non-empty tuple"),
    (SearchConfig, "hold_s", (10.0, -1.0), r"SearchConfig.hold_s must be a non-empty tuple"),
    (SearchConfig, "keep_margin", 0.2, r"SearchConfig.keep_margin must be in \[0, sep_margin = 0.05\]"),
    (SearchConfig, "horizon_max", 10.0, r"SearchConfig.horizon_max must be in \[horizon_min = 60.0, 3600\]"),
    (SearchConfig, "friendly_margin", 0.5, r"SearchConfig.friendly_margin must be a number >= 1"),
    (SearchConfig, "heading_step_deg", 0.0, r"SearchConfig.heading_step_deg must be in \[1, 90\]"),
    (SearchConfig, "lead_alternatives", 2.5, r"SearchConfig.lead_alternatives must be an integer in \[0, 1000\]"),
    (SearchConfig, "lead_alternatives", -1, r"SearchConfig.lead_alternatives must be an integer in \[0, 1000\]"),
])
def test_config_errors_name_the_field_and_range(cls, field, value, message):
    with pytest.raises(ValueError, match=message):
        cls(**{field: value})


def test_policies_need_a_reset_first():
    env = random_env([1])
    with pytest.raises(RuntimeError, match="reset"):
        SearchPolicy().act(env, None)
    with pytest.raises(RuntimeError, match="reset"):
        ExpertPolicy().act(env, None)


# ------------------------------------------------------------------------------------------------
# ORCA (optional extra)


def test_orca_config_errors_and_avoidance():
    pytest.importorskip("rvo23d")
    from baselines.orca import ORCAConfig, ORCAPolicy

    with pytest.raises(ValueError, match=r"ORCAConfig.max_neighbors must be an integer in \[1, 256\]"):
        ORCAConfig(max_neighbors=0)
    with pytest.raises(ValueError, match=r"ORCAConfig.time_horizon must be a finite number > 0"):
        ORCAConfig(time_horizon=-1.0)
    # a head-on obstacle at the UAV's speed, slightly off the line: ORCA turns away and keeps d_C
    sc = single([[16000.0, 200.0, 0.0]], [[-56.0, 0.0, 0.0]], goal=(25000.0, 0.0, 0.0), t_end=600.0)
    orca, _, _, psi = fly(ORCAPolicy(), env_of([sc]))
    assert orca[0]["min_separation_obstacle_m"] > base_config({}).sensor.d_c and orca[0]["success"]
    assert np.abs(psi[:, 0, 0]).max() > np.radians(20.0)


@pytest.mark.parametrize("cls", [APFConfig, ORCAConfig, SearchConfig, ExpertConfig])
def test_scripted_configs_share_the_nominal_gains_and_their_checks(cls):
    """The Eq. (23) gains and freeze radius are one base class: same defaults, errors name the class."""
    from uav_formation_env.guidance import FREEZE_RADIUS, K_GAMMA, K_PSI, NominalGains

    c = cls()
    assert isinstance(c, NominalGains) and (c.k_psi, c.k_gamma, c.freeze_radius) == (K_PSI, K_GAMMA, FREEZE_RADIUS)
    with pytest.raises(ValueError, match=rf"{cls.__name__}\.k_gamma must be a finite number > 0"):
        cls(k_gamma=0.0)
    with pytest.raises(ValueError, match=rf"{cls.__name__}\.freeze_radius"):
        cls(freeze_radius=float("nan"))
