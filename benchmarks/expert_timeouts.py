"""Where the expert's time-outs come from on the validation set: what the formation leader (UAV 0) does.

Flies the expert on the validation entries (``benchmarks/validation.py``, v1 rules) in one batch and
records, at every decision, which UAVs the expert is avoiding with (``batch_env.expert_avoiding``: a plane
latched, an Eq. 44 copy, the friendly guard or the reachable escape), the leader's distance to its goal
and its heading off the bearing to the goal. Prints, per end reason, the leader's share of decisions
avoiding, its progress (1 - final / initial distance to the goal), the share of decisions it moved away
from the goal, and its heading error to the goal while avoiding (docs/learning.md, section 9).
Run: ``python benchmarks/expert_timeouts.py [--n 300] [--seed 777]``.
"""

from __future__ import annotations

import argparse
import collections

import numpy as np
from validation import validation_entries

from baselines import make_policy
from uav_formation_env.batch_env import BatchedEnv, expert_avoiding
from uav_formation_env.dynamics import wrap_angle
from uav_formation_env.suites import base_config


def fly(entries) -> tuple[list[dict], dict[str, np.ndarray]]:
    """The expert over ``entries`` in one BatchedEnv: episode metrics and (T, B) logs of the leader."""
    scs = [sc for sc, _ in entries]
    env = BatchedEnv(scs[0], len(scs), config=base_config(entries[0][1]), labels=False,
                     max_uavs=max(s.n_uavs for s in scs), max_obstacles=max(s.n_obstacles for s in scs))
    env.reset(options={"scenario": scs[0]}, observe=False)
    for b in range(1, len(scs)):
        env.reset(rows=[b], options={"scenario": scs[b]}, observe=False)
    policy = make_policy("expert")
    policy.reset(env, np.arange(len(scs)))
    log, metrics = collections.defaultdict(list), [None] * len(scs)
    while env.active.any():
        actions = policy.act(env, None)
        ws, on = env.world_state, env.active[:, 0]
        to_goal = ws.uav_goal[:, 0] - ws.uav_pos[:, 0]
        log["on"].append(on)
        log["avoiding"].append(expert_avoiding(policy.expert.info)[:, 0] & on)
        log["d_goal"].append(np.linalg.norm(to_goal, axis=-1))
        log["heading_err"].append(np.abs(wrap_angle(ws.uav_psi[:, 0] - np.arctan2(to_goal[:, 1], to_goal[:, 0]))))
        _, _, _, _, info = env.step(actions, observe=False)
        for b in info["ended"]:
            metrics[b] = info["episode_metrics"][b]
    return metrics, {k: np.array(v) for k, v in log.items()}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=300)
    parser.add_argument("--seed", type=int, default=777)
    args = parser.parse_args()
    entries = validation_entries(args.n, args.seed)
    metrics, log = fly(entries)
    on, avoiding, d_goal, err = log["on"], log["avoiding"], log["d_goal"], log["heading_err"]
    by_end = collections.defaultdict(list)
    for b, m in enumerate(metrics):
        t = np.nonzero(on[:, b])[0]
        d = d_goal[t, b]
        by_end[m["end_reason"]].append({
            "avoiding": avoiding[t, b].mean(), "progress": 1.0 - d[-1] / d[0], "away": (np.diff(d) > 0).mean(),
            "err_avoiding": np.degrees(np.median(err[t, b][avoiding[t, b]])) if avoiding[t, b].any() else np.nan,
            "farther": d[-1] > d[0], "avoiding_at_end": avoiding[t[-1], b], "near_goal_at_end": d[-1] < 600.0,
            "single": entries[b][0].n_uavs == 1})
    print("| end reason | n | leader avoiding (share of decisions) | progress (median) | decisions moving away "
          "| heading off the goal while avoiding (median) | ended farther than it started | avoiding at the end "
          "| leader within 600 m of its goal at the end | single UAVs |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for end, recs in sorted(by_end.items()):
        col = {k: np.array([r[k] for r in recs], float) for k in recs[0]}
        print(f"| {end} | {len(recs)} | {col['avoiding'].mean():.3f} | {np.median(col['progress']):.3f} | "
              f"{col['away'].mean():.3f} | {np.nanmedian(col['err_avoiding']):.0f} deg | {int(col['farther'].sum())} | "
              f"{int(col['avoiding_at_end'].sum())} | {int(col['near_goal_at_end'].sum())} | "
              f"{int(col['single'].sum())} |")

if __name__ == "__main__":
    main()
