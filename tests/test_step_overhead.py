"""The step's remaining overhead (issue 14): the rate mode's compiled setpoints equal the NumPy mapping bit for
bit, and montecarlo flies a learned policy without the expert shadow whose columns it drops."""

import dataclasses
import json

import numpy as np
import pytest

from training import montecarlo as mc
from training import runner
from uav_formation_env.batch_env import BatchedEnv, random_config
from uav_formation_env.dynamics import rate_setpoints
from uav_formation_env.geometry import stack, wrap_angle

SETS = {"n_uavs": (1, 2), "n_obstacles": (1, 1), "approach_weights": (1, 0, 0, 0, 0), "start_range": (1.0, 1.1)}


def test_rate_setpoints_equal_the_numpy_mapping_bit_for_bit():
    rng = np.random.default_rng(5)
    for b, n in ((1, 1), (3, 2), (64, 6)):
        psi, gamma = rng.uniform(-7, 7, (b, n)), rng.uniform(-0.4, 0.4, (b, n))
        a = np.clip(rng.uniform(-1.5, 1.5, (b, n, 2)), -1.0, 1.0)
        scale = np.array([rng.uniform(0.01, 2), rng.uniform(0.01, 1)])
        expected = stack([wrap_angle(psi + a[..., 0] * scale[0]), gamma + a[..., 1] * scale[1]], -1)
        out = np.full((b, n, 2), np.nan)
        assert rate_setpoints(psi, gamma, a, scale, out) is out
        np.testing.assert_array_equal(out, expected)
        assert (out[..., 0] >= -np.pi).all() and (out[..., 0] < np.pi).all()


def test_rate_setpoints_reject_bad_arrays():
    psi = np.zeros((2, 3))
    with pytest.raises(ValueError, match=r"actions \(B, N, 2\)"):
        rate_setpoints(psi, psi, np.zeros((2, 3, 3)), np.ones(2))
    with pytest.raises(ValueError, match="must be float64"):
        rate_setpoints(psi, psi, np.zeros((2, 3, 2), np.float32), np.ones(2))
    with pytest.raises(ValueError, match=r"out must be float64 of shape \(2, 3, 2\)"):
        rate_setpoints(psi, psi, np.zeros((2, 3, 2)), np.ones(2), np.empty((2, 3)))


def test_env_setpoints_take_float32_and_broadcast_actions_as_before():
    """``setpoints_from_actions`` (now the compiled mapping) keeps NumPy's promotion and broadcasting."""
    env = BatchedEnv("random", 2, config=random_config())
    env.reset(seeds=[3, 4], observe=False)
    ws = env.world_state
    a = np.random.default_rng(0).uniform(-1.2, 1.2, ws.uav_psi.shape + (2,)).astype(np.float32)
    c = np.clip(a, -1.0, 1.0)
    expected = stack([wrap_angle(ws.uav_psi + c[..., 0] * env.scale[0]), ws.uav_gamma + c[..., 1] * env.scale[1]], -1)
    np.testing.assert_array_equal(env.setpoints_from_actions(a, ws), expected)
    one = np.array([0.5, -0.25])
    np.testing.assert_array_equal(env.setpoints_from_actions(one, ws),
                                  env.setpoints_from_actions(np.broadcast_to(one, expected.shape).copy(), ws))


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import PPO

    from training import make_vec_env
    from training.learned import META_ATTR, model_metadata

    model = PPO("MlpPolicy", make_vec_env("random", n_envs=1, seed=0), seed=0, device="cpu", n_steps=64)
    setattr(model, META_ATTR, model_metadata("ppo", random_config()))
    path = tmp_path_factory.mktemp("tiny_run") / "model.zip"
    model.save(path)
    return str(path)


def test_montecarlo_flies_a_learned_policy_without_the_expert_shadow(tiny_model, tmp_path, monkeypatch):
    """The shadow's agreement columns are not montecarlo's rows: it must not pay an expert decision per decision."""
    entries, _ = mc.draw_batch(3, 0, 2, mc.generator("encounters_v1", SETS), 0)
    shadowed = runner.run_suite_entries(tiny_model, entries)
    plain = runner.run_suite_entries(tiny_model, entries, shadow=False)
    assert all("agree_decisions" in r for r in shadowed) and not any("agree_decisions" in r for r in plain)
    strip = [{k: v for k, v in r.items() if not k.startswith("agree_")} for r in shadowed]
    assert json.dumps(plain, sort_keys=True) == json.dumps(strip, sort_keys=True)  # the shadow only reads

    class NoShadow:
        def __init__(self, env):
            raise AssertionError("montecarlo built an ExpertShadow")

    monkeypatch.setattr(runner, "ExpertShadow", NoShadow)
    rep = mc.run_montecarlo(tiny_model, 2, tmp_path / "mc", seed=3, batch=2, preset="encounters_v1", sets=SETS,
                            progress=False, plots=False)
    assert rep["overall"]["n"] == 2
    rows = [json.loads(line) for line in (tmp_path / "mc" / mc.ROWS_FILE).read_text().splitlines()]
    policy_rows = sorted((r for r in rows if r["role"] == "policy"), key=lambda r: r["index"])
    assert [r["success"] for r in policy_rows] == [r["success"] for r in plain]


