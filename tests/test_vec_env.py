"""Contracts of the SB3 VecEnv: one row per real UAV, one episode per (env episode, UAV), and SB3's
own tools (VecMonitor, evaluate_policy, VecNormalize, PPO.save + evaluate) giving true figures."""

import json
import math
import warnings

import numpy as np
import pytest

import uav_formation_env as ufe
from training import make_vec_env
from training.cli import main
from uav_formation_env.batch_env import random_config
from uav_formation_env.config import EncounterConfig

#: A loss of separation ends only the UAV's own episode: UAVs leave before their env's episode ends.
NO_TERMINATE = random_config(terminate_on_loss=False)


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Tiny networks: a second torch thread only spins against the other processes (4 ms a forward)."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _random_run(venv, steps, seed=0):
    """Yield (actions, obs, rewards, dones, infos) of ``steps`` random-action steps after a reset."""
    rng = np.random.default_rng(seed)
    venv.reset()
    for _ in range(steps):
        actions = rng.uniform(-1, 1, (venv.num_envs, 2)).astype(np.float32)
        yield (actions, *venv.step(actions))


def test_rows_are_the_real_uavs_of_fixed_size_envs():
    venv = make_vec_env("random", n_envs=8, seed=0)
    assert venv.sizes.tolist() == [1, 2, 3, 4, 5, 6, 1, 2] and venv.num_envs == 24
    assert venv.row_env.tolist()[:6] == [0, 1, 1, 2, 2, 2] and venv.row_uav.tolist()[:6] == [0, 0, 1, 0, 1, 2]
    assert venv.seed(5)[:4] == [5, 6, 6, 7]
    ends = 0
    for _, obs, _, done, _ in _random_run(venv, 300):
        assert (np.abs(obs).sum(-1) > 0).all()  # no padding row, no zero observation
        for b in np.unique(venv.row_env[done]):   # an env's rows end together
            assert done[venv.row_env == b].all()
            assert venv.core.scenarios[b].n_uavs == venv.sizes[b]  # and its next episode has the same size
            ends += 1
    assert ends >= 5
    assert ufe.make_scenario("paper_iv_b").scenario.n_uavs == 3
    assert make_vec_env("paper_iv_b", n_envs=2, seed=0).num_envs == 6


def test_rows_equal_parallel_envs_of_the_same_size_seeded_seed_plus_b():
    n_envs, seed = 3, 11
    venv = make_vec_env("random", n_envs=n_envs, seed=seed, config=NO_TERMINATE)
    pes = [ufe.parallel_env("random", config=NO_TERMINATE, encounter=EncounterConfig(n_uavs=(n, n)))
           for n in venv.sizes]
    pobs = [pe.reset(seed=seed + b)[0] for b, pe in enumerate(pes)]

    def row(b, agent):
        return venv.offsets[b] + pes[b].agent_name_mapping[agent]

    obs = venv.reset()
    last = obs.copy()
    rng = np.random.default_rng(0)
    running, steps, waited = [True] * n_envs, 0, 0
    while any(running):
        for b in range(n_envs):
            if running[b]:
                for agent, o in pobs[b].items():
                    np.testing.assert_array_equal(obs[row(b, agent)], o)
        actions = rng.uniform(-1, 1, (venv.num_envs, 2)).astype(np.float32)
        obs, rew, done, infos = venv.step(actions)
        steps += 1
        for b, pe in enumerate(pes):
            if not running[b]:
                continue
            rows = np.flatnonzero(venv.row_env == b)
            live = list(pe.agents)
            pobs[b], prew, pterm, ptrunc, _ = pe.step({a: actions[row(b, a)] for a in live})
            running[b] = bool(pe.agents)
            assert (done[rows] == (not running[b])).all()  # a row ends once: when its env's episode ends
            gone = [r for r in rows if r not in [row(b, a) for a in live]]
            waited += len(gone) * running[b]
            for r in gone:  # left earlier: reward 0, its last real observation, until the env ends
                assert rew[r] == 0.0
                ref = infos[r]["terminal_observation"] if not running[b] else obs[r]
                np.testing.assert_array_equal(ref, last[r])
                if not running[b]:
                    assert infos[r]["TimeLimit.truncated"] is False
            for a in live:
                r = row(b, a)
                assert rew[r] == pytest.approx(prew[a], rel=1e-6, abs=1e-6)
                if pterm[a] or ptrunc[a]:
                    real = infos[r]["terminal_observation"] if not running[b] else obs[r]
                    np.testing.assert_array_equal(real, pobs[b][a])
                    assert np.abs(real).sum() > 0  # a real last observation, not padding zeros
                if not running[b]:
                    assert infos[r]["TimeLimit.truncated"] == (ptrunc[a] and not pterm[a])
        last = obs.copy()
    assert steps > 10 and waited > 0


