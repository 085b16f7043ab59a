"""Evaluate a policy on a frozen suite: per-entry metrics, aggregates with 95 % intervals, strata.

``uav-formation evaluate --policy NAME|PATH --suite NAME`` runs every entry of the suite once and
writes ``results.csv`` (one row per entry), ``results.json`` and ``results.md`` (aggregates).

How entries run: the entries are grouped by their config overrides (``suites.base_config``;
``vertical_v0`` has an ``r_lim`` override, ``paper_v0`` a decision interval and delays). Each group
is split into ``workers`` strided chunks; a chunk is ONE :class:`BatchedEnv` with one row per
entry (UAVs and obstacles padded to the group's maxima, over the whole group so that the padding
does not depend on ``workers``), every row reset to its entry, stepped until no row is active.
Rows are independent, so the results are identical whatever ``workers`` (a test).

Aggregate metrics (names shared with ``compare``'s ``summary.json``), from the env's
``info["episode_metrics"]``:

=============================  ==========================================================================
``success_rate``               every UAV arrived (``EpisodeConfig.arrival_rule``) with no loss of separation
``separation_loss_rate``       any loss of separation (obstacle < d_C or UAV-UAV < friendly radius)
``separation_loss_obstacle_rate``  a UAV came within d_C of an obstacle
``separation_loss_friendly_rate``  two UAVs came within the friendly radius
``min_separation_m``           mean over entries of the episode's minimum UAV-obstacle distance [m]
``min_separation_uav_m``       mean over entries (with >= 2 UAVs) of the minimum UAV-UAV distance [m]
``formation_error_m``          mean over entries of the episode-mean formation shape error [m]
``time_to_goal_s``             mean over successful entries of the time the last UAV arrived [s]
``path_efficiency``            mean over entries with an arrival of path length / (straight line - goal radius)
``control_effort``             mean over entries of the mean squared normalised action
=============================  ==========================================================================

Intervals: rates get the Wilson score interval (z = 1.96); means get a percentile bootstrap
(2,000 resamples of the entries, ``np.random.default_rng(0)``, so a rerun gives the same bounds).
A metric that is None for an entry (the time to goal of a failed run, the UAV separation of a
single UAV) is averaged over the entries that have it; ``n`` says how many.

End reasons (``end_reasons`` of every aggregate): how many entries ended ``arrived`` (success),
``obstacle_loss``, ``friendly_loss`` or ``timeout`` (``episode_metrics["end_reason"]``; a loss beats
arrivals, an obstacle loss a friendly one in the same step), their rates with Wilson intervals, and
``timeout_share_of_failures``: time-outs over all failed entries (None without a failure).

Shielded policies (``shield:NAME``, ``baselines.shield``) add ``intervention`` to every aggregate:
``override_share``, the share of UAV-decisions the shield overrode (pooled; bootstrap interval),
and ``intervened_rate``, the share of entries with any override (Wilson); per entry the columns
``shield_decisions``, ``shield_overrides``, ``shield_override_share``, ``shield_intervened``.

Strata: per envelope label (``envelope_label``: feasible / marginal / no_simple_escape; v0 suites
say infeasible), per approach of the primary obstacle and per speed band (``suites.stratum``;
``faster`` = the primary obstacle is faster than the UAV, where the paper's method fails).

Normalised scores: every aggregate divided by the expert's on the same entries (a plain ratio:
> 1 means a larger value than the expert's), and ``success_given_expert_success``: the policy's
success rate on the entries the expert solves. The expert's per-entry results are computed once
per output folder and cached in ``<out>/expert_reference.json`` (keyed by the suite file's
SHA-256 and the entry indices; delete it after changing the expert).

Expert agreement (learned policies: a ``LearnedPolicy`` or ``learned = True``): an
:class:`~baselines.policy.ExpertPolicy` shadow acts on the same env at every decision (it is
stateful, so it sees every state the learner visits; its actions are never applied). Over the
decisions of active UAVs, with a the learner's clipped action and e the shadow's:

* ``mae_heading`` / ``mae_flight_path``: mean |a - e| per channel; ``rms_*``: sqrt(mean (a - e)^2).
* At decisions where the shadow is avoiding (``expert.info["plane"] != IDLE``): ``same_side`` is
  the fraction where sign(a) = sign(e) on the avoidance channel (heading for planes H and BOTH,
  flight path for V): both turning left (up), both right (down), or both holding (0).
* ``same_plane``: at avoiding decisions in plane H or V (BOTH has no single plane and is left
  out), the fraction where the learner's dominant channel (argmax |a|, heading on a tie) is that
  plane.

Pooled over all decisions of all entries; the interval is a bootstrap over entries (decisions
within an episode are correlated), 2,000 resamples, seed 0.
"""

from __future__ import annotations

import copy
import csv
import hashlib
import json
import math
import os
import signal
import sys
import time
from collections import defaultdict
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from baselines.expert import BOTH, IDLE, V
from baselines.policy import ExpertPolicy
from uav_formation_env.batch_env import END_REASONS, BatchedEnv, end_reason
from uav_formation_env.cones import take_along
from uav_formation_env.suites import SUITE_DIR, SUITES, base_config, load_suite, primary_obstacle, speed_band, stratum

