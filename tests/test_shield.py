"""The safety shield (baselines/shield.py): it overrides a policy flying into an obstacle or into
another UAV, passes the policy through untouched in open sky, holds its overrides (hysteresis),
forgets at reset; ``shield:NAME`` names; the intervention metric in evaluate and compare."""

import numpy as np
import pytest
from policy_helpers import GOAL_BEHIND, goal_behind

from baselines.search import SearchConfig
from baselines.shield import ShieldConfig, ShieldPolicy
from baselines.simple import GoalPolicy
from training import metrics, report_md, runner
from training.compare import SAFETY_HEADER, safety_rows
from training.policies import policy_label, resolve_policy
from uav_formation_env import ScenarioConfig
from uav_formation_env.batch_env import BatchedEnv
from uav_formation_env.formation import slot_offsets
from uav_formation_env.suites import base_config


def _single(obs_pos, goal=(30000.0, 0.0, 0.0), t_end=700.0):
    """One UAV at the origin flying +x toward ``goal``; static obstacles at ``obs_pos``."""
    obs_pos = np.array(obs_pos, float).reshape(-1, 3)
    return ScenarioConfig(name="crafted", uav_pos=np.zeros((1, 3)), uav_psi=np.zeros(1), uav_gamma=np.zeros(1),
                          obs_pos=obs_pos, obs_vel=np.zeros_like(obs_pos), goal=np.array(goal),
                          slots=np.zeros((1, 3)), t_end=t_end)


def _pair(spacing=1800.0, goal=(20000.0, 0.0, 0.0)):
    """Two UAVs side by side (leader at the origin, the follower ``spacing`` to its right), no obstacle."""
    slots = np.array([[0.0, 0.0, 0.0], [0.0, -spacing, 0.0]])
    return ScenarioConfig(name="pair", uav_pos=slots.copy(), uav_psi=np.zeros(2), uav_gamma=np.zeros(2),
                          obs_pos=np.zeros((0, 3)), obs_vel=np.zeros((0, 3)), goal=np.array(goal), slots=slots,
                          t_end=500.0)


def _env(sc):
    env = BatchedEnv(sc, 1, base_config({}), labels=False)
    env.reset(options={"scenario": sc}, observe=False)
    return env


def _fly(policy, env):
    """Run one episode; returns (episode metrics, actions (T, B, N, 2), override flags (T, B, N) or None)."""
    policy.reset(env, np.arange(env.n_envs))
    acts, over, m = [], [], None
    while env.active.any():
        a = policy.act(env, None)
        acts.append(a)
        if isinstance(policy, ShieldPolicy):
            over.append(policy._over.copy())
        _, _, _, _, info = env.step(a, observe=False)
        if info["episode_metrics"][0] is not None:
            m = info["episode_metrics"][0]
    return m, np.array(acts), (np.array(over) if over else None)


class Converge:
    """A policy that turns two side-by-side UAVs toward each other for ever (the follower left, the leader right)."""

    name = "converge"

    def reset(self, env, rows):
        pass

    def act(self, env, obs):
        a = np.zeros((env.n_envs, env.n_max, 2))
        a[:, 0, 0], a[:, 1, 0] = -0.3, 0.3
        return a


class Wander:
    """Deterministic pseudo-random actions that read obs (as a learned policy does)."""

    name = "wander"
    needs_obs = True

    def reset(self, env, rows):
        self.k = 0

    def act(self, env, obs):
        assert obs is not None
        self.k += 1
        return np.sin(self.k * np.array([0.37, 0.11]) + np.arange(env.n_max)[:, None])[None] * 0.8


# ------------------------------------------------------------------------------------------------
# behaviour


