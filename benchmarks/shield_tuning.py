"""Variants of the safety shield (``baselines/shield.py``) on the validation set, for choosing its settings.

Each variant is a :class:`~baselines.shield.ShieldConfig` override; the wrapped policy is any
``--policy`` name. Only the validation set (``benchmarks/validation.py``) is used, never a suite.
Run: ``python benchmarks/shield_tuning.py ppo --variants default uav hold_inf [--n 300] [--step 1]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import math

from baselines.search import SearchConfig
from baselines.shield import ShieldConfig, ShieldPolicy
from benchmarks.validation import fly_and_report, validation_entries
from training.policies import resolve_policy

#: name -> ShieldConfig overrides.
VARIANTS = {
    "default": {},
    "uav": {"scope": "uav"},
    "uav_margin_10": {"scope": "uav", "sep_margin": 0.10, "release_margin": 0.15,
                      "search": SearchConfig(sep_margin=0.10)},
    "hold_inf": {"hold_s": math.inf},
    "hold_9": {"hold_s": 9.0},
    "no_dwell": {"min_override_s": 0.0, "release_margin": 0.05},
}

def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("policy", help="the wrapped policy (a --policy name or model path)")
    parser.add_argument("--variants", nargs="+", default=["default"], choices=sorted(VARIANTS))
    parser.add_argument("--n", type=int, default=300)
    parser.add_argument("--seed", type=int, default=777)
    parser.add_argument("--step", type=int, default=1, help="every step-th validation entry only")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--rows", default=None, help="write every variant's per-entry rows to ROWS_<variant>.json")
    args = parser.parse_args()
    entries = validation_entries(args.n, args.seed)[::args.step]
    for name in args.variants:
        shield = ShieldPolicy(resolve_policy(args.policy), dataclasses.replace(ShieldConfig(), **VARIANTS[name]))
        fly_and_report(f"shield:{args.policy} [{name}]", shield, entries, args.workers,
                       args.rows and f"{args.rows}_{name}.json")


if __name__ == "__main__":
    main()
