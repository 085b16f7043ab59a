"""The optional Ray extra: RLlib PPO with one shared policy, the RLlib env wrapper, Ray tasks for evaluate.

Skipped without ray (the main venv); run in a venv with ``pip install -e ".[train,ray,dev]"``.
"""

import csv
import json
import math
import sys

import pytest

ray = pytest.importorskip("ray")

import numpy as np  # noqa: E402
from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv  # noqa: E402

import uav_formation_env as ufe  # noqa: E402
from training import ray_backend  # noqa: E402
from training.evaluate import evaluate  # noqa: E402
from training.ray_backend import (  # noqa: E402
    COLUMNS,
    POLICY_ID,
    RayUnavailableError,
    load_rllib_policy,
    make_rllib_env,
    ray_map,
    train_rllib_ppo,
)

#: Straight flight (zero actions): UAV 0 is 500 m short of its goal radius, so it arrives in decision 18
#: (500 m / 56 m/s = 8.93 s, a decision every 0.5 s); UAV 1 has 2,000 m to go (35.7 s, decision 72).
ARRIVAL_0, ARRIVAL_1 = 18, 72


def staggered(t_end: float = 60.0):
    """Two UAVs 2 km apart (no friendly loss), no obstacle, goals 1,000 m and 2,500 m ahead."""
    return ufe.ScenarioConfig(
        name="staggered", uav_pos=np.array([[0.0, 0, 0], [-1500.0, 2000, 0]]), uav_psi=np.zeros(2),
        uav_gamma=np.zeros(2), obs_pos=np.zeros((0, 3)), obs_vel=np.zeros((0, 3)), goal=np.array([1000.0, 0, 0]),
        slots=np.array([[0.0, 0, 0], [0, 2000, 0]]), t_end=t_end)


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    yield
    ray.shutdown()


def _fly_straight(env, max_steps=200):
    """Step a wrapped env with zero actions for the agents RLlib would ask (those not done yet)."""
    obs, _ = env.reset(seed=0)
    steps = []
    for _ in range(max_steps):
        obs, _, term, trunc, _ = env.step({a: np.zeros(2, np.float32) for a in obs})
        steps.append((set(obs), term, trunc))
        obs = {a: o for a, o in obs.items() if not (term[a] or trunc[a])}
        if term["__all__"] or trunc["__all__"] or not env.par_env.agents:
            break
    return steps


def test_wrapper_agents_leave_at_different_times():
    steps = _fly_straight(make_rllib_env({"scenario": staggered()}))
    assert len(steps) == ARRIVAL_1
    obs, term, trunc = steps[ARRIVAL_0 - 1]
    assert obs == {"uav_0", "uav_1"} and term == {"uav_0": True, "uav_1": False, "__all__": False}
    assert not trunc["__all__"]
    assert all(o == {"uav_1"} for o, _, _ in steps[ARRIVAL_0:])  # the final observation of uav_0 came once
    obs, term, trunc = steps[-1]
    assert term == {"uav_1": True, "__all__": True} and trunc == {"uav_1": False, "__all__": False}


def test_wrapper_ends_an_episode_that_mixes_arrival_and_time_limit():
    """t_end = 9 s: uav_0 arrives in the decision where uav_1 hits the time limit. RLlib's own wrapper
    then sets neither ``__all__`` flag though the env has ended; ours reports a truncation."""
    ours = _fly_straight(make_rllib_env({"scenario": staggered(t_end=9.0)}))
    plain = _fly_straight(ParallelPettingZooEnv(make_rllib_env({"scenario": staggered(t_end=9.0)}).par_env))
    for steps in (ours, plain):
        assert len(steps) == ARRIVAL_0
        _, term, trunc = steps[-1]
        assert term["uav_0"] and not term["uav_1"] and trunc["uav_1"] and not trunc["uav_0"]
    assert ours[-1][2]["__all__"] and not ours[-1][1]["__all__"]
    assert not plain[-1][1]["__all__"] and not plain[-1][2]["__all__"]


