"""Contracts of the learning interface: PettingZoo, Gymnasium, and the expert in the env (the SB3 VecEnv:
test_vec_env.py)."""

import gymnasium
import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, render_test

import uav_formation_env as ufe
from baselines import CollisionConeExpert
from training.simulate import run_scenario
from uav_formation_env.batch_env import EPISODE_FIELDS, BatchedEnv, EpisodeArrays
from uav_formation_env.config import EncounterConfig, EnvConfig, RewardConfig


def _random_actions(env, rng):
    return {a: rng.uniform(-1, 1, 2).astype(np.float32) for a in env.agents}


def test_parallel_api_random_and_paper():
    parallel_api_test(ufe.parallel_env("random"), num_cycles=1000)
    parallel_api_test(ufe.parallel_env("paper_iv_d"), num_cycles=1000)


def test_render_on_aec():
    render_test(lambda render_mode=None: ufe.env("random", render_mode=render_mode))
    env = ufe.parallel_env("paper_iv_b", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3 and frame.std() > 0


def _episode(seed, n_max=None):
    env = ufe.parallel_env("random")
    rng = np.random.default_rng(123)
    obs, _ = env.reset(seed=seed)
    stream = [obs]
    while env.agents and (n_max is None or len(stream) < n_max):
        out = env.step(_random_actions(env, rng))
        stream.append(out)
    return stream


def _flatten(stream):
    vals = []
    for item in stream:
        for d in (item if isinstance(item, tuple) else (item,)):
            for k in sorted(d):
                v = d[k]
                if isinstance(v, dict):
                    v = [v[x] for x in sorted(v) if isinstance(v[x], (int, float, bool))]
                vals.append(np.asarray(v, dtype=float).ravel())
    return np.concatenate(vals)


def test_full_episode_determinism():
    a, b = _episode(7), _episode(7)
    assert len(a) == len(b) > 10
    np.testing.assert_array_equal(_flatten(a), _flatten(b))
    c = _episode(8, n_max=len(a))
    assert not np.array_equal(_flatten(a[:1]), _flatten(c[:1]))


def test_episode_end_infos_carry_metrics():
    env = ufe.parallel_env("random")
    rng = np.random.default_rng(1)
    env.reset(seed=3)
    last = None
    while env.agents:
        last = env.step(_random_actions(env, rng))
    infos = last[4]
    m = next(iter(infos.values()))["episode_metrics"]
    for key in ("success", "separation_loss_obstacle", "separation_loss_friendly", "min_separation_obstacle_m",
                "min_separation_uav_m", "formation_error_mean_m", "formation_error_max_m", "time_to_goal_s",
                "path_efficiency", "control_effort", "rate_saturation_fraction", "splits", "rejoin_time_s",
                "envelope_label", "counterfactual_loss"):
        assert key in m
    assert all("is_success" in i for i in infos.values())
    assert m["envelope_label"] in ("feasible", "marginal", "no_simple_escape")


def test_single_agent_env_checker():
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env

    env = gym.make("uav_formation/SingleUAV-v0")
    check_env(env.unwrapped)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs) and info["encounter"]["label"] in ("feasible", "marginal",
                                                                                   "no_simple_escape")


@pytest.mark.parametrize("full", [False, pytest.param(True, marks=pytest.mark.slow)])
def test_expert_through_env_reproduces_direct_runs(paper_runs, full):
    """Spec 5.13 / design: the expert acting through the normalised actions of the env flies exactly
    the trajectories of the expert driving the core, on every paper scenario (delays included).

    The default run checks the first 100 s (detection, the first decisions, cone overlap and the split)
    of three scenarios, one of them delayed; ``-m slow`` checks all ten for their whole 500 s."""
    groups = [("paper_iv_b", ["paper_iv_b", "paper_right_front", "paper_left_back", "paper_iv_d",
                              "paper_iv_d_1800", "paper_keep_1800", "unit_head_on_tie"]),
              ("paper_delay_1_5", ["paper_delay_1_5"]), ("paper_delay_3_0", ["paper_delay_3_0"]),
              ("unit_vertical", ["unit_vertical"])]
    if not full:
        groups = [("paper_iv_b", ["paper_iv_b", "paper_iv_d"]), ("paper_delay_1_5", ["paper_delay_1_5"])]
    for base, names in groups:
        env = BatchedEnv(base, len(names), labels=False, max_uavs=3, max_obstacles=2)
        env.reset()
        for b, name in enumerate(names):
            env.reset(rows=[b], options={"scenario": name})
        expert = CollisionConeExpert(env.config)
        expert.reset(env.world_state)
        traj = []
        steps = paper_runs[names[0]]["uav_pos"].shape[0] if full else 2000   # the paper runs' 500 s, or 100 s
        while env.active.any() and len(traj) < steps:
            traj.append(env.state.uav_pos.copy())
            env.step(env.expert_actions(expert))
        traj = np.array(traj)
        for b, name in enumerate(names):
            # the direct run: the session's 500 s paper run, or a 100 s run of its own (same first steps)
            ref = (paper_runs[name] if full else run_scenario(ufe.make_scenario(name, t_end=100.0)))["uav_pos"]
            n = ref.shape[1]
            assert traj.shape[0] == (ref.shape[0] if full else steps)
            np.testing.assert_allclose(traj[:, b, :n], ref[:len(traj)], atol=1e-6, err_msg=name)


