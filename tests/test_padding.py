"""A row does not depend on the env's padding (UAV and obstacle slots beyond the entry's own)."""

import json
from pathlib import Path

import numpy as np

from baselines.policy import ExpertPolicy
from training.batch_runs import draw_batch, generator
from training.policies import resolve_policy
from training.runner import run_entries
from uav_formation_env.batch_env import BatchedEnv
from uav_formation_env.config import ScenarioConfig
from uav_formation_env.suites import base_config

DATA = Path(__file__).parent / "data"


def test_the_expert_commands_the_same_whatever_the_obstacle_padding():
    """encounters_v1 montecarlo draw 758 (6 UAVs, 4 obstacles), flown with 4 and with 8 obstacle slots: the
    same actions at every decision. Before the joint heading ignored the slots outside its blocked set, the
    commands parted at decision 237 (the masked slots' tangents were candidate headings)."""
    sc = ScenarioConfig.from_dict(json.loads((DATA / "padding_scenario.json").read_text()))
    config = base_config({"arrival_rule": "formation"})
    envs, policies = [], []
    for k_max in (4, 8):
        env = BatchedEnv(sc, 1, config=config, labels=False, max_uavs=sc.n_uavs, max_obstacles=k_max)
        env.reset(seeds=[None], options={"scenario": sc}, observe=False)
        policy = ExpertPolicy()
        policy.reset(env, np.arange(1))
        envs.append(env)
        policies.append(policy)
    for decision in range(260):
        acts = [np.asarray(p.act(e, None)) for p, e in zip(policies, envs)]
        np.testing.assert_array_equal(acts[0], acts[1], err_msg=f"decision {decision}")
        for env, a in zip(envs, acts):
            env.step(a, observe=False)
        np.testing.assert_array_equal(envs[0].state.uav_pos, envs[1].state.uav_pos)


def test_rows_are_the_same_with_more_padding():
    """30 montecarlo encounters of mixed sizes flown padded to their maxima and to 2 UAV and 3 obstacle slots
    more: the same rows for the expert and for goal; the per-obstacle columns hold the real obstacles."""
    entries, _ = draw_batch(3, 0, 30, generator("encounters_v1", None), 0)
    scenarios = [sc for sc, _ in entries]
    config = base_config(entries[0][1])
    n_max, k_max = max(sc.n_uavs for sc in scenarios), max(sc.n_obstacles for sc in scenarios)
    for name in ("expert", "goal"):
        tight = run_entries(resolve_policy(name), scenarios, config, shadow=False, batch=15)
        loose = run_entries(resolve_policy(name), scenarios, config, n_max + 2, k_max + 3, shadow=False, batch=15)
        assert tight == loose
        assert all(len(r["obstacle_approaches"]) == r["n_obstacles"] == len(r["obstacle_speed_ratios"]) for r in tight)