from .policies import is_learned, needs_obs, policy_label, resolve_policy

Z95 = 1.959963984540054
BOOTSTRAP_RESAMPLES = 2000
BOOTSTRAP_SEED = 0

#: Rate metrics: name -> per-entry boolean from the episode metrics.
RATE_METRICS = {
    "success_rate": lambda m: bool(m["success"]),
    "separation_loss_rate": lambda m: bool(m["separation_loss"]),
    "separation_loss_obstacle_rate": lambda m: m["separation_loss_obstacle"] > 0,
    "separation_loss_friendly_rate": lambda m: m["separation_loss_friendly"] > 0,
}
#: Mean metrics: name -> the episode-metrics key averaged (None entries left out).
MEAN_METRICS = {
    "min_separation_m": "min_separation_obstacle_m",
    "min_separation_uav_m": "min_separation_uav_m",
    "formation_error_m": "formation_error_mean_m",
    "time_to_goal_s": "time_to_goal_s",
    "path_efficiency": "path_efficiency",
    "control_effort": "control_effort",
}
METRICS = tuple(RATE_METRICS) + tuple(MEAN_METRICS)
STRATA = {"by_label": "envelope_label", "by_approach": "approach", "by_speed_band": "speed_band"}
AGREEMENT_KEYS = ("mae_heading", "mae_flight_path", "rms_heading", "rms_flight_path", "same_side", "same_plane")


# ---------------------------------------------------------------------------------------------
# statistics
def wilson_interval(k: int, n: int, z: float = Z95) -> tuple[float, float] | None:
    """Wilson score interval of a proportion k / n (None when n = 0)."""
    if n == 0:
        return None
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def _resample(n: int, seed: int = BOOTSTRAP_SEED, resamples: int = BOOTSTRAP_RESAMPLES) -> np.ndarray:
    """(resamples, n) bootstrap indices, the same for every call with the same n and seed."""
    return np.random.default_rng(seed).integers(0, n, size=(resamples, n))


def bootstrap_mean_ci(values, seed: int = BOOTSTRAP_SEED,
                      resamples: int = BOOTSTRAP_RESAMPLES) -> tuple[float, float] | None:
    """Percentile-bootstrap 95 % interval of the mean of ``values`` (None when empty)."""
    x = np.asarray(values, dtype=float)
    if x.size == 0:
        return None
    if x.size == 1:
        return (float(x[0]), float(x[0]))
    means = x[_resample(x.size, seed, resamples)].mean(1)
    lo, hi = np.quantile(means, [0.025, 0.975])
    return (float(lo), float(hi))


def bootstrap_ratio_ci(num, den, seed: int = BOOTSTRAP_SEED,
                       resamples: int = BOOTSTRAP_RESAMPLES) -> tuple[float, float] | None:
    """Percentile-bootstrap 95 % interval of sum(num) / sum(den) resampling the entries."""
    num, den = np.asarray(num, dtype=float), np.asarray(den, dtype=float)
    if den.sum() <= 0:
        return None
    idx = _resample(num.size, seed, resamples)
    d = den[idx].sum(1)
    ratios = num[idx].sum(1)[d > 0] / d[d > 0]
    lo, hi = np.quantile(ratios, [0.025, 0.975])
    return (float(lo), float(hi))


def _num(x, digits: int = 4):
    return None if x is None else round(float(x), digits)


def _stat(value, ci, n: int) -> dict:
    return {"value": _num(value), "ci95": None if ci is None else [_num(ci[0]), _num(ci[1])], "n": int(n)}


def row_end_reason(m: dict) -> str:
    """An entry's end reason (rows written before the field existed get it from their loss counts)."""
    return m.get("end_reason") or end_reason(bool(m["success"]), m["separation_loss_obstacle"] > 0,
                                             m["separation_loss_friendly"] > 0)


def end_reasons(rows: list[dict]) -> dict:
    """{counts: {reason: k}, rates: {reason: stat}, timeout_share_of_failures: stat} over ``rows``."""
    got = [row_end_reason(m) for m in rows]
    counts = {r: got.count(r) for r in END_REASONS}
    failed = len(rows) - counts["arrived"]
    return {"counts": counts,
            "rates": {r: _stat(k / len(rows) if rows else None, wilson_interval(k, len(rows)), len(rows))
                      for r, k in counts.items()},
            "timeout_share_of_failures": _stat(counts["timeout"] / failed if failed else None,
                                               wilson_interval(counts["timeout"], failed), failed)}


def aggregate(rows: list[dict]) -> dict:
    """Every metric of ``METRICS`` over per-entry episode metrics: {name: {value, ci95, n}}, and
    ``end_reasons`` (:func:`end_reasons`)."""
    out = {}
    for name, fn in RATE_METRICS.items():
        k = sum(fn(m) for m in rows)
        out[name] = _stat(k / len(rows) if rows else None, wilson_interval(k, len(rows)), len(rows))
    for name, key in MEAN_METRICS.items():
        vals = [m[key] for m in rows if m.get(key) is not None]
        out[name] = _stat(float(np.mean(vals)) if vals else None, bootstrap_mean_ci(vals), len(vals))
    out["end_reasons"] = end_reasons(rows)
    shield = intervention(rows)
    if shield is not None:
        out["intervention"] = shield
    return out


