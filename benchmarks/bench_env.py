"""Throughput of the environment adapters beside MPE2 and VMAS, medians of repeated timed runs.

* ParallelEnv steps/s (N = 3 UAVs, K = 4 obstacles, random actions sampled from the action
  spaces) beside ``mpe2.simple_spread_v3`` (N = 3, continuous actions) stepped the same way.
* VecEnv agent-steps/s (rows x steps / s) for B = 64, 1024, 4096 beside VMAS ``navigation``
  (3 agents) on the CPU at the same B.

One step is one decision. With ``decision_interval = 1`` it is one physics step (dt = 0.05 s), as
one step is one integration in MPE2 and VMAS; the ``di = 10`` rows (0.5 s decisions, the random
encounter default) are given too. MPE2 and VMAS are benchmark-only extras:
``pip install -e ".[bench]"``. Run: ``python benchmarks/bench_env.py``.
"""

from __future__ import annotations

import argparse
import statistics
import time
import warnings

import numpy as np

import uav_formation_env as ufe
from uav_formation_env.config import EncounterConfig

ENC = EncounterConfig(n_uavs=(3, 3), n_obstacles=(4, 4))


def _median_rate(fn, units, repeats, seconds):
    """Median of ``units / elapsed`` over repeats of fn(), each about ``seconds`` long."""
    rates = []
    for _ in range(repeats):
        t0, done = time.perf_counter(), 0
        while time.perf_counter() - t0 < seconds:
            fn()
            done += units
        rates.append(done / (time.perf_counter() - t0))
    return statistics.median(rates)


def _parallel_rate(env, repeats, seconds):
    """Median steps/s of a PettingZoo ParallelEnv under random actions (reset when it ends)."""
    env.reset(seed=0)

    def step():
        if not env.agents:
            env.reset()
        env.step({a: env.action_space(a).sample() for a in env.agents})

    return _median_rate(step, 1, repeats, seconds)


def ours_parallel(di, repeats, seconds):
    return _parallel_rate(ufe.parallel_env("random", config=ufe.make_scenario("paper_iv_b", decision_interval=di),
                                           encounter=ENC, labels=False), repeats, seconds)


def mpe2_parallel(repeats, seconds):
    from mpe2 import simple_spread_v3

    return _parallel_rate(simple_spread_v3.parallel_env(N=3, max_cycles=25, continuous_actions=True), repeats, seconds)


def ours_vec(b, di, repeats, seconds):
    from training import make_vec_env

    env = make_vec_env("random", n_envs=b, seed=0, config=ufe.make_scenario("paper_iv_b", decision_interval=di),
                       encounter=ENC, labels=False)
    env.reset()
    rng = np.random.default_rng(0)
    acts = rng.uniform(-1, 1, (env.num_envs, 2)).astype(np.float32)
    return _median_rate(lambda: env.step(acts), env.num_envs, repeats, seconds)


def vmas_vec(b, repeats, seconds):
    import torch
    import vmas

    torch.set_num_threads(2)
    env = vmas.make_env("navigation", num_envs=b, device="cpu", continuous_actions=True, n_agents=3, seed=0)
    env.reset()
    acts = [torch.rand(b, 2) * 2 - 1 for _ in range(3)]
    return _median_rate(lambda: env.step(acts), b * 3, repeats, seconds)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seconds", type=float, default=2.0)
    parser.add_argument("--batch", type=int, nargs="*", default=[64, 1024, 4096])
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    r, s = args.repeats, args.seconds
    mpe = mpe2_parallel(r, s)
    ours1, ours10 = ours_parallel(1, r, s), ours_parallel(10, r, s)
    print("ParallelEnv, B = 1, N = 3 [steps/s]")
    print(f"  mpe2 simple_spread_v3      {mpe:>12,.0f}")
    print(f"  uav_formation_v0 (di = 1)  {ours1:>12,.0f}   ratio {ours1 / mpe:.2f} (target >= 1.5)")
    print(f"  uav_formation_v0 (di = 10) {ours10:>12,.0f}   ratio {ours10 / mpe:.2f}")
    print("VecEnv, N = 3 agents per env [agent-steps/s]")
    print(f"  {'B':>6} {'VMAS navigation':>16} {'ours di = 1':>14} {'ratio':>6} {'ours di = 10':>14}")
    for b in args.batch:
        v = vmas_vec(b, r, s)
        o1, o10 = ours_vec(b, 1, r, s), ours_vec(b, 10, r, s)
        print(f"  {b:>6} {v:>16,.0f} {o1:>14,.0f} {o1 / v:>6.2f} {o10:>14,.0f}")
    print("target: ours >= 1.5 x VMAS at B = 1024")


if __name__ == "__main__":
    main()