def test_vec_monitor_counts_the_real_episodes_with_their_lengths_and_returns():
    from stable_baselines3.common.vec_env import VecMonitor

    raw = make_vec_env("random", n_envs=6, seed=3, config=NO_TERMINATE)
    mon = VecMonitor(make_vec_env("random", n_envs=6, seed=3, config=NO_TERMINATE))
    rng = np.random.default_rng(0)
    raw.reset()
    mon.reset()
    ret, length = np.zeros(raw.num_envs), np.zeros(raw.num_envs, int)
    expected, counted, env_ends, early = [], [], [], 0
    di = NO_TERMINATE.decision_interval
    for _ in range(300):
        actions = rng.uniform(-1, 1, (raw.num_envs, 2)).astype(np.float32)
        _, rew, done, infos = raw.step(actions)
        _, mrew, mdone, minfos = mon.step(actions)
        np.testing.assert_array_equal(done, mdone)
        ret += rew
        length += 1
        env_ends += np.unique(raw.row_env[done]).tolist()
        for r in np.flatnonzero(done):
            steps = math.ceil(round(infos[r]["episode_metrics"]["episode_length_s"] / NO_TERMINATE.dynamics.dt) / di)
            assert length[r] == steps == infos[r]["episode"]["l"]  # the env episode's decisions
            assert infos[r]["episode"]["r"] == pytest.approx(ret[r], rel=1e-5, abs=1e-4)
            early += infos[r]["uav_decisions"] < length[r]
            expected.append((ret[r], length[r]))
            counted.append((minfos[r]["episode"]["r"], minfos[r]["episode"]["l"]))  # VecMonitor's own
        ret[done], length[done] = 0.0, 0
    # one episode per (env episode, UAV): the sizes of the envs whose episode ended
    assert len(counted) == len(expected) == sum(raw.sizes[b] for b in env_ends) >= 10 and early > 0
    np.testing.assert_allclose(counted, expected, rtol=1e-5, atol=1e-4)
    assert min(lc for _, lc in counted) > 1


def test_evaluate_policy_returns_n_episodes_of_their_true_lengths():
    from stable_baselines3 import PPO
    from stable_baselines3.common.evaluation import evaluate_policy

    # (PPO(env=...) would re-seed its env with the model's seed)
    model = PPO("MlpPolicy", make_vec_env("random", n_envs=1), seed=0, device="cpu", n_steps=16, batch_size=16)
    venv = make_vec_env("random", n_envs=4, seed=5)
    # the truth: each row's first episode, its length from the env's own metrics
    truth = make_vec_env("random", n_envs=4, seed=5)
    obs = truth.reset()
    ret, length = np.zeros(truth.num_envs), np.zeros(truth.num_envs, int)
    first = {}
    while len(first) < truth.num_envs:
        obs, rew, done, infos = truth.step(model.predict(obs, deterministic=True)[0])
        ret += rew
        length += 1
        for r in np.flatnonzero(done):
            if r not in first:
                s = round(infos[r]["episode_metrics"]["episode_length_s"] / truth.core.config.dynamics.dt)
                assert length[r] == math.ceil(s / truth.core.config.decision_interval)
                first[r] = (ret[r], length[r])
        ret[done], length[done] = 0.0, 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "not wrapped with a Monitor": it counts its own, as intended
        rewards, lengths = evaluate_policy(model, venv, n_eval_episodes=venv.num_envs, return_episode_rewards=True)
    assert len(lengths) == venv.num_envs == 10
    assert sorted(lengths) == sorted(int(v[1]) for v in first.values())
    np.testing.assert_allclose(sorted(rewards), sorted(v[0] for v in first.values()), rtol=1e-5, atol=1e-4)
    assert min(lengths) > 1


