"""action_mode="residual" (issue 13, docs/learning.md section 7): a learned correction added to the
collision-cone expert's rate command, so a zero-mean policy flies the expert."""

import numpy as np
import pytest

from baselines import make_policy
from training.cli import main
from training.learned import META_ATTR, LearnedPolicy, load_model, load_policy
from training.params import defaults
from training.ppo import make_ppo, zero_actor_mean
from training.runner import run_entries
from training.vec_env import make_vec_env
from uav_formation_env.batch_env import BatchedEnv, random_config
from uav_formation_env.config import ACTION_MODES, EncounterConfig, EnvConfig, RewardConfig
from uav_formation_env.scenarios import sample_encounter
from uav_formation_env.suites import base_config

#: Small, short encounters whose obstacles start at the detection range: the expert avoids from the first decision.
NEAR = EncounterConfig(n_uavs=(1, 3), n_obstacles=(1, 2), start_range=(1.0, 1.1), max_encounter_time=60.0,
                       goal_margin=20.0, time_limit=(1.6, 30.0))


def _zero_residual_model():
    """A fresh ``train ppo`` network in residual mode, its action net zeroed as the command does."""
    config = random_config(action_mode="residual")
    env = make_vec_env("random", n_envs=1, seed=0, config=config)
    params = {**defaults("ppo"), "n_steps": 8, "batch_size": 8, "log_std_init": -1.6}
    model = make_ppo(env, params, seed=0)
    zero_actor_mean(model)
    return model


def test_residual_is_an_action_mode_and_a_bad_mode_names_the_field_and_the_choices():
    assert "residual" in ACTION_MODES
    with pytest.raises(ValueError, match=r"EnvConfig.action_mode must be one of \('rate', 'setpoint', 'residual'\), "
                                         r"got 'residuals'"):
        random_config(action_mode="residuals")
    assert random_config(action_mode="residual").action_mode == "residual"


def test_the_residual_is_added_to_the_expert_and_clipped():
    """a = +1 on an expert command of 0.5 applies 1 (not 1.5); a = -0.2 applies 0.3. The applied action
    shows in the expert_agreement term, mean((applied - expert)^2): (0.5^2 + 0.2^2) / 2 = 0.145 (unclipped: 0.52)."""
    config = random_config(action_mode="residual", reward=RewardConfig(expert_agreement=1.0))
    env = BatchedEnv("random", 2, config, encounter=NEAR, labels=False)
    env.reset(seeds=[3, 4], observe=False)
    assert type(env._expert).__name__ == "CollisionConeExpert"  # built by the core, none passed

    class Half:
        """Stands in for the expert: rate commands of 0.5 on both channels (setpoints 0.5 scale ahead)."""

        def reset(self, state, rows=None):
            pass

        def act(self, state):
            return np.stack([state.uav_psi + 0.5 * env.scale[0], state.uav_gamma + 0.5 * env.scale[1]], -1)

    env._expert = Half()
    a = np.zeros((2, env.n_max, 2))
    a[..., 0], a[..., 1] = 1.0, -0.2
    on = env.active.copy()
    _, _, _, _, info = env.step(a, observe=False)
    heading_rate = env.state.psi_rate[on] / env.config.dynamics.r_lim
    assert np.allclose(heading_rate, 1.0)             # 0.5 + 1 clipped to 1: the full heading rate
    gamma_rate = env.state.gamma_rate[on] / env.config.dynamics.q_lim
    assert np.allclose(gamma_rate, 0.3)               # 0.5 - 0.2
    assert np.allclose(info["reward_terms"]["expert_agreement"][on], -0.145)


def _rows_as_compared(rows):
    keys = ("scenario", "end_reason", "success", "min_separation_obstacle_m", "min_separation_uav_m",
            "episode_length_s", "time_to_goal_s")
    return [{k: r.get(k) for k in keys} for r in rows]


def test_a_zero_mean_residual_policy_flies_exactly_as_the_expert():
    """The same rows, through training.runner, for the expert (rate mode) and the untrained residual model;
    a rate-mode policy of zeros (what a residual the env did not add would fly) differs."""
    rng = np.random.default_rng(12)
    config = base_config({})
    scenarios = [sample_encounter(rng, NEAR, config, name=f"near_{i}") for i in range(3)]
    expert = run_entries(make_policy("expert"), scenarios, config)
    assert sorted(r["end_reason"] for r in expert) == ["arrived", "arrived", "timeout"]  # not one kind of end
    model = _zero_residual_model()
    residual = run_entries(LearnedPolicy(model.policy, name="zero", action_mode="residual"), scenarios, config)
    assert _rows_as_compared(residual) == _rows_as_compared(expert)
    assert any(r["agree_decisions"] for r in residual)
    assert all(r["agree_mae_heading"] == 0.0 for r in residual if r["agree_decisions"])  # it flies the expert
    straight = run_entries(LearnedPolicy(model.policy, name="zero", action_mode="rate"), scenarios, config)
    assert _rows_as_compared(straight) != _rows_as_compared(expert)


