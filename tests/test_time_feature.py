"""ObsConfig.time_feature and RewardConfig.timeout (issue 13, docs/learning.md section 8): the remaining fraction
of the time limit in every UAV's observation, a time-out then a termination (no bootstrap), and a time-out cost."""

import dataclasses

import numpy as np
import pytest

import uav_formation_env as ufe
from training.learned import META_ATTR, load_policy, model_metadata
from training.params import defaults
from training.ppo import make_ppo
from training.vec_env import FormationVecEnv
from uav_formation_env import ScenarioConfig
from uav_formation_env.batch_env import BatchedEnv, random_config
from uav_formation_env.config import ObsConfig, RewardConfig
from uav_formation_env.observations import ObsLayout, observe
from uav_formation_env.suites import base_config

#: decisions of 0.5 s (base_config), so a 5 s limit is 100 physics steps and 10 decisions
T_END = 5.0


def pair(goal_x=30000.0, t_end=T_END, obstacle=None):
    """Two UAVs abreast flying +x at a goal ``goal_x`` m ahead, with an optional static obstacle (x, y, z)."""
    obs = np.zeros((0, 3)) if obstacle is None else np.array([obstacle], float)
    return ScenarioConfig(name="pair", uav_pos=np.array([[0.0, 0.0, 0.0], [0.0, -1500.0, 0.0]]),
                          uav_psi=np.zeros(2), uav_gamma=np.zeros(2), obs_pos=obs, obs_vel=np.zeros_like(obs),
                          goal=np.array([goal_x, 0.0, 0.0]), slots=np.array([[0.0, 0.0, 0.0], [0.0, -1500.0, 0.0]]),
                          t_end=t_end)


def run(scenario, **overrides):
    """Fly straight (zero rate actions) to the end; per decision the time entries (T, N), rewards (T, N), the
    timeout term (T, N), terminated and truncated (T, N), and the metrics of the end."""
    config = base_config(overrides)
    env = BatchedEnv(scenario, 1, config, labels=False)
    obs = env.reset(seeds=[0])
    rows = {"time": [obs[0, :, -1]], "reward": [], "timeout": [], "term": [], "trunc": [], "obs": [obs[0]]}
    metrics = None
    while env.active.any():
        obs, rew, term, trunc, info = env.step(np.zeros((1, 2, 2)))
        rows["time"].append(obs[0, :, -1])
        rows["obs"].append(obs[0])
        for key, v in (("reward", rew), ("timeout", info["reward_terms"]["timeout"]), ("term", term),
                       ("trunc", trunc)):
            rows[key].append(v[0])
        metrics = info["episode_metrics"][0] or metrics
    return {k: np.array(v) for k, v in rows.items()}, metrics, env


def test_the_time_entry_is_one_at_reset_the_fraction_left_mid_episode_and_zero_at_the_limit():
    out, metrics, env = run(pair(), time_feature=True)
    assert metrics["end_reason"] == "timeout" and env.layout.blocks[-1] == ("time", 1, 1)
    assert env.layout.size == ObsLayout.from_config(base_config()).size + 1
    steps = np.arange(len(out["time"])) * 10                       # 10 physics steps per decision
    want = (1.0 - steps / 100).astype(np.float32)
    np.testing.assert_allclose(out["time"], np.repeat(want[:, None], 2, 1), atol=1e-7)
    assert out["time"][0].tolist() == [1.0, 1.0] and out["time"][-1].tolist() == [0.0, 0.0]
    assert len(out["time"]) == 11                                   # reset + 10 decisions


def test_the_time_entry_sits_inside_the_observation_space_and_is_zero_for_absent_uavs():
    env = ufe.parallel_env(pair(), config=base_config({"time_feature": True}), labels=False)
    obs, _ = env.reset(seed=0)
    space = env.observation_space("uav_0")
    assert space.shape == (env.unwrapped.core.layout.size,) and all(space.contains(o) for o in obs.values())
    while env.agents:
        obs, *_ = env.step({a: np.zeros(2, np.float32) for a in env.agents})
        assert all(space.contains(o) for o in obs.values())
    core = BatchedEnv("random", 2, random_config(time_feature=True), labels=False, max_uavs=6)
    o = core.reset(seeds=[1, 2])
    alive = core.state.alive
    assert (o[..., -1][alive] == 1.0).all() and (o[..., -1][~alive] == 0.0).all() and (~alive).any()


def test_defaults_are_unchanged_the_feature_only_appends_and_a_zero_timeout_weight_adds_nothing():
    """Without the flag the observation, rewards and ends are today's; with it the same values plus the time entry,
    and the time-out moves from truncated to terminated."""
    base, _, env0 = run(pair())
    timed, _, _ = run(pair(), time_feature=True)
    assert env0.layout.blocks[-1][0] == "other" and base["obs"].shape[-1] + 1 == timed["obs"].shape[-1]
    np.testing.assert_array_equal(timed["obs"][..., :-1], base["obs"])
    np.testing.assert_array_equal(timed["reward"], base["reward"])
    assert not base["term"].any() and base["trunc"][-1].all() and not base["trunc"][:-1].any()
    assert not timed["trunc"].any() and timed["term"][-1].all() and not timed["term"][:-1].any()
    assert RewardConfig().timeout == 0.0 and ObsConfig().time_feature is False
    assert (base["timeout"] == 0).all()