# ------------------------------------------------------------------------------------ bad input

def test_bad_actions_and_call_order():
    env = ufe.parallel_env("paper_iv_b")
    with pytest.raises(RuntimeError, match="reset"):
        env.step({"uav_0": np.zeros(2)})
    env.reset(seed=0)
    good = {a: np.zeros(2) for a in env.agents}
    with pytest.raises(ValueError, match="uav_1"):
        env.step({**good, "uav_1": np.array([np.nan, 0.0])})
    with pytest.raises(ValueError, match="uav_2"):
        env.step({**good, "uav_2": np.array([0.0, np.inf])})
    with pytest.raises(ValueError, match="uav_0 must have shape"):
        env.step({**good, "uav_0": np.zeros(3)})
    with pytest.raises(ValueError, match="uav_1 must be 2 numbers"):
        env.step({**good, "uav_1": [0.0, [1.0, 2.0]]})  # ragged
    with pytest.raises(ValueError, match="uav_2 must be 2 numbers"):
        env.step({**good, "uav_2": ["left", "up"]})
    with pytest.raises(ValueError, match="missing"):
        env.step({"uav_0": np.zeros(2)})
    with pytest.raises(ValueError, match="unknown"):
        env.step({**good, "uav_9": np.zeros(2)})


def test_out_of_range_actions_are_clipped():
    e1, e2 = ufe.parallel_env("paper_iv_b"), ufe.parallel_env("paper_iv_b")
    e1.reset(seed=0)
    e2.reset(seed=0)
    for _ in range(20):
        o1 = e1.step({a: np.array([5.0, -7.0]) for a in e1.agents})[0]
        o2 = e2.step({a: np.array([1.0, -1.0]) for a in e2.agents})[0]
        for a in o1:
            np.testing.assert_array_equal(o1[a], o2[a])


def test_step_after_the_episode_ended():
    env = ufe.parallel_env("paper_iv_b", config=ufe.make_scenario("paper_iv_b", t_end=1.0))
    env.reset(seed=0)
    while env.agents:
        env.step({a: np.zeros(2) for a in env.agents})
    with pytest.raises(RuntimeError, match="ended"):
        env.step({"uav_0": np.zeros(2)})


def test_invalid_config_and_encounter():
    with pytest.raises(ValueError, match="EncounterConfig.n_uavs"):
        EncounterConfig(n_uavs=(0, 3))
    with pytest.raises(ValueError, match="EncounterConfig.max_speed_ratio"):
        EncounterConfig(max_speed_ratio=9.0)
    with pytest.raises(ValueError, match="RewardConfig.progress"):
        RewardConfig(progress=float("nan"))
    with pytest.raises(ValueError, match="EnvConfig.decision_interval"):
        ufe.make_scenario("paper_iv_b", decision_interval=0)
    with pytest.raises(ValueError, match="unknown scenario"):
        ufe.parallel_env("nope")
    with pytest.raises(ValueError, match="render_mode"):
        ufe.parallel_env("random", render_mode="video")
    with pytest.raises(ValueError, match="EnvConfig"):
        ufe.parallel_env("random", config="paper_iv_b")
    env = ufe.parallel_env("paper_iv_b")
    with pytest.raises(ValueError, match="options"):
        env.reset(seed=0, options={"scenario": "nope"})
    with pytest.raises(ValueError, match="at most"):  # 3-UAV env cannot hold a 6-UAV encounter
        env.reset(seed=0, options={"scenario": ufe.make_scenario("unit_vertical").scenario.__class__(
            name="big", uav_pos=np.zeros((6, 3)), uav_psi=np.zeros(6), uav_gamma=np.zeros(6),
            obs_pos=np.zeros((0, 3)), obs_vel=np.zeros((0, 3)), goal=np.ones(3),
            slots=np.arange(6.0)[:, None] * [-1000.0, 0.0, 0.0])})
    assert isinstance(env.config, EnvConfig)


