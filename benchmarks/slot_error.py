"""Slot errors of the expert's followers at the decision their leader arrives: the numbers behind
``EpisodeConfig.slot_tolerance`` (docs/benchmark_v1.md).

Runs under the v0 rules (own-goal arrival), so the formation rule does not decide who stops.
Run: ``python benchmarks/slot_error.py [--suite encounters_v0] [--n 300]``.
"""

from __future__ import annotations

import argparse

import numpy as np

from baselines.policy import ExpertPolicy
from uav_formation_env import suites as S
from uav_formation_env.batch_env import BatchedEnv
from uav_formation_env.formation import slot_positions


def slot_errors(suite: str, n: int) -> tuple[np.ndarray, np.ndarray, int]:
    """(errors [m], errors / slot spacing, leaders arrived without a loss) over the first n formation entries."""
    entries = [(sc, o) for sc, o in S.load_suite(suite) if sc.n_uavs >= 2][:n]
    scs = [sc for sc, _ in entries]
    env = BatchedEnv(scs[0], len(scs), S.base_config({**entries[0][1], "arrival_rule": "own_goal"}), labels=False,
                     max_uavs=max(s.n_uavs for s in scs), max_obstacles=max(s.n_obstacles for s in scs))
    env.reset(options={"scenario": scs[0]}, observe=False)
    for b in range(1, len(scs)):  # reset time, one row each
        env.reset(rows=[b], options={"scenario": scs[b]}, observe=False)
    policy = ExpertPolicy()
    policy.reset(env, np.arange(len(scs)))
    seen, errs, rel, leaders = np.zeros(len(scs), bool), [], [], 0
    while env.active.any():
        _, _, _, _, info = env.step(policy.act(env, None), observe=False)
        st, acc = env.state, env._acc
        for b in np.flatnonzero(info["arrived"][:, 0] & ~seen):  # the leader (row 0) arrived in this decision
            seen[b] = True
            if acc.rules.lost_obs[b].any() or acc.rules.lost_fr[b].any():
                continue
            k = scs[b].n_uavs
            slots = slot_positions(st.uav_pos[b, 0], st.uav_psi[b, 0], st.slots[b, :k] - st.slots[b, 0])
            e = np.linalg.norm(st.uav_pos[b, 1:k] - slots[1:], axis=-1)
            errs += e.tolist()
            rel += (e / acc.decision.scale[b, 0]).tolist()
            leaders += 1
    return np.array(errs), np.array(rel), leaders


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", default="encounters_v0")
    parser.add_argument("--n", type=int, default=300)
    args = parser.parse_args()
    errs, rel, leaders = slot_errors(args.suite, args.n)
    print(f"{args.suite}: {leaders} leaders arrived without a loss, {errs.size} followers")
    for q in (50, 90, 95, 99):
        print(f"  p{q}: {np.percentile(errs, q):7.1f} m  {np.percentile(rel, q):.3f} x spacing")
    print(f"  within 500 m: {np.mean(errs < 500):.3f}, within 0.25 x spacing: {np.mean(rel < 0.25):.3f}")


if __name__ == "__main__":
    main()