def test_shield_keeps_separation_where_goal_flies_into_a_static_obstacle():
    """goal flies straight through a static obstacle on its path; behind the shield the search takes
    over before d_C is reached, the UAV keeps more than d_C and still arrives; every override is held
    at least min_override_s and the shield switches back to the policy only a few times."""
    sc = _single([15000.0, 0.0, 0.0])
    d_c = base_config({}).sensor.d_c
    goal, _, _ = _fly(GoalPolicy(), _env(sc))
    assert goal["separation_loss_obstacle"] == 1 and goal["min_separation_obstacle_m"] < d_c
    shield = ShieldPolicy(GoalPolicy())
    m, _, over = _fly(shield, _env(sc))
    assert m["separation_loss_obstacle"] == 0 and m["min_separation_obstacle_m"] > d_c and m["success"]
    cols = shield.episode_columns(0)
    assert cols["shield_intervened"] and 0 < cols["shield_overrides"] < cols["shield_decisions"]
    flags = over[:, 0, 0]
    starts = np.flatnonzero(np.diff(flags.astype(int)) == 1) + 1
    ends = np.flatnonzero(np.diff(flags.astype(int)) == -1) + 1
    decision_s = base_config({}).decision_interval * base_config({}).dynamics.dt
    assert 1 <= len(starts) <= 3 and len(ends) == len(starts)
    assert ((ends - starts) * decision_s >= shield.config.min_override_s).all()


def test_shield_keeps_two_converging_uavs_apart():
    """An inner policy that steers two UAVs into each other loses friendly separation; the shield
    overrides it (the search's nominal guidance: back to the slots) and no loss happens."""
    fr = base_config({}).episode.friendly_radius
    bare, _, _ = _fly(Converge(), _env(_pair()))
    assert bare["separation_loss_friendly"] > 0
    shield = ShieldPolicy(Converge())
    m, _, _ = _fly(shield, _env(_pair()))
    assert m["separation_loss_friendly"] == 0 and m["min_separation_uav_m"] > fr
    assert shield.episode_columns(0)["shield_intervened"]


def test_shield_holds_friendly_separation_where_the_goal_policy_crosses_in_open_sky():
    """GoalPolicy in formations whose goal lies behind them loses friendly separation with nothing detected;
    the shield overrides it and its search holds every pair beyond friendly_radius (measured: 1,217 /
    1,012 / 1,093 m) and arrives."""
    fr = base_config({}).episode.friendly_radius
    for shape, goal in GOAL_BEHIND:
        shield = ShieldPolicy(GoalPolicy())
        m, _, _ = _fly(shield, _env(goal_behind(shape, goal)))
        assert m["success"] and m["separation_loss_friendly"] == 0 and m["min_separation_uav_m"] > 1.5 * fr, shape
        assert shield.episode_columns(0)["shield_intervened"]


def test_open_sky_passes_the_policy_through_unchanged():
    """No obstacle within range, formation kept: not one override, and every action is the wrapped
    policy's, bit for bit (goal in a triangle; an obs-reading wanderer alone)."""
    slots = slot_offsets("triangle", 3, 1800.0)
    tri = ScenarioConfig(name="tri", uav_pos=slots, uav_psi=np.zeros(3), uav_gamma=np.zeros(3),
                         obs_pos=np.array([[5000.0, 40000.0, 0.0]]), obs_vel=np.zeros((1, 3)),
                         goal=np.array([20000.0, 0.0, 0.0]), slots=slots, t_end=500.0)
    m_goal, a_goal, _ = _fly(GoalPolicy(), _env(tri))
    shield = ShieldPolicy(GoalPolicy())
    m, a, over = _fly(shield, _env(tri))
    np.testing.assert_array_equal(a, a_goal)
    assert not over.any() and m == m_goal
    assert shield.episode_columns(0) == {"shield_decisions": int(shield.decisions[0]), "shield_overrides": 0,
                                         "shield_override_share": 0.0, "shield_intervened": False}
    assert shield.decisions[0] > 3 * 300
    env = _env(_single(np.zeros((0, 3)), goal=(8000.0, 0.0, 0.0)))
    inner, wrapped = Wander(), ShieldPolicy(Wander())
    assert wrapped.needs_obs
    inner.reset(env, [0])
    wrapped.reset(env, [0])
    obs = env.observe()
    for _ in range(60):
        a = wrapped.act(env, obs)
        np.testing.assert_array_equal(a, inner.act(env, obs))
        obs, *_ = env.step(a)
    assert wrapped.overrides[0] == 0


