"""Metrics of evaluated entries: aggregates with 95 % intervals, end reasons, strata, the expert
normalisation and agreement (``training.evaluate`` computes them, ``compare`` and ``montecarlo`` read them).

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

import math
from collections import defaultdict

import numpy as np

from uav_formation_env.batch_env import END_REASONS, end_reason

from .intervals import Z95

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
