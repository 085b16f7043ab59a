"""The ceiling of a discrete action head: a scripted policy flown with its actions rounded to the levels.

A discrete clone (``EnvConfig.action_bins = n``) can at best fly its teacher's actions rounded to the
nearest of n levels per channel. This flies a policy (default ``search``) in an action mode with every
action replaced by its nearest level's (``uav_formation_env.actions.nearest_levels``, then
``level_actions``), over every ``--every``-th entry of the validation set (``benchmarks/validation.py``,
v1 rules), beside the same policy unrounded (``--bins 0``).
Run: ``python benchmarks/discrete_ceiling.py [--policy search] [--mode setpoint] [--bins 0 21 11] [--every 3]``.
"""

from __future__ import annotations

import argparse

from benchmarks.validation import fly_and_report, validation_entries
from training.policies import needs_obs, resolve_policy
from uav_formation_env.actions import level_actions, nearest_levels
from uav_formation_env.config import ACTION_BINS_RANGE, ACTION_MODES


class RoundedPolicy:
    """``policy`` acting in ``mode``, its actions rounded to the nearest of ``bins`` levels (0: unrounded).

    Raises:
        ValueError: a mode not in ACTION_MODES, bins not 0 nor odd in ACTION_BINS_RANGE.
    """

    def __init__(self, policy, mode: str, bins: int):
        lo, hi = ACTION_BINS_RANGE
        if mode not in ACTION_MODES:
            raise ValueError(f"mode must be one of {ACTION_MODES}, got {mode!r}")
        if not (isinstance(bins, int) and (bins == 0 or (lo <= bins <= hi and bins % 2))):
            raise ValueError(f"bins must be 0 or an odd integer in [{lo}, {hi}], got {bins!r}")
        self.policy, self.mode, self.bins = policy, mode, bins
        self.name = f"{getattr(policy, 'name', 'policy')}@{bins or 'continuous'}"
        self.needs_obs = needs_obs(policy)  # the harness observes only for policies that read obs

    def env_config(self, config):
        return config.replace(action_mode=self.mode)

    def reset(self, env, rows) -> None:
        self.policy.reset(env, rows)

    def act(self, env, obs):
        """(B, N, 2) actions: the policy's, rounded to levels' (with ``bins``)."""
        a = self.policy.act(env, obs)
        return level_actions(nearest_levels(a, self.bins), self.bins) if self.bins else a


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default="search")
    parser.add_argument("--mode", default="setpoint", choices=ACTION_MODES)
    parser.add_argument("--bins", type=int, nargs="+", default=[0, 21])
    parser.add_argument("--every", type=int, default=3, help="fly every k-th of the 300 validation entries")
    parser.add_argument("--workers", type=int, default=1)
    args = parser.parse_args()
    entries = validation_entries(300, 777)[::args.every]
    for bins in args.bins:
        fly_and_report(f"{args.policy} {args.mode} bins={bins} ({len(entries)} entries)",
                       RoundedPolicy(resolve_policy(args.policy), args.mode, bins), entries, args.workers)


if __name__ == "__main__":
    main()
