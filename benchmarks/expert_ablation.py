"""Ablation of the expert's resolutions of spec 9.2 on the validation set (docs/expert.md).

Runs the default expert, the spec-section-5 preset (``ExpertConfig.paper()``) and the default with
each resolution flag set back to the spec's behaviour in turn, and prints success and the
separation-loss rates (all entries and ``label=feasible``; obstacle and friendly losses).
Settings are chosen on this set only, never on the test suites (``encounters_v0`` / ``v1``).
Run: ``python benchmarks/expert_ablation.py [--n 300] [--seed 777] [--workers 2] [--only NAME ...]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

from baselines.expert import ExpertConfig
from baselines.policy import ExpertPolicy
from benchmarks.validation import loss_summary, validation_entries
from training.runner import run_suite_entries

PAPER = ExpertConfig.paper()
#: name: config; "no_X" is the default with resolution X at the spec's behaviour; "leader_kept" the
#: default with the kept leader (the default keeps spec 5.10's leader, see docs/expert.md).
CONFIGS = {"default": ExpertConfig(), "paper": PAPER,
           **{f"no_{f}": dataclasses.replace(ExpertConfig(), **{f: getattr(PAPER, f)})
              for f in ("completion", "escape", "side_latch", "empty_v_guard", "friendly_guard", "eq44_leader_free",
                        "reachable_escape", "side_relatch", "guard_commanded", "leader_hysteresis", "ordered_split")},
           "leader_kept": dataclasses.replace(ExpertConfig(), leader="kept")}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=300)
    parser.add_argument("--seed", type=int, default=777)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--only", nargs="+", choices=list(CONFIGS), help="run only these configs")
    args = parser.parse_args()
    entries = validation_entries(args.n, args.seed)
    print("| config | success | loss | obstacle | friendly | feasible loss | feasible obstacle | "
          "feasible friendly | s |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for name in args.only or CONFIGS:
        t0 = time.perf_counter()
        s = loss_summary(run_suite_entries(ExpertPolicy(CONFIGS[name]), entries, workers=args.workers))
        print(f"| {name} | {s['success']:.3f} | {s['loss']:.3f} | {s['loss_obstacle']:.3f} "
              f"| {s['loss_friendly']:.3f} | "
              f"{s['feasible_loss']:.3f} | {s['feasible_loss_obstacle']:.3f} | {s['feasible_loss_friendly']:.3f} | "
              f"{time.perf_counter() - t0:.0f} |", flush=True)
    print(f"n = {s['n']} entries, {s['n_feasible']} feasible (seed {args.seed})")


if __name__ == "__main__":
    main()