def test_reward_is_the_in_order_sum_of_its_reported_terms():
    # one UAV at B = 1 is the case where a NumPy reduction would add the terms pairwise
    env = gymnasium.make("uav_formation/SingleUAV-v0")
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    for _ in range(3000):  # the pairwise sum differed in the last bit at step 2,663
        _, r, term, trunc, info = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
        assert r == sum(info["reward_terms"].values())
        if term or trunc:
            env.reset()


def test_metrics_on_a_straight_flight_to_a_near_goal():
    """One UAV, no obstacles, goal 2 km ahead: success, time and path efficiency by hand."""
    sc = ufe.ScenarioConfig(name="straight", uav_pos=np.zeros((1, 3)), uav_psi=np.zeros(1), uav_gamma=np.zeros(1),
                            obs_pos=np.zeros((0, 3)), obs_vel=np.zeros((0, 3)), goal=np.array([2000.0, 0, 0]),
                            slots=np.zeros((1, 3)), t_end=100.0)
    for b in (1, 2):  # the same figures when another env keeps running
        env = BatchedEnv(sc, b, labels=False, max_obstacles=1)
        env.reset()
        metrics = None
        while metrics is None:
            _, _, term, trunc, info = env.step(np.zeros((b, 1, 2)))
            metrics = info["episode_metrics"][0]
        assert metrics["success"] and term[0, 0] and not trunc[0, 0]
        assert metrics["time_to_goal_s"] == pytest.approx(1500.0 / 56.0, abs=0.06)
        assert metrics["episode_length_s"] == pytest.approx(metrics["time_to_goal_s"], abs=1e-9)
        assert metrics["path_efficiency"] == pytest.approx(1.0, abs=0.01)
        assert metrics["separation_loss_obstacle"] == 0 and metrics["splits"] == 0


def test_an_env_that_ends_inside_a_decision_stops_there():
    """decision_interval 10: env 0 arrives between two decisions and stays exactly as it arrived
    (its clock stops at the arrival step) while env 1, with a far goal, flies on."""
    def straight(goal_x):
        return ufe.ScenarioConfig(name=f"to_{goal_x:.0f}", uav_pos=np.zeros((1, 3)), uav_psi=np.zeros(1),
                                  uav_gamma=np.zeros(1), obs_pos=np.zeros((0, 3)), obs_vel=np.zeros((0, 3)),
                                  goal=np.array([goal_x, 0, 0]), slots=np.zeros((1, 3)), t_end=100.0)

    env = BatchedEnv(straight(2000.0), 2, config=ufe.make_scenario("paper_iv_b", decision_interval=10),
                     labels=False, max_obstacles=1)
    env.reset()
    env.reset(rows=[1], options={"scenario": straight(50000.0)})
    dt = env.config.dynamics.dt
    while True:
        _, _, term, _, info = env.step(np.zeros((2, 1, 2)))
        if info["episode_metrics"][0] is not None:
            break
    m, t_end = info["episode_metrics"][0], int(env.state.t[0])
    assert term[0, 0] and not env.state.alive[0, 0] and env.state.alive[1, 0]
    assert t_end % 10 != 0 and env.state.t[1] % 10 == 0  # env 0 stopped inside the decision
    assert m["time_to_goal_s"] == pytest.approx(t_end * dt) and m["episode_length_s"] == pytest.approx(t_end * dt)
    assert m["time_to_goal_s"] == pytest.approx(1500.0 / 56.0, abs=dt)
    pos0, t1 = env.state.uav_pos[0].copy(), int(env.state.t[1])
    env.step(np.zeros((2, 1, 2)))
    np.testing.assert_array_equal(env.state.uav_pos[0], pos0)
    assert env.state.t[0] == t_end and env.state.t[1] == t1 + 10