def test_learned_policy_forwards_only_the_active_rows(tiny_model):
    """The UAVs not in their episode (padding here) get 0 without a forward; the others the full batch's actions."""
    import torch

    from training.learned import action_mean
    from training.policies import resolve_policy

    policy = resolve_policy(tiny_model)
    config = policy.env_config(random_config())
    env = BatchedEnv("random", 3, config=config, max_uavs=6, env_n_uavs=[2, 4, 6])
    obs = env.reset(seeds=[0, 1, 2])
    active = env.active
    assert not active.all() and active.any()
    actions = policy.act(env, obs)
    assert actions.shape == (3, 6, 2) and (actions[~active] == 0).all()
    with torch.no_grad():
        full = action_mean(policy.policy, torch.from_numpy(obs.reshape(18, -1).astype(np.float32))).numpy()
    full = np.clip(full.astype(np.float64), -1.0, 1.0).reshape(3, 6, 2)
    np.testing.assert_allclose(actions[active], full[active], rtol=0, atol=1e-6)
    assert (np.abs(actions[active]) > 0).any()
    np.testing.assert_array_equal(policy.act(None, obs), full)  # no env to ask: every row, as before


def _numpy_reward_terms(config, active, progress_m, formation_err, formation_scale, d_obs_min, d_uav_min, effort,
                        arrived, lost, agreement, timed_out):
    """The NumPy expressions the env computed its terms with before the compiled pass (the reference)."""
    w, d = config.reward, config.dynamics
    d_c, d_fs = config.sensor.d_c, config.formation.d_fs
    per_decision = d.speed * d.dt * config.decision_interval
    warn = w.warn_factor * d_c
    zeros = np.zeros(np.shape(progress_m))
    terms = stack([
        w.progress * progress_m / per_decision,
        -w.formation * np.minimum(formation_err / formation_scale, 1.0),
        -w.separation * np.clip((warn - d_obs_min) / (warn - d_c), 0.0, 1.0),
        -w.friendly * np.clip((d_fs - d_uav_min) / max(d_fs - config.episode.friendly_radius, 1e-9), 0.0, 1.0),
        -w.control * effort, w.arrival * arrived, -w.collision * lost,
        -w.expert_agreement * agreement if agreement is not None else zeros,
        -w.timeout * timed_out if timed_out is not None else zeros,
    ])
    terms = np.where(active, terms, 0.0)
    return terms, sum(terms)


@pytest.mark.parametrize("b, n", [(1, 1), (7, 3), (100, 6)])
def test_compiled_reward_terms_equal_the_numpy_expressions_bit_for_bit(b, n):
    """Every term, sign of zero included, and their sum in TERMS order; infinite separations (no obstacle or
    peer), separations beyond the warning band and a NaN formation error (zero spacing) as NumPy gives them."""
    from uav_formation_env.config import RewardConfig
    from uav_formation_env.rewards import reward_terms

    rng = np.random.default_rng(b)
    weights = dict(zip(("formation", "expert_agreement", "timeout"), rng.uniform(0.1, 2, 3)))
    config = dataclasses.replace(random_config(), reward=RewardConfig(**weights))
    d_c = config.sensor.d_c
    active = rng.random((b, n)) < 0.8
    d_obs = rng.uniform(0.5 * d_c, 2.5 * d_c, (b, n))
    d_obs[rng.random((b, n)) < 0.2] = np.inf
    d_uav = rng.uniform(0, 3 * config.formation.d_fs, (b, n))
    d_uav[rng.random((b, n)) < 0.2] = np.inf
    ferr, scale = rng.uniform(0, 800, (b, n)), rng.uniform(100, 600, (b, 1))
    scale[0, 0], ferr[0, 0] = 0.0, 0.0  # 0 / 0: NaN
    inputs = dict(progress_m=rng.uniform(-300, 300, (b, n)), formation_err=ferr, formation_scale=scale,
                  d_obs_min=d_obs, d_uav_min=d_uav, effort=rng.uniform(0, 1, (b, n)),
                  arrived=rng.random((b, n)) < 0.3, lost=rng.random((b, n)) < 0.3)
    for agreement, timed_out in ((None, None), (rng.uniform(0, 4, (b, n)), rng.random((b, n)) < 0.5)):
        with np.errstate(invalid="ignore", divide="ignore"):
            want_terms, want_reward = _numpy_reward_terms(config, active, agreement=agreement, timed_out=timed_out,
                                                          **inputs)
        terms, reward = reward_terms(config, active, agreement=agreement, timed_out=timed_out, **inputs)
        assert terms.shape == (9, b, n) and terms.dtype == np.float64
        np.testing.assert_array_equal(terms, want_terms)
        np.testing.assert_array_equal(reward, want_reward)
        assert np.array_equal(np.signbit(terms), np.signbit(want_terms))
        assert np.array_equal(np.signbit(reward), np.signbit(want_reward))
    assert np.isnan(terms[1, 0, 0]) == bool(active[0, 0])