def test_reset_forgets_the_episode():
    """The same encounter flown twice by one shield (reset between) gives the same actions: the
    search's plans, the override state and the counters are reset with the episode."""
    sc = _single([15000.0, 300.0, 0.0])
    shield = ShieldPolicy(GoalPolicy())
    _, a1, o1 = _fly(shield, _env(sc))
    n1 = shield.episode_columns(0)
    _, a2, o2 = _fly(shield, _env(sc))
    np.testing.assert_array_equal(a1, a2)
    np.testing.assert_array_equal(o1, o2)
    assert shield.episode_columns(0) == n1


# ------------------------------------------------------------------------------------------------
# names and errors


def test_resolve_policy_shield_names():
    goal = resolve_policy("shield:goal")
    assert isinstance(goal, ShieldPolicy) and isinstance(goal.inner, GoalPolicy) and goal.name == "shield:goal"
    assert not goal.needs_obs
    expert = resolve_policy("shield:expert")
    assert expert.name == "shield:expert" and type(expert.inner).__name__ == "ExpertPolicy"
    ppo = resolve_policy("shield:ppo")
    assert ppo.name == "shield:ppo" and ppo.needs_obs and ppo.inner.name == "ppo"
    config = base_config({})
    model = getattr(ppo.inner, "inner", ppo.inner)  # the shipped ppo is residual: flown through ExpertResidual
    assert ppo.env_config(config).obs == model.obs_config and goal.env_config(config) is config
    assert ppo.env_config(config).action_mode == "rate"  # the shield flies whole commands
    from training.policies import SHIPPED_MODELS

    path = str(SHIPPED_MODELS["ppo"])
    assert resolve_policy("shield:" + path).name == "shield:ppo"
    assert policy_label("shield:runs/abc/model.zip") == "shield:abc" and policy_label("shield:goal") == "shield:goal"


@pytest.mark.parametrize("spec, match", [
    ("shield:", "name the policy to shield"),
    ("shield:shield:goal", "cannot wrap another shield"),
    ("shield:nope", r"cannot shield 'nope': unknown policy 'nope'"),
    ("shield:/no/such/model.zip", "cannot shield"),
])
def test_bad_shield_names(spec, match):
    with pytest.raises(ValueError, match=match):
        resolve_policy(spec)


def test_bad_shield_arguments():
    with pytest.raises(ValueError, match="already shielded"):
        ShieldPolicy(ShieldPolicy(GoalPolicy()))
    with pytest.raises(ValueError, match="inner must be a policy"):
        ShieldPolicy(object())
    with pytest.raises(ValueError, match=r"sep_margin must be in \[0, search.sep_margin = 0.05\]"):
        ShieldConfig(sep_margin=0.2)
    assert ShieldConfig(sep_margin=0.2, release_margin=0.3, search=SearchConfig(sep_margin=0.2)).sep_margin == 0.2
    with pytest.raises(ValueError, match="release_margin must be in"):
        ShieldConfig(release_margin=0.01)
    with pytest.raises(ValueError, match="hold_s must be a number > 0"):
        ShieldConfig(hold_s=0.0)
    with pytest.raises(ValueError, match="scope must be one of"):
        ShieldConfig(scope="env")
    with pytest.raises(ValueError, match="friendly_margin"):
        ShieldConfig(friendly_margin=float("nan"))
    with pytest.raises(ValueError, match="config must be a ShieldConfig"):
        ShieldPolicy(GoalPolicy(), config=SearchConfig())
    with pytest.raises(RuntimeError, match="call reset"):
        ShieldPolicy(GoalPolicy()).act(_env(_single([15000.0, 0.0, 0.0])), None)


# ------------------------------------------------------------------------------------------------
# the metric


def _row(i, decisions, overrides, label="feasible"):
    return {"index": i, "success": overrides == 0, "separation_loss": False, "separation_loss_obstacle": 0,
            "separation_loss_friendly": 0, "min_separation_obstacle_m": 4000.0, "min_separation_uav_m": None,
            "formation_error_mean_m": None, "time_to_goal_s": 100.0 if overrides == 0 else None,
            "path_efficiency": 1.0, "control_effort": 0.1, "end_reason": "arrived" if overrides == 0 else "timeout",
            "envelope_label": label, "approach": "head_on", "speed_band": "slower", "shield_decisions": decisions,
            "shield_overrides": overrides, "shield_override_share": overrides / decisions,
            "shield_intervened": overrides > 0}