def test_vec_normalize_statistics_see_only_real_observations():
    from stable_baselines3.common.vec_env import VecNormalize

    venv = VecNormalize(make_vec_env("random", n_envs=6, seed=0, config=NO_TERMINATE), norm_reward=False)
    speed = venv.venv.core.layout["own"].start + 1  # speed / v_ref, 1.0 for every UAV in flight
    for _ in _random_run(venv, 200):
        pass
    assert venv.obs_rms.count > 200 * venv.num_envs
    assert venv.obs_rms.mean[speed] == pytest.approx(1.0, abs=1e-4)


def test_get_attr_set_attr_and_env_method_reach_the_same_core():
    venv = make_vec_env("random", n_envs=2, seed=0)
    venv.reset()
    assert all(s is venv.core.scenarios for s in venv.get_attr("scenarios"))
    venv.set_attr("labels", True)
    assert venv.core.labels and venv.get_attr("labels", indices=[0, 2]) == [True, True]
    ret, length = venv.env_method("episode_stats", 1, indices=0)[0]
    ret2, length2 = venv.get_attr("episode_stats")[0](1)
    np.testing.assert_array_equal(length, length2)


def test_seed_is_validated():
    for bad in ("a", -1, 1.5, True):
        with pytest.raises(ValueError, match=r"seed must be None or an integer >= 0, got"):
            make_vec_env("random", n_envs=2, seed=bad)
    venv = make_vec_env("random", n_envs=2)
    with pytest.raises(ValueError, match="seed"):
        venv.seed("a")


def test_time_limit_is_a_truncation_with_a_real_terminal_observation():
    venv = make_vec_env("paper_iv_b", n_envs=2, seed=0, config=ufe.make_scenario("paper_iv_b", t_end=20.0))
    venv.reset()
    while True:
        obs, rew, done, infos = venv.step(np.zeros((venv.num_envs, 2), np.float32))
        if done.any():
            break
    assert done.all() and all(i["TimeLimit.truncated"] for i in infos)
    assert all(np.abs(i["terminal_observation"]).sum() > 0 for i in infos)


def test_ppo_runs_2048_steps_on_the_vecenv():
    from stable_baselines3 import PPO

    venv = make_vec_env("random", n_envs=4, seed=0)
    model = PPO("MlpPolicy", venv, seed=0, n_steps=128, batch_size=256, n_epochs=1, verbose=0, device="cpu")
    model.learn(2048)
    assert model.num_timesteps >= 2048


def test_rollout_log_counts_each_env_episode_once():
    from training.ppo import RolloutLog

    venv = make_vec_env("random", n_envs=4, seed=0, config=NO_TERMINATE)
    log = RolloutLog(venv.row_uav == 0, write_row=None, checkpoint=None)
    env_episodes = 0
    for _, _, _, done, infos in _random_run(venv, 300):
        log.locals = {"dones": done, "infos": infos}
        log._on_step()
        env_episodes += len(np.unique(venv.row_env[done]))
    assert env_episodes >= 3
    assert len(log._success) == env_episodes and len(log._returns) == len(log._lengths) > env_episodes


