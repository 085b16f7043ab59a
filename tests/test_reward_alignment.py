"""Reward alignment (benchmarks/reward_alignment.py): the harness's returns are the env's, and on a small
fixed set of encounters_v1 the safer, more successful policy earns more: search > expert > goal."""

import dataclasses
import importlib.util
from pathlib import Path

import numpy as np
import pytest

from training.policies import resolve_policy
from uav_formation_env.batch_env import BatchedEnv
from uav_formation_env.config import RewardConfig
from uav_formation_env.rewards import TERMS
from uav_formation_env.suites import base_config, load_suite

_PATH = Path(__file__).parents[1] / "benchmarks" / "reward_alignment.py"
_SPEC = importlib.util.spec_from_file_location("reward_alignment", _PATH)
ra = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(ra)

#: The fixed set of the order test: 12 encounters_v1 entries spread over the suite (every 84th).
ORDER_SET = tuple(range(0, 1000, 84))


@pytest.fixture(scope="module")
def order_set():
    entries = load_suite("encounters_v1")
    return [entries[i] for i in ORDER_SET]


def test_harness_returns_are_the_envs_own_episode_returns():
    entries = load_suite("encounters_v1")[:6]
    res = ra.fly_returns(resolve_policy("goal"), entries, gamma=1.0)
    # the same flights, summed by the env itself (BatchedEnv.episode_stats) at the episode ends
    scenarios = [sc for sc, _ in entries]
    env = BatchedEnv(scenarios[0], 6, config=base_config(entries[0][1]), labels=False,
                     max_uavs=max(sc.n_uavs for sc in scenarios), max_obstacles=max(sc.n_obstacles for sc in scenarios))
    env.reset(options={"scenario": scenarios[0]}, observe=False)
    for b in range(1, 6):
        env.reset(rows=[b], options={"scenario": scenarios[b]}, observe=False)
    policy = resolve_policy("goal")
    policy.reset(env, np.arange(6))
    own = [None] * 6
    while env.active.any():
        _, _, _, _, info = env.step(policy.act(env, None), observe=False)
        for b in info["ended"]:
            own[b] = env.episode_stats(b)[0][:scenarios[b].n_uavs].mean()
    np.testing.assert_allclose(res["return"], own, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(res["discounted"], res["return"], rtol=1e-12)  # gamma = 1
    np.testing.assert_allclose(res["terms"].sum(0), res["return"], rtol=1e-12)
    assert res["terms"].shape == (len(TERMS), 6) and res["loss"].dtype == bool


def test_discounting_and_reweighting():
    entries = load_suite("encounters_v1")[:4]
    res = ra.fly_returns(resolve_policy("goal"), entries, gamma=0.9)
    assert np.all(np.abs(res["discounted"]) <= np.abs(res["terms"]).sum(0) + 1e-9)
    old = RewardConfig()
    np.testing.assert_allclose(ra.reweighted(res, old, old), res["return"], rtol=1e-12)
    new = dataclasses.replace(old, collision=3 * old.collision)
    c = TERMS.index("collision")
    np.testing.assert_allclose(ra.reweighted(res, old, new), res["return"] + 2 * res["terms"][c], rtol=1e-12)
    with pytest.raises(ValueError, match="expert_agreement"):
        ra.reweighted(res, old, dataclasses.replace(old, expert_agreement=1.0))
    with pytest.raises(ValueError, match="overrides"):
        ra.fly_returns(resolve_policy("goal"), [entries[0], (entries[1][0], {"arrival_rule": "own_goal"})])


def test_ranking_names_the_discordant_pairs():
    rows = [{"policy": "a", "loss": 0.1, "success": 0.8, "return": 5.0},
            {"policy": "b", "loss": 0.1, "success": 0.6, "return": 7.0},
            {"policy": "c", "loss": 0.5, "success": 0.9, "return": 1.0}]
    rank = ra.ranking(rows)
    assert rank["by_outcome"] == ["a", "b", "c"] and rank["by_return"] == ["b", "a", "c"]
    assert rank["discordant"] == [("a", "b")]


@pytest.mark.slow
def test_order_search_over_expert_over_goal(order_set):
    rows = {name: ra.summary(name, ra.fly_returns(resolve_policy(name), order_set)) for name in ("search", "expert",
                                                                                                  "goal")}
    # the outcomes this set is chosen for: each policy safer (or as safe and more successful) than the next
    outcome = lambda r: (r["loss"], -r["success"])
    assert outcome(rows["search"]) <= outcome(rows["expert"]) < outcome(rows["goal"])
    for key in ("return", "discounted"):
        assert rows["search"][key] > rows["expert"][key] > rows["goal"][key], {n: r[key] for n, r in rows.items()}