def intervention(rows: list[dict]) -> dict | None:
    """How often a shielded policy's shield intervened (None without the ``shield_*`` columns):
    ``override_share``: overridden UAV-decisions over all UAV-decisions of active UAVs, pooled
    (bootstrap interval over entries); ``intervened_rate``: entries with any override (Wilson)."""
    if not rows or "shield_decisions" not in rows[0]:
        return None
    n = np.array([r["shield_decisions"] for r in rows], dtype=float)
    k = np.array([r["shield_overrides"] for r in rows], dtype=float)
    hit = int(sum(bool(r["shield_intervened"]) for r in rows))
    return {"override_share": _stat(k.sum() / n.sum() if n.sum() else None, bootstrap_ratio_ci(k, n), n.sum()),
            "intervened_rate": _stat(hit / len(rows), wilson_interval(hit, len(rows)), len(rows))}


def fmt_intervention(agg: dict) -> str:
    """'overridden x % of UAV-decisions, y % of entries' of an aggregate ('-' for an unshielded policy)."""
    iv = agg.get("intervention")
    if iv is None:
        return "-"
    return (f"{fmt_stat(iv['override_share'], True)} of UAV-decisions, {fmt_stat(iv['intervened_rate'], True)} "
            f"{fmt_ci(iv['intervened_rate'], True)} of entries")


def agreement_summary(rows: list[dict]) -> dict | None:
    """Expert agreement pooled over every decision of ``rows`` (None without shadow columns)."""
    if not rows or "agree_decisions" not in rows[0]:
        return None
    col = lambda key: np.array([r[key] or 0.0 for r in rows], dtype=float)
    n, n_avoid, n_planar = col("agree_decisions"), col("agree_avoid_decisions"), col("agree_plane_decisions")
    out = {"decisions": int(n.sum()), "avoid_decisions": int(n_avoid.sum()), "plane_decisions": int(n_planar.sum())}
    for ch in ("heading", "flight_path"):
        mae, ms = col(f"agree_mae_{ch}") * n, col(f"agree_rms_{ch}") ** 2 * n
        out[f"mae_{ch}"] = _stat(mae.sum() / n.sum() if n.sum() else None, bootstrap_ratio_ci(mae, n), n.sum())
        ci = bootstrap_ratio_ci(ms, n)
        out[f"rms_{ch}"] = _stat(math.sqrt(ms.sum() / n.sum()) if n.sum() else None,
                                 None if ci is None else (math.sqrt(ci[0]), math.sqrt(ci[1])), n.sum())
    for key, den in (("same_side", n_avoid), ("same_plane", n_planar)):
        hits = col(f"agree_{key}") * den
        out[key] = _stat(hits.sum() / den.sum() if den.sum() else None, bootstrap_ratio_ci(hits, den), den.sum())
    return out


def summarise(rows: list[dict], expert_rows: list[dict] | None = None) -> dict:
    """Aggregates overall and per stratum, the expert-normalised scores and the expert agreement.

    Args:
        rows: per-entry rows (episode metrics plus ``envelope_label``, ``approach``, ``speed_band``).
        expert_rows: the expert's rows on the same entries (same order), or None.
    """
    out = {"overall": aggregate(rows)}
    for group, key in STRATA.items():
        cells = defaultdict(list)
        for r in rows:
            cells[str(r[key])].append(r)
        out[group] = {c: aggregate(v) for c, v in sorted(cells.items())}
    out["normalised"] = None if expert_rows is None else normalise(rows, expert_rows)
    out["expert_agreement"] = agreement_summary(rows)
    return out


def _ratios(agg: dict, ref: dict) -> dict:
    return {m: (None if agg[m]["value"] is None or not ref[m]["value"] else _num(agg[m]["value"] / ref[m]["value"]))
            for m in METRICS}


def normalise(rows: list[dict], expert_rows: list[dict]) -> dict:
    """Aggregates divided by the expert's on the same entries, overall and per stratum.

    Raises:
        ValueError: the expert rows are not the same entries.
    """
    if [r["index"] for r in rows] != [r["index"] for r in expert_rows]:
        raise ValueError("expert_rows must hold the expert's results on the same entries as rows")
    out = {"overall": _ratios(aggregate(rows), aggregate(expert_rows)),
           "expert_overall": {m: s["value"] for m, s in aggregate(expert_rows).items() if m in METRICS}}
    for group, key in STRATA.items():
        cells = defaultdict(lambda: ([], []))
        for r, e in zip(rows, expert_rows):
            cells[str(r[key])][0].append(r)
            cells[str(r[key])][1].append(e)
        out[group] = {c: _ratios(aggregate(a), aggregate(b)) for c, (a, b) in sorted(cells.items())}
    solved = [r for r, e in zip(rows, expert_rows) if e["success"]]
    k = sum(bool(r["success"]) for r in solved)
    out["success_given_expert_success"] = _stat(k / len(solved) if solved else None,
                                                wilson_interval(k, len(solved)), len(solved))
    return out