def test_wrapper_declares_every_possible_uav_of_random_encounters():
    n_max = ufe.parallel_env("random", labels=False).core.n_max
    for seed in range(20):  # a first reset with fewer UAVs than the maximum (RLlib's wrapper resets unseeded)
        par = ufe.parallel_env("random", labels=False)
        par.reset(seed=seed)  # the wrapper's unseeded reset continues this stream
        plain = ParallelPettingZooEnv(par)
        if len(plain.possible_agents) < n_max:
            break
    else:
        pytest.fail("no seed in 0-19 drew fewer than the maximum number of UAVs")
    par = ufe.parallel_env("random", labels=False)
    par.reset(seed=seed)
    ours = ray_backend.wrap_parallel_env(par)
    assert ours.possible_agents == [f"uav_{i}" for i in range(n_max)] == list(ours.observation_spaces)
    assert set(ours.action_spaces) == set(ours.possible_agents)
    sizes = set()
    for s in range(12):
        obs, _ = ours.reset(seed=s)
        sizes.add(len(obs))
        assert set(obs) <= set(ours.possible_agents) and ours.agents == list(obs)
        assert all(ours.get_observation_space(a).contains(o) for a, o in obs.items())
    assert len(sizes) > 1


def test_rllib_ppo_run_files_and_one_shared_policy(tmp_path):
    out = tmp_path / "run"
    res = train_rllib_ppo(out, 400, seed=0, scenario=staggered(), train_batch_size=200, minibatch_size=100,
                          num_epochs=2, hidden=[32, 32])
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["algo"] == "rllib-ppo" and cfg["timesteps"] == 400 and cfg["policy_id"] == POLICY_ID
    assert cfg["params"]["num_env_runners"] == 0 and cfg["params"]["train_batch_size"] == 200
    assert cfg["scenario"]["name"] == "staggered" and cfg["env_config"]["decision_interval"] == 10
    assert cfg["versions"]["ray"] == ray.__version__
    with open(out / "progress.csv") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == COLUMNS and len(rows) == res["iterations"] == 2
    steps = [int(r["timesteps"]) for r in rows]
    assert steps[0] >= 200 and steps[1] >= 400 and steps[1] > steps[0] and res["timesteps"] == steps[-1]
    assert float(rows[0]["wall_time_s"]) < float(rows[1]["wall_time_s"])
    last = rows[-1]
    # every episode ends within 120 decisions (t_end 60 s) of 2 UAVs: 400 agent steps hold one at least
    assert int(last["episodes"]) >= 1
    ep_rew, ep_ret = float(last["ep_rew_mean"]), float(last["episode_return_mean"])
    assert math.isfinite(ep_rew) and 0.0 <= float(last["success_rate"]) <= 1.0
    assert ep_ret == pytest.approx(2 * ep_rew, rel=1e-5)  # both UAVs fly every episode: formation = 2 x one UAV
    modules = [p.name for p in (out / "checkpoint/learner_group/learner/rl_module").iterdir() if p.is_dir()]
    assert modules == [POLICY_ID]

    policy = load_rllib_policy(out)
    env = ufe.parallel_env("paper_iv_b")
    obs, _ = env.reset(seed=0)
    actions = policy.agent_actions(obs)
    assert set(actions) == set(env.agents) == {"uav_0", "uav_1", "uav_2"}
    for a in actions.values():
        assert a.shape == (2,) and np.isfinite(a).all() and np.abs(a).max() <= 1.0
    env.step(actions)  # the env accepts them: exactly the live agents, shape (2,)
    same = policy.actions(np.stack([obs["uav_1"]] * 3))  # one module: the same obs, the same action
    np.testing.assert_array_equal(same[0], same[2])
    np.testing.assert_allclose(same[0], actions["uav_1"], rtol=1e-6)
    with pytest.raises(ValueError, match="already holds a run"):
        train_rllib_ppo(out, 400)


def test_rllib_sampling_stops_asking_a_uav_that_arrived():
    params = {**ray_backend.defaults(), "train_batch_size": 200, "minibatch_size": 100, "hidden": [32, 32]}
    algo = ray_backend.build_ppo_config(staggered(), 0, params).build_algo()
    try:
        episodes = algo.env_runner.sample(num_episodes=1, explore=False)
    finally:
        algo.stop()
    ep = next(e for e in episodes if e.is_done)
    first, second = ep.agent_episodes["uav_0"], ep.agent_episodes["uav_1"]
    assert first.is_terminated and first.is_done and second.is_done
    assert len(first) < len(second) == ep.env_t  # no action for uav_0 after it left
    assert ep.module_for("uav_0") == ep.module_for("uav_1") == POLICY_ID


