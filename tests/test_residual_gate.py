"""EnvConfig.residual_gate (issue 13, docs/learning.md section 7b): with "idle" the residual corrects only the
UAVs whose expert is not avoiding; the avoiding ones fly the expert's command unchanged."""

import dataclasses

import numpy as np
import pytest
import torch

from baselines.expert_memory import IDLE, H
from training.learned import (
    META_ATTR,
    LearnedPolicy,
    load_policy,
    metadata_action_mode,
    metadata_residual_gate,
    model_metadata,
)
from training.params import defaults
from training.ppo import make_ppo, zero_actor_mean
from training.runner import run_entries
from training.vec_env import make_vec_env
from uav_formation_env.batch_env import BatchedEnv, expert_avoiding, random_config
from uav_formation_env.config import RESIDUAL_GATES, EncounterConfig, RewardConfig
from uav_formation_env.scenarios import sample_encounter
from uav_formation_env.suites import base_config

#: Short encounters of 3 UAVs whose obstacles start at the detection range: the expert avoids early.
NEAR3 = EncounterConfig(n_uavs=(3, 3), n_obstacles=(1, 2), start_range=(1.0, 1.1), max_encounter_time=60.0,
                        goal_margin=20.0, time_limit=(1.6, 30.0))


class HalfWithInfo:
    """Stands in for the expert: rate commands of 0.5 on both channels and a chosen ``info`` of avoidance flags."""

    def __init__(self, env, info):
        self.env, self.info = env, info

    def reset(self, state, rows=None):
        pass

    def act(self, state):
        s = self.env.scale
        return np.stack([state.uav_psi + 0.5 * s[0], state.uav_gamma + 0.5 * s[1]], -1)


def _gated_env(n_envs, **config):
    config = random_config(action_mode="residual", residual_gate="idle",
                           reward=RewardConfig(expert_agreement=1.0), **config)
    env = BatchedEnv("random", n_envs, config, encounter=NEAR3, labels=False)
    env.reset(seeds=list(range(5, 5 + n_envs)), observe=False)
    return env


def test_an_avoiding_uav_flies_the_expert_whatever_its_action_and_an_idle_one_gets_the_clipped_sum():
    """Each avoidance flag alone gates: a latched plane, an Eq. 44 copy, the friendly guard (the UAV copied, -1
    none), the reachable escape. Gated UAVs apply the expert's 0.5 on both channels (agreement 0), the two idle
    ones clip(0.5 + 1) = 1 and 0.5 - 0.2 = 0.3 (agreement -(0.5^2 + 0.2^2) / 2 = -0.145)."""
    env = _gated_env(2)
    b, n = env.active.shape
    assert env.active[:, :3].all()
    info = {"plane": np.full((b, n), IDLE), "friendly_active": np.zeros((b, n), bool),
            "friendly_guard": np.full((b, n), -1), "reachable_escape": np.zeros((b, n), bool)}
    info["plane"][0, 0] = H
    info["friendly_active"][0, 1] = True
    info["friendly_guard"][0, 2] = 0   # UAV (0, 2) copies UAV 0's command
    info["reachable_escape"][1, 0] = True
    env._expert = HalfWithInfo(env, info)
    gated = np.zeros((b, n), bool)
    gated[0, :3] = gated[1, 0] = True
    idle = env.active & ~gated
    assert idle[1, 1] and idle[1, 2]
    a = np.zeros((b, n, 2))
    a[..., 0], a[..., 1] = 1.0, -0.2
    _, _, _, _, info_out = env.step(a, observe=False)
    heading = env.state.psi_rate / env.config.dynamics.r_lim
    climb = env.state.gamma_rate / env.config.dynamics.q_lim
    assert np.allclose(heading[gated], 0.5) and np.allclose(climb[gated], 0.5)
    assert np.allclose(heading[idle], 1.0) and np.allclose(climb[idle], 0.3)
    agreement = info_out["reward_terms"]["expert_agreement"]
    assert (agreement[gated] == 0.0).all()
    assert np.allclose(agreement[idle], -0.145)


def test_with_the_real_expert_the_gate_follows_its_avoidance():
    """A constant residual of (0.7, -0.7) over the first decisions of near encounters: the UAVs the
    CollisionConeExpert avoids with at a decision apply its command exactly (agreement 0), all others differ."""
    env = _gated_env(4)
    a = np.zeros((4, env.n_max, 2))
    a[..., 0], a[..., 1] = 0.7, -0.7
    n_avoid = n_idle = 0
    for _ in range(15):
        on = env.active.copy()
        _, _, _, _, info = env.step(a, observe=False)
        avoiding = expert_avoiding(env._expert.info)  # the info of this decision's expert call
        agreement = info["reward_terms"]["expert_agreement"]
        assert (agreement[on & avoiding] == 0.0).all()
        assert (agreement[on & ~avoiding] < 0.0).all()
        n_avoid += (on & avoiding).sum()
        n_idle += (on & ~avoiding).sum()
    assert n_avoid > 20 and n_idle > 20   # both branches are exercised


