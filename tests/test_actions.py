"""The two action modes (``EnvConfig.action_mode``): rate mode is today's mapping; in setpoint mode an action
is an offset from the nominal guidance (a = 0 flies the ``goal`` policy) and a scripted policy's setpoints
round-trip through the env's one action mapping."""

import math

import numpy as np
import pytest

import uav_formation_env as ufe
from baselines.expert import ExpertConfig
from baselines.policy import ExpertPolicy
from baselines.search import SearchPolicy
from baselines.simple import GoalPolicy, nominal_setpoints
from uav_formation_env.actions import SETPOINT_HEADING_OFFSET, action_scale
from uav_formation_env.batch_env import BatchedEnv, random_config
from uav_formation_env.config import EnvConfig
from uav_formation_env.core import FormationSim
from uav_formation_env.geometry import wrap_angle


def _env(mode, n=3, seed=0, **overrides):
    env = BatchedEnv("random", n, random_config(action_mode=mode, **overrides), labels=False)
    env.reset(seeds=[seed + b for b in range(n)])
    return env


# ------------------------------------------------------------------------------------ rate mode

def test_rate_mode_is_the_default_and_todays_mapping():
    assert EnvConfig(scenario=ufe.make_scenario("paper_iv_b").scenario).action_mode == "rate"
    env = _env("rate")
    ws = env.world_state
    a = np.random.default_rng(0).uniform(-1.5, 1.5, (3, env.n_max, 2))
    d = env.config.dynamics
    scale = np.array([d.r_lim * d.tau_psi, d.q_lim * d.tau_gamma])   # no delay: rate_limit * tau
    np.testing.assert_array_equal(action_scale(env.config), scale)
    c = np.clip(a, -1, 1)
    u = env.setpoints_from_actions(a)
    np.testing.assert_array_equal(u[..., 0], wrap_angle(ws.uav_psi + c[..., 0] * scale[0]))
    np.testing.assert_array_equal(u[..., 1], ws.uav_gamma + c[..., 1] * scale[1])
    # the realised rates are a * rate_limit (one physics step of a rate-mode decision)
    one = BatchedEnv("random", 3, random_config().replace(decision_interval=1), labels=False)
    one.reset(seeds=[0, 1, 2])
    a = np.full((3, one.n_max, 2), [0.4, -0.6])
    one.step(a)
    alive = one.active
    np.testing.assert_allclose(one.state.psi_rate[alive], 0.4 * d.r_lim, rtol=1e-9)
    np.testing.assert_allclose(one.state.gamma_rate[alive], -0.6 * d.q_lim, rtol=1e-9)


# ------------------------------------------------------------------------------- setpoint mode

def test_setpoint_scale_is_90_deg_of_heading_and_gamma_max_of_flight_path():
    cfg = random_config(action_mode="setpoint", delay_s=1.5)   # no delay term in setpoint mode
    np.testing.assert_array_equal(action_scale(cfg), [math.pi / 2, cfg.dynamics.gamma_max])
    assert SETPOINT_HEADING_OFFSET == math.pi / 2


def _goal_on_the_core(config, state, n_steps):
    """The goal policy driving the core: its setpoints from the state it observes at each decision, held
    over the decision's physics steps."""
    sim, traj, u = FormationSim(config), [], None
    for i in range(n_steps):
        traj.append(state.uav_pos.copy())
        if i % config.decision_interval == 0:
            u = nominal_setpoints(sim.observed(state), config, ExpertConfig())
        state = sim.step(state, u).state
    return np.array(traj)