def test_the_timeout_term_is_paid_by_every_flying_uav_exactly_at_a_time_out():
    cost, _, _ = run(pair(), timeout=300.0)
    free, _, _ = run(pair())
    assert cost["timeout"][-1].tolist() == [-300.0, -300.0] and (cost["timeout"][:-1] == 0).all()
    np.testing.assert_array_equal(cost["reward"][:-1], free["reward"][:-1])
    np.testing.assert_allclose(cost["reward"][-1] - free["reward"][-1], -300.0, rtol=0, atol=1e-9)


@pytest.mark.parametrize("case", ["arrival", "loss"])
def test_no_timeout_cost_on_an_arrival_or_a_loss(case):
    if case == "arrival":  # the goal 2 km ahead, 120 s to get there
        scenario = pair(goal_x=2000.0, t_end=120.0)
    else:  # a static obstacle on the leader's track: lost before the 120 s limit
        scenario = pair(goal_x=30000.0, t_end=120.0, obstacle=(4000.0, 0.0, 0.0))
    out, metrics, _ = run(scenario, timeout=300.0, time_feature=True)
    assert metrics["end_reason"] == ("arrived" if case == "arrival" else "obstacle_loss")
    assert (out["timeout"] == 0).all() and not out["trunc"].any() and out["term"].any()
    assert out["time"][-1].min() > 0.0                              # ended before the limit


@pytest.mark.parametrize("feature", [False, True])
def test_a_time_out_is_truncated_without_the_feature_and_terminated_with_it_in_both_adapters(feature):
    config = base_config({"time_feature": feature})
    pz = ufe.parallel_env(pair(), config=config, labels=False)
    pz.reset(seed=0)
    while pz.agents:
        _, _, term, trunc, _ = pz.step({a: np.zeros(2, np.float32) for a in pz.agents})
    assert term == {"uav_0": feature, "uav_1": feature} and trunc == {"uav_0": not feature, "uav_1": not feature}
    vec = FormationVecEnv(pair(), n_envs=2, config=config)
    vec.seed(0)
    vec.reset()
    for _ in range(10):
        _, _, dones, infos = vec.step(np.zeros((vec.num_envs, 2)))
    assert dones.all() and [i["TimeLimit.truncated"] for i in infos] == [not feature] * 4
    assert all(i["episode_metrics"]["end_reason"] == "timeout" for i in infos)
    if feature:  # the last observation shows the limit reached
        assert all(i["terminal_observation"][-1] == 0.0 for i in infos)


def test_a_model_records_the_time_feature_and_old_metadata_load_without_it(tmp_path):
    config = random_config(time_feature=True)
    env = FormationVecEnv("random", n_envs=1, config=config)
    model = make_ppo(env, {**defaults("ppo"), "n_steps": 8, "batch_size": 8}, seed=0)
    setattr(model, META_ATTR, model_metadata("ppo", config))
    assert model_metadata("ppo", config)["obs"]["time_feature"] is True
    model.save(tmp_path / "timed.zip")
    policy = load_policy(tmp_path / "timed.zip")
    assert policy.obs_config.time_feature and policy.env_config(random_config()).obs.time_feature
    untimed = BatchedEnv("random", 1, random_config(), labels=False)
    with pytest.raises(ValueError, match="expects observations of size 85, this env gives 84"):
        policy.reset(untimed, np.arange(1))
    # a model saved before the flag existed: its metadata has no time_feature, so it observes without time
    plain = random_config()
    env = FormationVecEnv("random", n_envs=1, config=plain)
    model = make_ppo(env, {**defaults("ppo"), "n_steps": 8, "batch_size": 8}, seed=0)
    meta = model_metadata("ppo", plain)
    del meta["obs"]["time_feature"]
    setattr(model, META_ATTR, meta)
    model.save(tmp_path / "old.zip")
    old = load_policy(tmp_path / "old.zip")
    assert old.obs_config == ObsConfig() and not old.env_config(config).obs.time_feature


def test_bad_values_name_the_field():
    with pytest.raises(ValueError, match=r"ObsConfig.time_feature must be True or False, got 1"):
        ObsConfig(time_feature=1)
    with pytest.raises(ValueError, match=r"RewardConfig.timeout must be a finite number in \[-1e\+06, 1e\+06\]"):
        RewardConfig(timeout=float("nan"))
    with pytest.raises(ValueError, match=r"RewardConfig.timeout must be a finite number"):
        random_config(timeout="300")
    env = BatchedEnv("random", 1, random_config(time_feature=True), labels=False)
    env.reset(seeds=[0], observe=False)
    with pytest.raises(ValueError, match=r"observe: the time feature needs .*time_left="):
        observe(env.world_state, env.config, env.layout)
    assert dataclasses.replace(RewardConfig(), timeout=-50.0).timeout == -50.0  # a bonus is a weight too
