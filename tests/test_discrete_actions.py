"""Discrete actions (``EnvConfig.action_bins``): spaces, the level map, bad input, cross-entropy cloning."""

import json

import numpy as np
import pytest
import torch
from gymnasium import spaces

from uav_formation_env import env as aec_env
from uav_formation_env import parallel_env
from uav_formation_env.actions import action_space, actions_from_levels, level_actions, nearest_levels
from uav_formation_env.batch_env import BatchedEnv, random_config
from uav_formation_env.single_env import SingleUAVEnv

pytest.importorskip("stable_baselines3")

from training.cli import main  # noqa: E402
from training.imitation import BCTrainer, as_tensors  # noqa: E402
from training.learned import META_ATTR, LearnedPolicy, load_model, load_policy, model_metadata  # noqa: E402
from training.vec_env import make_vec_env  # noqa: E402


@pytest.mark.parametrize("bins", [1, 2, 4, 102, 103, -1, 3.0, True, "21", None])
def test_action_bins_outside_its_range_is_refused_naming_the_field(bins):
    with pytest.raises(ValueError, match=r"EnvConfig.action_bins must be 0 \(continuous actions\) or an odd integer "
                                         r"in \[3, 101\]"):
        random_config(action_bins=bins)


def test_spaces_follow_action_bins():
    box = spaces.Box(-1.0, 1.0, (2,), np.float32)
    assert action_space(random_config()) == box
    assert action_space(random_config(action_bins=21)) == spaces.MultiDiscrete([21, 21])
    cfg = random_config(action_bins=5)
    pz = parallel_env("random", config=cfg, n_uavs=2)
    assert pz.action_space("uav_0") == spaces.MultiDiscrete([5, 5])
    assert parallel_env("random", n_uavs=2).action_space("uav_0") == box
    assert SingleUAVEnv(config=cfg).action_space == spaces.MultiDiscrete([5, 5])
    assert make_vec_env("random", n_envs=2, seed=0, config=cfg).action_space == spaces.MultiDiscrete([5, 5])
    assert make_vec_env("random", n_envs=2, seed=0).action_space == box