# ---------------------------------------------------------------------------------------------
# running entries
def entry_stratum(sc, speed: float) -> tuple[str, str]:
    """(primary approach, speed band) of a suite entry; entries without generator labels (paper_v0)
    get approach ``unlabelled`` and the band of the primary obstacle's speed ratio."""
    if "approach" in sc.info and "speed_ratio" in sc.info:
        return stratum(sc, speed)
    k = primary_obstacle(sc, speed)
    if k < 0:
        return ("none", "none")
    ratio = float(np.linalg.norm(sc.obs_vel[k])) / speed
    return ("unlabelled", "static" if ratio == 0 else speed_band(ratio))


class ExpertShadow:
    """An ExpertPolicy acting on the same env as a learner, never applied: agreement statistics.

    Call :meth:`update` with the learner's actions before every ``env.step``; :meth:`row` gives one
    env's statistics at its episode end (definitions in the module docstring).
    """

    def __init__(self, env):
        b = env.n_envs
        self.policy = ExpertPolicy()
        self.policy.reset(env, np.arange(b))
        self.n = np.zeros(b)
        self.abs = np.zeros((b, 2))
        self.sq = np.zeros((b, 2))
        self.n_avoid, self.n_side = np.zeros(b), np.zeros(b)
        self.n_planar, self.n_plane = np.zeros(b), np.zeros(b)

    def update(self, env, actions: np.ndarray) -> None:
        """Score the learner's (B, N, 2) actions against the shadow's at this decision."""
        e = self.policy.act(env, None)
        info = self.policy.expert.info
        on = env.active
        a = np.clip(actions, -1.0, 1.0)
        err = np.where(on[..., None], a - e, 0.0)
        self.n += on.sum(-1)
        self.abs += np.abs(err).sum(1)
        self.sq += (err * err).sum(1)
        plane = info["plane"]
        avoid = on & (plane != IDLE)
        channel = np.where(plane == V, 1, 0)
        side = np.sign(take_along(a, channel, -1)) == np.sign(take_along(e, channel, -1))
        planar = avoid & (plane != BOTH)
        dominant = np.where(np.abs(a[..., 1]) > np.abs(a[..., 0]), 1, 0)
        self.n_avoid += avoid.sum(-1)
        self.n_side += (avoid & side).sum(-1)
        self.n_planar += planar.sum(-1)
        self.n_plane += (planar & (dominant == plane)).sum(-1)

    def row(self, b: int) -> dict:
        """Env b's agreement columns (``agree_*``; fractions None without a decision to count)."""
        n = self.n[b]
        frac = lambda k, d: float(k / d) if d else None
        return {"agree_decisions": int(n), "agree_mae_heading": frac(self.abs[b, 0], n),
                "agree_mae_flight_path": frac(self.abs[b, 1], n),
                "agree_rms_heading": math.sqrt(self.sq[b, 0] / n) if n else None,
                "agree_rms_flight_path": math.sqrt(self.sq[b, 1] / n) if n else None,
                "agree_avoid_decisions": int(self.n_avoid[b]), "agree_same_side": frac(self.n_side[b], self.n_avoid[b]),
                "agree_plane_decisions": int(self.n_planar[b]),
                "agree_same_plane": frac(self.n_plane[b], self.n_planar[b])}


def run_entries(policy, scenarios: list, config, max_uavs: int | None = None, max_obstacles: int | None = None,
                record: bool = False, shadow: bool | None = None) -> list[dict]:
    """Run one episode per scenario in ONE BatchedEnv (all with the same config).

    Args:
        policy: an object of the policy protocol (a fresh or reusable one; it is reset here).
        scenarios: ScenarioConfigs with their labels in ``info`` (B of them).
        config: the EnvConfig (``suites.base_config(overrides)``); a learned policy's own
            observation config replaces its ``obs`` (``policy.env_config``).
        max_uavs, max_obstacles: padding (default: the maxima of ``scenarios``).
        record: also return each env's trajectory (positions at every decision) under ``"trajectory"``.
        shadow: run the expert shadow for agreement statistics (default: for learned policies).

    Returns:
        One dict per scenario: the env's episode metrics, ``approach`` / ``speed_band`` (primary
        obstacle), the agreement columns with a shadow, and the trajectory when recorded.
    """
    if not scenarios:
        raise ValueError("scenarios must not be empty")
    b_total = len(scenarios)
    if hasattr(policy, "env_config"):
        config = policy.env_config(config)
    env = BatchedEnv(scenarios[0], b_total, config=config, labels=False,
                     max_uavs=max_uavs or max(sc.n_uavs for sc in scenarios),
                     max_obstacles=max(sc.n_obstacles for sc in scenarios) if max_obstacles is None else max_obstacles)
    # an entry's "seed" (set by the sweep) seeds its env's generator, which draws config.perturb's randomness
    seeds = [sc.info.get("seed") for sc in scenarios]
    env.reset(seeds=seeds[:1] + [None] * (b_total - 1), options={"scenario": scenarios[0]}, observe=False)
    for b in range(1, b_total):  # reset time, one row each
        env.reset(rows=[b], seeds=[seeds[b]], options={"scenario": scenarios[b]}, observe=False)
    policy.reset(env, np.arange(b_total))
    use_obs = needs_obs(policy)
    shade = ExpertShadow(env) if (is_learned(policy) if shadow is None else shadow) else None
    columns = getattr(policy, "episode_columns", None)   # a policy's own per-episode columns (the shield's)
    columns = columns if callable(columns) else None
    obs = env.observe() if use_obs else None
    metrics: list[dict | None] = [None] * b_total
    frames = [_frame(env)] if record else None
    while env.active.any():
        actions = np.asarray(policy.act(env, obs), dtype=float)
        if shade is not None:
            shade.update(env, actions)
        obs, _, _, _, info = env.step(actions, observe=use_obs)
        for b in info["ended"]:
            metrics[b] = info["episode_metrics"][b]
        if record:
            frames.append(_frame(env))
    missing = [sc.name for sc, m in zip(scenarios, metrics) if m is None]
    if missing:
        raise RuntimeError(f"episodes that never ran (no active UAV after reset): {missing}")
    speed = config.dynamics.speed
    rows = []
    for b, (sc, m) in enumerate(zip(scenarios, metrics)):
        approach, band = entry_stratum(sc, speed)
        row = {"scenario": sc.name, **{k: v for k, v in m.items() if k not in ("approach", "speed_ratio", "scenario")},
               "approach": approach, "speed_band": band,
               "obstacle_approaches": m["approach"], "obstacle_speed_ratios": m["speed_ratio"]}
        if shade is not None:
            row.update(shade.row(b))
        if columns is not None:
            row.update(columns(b))
        if record:
            row["trajectory"] = _trajectory(frames, b, sc, env.config.dynamics.dt)
        rows.append(row)
    return rows