def test_intervention_metric_aggregates_and_shows_in_compare():
    rows = [_row(0, 100, 10), _row(1, 300, 0), _row(2, 100, 50, "marginal"), _row(3, 500, 0)]
    agg = metrics.aggregate(rows)
    iv = agg["intervention"]
    assert iv["override_share"]["value"] == pytest.approx(60 / 1000) and iv["override_share"]["n"] == 1000
    lo, hi = iv["override_share"]["ci95"]
    assert lo <= 0.06 <= hi
    assert iv["intervened_rate"]["value"] == 0.5 and iv["intervened_rate"]["n"] == 4
    summary = metrics.summarise(rows)
    feasible = summary["by_label"]["feasible"]["intervention"]
    assert feasible["override_share"]["value"] == pytest.approx(10 / 900, abs=1e-4)
    plain = [{k: v for k, v in r.items() if not k.startswith("shield_")} for r in rows]
    assert "intervention" not in metrics.aggregate(plain) and metrics.intervention(plain) is None
    results = {"shield:goal": summary, "goal": metrics.summarise(plain)}
    table = safety_rows(results)
    assert SAFETY_HEADER[-1] == "shield overrides"
    assert table[0][-1] == "6.0 % of UAV-decisions, 50.0 % [15.0, 85.0] of entries" and table[1][-1] == "-"
    report = report_md.markdown_report({"policy": "shield:goal", "suite": "s", "n_entries": 4, "normalised": None,
                                 "intervals": {"rates": "r", "means": "m"}, **summary})
    assert "Shield: the search flew 6.0 % of UAV-decisions" in report


def test_run_entries_records_the_shield_columns():
    """evaluate's rows carry the shield's columns, counted over the UAV-decisions of the episode."""
    config = base_config({})
    rows = runner.run_entries(ShieldPolicy(GoalPolicy()), [_single([15000.0, 0.0, 0.0]), _single(np.zeros((0, 3)),
                                                        goal=(6000.0, 0.0, 0.0))], config)
    hit, calm = rows
    assert hit["shield_intervened"] and hit["shield_overrides"] > 0 and hit["separation_loss_obstacle"] == 0
    assert not calm["shield_intervened"] and calm["shield_overrides"] == 0
    decision_s = config.decision_interval * config.dynamics.dt
    assert abs(calm["shield_decisions"] - calm["episode_length_s"] / decision_s) <= 1
    assert hit["shield_override_share"] == hit["shield_overrides"] / hit["shield_decisions"]


def test_the_shield_keeps_the_noise_margin_under_sensing_noise():
    """Under 100 m of sensing noise, a straight course passing an obstacle 3,500-3,600 m off (d_C (1 + sep_margin)
    = 3,045 m; the seen distance's error about 140 m) is safe to the shield without a noise margin and unsafe with
    one of 10 stds (4,045 m): the shield reads the env's ``obstacle_position_std`` as the search does."""
    import dataclasses

    from uav_formation_env.config import PerturbationConfig

    scs = [_single([4000.0, y, 0.0]) for y in (3500.0, 3550.0, 3600.0)]
    config = dataclasses.replace(base_config({}), perturb=PerturbationConfig(noise_pos=100.0))
    env = BatchedEnv(scs[0], 3, config, labels=False)
    env.reset(seeds=[1, 2, 3], options=[{"scenario": sc} for sc in scs], observe=False)
    assert env.obstacle_position_std is not None
    u = np.zeros((3, 1, 2))      # straight on, past the obstacle
    plain = ShieldPolicy(GoalPolicy(), ShieldConfig(search=SearchConfig(noise_margin=0.0)))
    wide = ShieldPolicy(GoalPolicy(), ShieldConfig(search=SearchConfig(noise_margin=10.0)))
    assert not plain.predict(env, u)[0].any()
    assert wide.predict(env, u)[0].all()