def test_level_map_spans_minus_one_to_one_and_rounds_to_the_nearest_level():
    n = 21
    k = np.arange(n)
    a = level_actions(k, n)
    assert a[0] == -1.0 and a[n // 2] == 0.0 and a[-1] == 1.0
    np.testing.assert_allclose(np.diff(a), 2 / (n - 1))
    assert (nearest_levels(a, n) == k).all()                               # a level's action maps back to it
    x = np.random.default_rng(0).uniform(-1, 1, 10_000)
    err = np.abs(level_actions(nearest_levels(x, n), n) - x)
    assert err.max() <= 1 / (n - 1) + 1e-12                                # half a level step at most
    assert (nearest_levels([-3.0, 7.0, 0.04, 0.06], n) == [0, 20, 10, 11]).all()  # clipped first, then rounded
    assert nearest_levels(np.zeros((4, 3, 2)), n).shape == (4, 3, 2)


@pytest.mark.parametrize("bad", [[0, 21], [-1, 3], [2.5, 3], [np.nan, 3], [True, False], "ab"])
def test_levels_outside_range_are_refused_by_name(bad):
    with pytest.raises(ValueError, match=r"action of uav_0 must be integer levels in \[0, 20\] \(action_bins = 21\)"):
        actions_from_levels(bad, 21, "action of uav_0")
    assert actions_from_levels(np.array([0.0, 20.0]), 21).tolist() == [-1.0, 1.0]   # integer-valued floats


def _run_parallel(cfg, acts_of, steps=6):
    env = parallel_env("random", config=cfg, n_uavs=3, labels=False)
    obs, _ = env.reset(seed=4)
    out = []
    for t in range(steps):
        obs, rew, *_ = env.step({a: acts_of(t, i) for i, a in enumerate(env.agents)})
        out.append((np.stack(list(obs.values())), np.array(list(rew.values()))))
    return out


def test_the_adapters_fly_a_level_as_its_continuous_action_bit_for_bit():
    n = 7
    levels = lambda t, i: np.array([(t + 2 * i) % n, (3 * t + i) % n])  # noqa: E731
    cont = lambda t, i: level_actions(levels(t, i), n)  # noqa: E731
    for mode in ("rate", "setpoint"):
        disc = _run_parallel(random_config(action_mode=mode, action_bins=n), levels)
        box = _run_parallel(random_config(action_mode=mode), cont)
        for (o1, r1), (o2, r2) in zip(disc, box):
            assert np.array_equal(o1, o2) and np.array_equal(r1, r2)
    # the VecEnv: one row per UAV
    ve_d = make_vec_env("random", n_envs=3, seed=1, config=random_config(action_bins=n))
    ve_c = make_vec_env("random", n_envs=3, seed=1)
    ve_d.reset(), ve_c.reset()
    rows = ve_d.num_envs
    for t in range(5):
        k = np.stack([levels(t, r) for r in range(rows)])
        o1, r1, *_ = ve_d.step(k)
        o2, r2, *_ = ve_c.step(level_actions(k, n))
        assert np.array_equal(o1, o2) and np.array_equal(r1, r2)
    # the single-UAV env
    s_d, s_c = SingleUAVEnv(config=random_config(action_bins=n)), SingleUAVEnv()
    s_d.reset(seed=2), s_c.reset(seed=2)
    for t in range(5):
        o1, r1, *_ = s_d.step(levels(t, 0))
        o2, r2, *_ = s_c.step(cont(t, 0))
        assert np.array_equal(o1, o2) and r1 == r2


def test_the_adapters_refuse_levels_out_of_range_naming_the_agent():
    cfg = random_config(action_bins=5)
    env = parallel_env("random", config=cfg, n_uavs=2, labels=False)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action of uav_1 must be integer levels in \[0, 4\]"):
        env.step({"uav_0": [2, 2], "uav_1": [2, 5]})
    with pytest.raises(ValueError, match=r"action of uav_0 must be integer levels in \[0, 4\].*got 1.5"):
        env.step({"uav_0": [1.5, 2], "uav_1": [2, 2]})
    env.step({"uav_0": np.array([0, 4]), "uav_1": [2, 2]})              # valid levels still fly
    aec = aec_env("random", config=cfg, n_uavs=2, labels=False)
    aec.reset(seed=0)
    with pytest.raises(ValueError, match=r"action of uav_0 must be integer levels"):
        aec.step(np.array([7, 0]))
    single = SingleUAVEnv(config=cfg)
    single.reset(seed=0)
    with pytest.raises(ValueError, match=r"action must be integer levels in \[0, 4\]"):
        single.step([-1, 0])
    ve = make_vec_env("random", n_envs=2, seed=0, config=cfg)
    ve.reset()
    with pytest.raises(ValueError, match=r"actions \(levels\) of the live rows must be integer levels in \[0, 4\]"):
        ve.step(np.array([[0, 0], [9, 0], [0, 0]]))


def _discrete_model(bins=5, arch=(16,)):
    from stable_baselines3 import PPO

    cfg = random_config(action_bins=bins)
    model = PPO("MlpPolicy", make_vec_env("random", n_envs=1, seed=0, config=cfg), seed=0, device="cpu",
                policy_kwargs={"net_arch": list(arch)})
    setattr(model, META_ATTR, model_metadata("bc", cfg))
    return model, cfg


def test_a_classifier_takes_the_majority_side_where_a_regression_averages_it_away():
    """Labels +0.8 (60 %) and -0.8 (40 %) on one observation: the MSE clone turns at the average 0.16,
    the cross-entropy clone at the majority's level, 0.8."""
    rng = np.random.default_rng(0)
    model, _ = _discrete_model(bins=11)
    d = model.observation_space.shape[0]
    obs = np.zeros((2000, d), np.float32)
    side = np.where(rng.permutation(2000) < 1200, 0.8, -0.8)
    labels = np.stack([side, np.zeros(2000)], -1).astype(np.float32)
    ce = BCTrainer(model.policy, learning_rate=1e-2, batch_size=250, seed=0, loss="ce")
    first = ce.loss(*as_tensors(obs, labels))
    for _ in range(10):
        last = ce.epoch(*as_tensors(obs, labels))
    assert last < 0.6 * first
    pol = LearnedPolicy(model.policy)
    assert pol.action_bins == 11
    env = BatchedEnv("random", 1, random_config(), labels=False)
    act = pol.act(env, obs[:50].reshape(50, 1, d))
    np.testing.assert_allclose(act[..., 0], 0.8)                       # the 60 % side, at its level
    np.testing.assert_allclose(act[..., 1], 0.0, atol=1e-12)
    from stable_baselines3 import PPO

    box = PPO("MlpPolicy", make_vec_env("random", n_envs=1, seed=0), seed=0, device="cpu",
              policy_kwargs={"net_arch": [16]})
    mse = BCTrainer(box.policy, learning_rate=1e-2, batch_size=250, seed=0, loss="mse")
    for _ in range(10):
        mse.epoch(*as_tensors(obs, labels))
    mean = LearnedPolicy(box.policy).act(env, obs[:50].reshape(50, 1, d))[..., 0]
    assert np.abs(mean - 0.16).max() < 0.05                             # the average of the two sides


def test_the_loss_must_fit_the_policy():
    model, _ = _discrete_model()
    with pytest.raises(ValueError, match="loss='mse' does not fit a policy acting in MultiDiscrete"):
        BCTrainer(model.policy, loss="mse")
    from stable_baselines3 import PPO

    box = PPO("MlpPolicy", make_vec_env("random", n_envs=1, seed=0), seed=0, device="cpu")
    with pytest.raises(ValueError, match="loss='ce' does not fit a policy acting in Box"):
        BCTrainer(box.policy, loss="ce")


def test_a_discrete_model_round_trips_through_its_zip(tmp_path):
    model, cfg = _discrete_model(bins=5)
    model.save(tmp_path / "disc.zip")
    pol = load_policy(tmp_path / "disc.zip")
    assert pol.action_bins == 5 and getattr(load_model(tmp_path / "disc.zip"), META_ATTR)["action_bins"] == 5
    env = BatchedEnv("random", 3, pol.env_config(random_config()), labels=False)
    obs = env.reset(seeds=[0, 1, 2])
    pol.reset(env, np.arange(3))
    a = pol.act(env, obs)
    assert a.shape == (3, env.n_max, 2) and set(np.unique(a)) <= set(level_actions(np.arange(5), 5))
    setattr(model, META_ATTR, {**getattr(model, META_ATTR), "action_bins": 0})  # metadata and space disagree
    model.save(tmp_path / "bad.zip")
    with pytest.raises(ValueError, match=r"bad.zip: its metadata says action_bins = 0, its action space is "
                                         r"MultiDiscrete\(\[5 5\]\)"):
        load_policy(tmp_path / "bad.zip")


def test_dagger_with_a_discrete_head_and_ppo_from_it(tmp_path, capsys):
    out = tmp_path / "dag"
    base = ["--set", "action_mode=setpoint", "--set", "action_bins=5", "--set", "net_arch=[16]",
            "--set", "eval_episodes=2", "--set", "epochs=10", "--set", "learning_rate=0.01"]
    # the regression loss with a discrete head fails before the folder is written
    assert main(["train", "dagger", "--teacher", "goal", "--out", str(out), "--timesteps", "200", "--n-envs", "2",
                 "--dagger-iters", "2", *base]) == 2
    assert "loss = 'mse' does not fit action_bins = 5" in capsys.readouterr().err and not out.exists()
    assert main(["train", "dagger", "--teacher", "goal", "--out", str(out), "--timesteps", "200", "--n-envs", "2",
                 "--dagger-iters", "2", "--set", "loss=ce", *base]) == 0
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["env_config"]["action_bins"] == 5 and cfg["params"]["loss"] == "ce"
    pol = load_policy(out)
    assert (pol.action_bins, pol.action_mode) == (5, "setpoint")
    # goal in setpoint mode commands a = 0: the middle level, learnt by cross-entropy
    env = BatchedEnv("random", 2, pol.env_config(random_config()), labels=False)
    obs = env.reset(seeds=[5, 6])
    pol.reset(env, np.arange(2))
    assert (pol.act(env, obs)[env.active] == 0.0).mean() > 0.9
    ppo = tmp_path / "ppo"
    tiny = ["--n-envs", "2", "--set", "n_steps=32", "--set", "batch_size=96", "--set", "n_epochs=2"]
    assert main(["train", "bc-ppo", "--init", str(out / "model.zip"), "--out", str(ppo), "--timesteps", "96",
                 "--set", "action_mode=setpoint", "--set", "vf_warmup_rollouts=0", *tiny]) == 2
    assert "acts with action_bins=5, this run with 0: pass --set action_bins=5" in capsys.readouterr().err
    assert main(["train", "bc-ppo", "--init", str(out / "model.zip"), "--out", str(ppo), "--timesteps", "192",
                 "--set", "action_mode=setpoint", "--set", "action_bins=5", "--set", "vf_warmup_rollouts=1",
                 *tiny]) == 0
    tuned = load_model(ppo / "model.zip")
    assert tuned.action_space == spaces.MultiDiscrete([5, 5]) and tuned.num_timesteps == 192
    clone = load_model(out / "model.zip").policy.state_dict()
    after = tuned.policy.state_dict()
    assert not all(torch.equal(clone[k], after[k]) for k in clone if k.startswith("action_net"))  # PPO moved it
    assert getattr(tuned, META_ATTR)["action_bins"] == 5


def test_the_ceiling_policy_flies_its_policy_rounded_to_the_levels(tmp_path):
    from benchmarks.discrete_ceiling import RoundedPolicy
    from benchmarks.retrain_parts import load_parts

    class Fixed:
        name, needs_obs = "fixed", False

        def reset(self, env, rows):
            pass

        def act(self, env, obs):
            return np.array([[[0.33, -0.97], [1.7, 0.05]]])

    env = BatchedEnv("random", 1, random_config(), labels=False)
    rounded = RoundedPolicy(Fixed(), "setpoint", 5)
    assert rounded.env_config(random_config()).action_mode == "setpoint" and rounded.needs_obs is False
    np.testing.assert_allclose(rounded.act(env, None), [[[0.5, -1.0], [1.0, 0.0]]])
    np.testing.assert_allclose(RoundedPolicy(Fixed(), "rate", 0).act(env, None), Fixed().act(env, None))
    with pytest.raises(ValueError, match=r"bins must be 0 or an odd integer in \[3, 101\], got 4"):
        RoundedPolicy(Fixed(), "rate", 4)
    with pytest.raises(FileNotFoundError, match="no part_NNN.npz"):
        load_parts(tmp_path)
    (tmp_path / "data").mkdir()
    for k, m in enumerate((3, 2)):
        np.savez(tmp_path / "data" / f"part_{k:03d}.npz", obs=np.full((m, 4), k, np.float32),
                 labels=np.full((m, 2), k, np.float32))
    obs, labels = load_parts(tmp_path)
    assert obs.shape == (5, 4) and labels[:, 0].tolist() == [0, 0, 0, 1, 1]