def _frame(env) -> tuple:
    st = env.state
    return st.t.copy(), st.uav_pos.copy(), st.alive.copy(), st.obs_pos.copy()


def _trajectory(frames, b: int, sc, dt: float) -> dict:
    """Env b's recorded decisions: t (T,) [s], uav_pos (T, N, 3), alive (T, N), obs_pos (T, K, 3) [m]."""
    t = np.array([f[0][b] for f in frames]) * dt
    keep = np.concatenate([[True], np.diff(t) > 0])  # an ended env stays frozen: drop its repeats
    return {"t": t[keep], "uav_pos": np.array([f[1][b, :sc.n_uavs] for f in frames])[keep],
            "alive": np.array([f[2][b, :sc.n_uavs] for f in frames])[keep],
            "obs_pos": np.array([f[3][b, :sc.n_obstacles] for f in frames])[keep]}


def _single_thread_torch() -> None:
    """One torch thread per worker: the cores are shared and the MLP is small."""
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(1)


def _run_task(task) -> list[dict]:
    """Worker: one chunk of one override group -> its rows (with their suite indices)."""
    policy, indices, scenarios, overrides, n_max, k_max = task
    policy = resolve_policy(policy) if isinstance(policy, str) else policy
    _single_thread_torch()
    rows = run_entries(policy, scenarios, base_config(overrides), n_max, k_max)
    return [{"index": i, **r} for i, r in zip(indices, rows)]


def _tasks(policy, entries: list, workers: int) -> list[tuple]:
    """Chunks: per override group (in first-appearance order), ``workers`` strided slices."""
    groups: dict[str, list] = {}
    for i, (sc, over) in enumerate(entries):
        groups.setdefault(json.dumps(over, sort_keys=True), []).append((i, sc, over))
    tasks = []
    for members in groups.values():
        n_max = max(sc.n_uavs for _, sc, _ in members)
        k_max = max(sc.n_obstacles for _, sc, _ in members)
        for w in range(min(workers, len(members))):
            part = members[w::workers]
            tasks.append((policy, [i for i, _, _ in part], [sc for _, sc, _ in part], part[0][2], n_max, k_max))
    return tasks


def _quiet_worker() -> None:
    """Pool initializer: Ctrl-C, sent to the whole process group, ends a worker at once and without a
    traceback; the parent alone reports the interrupt."""
    signal.signal(signal.SIGINT, lambda signum, frame: os._exit(128 + signum))


#: How chunks run: ``process`` (this process or a ProcessPoolExecutor), ``ray`` (Ray tasks, the ray extra).
BACKENDS = ("process", "ray")