def test_named_scenario_with_other_parameters_is_refused():
    env = ufe.parallel_env("paper_iv_b")
    with pytest.raises(ValueError, match="delay_s"):
        env.reset(seed=0, options={"scenario": "paper_delay_3_0"})


def test_expert_agreement_needs_a_reference_policy():
    cfg = ufe.make_scenario("paper_iv_b", expert_agreement=1.0)
    with pytest.raises(ValueError, match="reference_policy"):
        BatchedEnv("paper_iv_b", 1, cfg)
    env = BatchedEnv("paper_iv_b", 1, cfg, reference_policy=CollisionConeExpert(cfg), labels=False)
    env.reset()
    _, _, _, _, info = env.step(np.ones((1, 3, 2)))
    assert (info["reward_terms"]["expert_agreement"] < 0).all()


def test_loss_of_separation_costs_the_whole_formation():
    """With terminate_on_loss, every UAV of the formation gets the collision penalty at the loss."""
    env = BatchedEnv("paper_iv_b", 1, labels=False)
    env.reset(seeds=[0], observe=False)
    weight = env.config.reward.collision
    while env.active.any():
        active0 = env.active.copy()
        _, reward, term, _, info = env.step(np.zeros((1, 3, 2)), observe=False)  # straight: no avoidance
    lost = info["lost_separation"][0]
    assert lost.any() and not lost.all()                   # one UAV lost separation, not all of them
    assert term[0][active0[0]].all()
    np.testing.assert_array_equal(info["reward_terms"]["collision"][0][active0[0]], -weight)
    assert weight >= 100 and env.config.reward.separation <= 0.1


def test_episode_accumulators_are_allocated_once_and_reset_per_env():
    """The accumulators are named arrays allocated with the env (no dict filled at the first reset):
    a step updates them in place and resetting env 1 resets its rows only."""
    env = BatchedEnv("paper_iv_b", 2, labels=False)
    acc = env._acc
    arrays = acc.named()
    assert isinstance(acc, EpisodeArrays) and arrays.keys() == EPISODE_FIELDS.keys()
    env.reset(seeds=[0, 1], observe=False)
    for _ in range(40):
        env.step(np.ones((2, 3, 2)), observe=False)
    assert env._acc is acc and all(a is arrays[name] for name, a in acc.named().items())  # updated in place
    assert (acc.rules.path > 0).all() and (acc.rules.sat_n == 40).all() and np.isfinite(acc.rules.min_obs).all()
    before = {name: a.copy() for name, a in arrays.items()}
    env.reset(rows=[1], observe=False)
    assert env._acc is acc
    for name, (_, _, value) in EPISODE_FIELDS.items():
        np.testing.assert_array_equal(arrays[name][0], before[name][0], err_msg=name)  # env 0 untouched
        if value is not None:
            assert (arrays[name][1] == value).all(), name
    np.testing.assert_array_equal(acc.d_goal[1], np.linalg.norm(env.state.uav_goal[1] - env.state.uav_pos[1], axis=-1))
    assert env.episode_stats(1)[1].tolist() == [0, 0, 0] and env.episode_stats(0)[1].tolist() == [40, 40, 40]


def test_initial_goals_are_the_formation_slots_around_the_goal():
    """WorldState's default UAV goals are formation.slot_positions (the one slot rotation) around the
    goal in the leader's initial heading, bit for bit."""
    from uav_formation_env.formation import slot_positions

    rng = np.random.default_rng(3)
    b, n = 4, 3
    psi, goal, slots = rng.uniform(-np.pi, np.pi, (b, n)), rng.normal(0, 5000, (b, 3)), rng.normal(0, 800, (b, n, 3))
    st = ufe.initial_state(np.zeros((b, n, 3)), psi, np.zeros((b, n)), np.full((b, n), 56.0), np.zeros((b, 0, 3)),
                           np.zeros((b, 0, 3)), np.ones((b, 0), bool), goal, slots)
    np.testing.assert_array_equal(st.uav_goal, slot_positions(goal, psi[:, 0], slots))
    c, s = np.cos(psi[:, 0]), np.sin(psi[:, 0])  # by hand: forward, left, up turned by the leader's heading
    want = goal[:, None] + np.stack([c[:, None] * slots[..., 0] - s[:, None] * slots[..., 1],
                                     s[:, None] * slots[..., 0] + c[:, None] * slots[..., 1], slots[..., 2]], -1)
    np.testing.assert_allclose(st.uav_goal, want, rtol=1e-12, atol=1e-9)
