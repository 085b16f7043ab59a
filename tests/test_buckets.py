"""Shape buckets (training.runner._tasks): an entry flies in arrays padded to its bucket, not to the whole
group's maxima, and its row does not depend on that padding."""

import json
from pathlib import Path

import numpy as np

import training.runner as runner
from baselines.policy import ExpertPolicy
from training.batch_runs import draw_batch, generator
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


def test_bucketed_rows_equal_the_rows_of_one_padding(monkeypatch):
    """60 montecarlo encounters of mixed sizes: bucketed into several paddings, the same rows as flown in
    one padding (the group's maxima), for the expert and for goal; per-obstacle columns hold the real ones."""
    entries, _ = draw_batch(3, 0, 60, generator("encounters_v1", None), 0)
    tasks = runner._tasks("expert", entries, 2, rows=20)
    assert len({(t[4], t[5]) for t in tasks}) >= 3                      # several paddings
    assert sorted(i for t in tasks for i in t[1]) == list(range(60))      # every entry once
    for t in tasks:
        assert all(sc.n_uavs <= t[4] and sc.n_obstacles <= t[5] for sc in t[2])
    for policy in ("expert", "goal"):
        bucketed = runner.run_suite_entries(policy, entries, 1, rows=20)
        with monkeypatch.context() as m:
            m.setattr(runner, "_ceiling", lambda n, top: top)
            assert len({(t[4], t[5]) for t in runner._tasks(policy, entries, 2, rows=20)}) == 1
            one = runner.run_suite_entries(policy, entries, 1, rows=20)
        assert bucketed == one
        assert all(len(r["obstacle_approaches"]) == r["n_obstacles"] for r in one)


def test_a_perturbed_group_keeps_one_padding():
    """Per-slot draws (turn rates, noise) are part of a perturbed env's stream: no buckets there."""
    entries, _ = draw_batch(3, 0, 40, generator("encounters_v1", None), 0)
    over = {**entries[0][1], "turn_rate": 0.01}
    tasks = runner._tasks("expert", [(sc, over) for sc, _ in entries], 2, rows=10)
    assert len({(t[4], t[5]) for t in tasks}) == 1