def run_suite_entries(policy, entries: list, workers: int = 1, backend: str = "process") -> list[dict]:
    """Rows of every entry (``load_suite`` pairs), in entry order, with ``workers`` processes.

    Args:
        policy: a policy name / path (resolved in every worker) or a policy object (each chunk gets
            its own copy, so no state leaks between chunks whatever ``workers``).
        backend: ``process``, or ``ray``: the same chunks as Ray tasks on a local Ray instance of
            ``workers`` CPUs (``training.ray_backend.ray_map``; same rows).
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {list(BACKENDS)}, got {backend!r}")
    tasks = _tasks(policy, entries, workers)
    if backend == "ray":
        from .ray_backend import ray_map

        results = ray_map(_run_task, tasks, num_cpus=workers)
    elif workers == 1 or len(tasks) == 1:
        own = resolve_policy(policy) if isinstance(policy, str) else policy
        results = [_run_task((copy.deepcopy(own),) + t[1:]) for t in tasks]
    else:
        # fork is quick and safe for NumPy; torch's thread pools are not fork-safe: spawn then
        ctx = get_context("fork" if "torch" not in sys.modules else "spawn")
        with ProcessPoolExecutor(max_workers=min(workers, len(tasks)), mp_context=ctx,
                                 initializer=_quiet_worker) as pool:
            results = list(pool.map(_run_task, tasks))
    rows = [r for chunk in results for r in chunk]
    return sorted(rows, key=lambda r: r["index"])


# ---------------------------------------------------------------------------------------------
def check_args(suite, workers, limit):
    """Raise ValueError naming a bad suite name, worker count or limit."""
    if suite not in SUITES:
        raise ValueError(f"unknown suite {suite!r}; expected one of {list(SUITES)}")
    if not (isinstance(workers, int) and not isinstance(workers, bool) and workers >= 1):
        raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
    if limit is not None and not (isinstance(limit, int) and not isinstance(limit, bool) and limit >= 1):
        raise ValueError(f"limit must be None or an integer >= 1, got {limit!r}")


def suite_entries(suite: str, limit: int | None = None) -> list:
    """The first ``limit`` entries of a suite (all with None)."""
    entries = load_suite(suite)
    return entries[:limit] if limit is not None else entries


def _suite_hash(suite: str) -> str:
    return hashlib.sha256((SUITE_DIR / f"{suite}.json").read_bytes()).hexdigest()


def _rows_key(suite: str, n_entries: int, policy: str | None = None) -> dict:
    """What a stored rows file must match: the suite file's hash, the entries and (if given) the policy."""
    key = {"suite": suite, "suite_sha256": _suite_hash(suite), "indices": list(range(n_entries))}
    return key if policy is None else {**key, "policy": policy}


def load_rows(path: Path, key: dict) -> dict | None:
    """The stored ``{rows, seconds}`` of ``path`` if its key matches ``key`` (else None: recompute)."""
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
        if {k: data.get(k) for k in key} == key and isinstance(data["rows"], list):
            return {"rows": data["rows"], "seconds": data.get("seconds")}
    except (ValueError, KeyError, TypeError, AttributeError):
        pass  # a damaged file (not UTF-8, not JSON, not the file's shape) is recomputed
    return None