# -- a plain SB3 model is evaluated -------------------------------------------------------------------
def test_plain_sb3_ppo_is_evaluated_and_a_mismatch_is_named(tmp_path, capsys):
    from stable_baselines3 import PPO

    from training.learned import load_policy

    model = PPO("MlpPolicy", make_vec_env("random", n_envs=2, seed=0), seed=0, device="cpu", n_steps=64,
                batch_size=64)
    model.learn(300)
    model.save(tmp_path / "ppo_uav_formation")
    out = tmp_path / "eval"
    assert main(["evaluate", "--policy", str(tmp_path / "ppo_uav_formation.zip"), "--suite", "encounters_v0",
                 "--limit", "3", "--out", str(out)]) == 0
    data = json.loads((out / "results.json").read_text())
    assert data["policy"] == "ppo_uav_formation" and (out / "results.csv").is_file()
    capsys.readouterr()

    other = PPO("MlpPolicy", make_vec_env("random", n_envs=1, seed=0, config=random_config(k_obstacles=2)),
                device="cpu", n_steps=16, batch_size=16)
    other.save(tmp_path / "two_obstacles")
    assert main(["evaluate", "--policy", str(tmp_path / "two_obstacles.zip"), "--suite", "encounters_v0",
                 "--limit", "1", "--out", str(tmp_path / "eval2")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "observation space Box(-1.0, 1.0, (68,), float32) does not match the env's Box(-1.0, 1.0, (84,)" in err
    assert "default ObsConfig" in err
    with pytest.raises(ValueError, match="does not match"):
        load_policy(tmp_path / "two_obstacles.zip")
    from stable_baselines3 import A2C, SAC

    A2C("MlpPolicy", make_vec_env("random", n_envs=1), device="cpu").save(tmp_path / "a2c")
    assert load_policy(tmp_path / "a2c.zip").obs_size == 84
    SAC("MlpPolicy", make_vec_env("random", n_envs=1), device="cpu", buffer_size=10).save(tmp_path / "sac")
    with pytest.raises(ValueError, match="sac.zip: not a model saved by uav-formation train nor an SB3 PPO / A2C zip"):
        load_policy(tmp_path / "sac.zip")


def test_fixed_formation_sizes_are_validated():
    from uav_formation_env.batch_env import BatchedEnv

    for bad in ([1], [0, 2], [2, 7], [1.0, 2], "12", [True, 2]):
        with pytest.raises(ValueError, match=r"env_n_uavs must be 2 integers \(one per env\) within "
                                             r"EncounterConfig.n_uavs = \(1, 6\)"):
            BatchedEnv("random", 2, labels=False, env_n_uavs=bad)
    with pytest.raises(ValueError, match="max_uavs = 2"):
        BatchedEnv("random", 2, labels=False, max_uavs=2, env_n_uavs=[1, 3])
    with pytest.raises(ValueError, match="env_n_uavs applies to scenario='random' only"):
        BatchedEnv("paper_iv_b", 2, labels=False, env_n_uavs=[3, 3])
    env = BatchedEnv("random", 2, labels=False, env_n_uavs=[1, 3])
    env.reset(seeds=[0, 1])
    assert [s.n_uavs for s in env.scenarios] == [1, 3] and env.active.sum(-1).tolist() == [1, 3]
    with pytest.raises(ValueError, match=r"options\['scenario'\] has 3 UAVs; env 0 flies formations of 1"):
        env.reset(rows=[0], options={"scenario": "paper_iv_b"})


def test_set_options_reach_each_env_once_and_rows_of_one_env_must_agree():
    """SB3's set_options (per row) apply at the next reset only, per env: env 1 flies paper_iv_d once;
    two UAVs of one env with different options are an error that names the env."""
    venv = make_vec_env("paper_iv_b", n_envs=2, seed=0)
    venv.reset()
    venv.set_options([{}] * 3 + [{"scenario": "paper_iv_d"}] * 3)
    venv.reset()
    assert [sc.name for sc in venv.core.scenarios] == ["paper_iv_b", "paper_iv_d"]
    venv.reset()
    assert [sc.name for sc in venv.core.scenarios] == ["paper_iv_b", "paper_iv_b"]
    venv.set_options({"scenario": "paper_iv_d"})
    venv.reset()
    assert [sc.name for sc in venv.core.scenarios] == ["paper_iv_d", "paper_iv_d"]
    venv.set_options([{}] * 4 + [{"scenario": "paper_iv_d"}] * 2)
    with pytest.raises(ValueError, match=r"rows 3-5 are the UAVs of env 1"):
        venv.reset()
    with pytest.raises(ValueError, match=r"options must have one entry per reset env \(1\), got 2"):
        venv.core.reset(rows=[0], options=[{}, {}])
    with pytest.raises(ValueError, match="a list of one dict"):
        venv.core.reset(options=["paper_iv_d", {}])
