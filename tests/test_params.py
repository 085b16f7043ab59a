"""Training parameters (training/params.py): defaults valid, every field documented, bad values named."""

import dataclasses

import pytest

from training.params import ALGOS, defaults, describe, params_class, params_for


@pytest.mark.parametrize("algo", [a for a in ALGOS if a != "bc-ppo"])
def test_defaults_are_valid_and_documented(algo):
    p = params_for(algo, **defaults(algo))
    assert dataclasses.asdict(p) == defaults(algo)
    assert all(describe(algo).values())


def test_bc_ppo_needs_its_init_model():
    with pytest.raises(ValueError, match=r"init must be the path of a BC or DAgger model .* got None"):
        params_for("bc-ppo", **defaults("bc-ppo"))
    assert params_for("bc-ppo", **{**defaults("bc-ppo"), "init": "runs/x/model.zip"}).learning_rate == 1e-4
    assert "net_arch" not in defaults("bc-ppo")  # the network is the --init model's


@pytest.mark.parametrize("algo, key, value, says", [
    ("ppo", "batch_size", 1, "batch_size must be an integer >= 2, got 1"),
    ("bc", "batch_size", 0, "batch_size must be an integer >= 1, got 0"),
    ("ppo", "gamma", 1.5, "gamma must be a number in [0.0, 1.0], got 1.5"),
    ("ppo", "learning_rate", 0.0, "learning_rate must be a number in (0.0, 1.0], got 0.0"),
    ("ppo", "target_kl", -1.0, "target_kl must be a number in (0.0, 10.0] or null, got -1.0"),
    ("ppo", "keep_best", 1, "keep_best must be true or false, got 1"),
    ("ppo", "net_arch", [64, 0], "net_arch must be a list of layer widths >= 1"),
    ("ppo", "eval_every", 6, "eval_every must be 0 or a multiple of checkpoint_every = 4, got 6"),
    ("bc", "loss", "huber", "loss must be one of 'mse', 'l1', 'ce', got 'huber'"),
    ("bc", "teacher", 3, "teacher must be a policy name, e.g. expert, got 3"),
    ("bc", "drop_own_rates", True, "drop_own_rates must be false when normalize is false"),
    ("dagger", "beta0", float("nan"), "beta0 must be a number in [0.0, 1.0], got nan"),
    ("dagger", "seed", True, "seed must be an integer >= 0, got True"),
])
def test_a_bad_value_names_the_field_and_its_range(algo, key, value, says):
    values = {**defaults(algo), key: value}
    if key == "drop_own_rates":
        values["normalize"] = False
    with pytest.raises(ValueError, match=says.replace("(", r"\(").replace(")", r"\)").replace("[", r"\[")
                       .replace("]", r"\]")):
        params_for(algo, **values)


def test_unknown_algorithm():
    with pytest.raises(ValueError, match="unknown algorithm 'sac'"):
        params_class("sac")
