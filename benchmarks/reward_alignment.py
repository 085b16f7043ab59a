"""Reward alignment: does a safer, more successful policy earn more under the default RewardConfig?

Flies each policy over the validation set (``benchmarks/validation.py``, v1 rules) in ONE BatchedEnv
per policy and records every UAV's reward and named reward terms at every decision. Per episode:
the undiscounted return per UAV and the return discounted at the PPO gamma from the first decision
(both the mean over the episode's UAVs), and each term's undiscounted sum (same mean). The table
gives success and loss rates beside the mean returns (bootstrap 95 % intervals over episodes) and
the mean of each term, so one sees which term lets a worse policy earn more; the ranking check
compares the order by mean return with the order by (loss rate, then success rate).

The terms are linear in their weights, so :func:`reweighted` gives the returns of the same flights
under other weights of the existing terms (the flights of a scripted policy do not depend on them).
Run: ``python benchmarks/reward_alignment.py [expert search goal apf orca bc_dagger ppo] [--n 300]
[--seed 777] [--json out.json]``; ``--load a.json b.json [--weights collision=1000]`` tabulates saved
flights (under other weights of the same terms).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np

from training.metrics import bootstrap_mean_ci
from training.params import PPOParams
from training.policies import needs_obs, resolve_policy
from training.runner import _single_thread_torch
from uav_formation_env.batch_env import BatchedEnv
from uav_formation_env.config import RewardConfig
from uav_formation_env.rewards import TERMS
from uav_formation_env.suites import base_config

#: The PPO discount.
GAMMA = PPOParams().gamma
#: The policies of the table, in report order (orca only where its extra is installed).
POLICIES = ("expert", "search", "goal", "apf", "orca", "bc_dagger", "ppo")


def fly_returns(policy, entries: list, gamma: float = GAMMA) -> dict:
    """Fly one episode per entry in one BatchedEnv and return the per-episode reward figures.

    Args:
        policy: an object of the policy protocol (reset here).
        entries: (ScenarioConfig, overrides) pairs, all with the same overrides.
        gamma: the discount per decision.

    Returns:
        Arrays over the E episodes: ``return`` and ``discounted`` (E,), the mean over the episode's
        UAVs of the undiscounted / discounted return; ``terms`` (len(TERMS), E) and
        ``terms_discounted`` (the same discounted), each term's per-UAV sum averaged over the UAVs;
        ``success``, ``loss``, ``loss_obstacle``, ``loss_friendly`` (E,) bool; ``decisions`` (E,).
    """
    if not entries:
        raise ValueError("entries must not be empty")
    overrides = [json.dumps(o, sort_keys=True) for _, o in entries]
    if len(set(overrides)) != 1:
        raise ValueError(f"entries must share one set of overrides, got {sorted(set(overrides))}")
    scenarios = [sc for sc, _ in entries]
    config = base_config(entries[0][1])
    if hasattr(policy, "env_config"):
        config = policy.env_config(config)
    b_total = len(scenarios)
    env = BatchedEnv(scenarios[0], b_total, config=config, labels=False,
                     max_uavs=max(sc.n_uavs for sc in scenarios), max_obstacles=max(sc.n_obstacles for sc in scenarios))
    env.reset(options={"scenario": scenarios[0]}, observe=False)
    for b in range(1, b_total):  # reset time, one row each
        env.reset(rows=[b], options={"scenario": scenarios[b]}, observe=False)
    policy.reset(env, np.arange(b_total))
    use_obs = needs_obs(policy)
    obs = env.observe() if use_obs else None
    n = env.active.shape[1]
    real = np.arange(n)[None, :] < np.array([sc.n_uavs for sc in scenarios])[:, None]
    sums, disc = np.zeros((len(TERMS), b_total, n)), np.zeros((len(TERMS), b_total, n))
    decisions = np.zeros(b_total, int)
    metrics: list[dict | None] = [None] * b_total
    k = 0
    while env.active.any():
        decisions += env.active.any(-1)
        actions = np.asarray(policy.act(env, obs), dtype=float)
        obs, _, _, _, info = env.step(actions, observe=use_obs)
        terms = np.stack([info["reward_terms"][t] for t in TERMS])  # zero for UAVs not in the episode
        sums += terms
        disc += gamma ** k * terms
        k += 1
        for b in info["ended"]:
            metrics[b] = info["episode_metrics"][b]
    if any(m is None for m in metrics):
        raise RuntimeError("an episode never ran (no active UAV after reset)")
    per_uav = lambda x: np.where(real, x, 0.0).sum(-1) / real.sum(-1)  # (T, E, N) -> (T, E)
    terms_u, terms_d = per_uav(sums), per_uav(disc)
    return {"return": terms_u.sum(0), "discounted": terms_d.sum(0), "terms": terms_u, "terms_discounted": terms_d,
            "success": np.array([m["success"] for m in metrics]),
            "loss": np.array([m["separation_loss"] for m in metrics]),
            "loss_obstacle": np.array([m["separation_loss_obstacle"] > 0 for m in metrics]),
            "loss_friendly": np.array([m["separation_loss_friendly"] > 0 for m in metrics]),
            "decisions": decisions}


def reweighted(result: dict, old, new, discounted: bool = False) -> np.ndarray:
    """(E,) returns of the same flights under the RewardConfig ``new`` instead of ``old``.

    Only the weights of ``TERMS`` may change (a term whose old weight is 0 cannot be rescaled).
    """
    key = "terms_discounted" if discounted else "terms"
    return (term_scales(old, new)[:, None] * result[key]).sum(0)


def term_scales(old, new) -> np.ndarray:
    """(len(TERMS),) factors that turn terms weighted by RewardConfig ``old`` into terms weighted by ``new``."""
    scale = []
    for t in TERMS:
        w0, w1 = getattr(old, t), getattr(new, t)
        if w0 == 0 and w1 != 0:
            raise ValueError(f"RewardConfig.{t}: its old weight is 0, the flights do not hold the raw term")
        scale.append(w1 / w0 if w0 else 0.0)
    if old.warn_factor != new.warn_factor:
        raise ValueError("RewardConfig.warn_factor changes the separation term itself, not only its weight")
    return np.array(scale)


def summary(name: str, result: dict) -> dict:
    """One table row: rates, mean returns with bootstrap 95 % intervals, the mean of every term."""
    return {"policy": name, "n": int(result["return"].size), "success": float(result["success"].mean()),
            "loss": float(result["loss"].mean()), "loss_obstacle": float(result["loss_obstacle"].mean()),
            "loss_friendly": float(result["loss_friendly"].mean()),
            "return": float(result["return"].mean()), "return_ci": bootstrap_mean_ci(result["return"]),
            "discounted": float(result["discounted"].mean()), "discounted_ci": bootstrap_mean_ci(result["discounted"]),
            "terms": {t: float(v) for t, v in zip(TERMS, result["terms"].mean(1))},
            "terms_discounted": {t: float(v) for t, v in zip(TERMS, result["terms_discounted"].mean(1))},
            "decisions": float(result["decisions"].mean())}


def ranking(rows: list[dict], key: str = "return") -> dict:
    """The order by mean ``key`` (highest first) and by (loss rate, then success), and their discordant pairs.

    A pair is discordant when one policy has a lower loss rate (or the same loss rate and a higher
    success rate) yet a lower mean return.
    """
    by_return = [r["policy"] for r in sorted(rows, key=lambda r: -r[key])]
    by_outcome = [r["policy"] for r in sorted(rows, key=lambda r: (r["loss"], -r["success"]))]
    better = lambda a, b: (a["loss"], -a["success"]) < (b["loss"], -b["success"])
    discordant = [(a["policy"], b["policy"]) for a in rows for b in rows if better(a, b) and a[key] < b[key]]
    return {"by_return": by_return, "by_outcome": by_outcome, "discordant": discordant}


def format_table(rows: list[dict]) -> str:
    """The printed table: one line per policy, then the mean of each term (undiscounted)."""
    ci = lambda c: f"[{c[0]:8.2f}, {c[1]:8.2f}]"
    lines = [f"{'policy':10s} {'n':>4s} {'success':>7s} {'loss':>6s} {'obst':>6s} {'friend':>6s} "
             f"{'return':>8s} {'95 % CI':>20s} {'disc.':>8s} {'95 % CI':>20s} {'decis.':>6s}"]
    for r in rows:
        lines.append(f"{r['policy']:10s} {r['n']:4d} {r['success']:7.3f} {r['loss']:6.3f} {r['loss_obstacle']:6.3f} "
                     f"{r['loss_friendly']:6.3f} {r['return']:8.2f} {ci(r['return_ci'])} {r['discounted']:8.2f} "
                     f"{ci(r['discounted_ci'])} {r['decisions']:6.1f}")
    lines.append("")
    lines.append(f"{'policy':10s} " + " ".join(f"{t[:10]:>10s}" for t in TERMS))
    for r in rows:
        lines.append(f"{r['policy']:10s} " + " ".join(f"{r['terms'][t]:10.2f}" for t in TERMS))
    return "\n".join(lines)


def paired(results: dict, ref: str = "expert") -> str:
    """Lines: each policy's mean return minus ``ref``'s on the same episodes, with bootstrap 95 % intervals."""
    lines = []
    for key in ("return", "discounted"):
        for name, res in results.items():
            if name != ref:
                diff = np.asarray(res[key]) - np.asarray(results[ref][key])
                lo, hi = bootstrap_mean_ci(diff)
                lines.append(f"{key:10s} {name:10s} - {ref}: {diff.mean():8.2f} [{lo:8.2f}, {hi:8.2f}]")
    return "\n".join(lines)


def main():
    from benchmarks.validation import validation_entries  # the validation set (its module is a script too)

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("policies", nargs="*", default=list(POLICIES), help="policy names or model paths")
    parser.add_argument("--n", type=int, default=300)
    parser.add_argument("--seed", type=int, default=777)
    parser.add_argument("--json", help="also write the rows (and per-episode arrays) to this file")
    parser.add_argument("--load", nargs="+", help="instead of flying, tabulate the episodes of these --json files")
    parser.add_argument("--weights", nargs="+", default=[], metavar="TERM=W",
                        help="report the returns under these RewardConfig weights instead (e.g. collision=1000)")
    args = parser.parse_args()
    try:
        new = dataclasses.replace(RewardConfig(), **{k: float(v) for k, v in (w.split("=", 1) for w in args.weights)})
    except (TypeError, ValueError) as exc:
        parser.error(f"--weights: expected TERM=NUMBER with TERM a RewardConfig field ({exc})")
    results = {}
    if args.load:
        for path in args.load:
            with open(path) as f:
                episodes = json.load(f)["episodes"]
            results.update({k: {a: np.asarray(v) for a, v in ep.items()} for k, ep in episodes.items()})
    else:
        entries = validation_entries(args.n, args.seed, "v1")
        for spec in args.policies:
            try:
                policy = resolve_policy(spec)
            except (ValueError, ImportError) as exc:  # orca without its extra
                print(f"{spec}: skipped ({exc})", flush=True)
                continue
            _single_thread_torch()  # the cores are shared; a learned model's MLP is small
            t0 = time.perf_counter()
            results[spec] = fly_returns(policy, entries)
            print(f"{spec}: {time.perf_counter() - t0:.0f} s", flush=True)
    raw = {name: {k: v.tolist() for k, v in res.items()} for name, res in results.items()}
    if args.weights:  # the same flights under other weights: terms rescaled, returns recomputed
        print(f"weights: {new}")
        scale = term_scales(RewardConfig(), new)[:, None]
        results = {name: {**res, "terms": scale * res["terms"], "terms_discounted": scale * res["terms_discounted"],
                          "return": reweighted(res, RewardConfig(), new),
                          "discounted": reweighted(res, RewardConfig(), new, discounted=True)}
                   for name, res in results.items()}
    rows = [summary(name, res) for name, res in results.items()]
    print(format_table(rows))
    if "expert" in results:
        print("\npaired differences from the expert (same episodes):\n" + paired(results))
    for key in ("return", "discounted"):
        rank = ranking(rows, key)
        print(f"\nby {key}: {' > '.join(rank['by_return'])}\nby (loss, success): {' > '.join(rank['by_outcome'])}"
              f"\ndiscordant (safer-or-more-successful first, yet earns less): {rank['discordant'] or 'none'}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"rows": rows, "episodes": raw, "n": args.n, "seed": args.seed, "gamma": GAMMA}, f)


if __name__ == "__main__":
    main()