def save_rows(path: Path, key: dict, rows: list[dict], seconds: float | None = None) -> Path:
    """Write ``rows`` with their key; a crash mid-write leaves the old file, not a torn one."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps({**key, "seconds": seconds, "rows": rows}))
    os.replace(tmp, path)
    return path


def expert_reference(suite: str, limit: int | None = None, workers: int = 1, cache: Path | None = None,
                     backend: str = "process") -> list[dict]:
    """The expert's rows on the suite's first ``limit`` entries, read from / written to ``cache``."""
    entries = suite_entries(suite, limit)
    key = _rows_key(suite, len(entries))
    stored = None if cache is None else load_rows(cache, key)
    if stored is not None:
        return stored["rows"]
    rows = run_suite_entries("expert", entries, workers, backend)
    if cache is not None:
        save_rows(cache, key, rows)
    return rows


def _is_reference_expert(policy) -> bool:
    from baselines.expert import ExpertConfig

    return type(policy) is ExpertPolicy and policy.expert_config == ExpertConfig()


def evaluate(policy_spec, suite: str, workers: int = 1, limit: int | None = None, out=None,
             expert_rows: list[dict] | None = None, normalised: bool = True, backend: str = "process",
             reuse: bool = False) -> dict:
    """Run a policy on every entry of a suite and aggregate.

    Args:
        policy_spec: a name or path for :func:`~training.policies.resolve_policy`, or a policy object.
        suite: a suite name (``suites.SUITES``).
        workers: processes (entries are split into ``workers`` chunks per override group).
        limit: only the first ``limit`` entries.
        out: folder for results.csv / results.json / results.md (None: write nothing).
        expert_rows: the expert's rows on the same entries (skips computing them).
        normalised: compute the expert-normalised scores (runs the expert once if needed).
        backend: ``process`` or ``ray`` (:func:`run_suite_entries`).
        reuse: take the rows of an earlier run of the same policy on the same suite entries from
            ``out/rows.json`` (written by every run with ``out``) instead of flying them again.

    Returns:
        The content of results.json (policy, suite, n_entries, intervals, overall, by_label,
        by_approach, by_speed_band, normalised, expert_agreement) plus ``rows`` (per entry),
        ``seconds`` (the policy's run), ``reused`` (rows taken from ``out/rows.json``) and ``files``.

    Raises:
        ValueError: unknown suite or policy, bad workers / limit.
    """
    check_args(suite, workers, limit)
    if out is not None:  # before the run, not after it
        from .cli_args import check_out_dir

        out = check_out_dir(out)
    policy = resolve_policy(policy_spec) if isinstance(policy_spec, str) else policy_spec
    name = policy_label(policy_spec) if isinstance(policy_spec, str) else getattr(policy, "name", type(policy).__name__)
    entries = suite_entries(suite, limit)
    out = None if out is None else Path(out)
    key = _rows_key(suite, len(entries), name)
    stored = load_rows(out / "rows.json", key) if reuse and out is not None else None
    if stored is not None:
        rows, seconds = stored["rows"], stored["seconds"]
    else:
        t0 = time.perf_counter()
        # workers resolve a name themselves (no pickled model); one process reuses the resolved policy
        source = policy_spec if isinstance(policy_spec, str) and workers > 1 else policy
        rows = run_suite_entries(source, entries, workers, backend)
        seconds = time.perf_counter() - t0
    if normalised and expert_rows is None:
        if _is_reference_expert(policy):
            expert_rows = rows
        else:
            cache = None if out is None else out / "expert_reference.json"
            expert_rows = expert_reference(suite, limit, workers, cache, backend)
    result = {"policy": name, "suite": suite, "n_entries": len(rows), "limit": limit,
              "intervals": {"rates": "Wilson score, z = 1.96",
                            "means": f"percentile bootstrap over entries, {BOOTSTRAP_RESAMPLES} resamples, "
                                     f"seed {BOOTSTRAP_SEED}"},
              **summarise(rows, expert_rows if normalised else None)}
    files = write_results(result, rows, out) if out is not None else []
    if out is not None and stored is None:
        files.append(save_rows(out / "rows.json", key, rows, seconds))
    return {**result, "rows": rows, "seconds": seconds, "reused": stored is not None, "files": files}


# ---------------------------------------------------------------------------------------------
# output
def _csv_value(v):
    if v is None:
        return ""
    if isinstance(v, (list, tuple, dict)):
        return json.dumps(v)
    return v


def write_results(result: dict, rows: list[dict], out: Path) -> list[Path]:
    """Write results.csv (per entry), results.json and results.md (aggregates) into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    columns = list(dict.fromkeys(k for r in rows for k in r if k != "trajectory"))
    with open(out / "results.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(columns)
        for r in rows:
            w.writerow([_csv_value(r.get(c)) for c in columns])
    (out / "results.json").write_text(json.dumps(result, indent=2))
    (out / "results.md").write_text(markdown_report(result))
    return [out / "results.csv", out / "results.json", out / "results.md"]


def fmt_stat(stat: dict | None, pct: bool = False) -> str:
    """A stat's value for a table ('-' when None); rates in percent with ``pct``."""
    if stat is None or stat["value"] is None:
        return "-"
    scale, unit = (100.0, " %") if pct else (1.0, "")
    v = stat["value"] * scale
    digits = 1 if pct or abs(v) >= 100 else 3
    return f"{v:.{digits}f}{unit}"


def fmt_ci(stat: dict | None, pct: bool = False) -> str:
    """A stat's 95 % interval as '[lo, hi]' ('-' when None)."""
    if stat is None or stat["ci95"] is None:
        return "-"
    scale = 100.0 if pct else 1.0
    lo, hi = (c * scale for c in stat["ci95"])
    digits = 1 if pct or max(abs(lo), abs(hi)) >= 100 else 3
    return f"[{lo:.{digits}f}, {hi:.{digits}f}]"


METRIC_LABELS = {
    "success_rate": "success rate", "separation_loss_rate": "separation loss (any)",
    "separation_loss_obstacle_rate": "separation loss (obstacle)",
    "separation_loss_friendly_rate": "separation loss (friendly)",
    "min_separation_m": "min separation to obstacles [m]", "min_separation_uav_m": "min separation UAV-UAV [m]",
    "formation_error_m": "formation error [m]", "time_to_goal_s": "time to goal [s]",
    "path_efficiency": "path length / straight line", "control_effort": "control effort (mean a^2)",
}


def overall_rows(result: dict) -> list[list[str]]:
    """[metric, value, 95 % CI, n, / expert] rows of the overall aggregates (for md and rich tables)."""
    norm = (result.get("normalised") or {}).get("overall", {})
    rows = []
    for m in METRICS:
        s, pct = result["overall"][m], m in RATE_METRICS
        ratio = norm.get(m)
        rows.append([METRIC_LABELS[m], fmt_stat(s, pct), fmt_ci(s, pct), str(s["n"]),
                     "-" if ratio is None else f"{ratio:.3f}"])
    return rows


def strata_rows(result: dict) -> list[list[str]]:
    """[stratum, n, success, 95 % CI, separation loss, 95 % CI, min separation] rows."""
    rows = []
    for group, title in (("by_label", "label"), ("by_approach", "approach"), ("by_speed_band", "speed")):
        for cell, agg in result[group].items():
            s, loss = agg["success_rate"], agg["separation_loss_rate"]
            rows.append([f"{title}={cell}", str(s["n"]), fmt_stat(s, True), fmt_ci(s, True), fmt_stat(loss, True),
                         fmt_ci(loss, True), fmt_stat(agg["min_separation_m"])])
    return rows


END_REASON_HEADER = ["stratum", "n", "arrived", "obstacle loss", "friendly loss", "timeout", "timeouts / failures"]


def end_reason_rows(result: dict) -> list[list[str]]:
    """[stratum, n, count (rate) per end reason, time-out share of the failures] rows, all entries first."""
    cells = [("all", result["overall"])] + [(f"{title}={cell}", agg) for group, title in
                                            (("by_label", "label"), ("by_approach", "approach"),
                                             ("by_speed_band", "speed")) for cell, agg in result[group].items()]
    rows = []
    for name, agg in cells:
        er = agg["end_reasons"]
        n = er["rates"]["arrived"]["n"]
        share = er["timeout_share_of_failures"]
        rows.append([name, str(n)] + [f"{er['counts'][r]} ({fmt_stat(er['rates'][r], True)})" for r in END_REASONS]
                    + [f"{fmt_stat(share, True)} of {share['n']}"])
    return rows


def agreement_rows(result: dict) -> list[list[str]]:
    ag = result.get("expert_agreement")
    if not ag:
        return []
    return [[k, fmt_stat(ag[k], k.startswith("same")), fmt_ci(ag[k], k.startswith("same")), str(ag[k]["n"])]
            for k in AGREEMENT_KEYS]


def md_table(header: list[str], rows: list[list[str]]) -> str:
    """A markdown table."""
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def markdown_report(result: dict) -> str:
    """results.md: the overall table, the strata and the expert agreement."""
    parts = [f"# {result['policy']} on {result['suite']} ({result['n_entries']} entries)", "",
             f"95 % intervals: rates {result['intervals']['rates']}; means {result['intervals']['means']}. "
             "A mean over entries that have the metric (n of them); '/ expert' is the value divided by the "
             "expert's on the same entries.", "",
             md_table(["metric", "value", "95 % CI", "n", "/ expert"], overall_rows(result)), ""]
    if result["overall"].get("intervention"):
        parts += [f"Shield: the search flew {fmt_intervention(result['overall'])} (the rest: the wrapped policy).",
                  ""]
    norm = result.get("normalised")
    if norm:
        s = norm["success_given_expert_success"]
        parts += [f"Success on the entries the expert solves: {fmt_stat(s, True)} {fmt_ci(s, True)} (n = {s['n']}).",
                  ""]
    parts += ["## Strata", "", "speed: band of the primary obstacle's speed over the UAV's (faster: > 1.05).", "",
              md_table(["stratum", "n", "success", "95 % CI", "separation loss", "95 % CI", "min separation [m]"],
                        strata_rows(result)), "",
              "## End reasons", "",
              "Why each episode ended: count (rate). A loss beats the arrival of other UAVs; an obstacle loss "
              "beats a friendly one in the same step; timeout = no loss and not every UAV arrived.", "",
              md_table(END_REASON_HEADER, end_reason_rows(result)), ""]
    if result.get("expert_agreement"):
        ag = result["expert_agreement"]
        parts += ["## Expert agreement", "",
                  f"{ag['decisions']} decisions, {ag['avoid_decisions']} with the expert shadow avoiding "
                  f"({ag['plane_decisions']} in plane H or V).", "",
                  md_table(["statistic", "value", "95 % CI", "n"], agreement_rows(result)), ""]
    return "\n".join(parts)


def print_tables(result: dict) -> None:
    """The overall, strata and agreement tables on the terminal (rich)."""
    from rich.console import Console
    from rich.table import Table

    console = Console(width=140)
    table = Table(title=f"{result['policy']} on {result['suite']} ({result['n_entries']} entries)")
    for col in ("metric", "value", "95 % CI", "n", "/ expert"):
        table.add_column(col, justify="left" if col == "metric" else "right")
    for r in overall_rows(result):
        table.add_row(*r)
    console.print(table)
    strata = Table(title="strata")
    for col in ("stratum", "n", "success", "95 % CI", "separation loss", "95 % CI", "min separation [m]"):
        strata.add_column(col, justify="left" if col == "stratum" else "right")
    for r in strata_rows(result):
        strata.add_row(*r)
    console.print(strata)
    if result.get("expert_agreement"):
        ag = Table(title="expert agreement")
        for col in ("statistic", "value", "95 % CI", "n"):
            ag.add_column(col)
        for r in agreement_rows(result):
            ag.add_row(*r)
        console.print(ag)


# ---------------------------------------------------------------------------------------------
# command line
def cmd_evaluate(args) -> int:
    from .cli_args import check_out_dir

    check_args(args.suite, args.workers, args.limit)
    out = check_out_dir(args.out if args.out else Path("reports/eval") / f"{policy_label(args.policy)}_{args.suite}")
    result = evaluate(args.policy, args.suite, workers=args.workers, limit=args.limit, out=out, backend=args.backend)
    print_tables(result)
    print(f"{result['n_entries']} entries in {result['seconds']:.1f} s with {args.workers} worker(s)")
    print("wrote " + ", ".join(str(f) for f in result["files"]))
    return 0


def register(subparsers) -> None:
    """Add ``uav-formation evaluate`` to the CLI's subparsers."""
    from .policies import policy_choices

    p = subparsers.add_parser("evaluate", help="run a policy on a frozen suite: metrics with 95 %% intervals")
    p.add_argument("--policy", required=True, help=f"one of {', '.join(policy_choices())}, or a model zip path; "
                                                   "shield:NAME: any of them behind the safety shield")
    p.add_argument("--suite", required=True, help=f"one of {', '.join(SUITES)}")
    p.add_argument("--workers", type=int, default=1, help="processes (default 1)")
    p.add_argument("--backend", choices=BACKENDS, default="process",
                   help="process (default) or ray: chunks as Ray tasks (needs the ray extra)")
    p.add_argument("--limit", type=int, default=None, help="only the first N entries")
    p.add_argument("--out", default=None, help="output folder (default reports/eval/<policy>_<suite>)")
    p.set_defaults(func=cmd_evaluate)