@pytest.mark.parametrize("name, interval", [("random", 10), ("paper_delay_1_5", 1)])
def test_zero_action_flies_exactly_the_goal_policy(name, interval):
    if name == "random":
        env = _env("setpoint", n=4, seed=11)
    else:
        env = BatchedEnv(name, 1, ufe.make_scenario(name, action_mode="setpoint"), labels=False)
        env.reset()
    assert env.config.decision_interval == interval
    start = env.state
    goal = GoalPolicy()
    goal.reset(env, np.arange(env.n_envs))
    got = []
    while (env.active == start.alive).all() and len(got) * interval < 1200:   # 60 s, while every UAV flies
        assert not goal.commands(env, None).any()             # the goal policy's command is exactly 0
        got.append(env.state.uav_pos.copy())
        env.step(np.zeros((env.n_envs, env.n_max, 2)))
    n = len(got) * interval
    assert n >= 600
    ref = _goal_on_the_core(env.config, start, n)
    np.testing.assert_array_equal(np.array(got), ref[::interval])
    # and it is the `goal` baseline of rate mode, up to float rounding of the rate mapping (interval 1)
    if interval == 1:
        rate = BatchedEnv(name, 1, ufe.make_scenario(name), labels=False)
        rate.reset()
        goal.reset(rate, np.arange(1))
        for i in range(n):
            np.testing.assert_allclose(rate.state.uav_pos, ref[i], atol=1e-6)
            rate.step(goal.act(rate, None))


def test_a_held_action_settles_the_heading_at_its_offset_from_the_course():
    env = BatchedEnv("paper_iv_b", 1, ufe.make_scenario("paper_iv_b", action_mode="setpoint", decision_interval=10),
                     labels=False)
    env.reset()
    for _ in range(60):   # 30 s at a = (0.25, 0)
        env.step(np.full((1, env.n_max, 2), [0.25, 0.0]))
    ws = env.world_state
    to_goal = ws.uav_goal[0, 0] - ws.uav_pos[0, 0]   # the leader's
    off = wrap_angle(ws.uav_psi[0, 0] - math.atan2(to_goal[1], to_goal[0]))
    assert abs(math.degrees(off) - 45.0) < 1.0          # a * 180 deg from the direction to the goal


def _flown_setpoints(policy, mode, n=6, decisions=120, seed=3):
    """(setpoints, commands, observed states) of ``policy`` at every decision of ``n`` random encounters."""
    env = _env(mode, n=n, seed=seed)
    policy.reset(env, np.arange(n))
    out = []
    for _ in range(decisions):
        if not env.active.any():
            break
        ws = env.world_state
        u = policy.setpoints(env, ws)
        c = env.commands_from_setpoints(u, ws)
        out.append((u, c, ws, env.active.copy()))
        env.step(np.clip(c, -1, 1))
    return env, out


@pytest.mark.parametrize("policy", [SearchPolicy, ExpertPolicy])
def test_a_scripted_policys_setpoints_round_trip(policy):
    env, flown = _flown_setpoints(policy(), "setpoint")
    within = beyond = turning = 0
    for u, c, ws, act in flown:
        back = env.setpoints_from_actions(np.clip(c, -1, 1), ws)
        u_nom = nominal_setpoints(ws, env.config, ExpertConfig())
        inside = (np.abs(c) <= 1) & act[..., None]
        err = np.stack([wrap_angle(back[..., 0] - u[..., 0]), back[..., 1] - u[..., 1]], -1)
        assert np.abs(err[inside]).max(initial=0) < 1e-12          # within range: exactly its setpoint
        # beyond the range: the edge of the range on the side of its setpoint
        edge = u_nom + np.sign(c) * env.scale
        err_edge = np.stack([wrap_angle(back[..., 0] - edge[..., 0]), back[..., 1] - edge[..., 1]], -1)
        out = ~inside & act[..., None]
        assert np.abs(err_edge[out]).max(initial=0) < 1e-12
        within, beyond = within + inside.sum(), beyond + out.sum()
        turning += (inside & (np.abs(c) > 0.05)).sum()
    assert within > 10 * beyond and turning > 0


def test_modes_are_validated_with_the_field_and_the_allowed_values():
    for bad in ("heading", "", None, 1, "Rate"):
        allowed = r"\('rate', 'setpoint', 'residual'\)"
        with pytest.raises(ValueError, match=r"EnvConfig.action_mode must be one of " + allowed):
            random_config(action_mode=bad)
    with pytest.raises(ValueError, match="EnvConfig.action_mode"):
        random_config().replace(action_mode="rates")