def test_a_gate_needs_an_expert_info_with_the_plane():
    env = _gated_env(1)

    class NoInfo(HalfWithInfo):
        def __init__(self, env):
            super().__init__(env, {})

    env._expert = NoInfo(env)
    with pytest.raises(ValueError, match=r"residual_gate = 'idle' reads the expert's info\['plane'\]"):
        env.step(np.zeros((1, env.n_max, 2)), observe=False)


def test_the_default_is_always_and_a_bad_gate_names_the_field_and_the_choices():
    assert RESIDUAL_GATES == ("always", "idle")
    assert random_config().residual_gate == "always"
    with pytest.raises(ValueError, match=r"EnvConfig.residual_gate must be one of \('always', 'idle'\), "
                                         r"got 'avoid'"):
        random_config(action_mode="residual", residual_gate="avoid")
    with pytest.raises(ValueError, match=r"EnvConfig.residual_gate must be 'always' unless action_mode = "
                                         r"'residual' .*action_mode = 'rate'\), got 'idle'"):
        random_config(residual_gate="idle")


def test_a_gated_model_records_its_gate_and_evaluation_envs_take_it(tmp_path):
    """The gate is part of what a model's actions mean: saved in its metadata, set by env_config, checked at reset
    (else validation would fly a gated model ungated)."""
    config = random_config(action_mode="residual", residual_gate="idle")
    env = make_vec_env("random", n_envs=1, seed=0, config=config)
    model = make_ppo(env, {**defaults("ppo"), "n_steps": 8, "batch_size": 8}, seed=0)
    setattr(model, META_ATTR, model_metadata("ppo", config))
    model.save(tmp_path / "model.zip")
    policy = load_policy(tmp_path / "model.zip")
    assert (policy.action_mode, policy.residual_gate) == ("residual", "idle")
    assert policy.env_config(random_config()).residual_gate == "idle"
    ungated = BatchedEnv("random", 1, dataclasses.replace(config, residual_gate="always"), labels=False)
    with pytest.raises(ValueError, match="trained with residual_gate='idle', this env has 'always'"):
        policy.reset(ungated, np.arange(1))
    assert LearnedPolicy(model.policy, action_mode="residual").residual_gate == "always"   # older models
    with pytest.raises(ValueError, match=r"residual_gate must be one of \('always', 'idle'\), got 'never'"):
        LearnedPolicy(model.policy, action_mode="residual", residual_gate="never")


def test_the_runner_shadow_compares_what_a_gated_model_flies():
    """A residual of (-1, -1) everywhere: gated, the avoiding decisions fly the expert (same side on all of
    them, as the shadow must count it); ungated, the same model turns against the expert's side on some."""
    config = random_config(action_mode="residual", residual_gate="idle")
    env = make_vec_env("random", n_envs=1, seed=0, config=config)
    model = make_ppo(env, {**defaults("ppo"), "n_steps": 8, "batch_size": 8}, seed=0)
    zero_actor_mean(model)
    with torch.no_grad():
        model.policy.action_net.bias.fill_(-1.0)
    rng = np.random.default_rng(12)
    base = base_config({})
    scenarios = [sample_encounter(rng, NEAR3, base, name=f"near_{i}") for i in range(2)]
    rows = {gate: run_entries(LearnedPolicy(model.policy, name=gate, action_mode="residual", residual_gate=gate),
                              scenarios, base) for gate in RESIDUAL_GATES}
    assert sum(r["agree_avoid_decisions"] for r in rows["idle"]) > 0
    assert all(r["agree_same_side"] == 1.0 for r in rows["idle"] if r["agree_avoid_decisions"])
    assert any(r["agree_same_side"] < 1.0 for r in rows["always"] if r["agree_avoid_decisions"])
    assert all(r["agree_mae_heading"] > 0 for r in rows["idle"])   # the idle decisions are corrected


def test_model_metadata_choices_default_for_old_models_and_name_a_bad_value():
    assert metadata_action_mode(None) == "rate" and metadata_action_mode({}) == "rate"
    assert metadata_residual_gate(None) == "always" and metadata_residual_gate({"action_mode": "residual"}) == "always"
    assert metadata_residual_gate({"residual_gate": "idle"}) == "idle"
    with pytest.raises(ValueError, match=r"model metadata action_mode must be one of .*'residual'\), got 'x'"):
        metadata_action_mode({"action_mode": "x"})
    with pytest.raises(ValueError, match=r"model metadata residual_gate must be one of \('always', 'idle'\), got 'x'"):
        metadata_residual_gate({"residual_gate": "x"})