def far_leader():
    """Six UAVs 3 km apart: uav_1-5 start 100 m short of their goal radius (they leave within a few
    decisions whatever the actions), uav_0 has 39.5 km to go (it flies until t_end = 300 s)."""
    y = 3000.0 * np.arange(6)
    x = np.where(np.arange(6) == 0, 0.0, 40000.0 - 600.0)
    return ufe.ScenarioConfig(
        name="far_leader", uav_pos=np.stack([x, y, np.zeros(6)], 1), uav_psi=np.zeros(6), uav_gamma=np.zeros(6),
        obs_pos=np.zeros((0, 3)), obs_vel=np.zeros((0, 3)), goal=np.array([40000.0, 0, 0]),
        slots=np.stack([np.zeros(6), y, np.zeros(6)], 1), t_end=300.0)


def test_rllib_ppo_survives_uavs_missing_from_a_sample():
    """The second sample holds only uav_0 after a first one with all six (RLlib 2.60's agent-step
    counting crashed there: int(NaN)); the UAV-decision count still adds up."""
    params = {**ray_backend.defaults(), "train_batch_size": 100, "minibatch_size": 50, "num_epochs": 1,
              "hidden": [32, 32]}
    algo = ray_backend.build_ppo_config(far_leader(), 0, params).build_algo()
    try:
        per_iter, totals = [], []
        for i in range(2):
            er = algo.train()["env_runners"]
            per_iter.append({a: int(v) for a, v in er["num_agent_steps_sampled"].items() if math.isfinite(float(v))})
            totals.append(ray_backend._progress_row(i + 1, {"env_runners": er}, 0.0)["timesteps"])
    finally:
        algo.stop()
    assert set(per_iter[0]) == {f"uav_{i}" for i in range(6)} and per_iter[0]["uav_0"] == 100
    assert per_iter[1] == {"uav_0": 100}  # a sample is train_batch_size formation decisions
    assert totals[0] == sum(per_iter[0].values()) and totals[1] == totals[0] + 100


def test_ray_backend_of_evaluate_matches_the_process_backend():
    kwargs = {"workers": 2, "limit": 4, "normalised": False}
    by_process = evaluate("expert", "encounters_v0", backend="process", **kwargs)
    by_ray = evaluate("expert", "encounters_v0", backend="ray", **kwargs)
    assert [r["index"] for r in by_ray["rows"]] == [0, 1, 2, 3]
    assert by_ray["rows"] == by_process["rows"]
    assert json.dumps(by_ray["overall"]) == json.dumps(by_process["overall"])
    with pytest.raises(ValueError, match="backend must be one of"):
        evaluate("expert", "encounters_v0", backend="dask", **kwargs)


def test_ray_map_keeps_input_order_and_raises_task_errors():
    assert ray_map(math.factorial, [10, 3, 0, 5]) == [3628800, 6, 1, 120]
    assert ray_map(len, []) == []
    with pytest.raises(ValueError, match="math domain error"):
        ray_map(math.sqrt, [4.0, -1.0])
    with pytest.raises(ValueError, match="fn must be callable"):
        ray_map(3, [1])


def test_bad_parameters_are_named(tmp_path):
    cases = [({"timesteps": 0}, "timesteps"), ({"minibatch_size": 500, "train_batch_size": 100}, "minibatch_size"),
             ({"num_env_runners": 3, "num_cpus": 2}, "num_env_runners"), ({"lr": -1.0}, "lr"),
             ({"gamma": 1.5}, "gamma"), ({"hidden": []}, "hidden"), ({"scenario": "nowhere"}, "scenario"),
             ({"batch": 3}, "unknown parameter"), ({"env_overrides": {"no_such_field": 1}}, "no_such_field")]
    for kwargs, match in cases:
        kwargs = {"timesteps": 100, **kwargs}
        with pytest.raises(ValueError, match=match):
            train_rllib_ppo(tmp_path / "bad", **kwargs)
    assert not (tmp_path / "bad").exists()  # refused before anything is written
    assert ray_backend.main(["train", "--out", str(tmp_path / "cli"), "--timesteps", "0"]) == 2


def test_without_ray_the_error_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now raises ImportError
    for call in (lambda: ray_map(len, [1]), lambda: ray_backend.load_rllib_policy("nowhere")):
        with pytest.raises(RayUnavailableError, match=r'pip install -e "\.\[ray\]"') as info:
            call()
        assert isinstance(info.value, ImportError) and isinstance(info.value, ValueError)