def test_parallel_env_and_vec_env_follow_the_mode():
    from training.vec_env import make_vec_env

    cfg = ufe.make_scenario("paper_iv_b", action_mode="setpoint")
    par = ufe.parallel_env("paper_iv_b", config=cfg)
    par.reset(seed=0)
    ref = BatchedEnv("paper_iv_b", 1, cfg, labels=False)
    ref.reset()
    for _ in range(40):
        par.step({a: np.zeros(2, np.float32) for a in par.agents})
        ref.step(np.zeros((1, ref.n_max, 2)))
    np.testing.assert_array_equal(par.core.state.uav_pos, ref.state.uav_pos)
    vec = make_vec_env("random", n_envs=2, seed=0, config=random_config(action_mode="setpoint"))
    vec.reset()
    assert vec.core.config.action_mode == "setpoint"


# ------------------------------------------------------------------------- learning in a mode

def test_the_goal_teachers_labels_are_zero_in_setpoint_mode():
    from training.imitation import collect

    ro = collect(GoalPolicy(), 400, n_envs=4, seed=0, config=random_config(action_mode="setpoint"))
    assert len(ro.labels) >= 400 and not ro.labels.any()


def test_a_model_trained_in_setpoint_mode_acts_in_it(tmp_path, capsys):
    import json

    from training.cli import main
    from training.learned import load_policy

    out = tmp_path / "bc_sp"
    assert main(["train", "bc", "--teacher", "goal", "--out", str(out), "--timesteps", "300", "--n-envs", "2",
                 "--set", "action_mode=setpoint", "--set", "epochs=1", "--set", "eval_episodes=2",
                 "--set", "net_arch=[8]"]) == 0
    assert json.loads((out / "config.json").read_text())["env_config"]["action_mode"] == "setpoint"
    pol = load_policy(out)
    assert pol.action_mode == "setpoint"
    cfg = pol.env_config(random_config())
    assert cfg.action_mode == "setpoint"
    env = BatchedEnv("random", 2, cfg, labels=False)
    env.reset(seeds=[0, 1])
    pol.reset(env, np.arange(2))
    rate = BatchedEnv("random", 2, random_config(), labels=False)
    rate.reset(seeds=[0, 1])
    with pytest.raises(ValueError, match="acts in action_mode='setpoint', this env in 'rate'"):
        pol.reset(rate, np.arange(2))
    # PPO from it must run in its mode (checked before the run folder is written)
    assert main(["train", "bc-ppo", "--init", str(out / "model.zip"), "--out", str(tmp_path / "ppo"),
                 "--timesteps", "64"]) == 2
    assert "acts in action_mode='setpoint', this run in 'rate': pass --set action_mode=setpoint" \
        in capsys.readouterr().err
    assert not (tmp_path / "ppo").exists()


def test_label_statistics_count_hard_runs_and_sign_flips():
    from benchmarks.label_stats import label_stats

    # one env, one UAV, 8 decisions of heading commands; flight path 0; the 7th decision not recorded
    heading = [0.0, 0.6, 0.7, 2.0, -0.6, 0.02, 0.9, 0.8]
    on = [True] * 6 + [False, True]
    records = [(np.array([[[h, 0.0]]]), np.array([[o]])) for h, o in zip(heading, on)]
    s = label_stats(records)
    assert s["decisions"] == 7
    assert s["heading_hard"] == pytest.approx(5 / 7)                 # 0.6, 0.7, 2.0 (clipped), -0.6, 0.8
    assert s["heading_beyond_range"] == pytest.approx(1 / 7)
    assert s["heading_mean_abs"] == pytest.approx((0.6 + 0.7 + 1.0 + 0.6 + 0.02 + 0.8) / 7)
    # consecutive recorded pairs with both |a| >= 0.05: (0.6, 0.7), (0.7, 1), (1, -0.6): one flip in three
    assert s["heading_sign_flips"] == pytest.approx(1 / 3)
    # hard runs of one sign: [0.6, 0.7, 1.0], [-0.6], [0.8]: 5 hard decisions in 3 runs
    assert s["heading_hard_run_mean"] == pytest.approx(5 / 3)
    assert s["flight_path_hard"] == 0 and s["flight_path_sign_flips"] is None
