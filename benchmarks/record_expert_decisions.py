"""Record the default expert's decisions and positions, for tests/test_compiled_expert.py.

The expert's friendly guard and re-entry test run compiled (issue 14) with their 3-vector norms summed
in x, y, z order, where the NumPy version's einsum summed in a shape-dependent order: the miss
distances can differ in the last bit. The issue's bar is the same decisions and positions within
1e-6 m. This script flies, with the code on its PYTHONPATH (run it at a commit with the NumPy rules,
e.g. 4afa439, to make the reference),

* ``encounters``: 40 entries of ``encounters_v1`` (200-239) in one BatchedEnv, 150 decisions, positions
  every 10 decisions;
* every ``paper_*`` scenario (B = 1), the whole flight (10,000 decisions), positions every 100;

and keeps at every decision the expert's discrete choices (:data:`DECISIONS` of ``expert.info``), and
the UAV positions every ``pos_every`` decisions and at the end.

Run: ``python benchmarks/record_expert_decisions.py tests/data/expert_decisions.npz`` (about 10 minutes).
"""

from __future__ import annotations

import argparse

import numpy as np

from baselines import CollisionConeExpert
from uav_formation_env.batch_env import BatchedEnv
from uav_formation_env.scenarios import make_scenario, scenario_names
from uav_formation_env.suites import base_config, load_suite

#: expert.info keys that are decisions (ints and bools), compared exactly.
DECISIONS = ("plane", "side_h", "side_v", "turn_dir", "episode", "avoiding", "group", "lead", "main", "split",
             "friendly_active", "first_done", "friendly_guard", "reachable_escape", "split_flip")
ENTRIES = slice(200, 240)
ENCOUNTER_DECISIONS = 150
PAPER = tuple(n for n in scenario_names() if n.startswith("paper"))


def encounter_env() -> BatchedEnv:
    """The 40 encounters, one row each, reset."""
    entries = load_suite("encounters_v1")[ENTRIES]
    env = BatchedEnv(entries[0][0], len(entries), config=base_config(), labels=False,
                     max_uavs=max(sc.n_uavs for sc, _ in entries),
                     max_obstacles=max(sc.n_obstacles for sc, _ in entries))
    env.reset(options={"scenario": entries[0][0]}, observe=False)
    for b in range(1, len(entries)):
        env.reset(rows=[b], options={"scenario": entries[b][0]}, observe=False)
    return env


def paper_env(name: str) -> BatchedEnv:
    env = BatchedEnv(name, 1, make_scenario(name), labels=False)
    env.reset(observe=False)
    return env


def fly(env: BatchedEnv, decisions: int | None, pos_every: int) -> dict[str, np.ndarray]:
    """The default expert over ``decisions`` decisions (None: until no UAV is active): {key: stacked array};
    ``uav_pos`` after every ``pos_every``-th decision, and at the end."""
    expert = CollisionConeExpert(env.config)
    expert.reset(env.world_state)
    rec: dict[str, list] = {}
    k = 0
    while env.active.any() and (decisions is None or k < decisions):
        actions = env.expert_actions(expert)
        for key in DECISIONS:
            rec.setdefault(key, []).append(np.array(expert.info[key]).astype(np.int8))
        env.step(actions, observe=False)
        k += 1
        if k % pos_every == 0:
            rec.setdefault("uav_pos", []).append(env.state.uav_pos.copy())
    rec.setdefault("uav_pos", []).append(env.state.uav_pos.copy())   # the end
    return {key: np.stack(v) for key, v in rec.items()}


#: name -> (env factory, decisions (None: the whole flight), pos_every) of every recorded run
RUNS = {"encounters": (encounter_env, ENCOUNTER_DECISIONS, 10)} | {
    name: (lambda n=name: paper_env(n), None, 100) for name in PAPER}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("file")
    args = ap.parse_args()
    arrays = {}
    for name, (make, decisions, pos_every) in RUNS.items():
        arrays |= {f"{name}/{key}": v for key, v in fly(make(), decisions, pos_every).items()}
        print(name, arrays[f"{name}/plane"].shape[0], "decisions")
    np.savez_compressed(args.file, **arrays)
    print(f"wrote {len(arrays)} arrays to {args.file}")


if __name__ == "__main__":
    main()
