"""The step's remaining overhead (issue 14): the rate mode's compiled setpoints equal the NumPy mapping bit for
bit, and montecarlo flies a learned policy without the expert shadow whose columns it drops."""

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