def test_a_scripted_policy_is_refused_in_residual_mode():
    sc = sample_encounter(np.random.default_rng(0), NEAR, base_config({}), name="near")
    with pytest.raises(ValueError, match="policy 'expert' computes whole commands; action_mode = 'residual'"):
        run_entries(make_policy("expert"), [sc], base_config({"action_mode": "residual"}))


def test_residual_mode_keeps_its_configured_expert():
    """A reference_policy passed in residual mode is the expert the actions correct (no second one built)."""
    from baselines.expert import CollisionConeExpert

    config = random_config(action_mode="residual")
    mine = CollisionConeExpert(config)
    env = BatchedEnv("random", 1, config, reference_policy=mine, labels=False)
    assert env._expert is mine and isinstance(config, EnvConfig)


def test_train_ppo_in_residual_mode_starts_as_the_expert_and_refuses_what_cannot_be_residual(tmp_path, capsys):
    """The run's model (actor frozen for its one rollout) has a zero action net: its mean is 0, the expert;
    bc / dagger and discrete residual actions fail before a run folder is written."""
    tiny = ["--timesteps", "16", "--n-envs", "2", "--set", "action_mode=residual", "--set", "n_steps=8",
            "--set", "batch_size=8", "--set", "eval_episodes=0", "--set", "log_std_init=-1.6"]
    out = tmp_path / "zero"
    assert main(["train", "ppo", "--out", str(out), "--set", "vf_warmup_rollouts=1", *tiny]) == 0
    model = load_model(out / "model.zip")
    assert getattr(model, META_ATTR)["action_mode"] == "residual"
    assert not model.policy.action_net.weight.any() and not model.policy.action_net.bias.any()
    assert np.allclose(model.policy.log_std.detach().numpy(), -1.6)
    policy = load_policy(out)
    assert policy.action_mode == "residual" and policy.env_config(random_config()).action_mode == "residual"
    assert main(["train", "ppo", "--out", str(tmp_path / "disc"), "--set", "action_bins=5", *tiny]) == 2
    assert "action_mode = 'residual' needs continuous actions (action_bins = 0)" in capsys.readouterr().err
    assert main(["train", "bc", "--out", str(tmp_path / "bc"), "--timesteps", "16", "--set",
                 "action_mode=residual"]) == 2
    assert "action_mode = 'residual' does not fit train bc" in capsys.readouterr().err
    assert not (tmp_path / "disc").exists() and not (tmp_path / "bc").exists()


def _constant_residual_policy(heading=0.3, path=-0.2, gate="always"):
    """A residual LearnedPolicy whose correction is the constant (heading, path) everywhere."""
    import torch

    model = _zero_residual_model()
    with torch.no_grad():
        model.policy.action_net.bias.copy_(torch.tensor([heading, path]))
    return LearnedPolicy(model.policy, name="const", action_mode="residual", residual_gate=gate)


@pytest.mark.parametrize("gate", ["always", "idle"])
def test_the_shield_adapter_flies_a_residual_model_in_rate_mode_as_the_residual_env_does(gate):
    """``baselines.shield.ExpertResidual`` (its own expert + the correction, in a rate-mode env) gives the rows the
    residual-mode env gives the same model; a shield over a residual model flies (it was refused: 'computes
    whole commands')."""
    from baselines.shield import ExpertResidual, ShieldPolicy

    rng = np.random.default_rng(12)
    config = base_config({})
    scenarios = [sample_encounter(rng, NEAR, config, name=f"near_{i}") for i in range(3)]
    policy = _constant_residual_policy(gate=gate)
    residual = run_entries(policy, scenarios, config, shadow=False)
    adapter = ExpertResidual(policy)
    assert adapter.env_config(config).action_mode == "rate" and adapter.name == "const"
    flown = run_entries(adapter, scenarios, config, shadow=False)
    assert _rows_as_compared(flown) == _rows_as_compared(residual)
    assert _rows_as_compared(flown) != _rows_as_compared(run_entries(make_policy("expert"), scenarios, config))
    if gate == "always":  # the shield's own path is the same for both gates
        shield = ShieldPolicy(policy)
        assert isinstance(shield.inner, ExpertResidual) and shield.name == "shield:const"
        rows = run_entries(shield, scenarios[:1], config)
        assert rows[0]["shield_decisions"] > 0
    residual_env = BatchedEnv(scenarios[0], 1, config=policy.env_config(config), labels=False)
    with pytest.raises(ValueError, match="ExpertResidual flies 'const' in a rate-mode env"):
        ExpertResidual(policy).reset(residual_env, [0])
