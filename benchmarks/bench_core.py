"""Throughput of the batched core: UAV-steps per second (N = 3 UAVs, K = 4 obstacles).

(a) the dynamics step alone, (b) the expert's decision plus the step; B = 1, 64, 1024, 4096.
Medians of repeated timed runs after a warm-up. Run: ``python benchmarks/bench_core.py``.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from baselines.expert import CollisionConeExpert
from uav_formation_env import FormationSim, initial_state, make_scenario


def make_batch(b, n=3, k=4, seed=0, delay_s=0.0):
    """B copies of the IV-B formation with K obstacles drawn around its path (a busy encounter)."""
    rng = np.random.default_rng(seed)
    cfg = make_scenario("paper_iv_b", delay_s=delay_s)
    slots = np.asarray(cfg.scenario.slots)[:n]
    obs_pos = np.stack([rng.uniform(6000, 16000, (b, k)), rng.uniform(-6000, 6000, (b, k)),
                        np.zeros((b, k))], -1)
    heading = rng.uniform(-np.pi, np.pi, (b, k))
    speed = rng.uniform(0, 56, (b, k))
    obs_vel = np.stack([speed * np.cos(heading), speed * np.sin(heading), np.zeros((b, k))], -1)
    state = initial_state(np.repeat(slots[None], b, 0), np.zeros((b, n)), np.zeros((b, n)),
                          np.full((b, n), 56.0), obs_pos, obs_vel, np.ones((b, k), bool),
                          np.repeat(np.array([[30000.0, 0, 0]]), b, 0), np.repeat(slots[None], b, 0),
                          delay_steps=cfg.delay_steps)
    return cfg, state


def bench(b, steps, repeats, with_expert, delay_s=0.0):
    cfg, state = make_batch(b, delay_s=delay_s)
    sim = FormationSim(cfg)
    expert = CollisionConeExpert(cfg)
    expert.reset(state)
    # Advance to where obstacles are detected, so the expert does its full work.
    u = np.zeros((b, 3, 2))
    for _ in range(1200):
        state = sim.step(state, u).state
    times = []
    for _ in range(repeats + 1):
        s = state
        t0 = time.perf_counter()
        for _ in range(steps):
            cmd = expert.act(s.delayed()) if with_expert else u
            s = sim.step(s, cmd).state
        times.append(time.perf_counter() - t0)
    return b * 3 * steps / statistics.median(times[1:])


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, nargs="*", default=[1, 64, 1024, 4096])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    print(f"{'B':>6} {'(a) step':>14} {'(b) expert+step':>16} {'(a) 3 s delay':>14} {'(b) 3 s delay':>14}"
          "   [UAV-steps/s]")
    for b in args.batch:
        steps = max(20, 20000 // b)
        row = [bench(b, steps, args.repeats, with_expert=False),
               bench(b, max(10, steps // 4), args.repeats, with_expert=True),
               bench(b, steps, args.repeats, with_expert=False, delay_s=3.0),
               bench(b, max(10, steps // 4), args.repeats, with_expert=True, delay_s=3.0)]
        print(f"{b:>6} {row[0]:>14,.0f} {row[1]:>16,.0f} {row[2]:>14,.0f} {row[3]:>14,.0f}")
    print("targets on 2 cores: (a) >= 3,000,000 at B = 4096; (b) >= 300,000 at B = 1024")


if __name__ == "__main__":
    main()