def test_reward_terms_reject_inputs_of_another_shape():
    from uav_formation_env.rewards import reward_terms

    z = np.zeros((2, 3))
    kw = dict(progress_m=z, formation_err=z, formation_scale=np.ones((2, 1)), d_obs_min=z, d_uav_min=z, effort=z,
              arrived=z > 0, lost=z > 0)
    with pytest.raises(ValueError, match=r"reward_terms: d_uav_min must be a float64 array of shape \(2, 3\)"):
        reward_terms(random_config(), z > 0, **{**kw, "d_uav_min": np.zeros((2, 4))})
    with pytest.raises(ValueError, match=r"reward_terms: lost must be a bool array of shape \(2, 3\)"):
        reward_terms(random_config(), z > 0, **{**kw, "lost": z})
    with pytest.raises(ValueError, match=r"reward_terms: formation_scale must be a float64 array of shape \(2, 1\)"):
        reward_terms(random_config(), z > 0, **{**kw, "formation_scale": np.ones(2)})
    with pytest.raises(ValueError, match="reward_terms: active must be a bool array, got float64"):
        reward_terms(random_config(), z, **kw)


def test_decision_start_clips_like_numpy_and_names_the_first_non_finite_action():
    from uav_formation_env.episode_rules import decision_start

    rng = np.random.default_rng(3)
    for b, n in ((1, 1), (5, 3), (64, 6)):
        active = rng.random((b, n)) < 0.7
        active[0, 0] = True
        acts = rng.uniform(-3, 3, (b, n, 2))
        acts[0, 0] = (-0.0, 1.0)
        acts[~active] = np.nan  # rows not in an episode may hold anything
        a, dec, bad = decision_start(acts, active)
        assert bad is None
        want = np.clip(np.where(active[..., None], acts, 0.0), -1.0, 1.0)
        np.testing.assert_array_equal(a, want)
        assert np.array_equal(np.signbit(a), np.signbit(want))
        np.testing.assert_array_equal(dec.running, active.any(axis=1))
        assert np.isposinf(dec.d_obs_min).all() and np.isposinf(dec.d_uav_min).all()
        assert not (dec.arrived.any() or dec.lost.any() or dec.timeout.any())
        assert dec.arrived.shape == dec.lost.shape == (b, n) and dec.timeout.shape == (b,)
    active = np.ones((3, 2), bool)
    active[0, 1] = False
    acts = np.zeros((3, 2, 2))
    acts[0, 1, 0] = np.inf  # not in its episode: ignored
    acts[2, 0, 1], acts[1, 1, 0] = np.nan, -np.inf
    assert decision_start(acts, active) == (None, None, (1, 1))


def test_step_rejects_a_non_finite_action_of_a_uav_in_its_episode():
    env = BatchedEnv("random", 2, config=random_config())
    env.reset(seeds=[3, 4], observe=False)
    acts = np.zeros((2, env.n_max, 2))
    acts[~env.state.alive] = np.nan
    env.step(acts, observe=False)  # the rows not in an episode are ignored
    acts[1, 0, 1] = np.nan
    with pytest.raises(ValueError, match=r"action of env 1, UAV 0 is not finite: \[0.0, nan\]"):
        env.step(acts, observe=False)
