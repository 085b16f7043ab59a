"""Compare every available policy on one suite: ``uav-formation compare --suite NAME``.

Evaluates the expert (always, first: the reference of the normalised scores), the baselines that
are installed (search, goal, apf, orca with its extra) and the shipped learned models (bc_dagger,
ppo) whose zips exist, or the list given with ``--policies``, each with
:func:`training.evaluate.evaluate` (written to ``OUT/<policy>/results.*``). Then it writes:

* ``summary.json``: ``{policy: {metric: value, metric + "_ci95": [lo, hi]}}`` for the metrics of
  :data:`SUMMARY_METRICS` over all entries (and, for a ``shield:NAME`` policy,
  ``shield_override_share`` and ``shield_intervened_rate``, ``training.metrics.intervention``):

  - ``success_rate``: fraction of entries where every UAV arrived (its goal region; under the v1
    ``formation`` rule also its slot once its leader has arrived) with no loss of separation
    (Wilson interval);
  - ``separation_loss_rate``: fraction with any loss of separation, obstacle (< d_C) or friendly
    (UAV-UAV < friendly radius) (Wilson);
  - ``min_separation_m``: mean over entries of the episode's minimum distance from any UAV to any
    obstacle [m] (bootstrap);
  - ``formation_error_m``: mean over entries with >= 2 UAVs of the episode-mean formation shape
    error (mean |d_ij - d0_ij|) [m];
  - ``time_to_goal_s``: mean over successful entries of the time the last UAV arrived [s];
  - ``path_efficiency``: mean over entries with an arrival of the arrived UAVs' path length over
    (straight-line distance - goal radius) (1 = straight);
  - ``control_effort``: mean over entries of the mean squared normalised action.

* ``report.md`` with ``metrics_overall.png`` and ``metrics_faster.png`` (bars with 95 % intervals,
  all entries and the faster-obstacle stratum), ``learning_curves.png`` (the learned policies'
  ``progress.csv``, when a learned policy is compared), ``trajectories_<policy>.png`` (top and side
  view of the expert and that policy flying the same encounter, re-run recording every decision)
  and ``encounter.gif`` (that encounter animated).
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

from uav_formation_env.suites import DEFAULT_SUITE, SUITES, base_config

from .evaluate import check_args, evaluate, suite_entries
from .metrics import RATE_METRICS
from .policies import (
    SHIELD_PREFIX,
    SHIPPED_MODELS,
    available_baselines,
    available_models,
    baseline_names,
    is_learned,
    policy_label,
    resolve_policy,
)
from .report_md import END_REASON_HEADER, METRIC_LABELS, end_reason_rows, fmt_ci, fmt_intervention, fmt_stat, md_table
from .runner import run_entries

SUMMARY_METRICS = ("success_rate", "separation_loss_rate", "min_separation_m", "formation_error_m",
                   "time_to_goal_s", "path_efficiency", "control_effort")


def default_policies() -> tuple[list[str], list[str]]:
    """(every policy that can run here, notices about the ones that cannot): the installed baselines,
    the shipped models and ``shield:ppo``."""
    notices = []
    have = available_baselines()
    names = [n for n in baseline_names() if n in have]
    missing = [n for n in baseline_names() if n not in have]
    if missing:
        notices.append(f"not installed here: {', '.join(missing)} (orca needs its optional extra)")
    models = available_models()
    for name, path in SHIPPED_MODELS.items():
        if name not in models:
            notices.append(f"no learned model {name!r}: {path} is missing or training.learned does not import")
    shielded = [SHIELD_PREFIX + "ppo"] if "ppo" in models else []  # the best learned model behind the shield
    return names + models + shielded, notices


def _parse_policies(text: str | None) -> list[str] | None:
    if text is None:
        return None
    names = [p.strip() for p in text.split(",") if p.strip()]
    if not names:
        raise ValueError(f"--policies must list at least one policy, got {text!r}")
    if len(set(names)) != len(names):
        raise ValueError(f"--policies lists a policy twice: {text!r}")
    return names


def _progress_file(spec: str) -> Path | None:
    """The ``progress.csv`` of a learned policy's run folder (None without one)."""
    if spec in SHIPPED_MODELS:
        folder = SHIPPED_MODELS[spec].parent
    else:
        path = Path(spec)
        folder = path if path.is_dir() else path.parent
    file = folder / "progress.csv"
    return file if file.is_file() else None


def pick_encounter(rows: list[dict]) -> int:
    """Index (into ``rows``) of the encounter to draw: the first faster-obstacle encounter of a
    formation that the expert solves, else the first faster one, else the first with an obstacle."""
    tests = (lambda r: r["speed_band"] == "faster" and r["n_uavs"] >= 2 and r["success"],
             lambda r: r["speed_band"] == "faster" and r["n_uavs"] >= 2,
             lambda r: r["speed_band"] == "faster",
             lambda r: r["n_obstacles"] > 0)
    for test in tests:
        for i, r in enumerate(rows):
            if test(r):
                return i
    return 0


def _outcome(row: dict) -> str:
    if row["success"]:
        return f"success in {row['time_to_goal_s']:.0f} s"
    if row["separation_loss"]:
        return "separation lost"
    return "time limit"


def _summary(aggs: dict) -> dict:
    out = {p: {k: v for m in SUMMARY_METRICS for k, v in ((m, agg[m]["value"]), (m + "_ci95", agg[m]["ci95"]))}
           for p, agg in aggs.items()}
    for p, agg in aggs.items():   # a shielded policy: how often the shield intervened
        for key, stat in (agg.get("intervention") or {}).items():
            out[p][f"shield_{key}"], out[p][f"shield_{key}_ci95"] = stat["value"], stat["ci95"]
    return out


def compare(suite: str, out="reports/compare", workers: int = 1, limit: int | None = None,
            policies: list[str] | None = None, log=print, reuse: bool = False) -> dict:
    """Evaluate the policies on ``suite`` and write the comparison report into ``out``.

    Args:
        suite: a suite name; workers, limit: as :func:`training.evaluate.evaluate`.
        policies: names, model paths or policy objects (default: every available policy); the
            expert is always evaluated first, as the reference.
        log: where notices and progress lines go.
        reuse: take each policy's rows from ``out/<policy>/rows.json`` of an earlier run on the same
            suite entries when there are any (``evaluate(reuse=True)``); the others are flown.

    Returns:
        The summary dict (as ``summary.json``) under ``"summary"``, and ``"files"``: what was written.

    Raises:
        ValueError: unknown suite or policy, bad workers / limit.
    """
    from . import report_plots  # matplotlib: only when a report is drawn
    from .cli_args import check_out_dir

    check_args(suite, workers, limit)
    out = check_out_dir(out)  # before any evaluation runs
    if policies is None:
        policies, notices = default_policies()
        for n in notices:
            log(f"notice: {n}")
    policies = ["expert"] + [p for p in policies if p != "expert"]
    # every name checked before the long runs; a policy object is used as it is
    specs = {}
    for p in policies:
        label = policy_label(p) if isinstance(p, str) else getattr(p, "name", type(p).__name__)
        if label in specs:
            raise ValueError(f"two policies are named {label!r}")
        specs[label] = (p, resolve_policy(p) if isinstance(p, str) else p)
    out.mkdir(parents=True, exist_ok=True)
    results, files = {}, []
    for name, (spec, _) in specs.items():
        log(f"evaluating {name} on {suite} ...")
        expert_rows = results["expert"]["rows"] if "expert" in results else None
        res = evaluate(spec, suite, workers=workers, limit=limit, out=out / name, expert_rows=expert_rows,
                       reuse=reuse)
        flown = "" if res["seconds"] is None else f" (flown in {res['seconds']:.1f} s)"
        how = f"reused from {out / name / 'rows.json'}{flown}" if res["reused"] else f"in {res['seconds']:.1f} s"
        log(f"  {name}: {res['n_entries']} entries {how}")
        results[name] = res
        files += res["files"]
    summary = _summary({n: r["overall"] for n, r in results.items()})
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    files.append(out / "summary.json")
    figs = {}
    figs["overall"] = report_plots.metric_bars(
        {n: r["overall"] for n, r in results.items()}, list(SUMMARY_METRICS), METRIC_LABELS,
        out / "metrics_overall.png", f"{suite}: all {results['expert']['n_entries']} entries", set(RATE_METRICS))
    faster = {n: r["by_speed_band"].get("faster") for n, r in results.items()}
    if all(v is not None for v in faster.values()):
        figs["faster"] = report_plots.metric_bars(
            faster, list(SUMMARY_METRICS), METRIC_LABELS, out / "metrics_faster.png",
            f"{suite}: primary obstacle faster than the UAV ({faster['expert']['success_rate']['n']} entries)",
            set(RATE_METRICS))
    learned = [n for n, (_, pol) in specs.items() if is_learned(pol)]
    runs = {n: f for n in learned if isinstance(specs[n][0], str) and (f := _progress_file(specs[n][0]))}
    if runs:
        figs["learning"] = report_plots.learning_curves(runs, out / "learning_curves.png")
    # the same encounter flown by the expert and by each learned policy (or search, or whatever else runs)
    others = learned or [n for n in specs if n == "search"] or [n for n in specs if n != "expert"][:1]
    entries = suite_entries(suite, limit)
    pick = pick_encounter(results["expert"]["rows"])
    sc, overrides = entries[pick]
    config = base_config(overrides)
    trajs, outcomes = {}, {}
    for name in ["expert"] + others:
        row = run_entries(copy.deepcopy(specs[name][1]), [sc], config, record=True, shadow=False)[0]
        trajs[name] = row.pop("trajectory")
        outcomes[name] = _outcome(row)
    d_c = config.sensor.d_c
    desc = f"{sc.name} ({results['expert']['rows'][pick]['approach']}, {results['expert']['rows'][pick]['speed_band']})"
    figs["trajectories"] = []
    for name in others or ["expert"]:
        pair = {"expert": trajs["expert"], name: trajs[name]}
        title = desc + "; " + ", ".join(f"{k}: {outcomes[k]}" for k in pair)
        figs["trajectories"].append(report_plots.trajectory_overlay(
            pair, sc.goal, d_c, out / f"trajectories_{name}.png", title))
    figs["gif"] = report_plots.encounter_gif(trajs, sc.goal, d_c, out / "encounter.gif", sc.name)
    files += [figs["overall"], figs.get("faster"), figs.get("learning"), *figs["trajectories"], figs["gif"]]
    files = [f for f in files if f is not None]
    (out / "report.md").write_text(_report(suite, results, figs, desc, outcomes, limit))
    files.append(out / "report.md")
    return {"summary": summary, "files": files, "results": results}


def _policy_table(aggs: dict) -> str:
    header = ["policy"] + [METRIC_LABELS[m] for m in SUMMARY_METRICS]
    cell = lambda s, pct: "-" if s["value"] is None else f"{fmt_stat(s, pct)} {fmt_ci(s, pct)} (n={s['n']})"
    rows = [[name] + [cell(a[m], m in RATE_METRICS) for m in SUMMARY_METRICS] for name, a in aggs.items()]
    return md_table(header, rows)


SAFETY_HEADER = ["policy", "success", "loss: obstacle", "loss: friendly", "loss on label=feasible", "time-outs",
                 "shield overrides"]


def safety_rows(results: dict) -> list[list[str]]:
    """Per policy: success, the obstacle and friendly loss rates, the loss rate (any) on the feasible
    stratum, each with its 95 % interval, the time-outs (count) and, for a shielded policy, how
    often its shield overrode it (share of UAV-decisions, share of entries): safety beside
    success, as the README's table shows it."""
    rows = []
    for name, r in results.items():
        o = r["overall"]
        feasible = r["by_label"].get("feasible")
        cell = lambda s: f"{fmt_stat(s, True)} {fmt_ci(s, True)}"
        rows.append([name, cell(o["success_rate"]), cell(o["separation_loss_obstacle_rate"]),
                     cell(o["separation_loss_friendly_rate"]),
                     "-" if feasible is None else f"{cell(feasible['separation_loss_rate'])} "
                                                  f"(n={feasible['separation_loss_rate']['n']})",
                     str(o["end_reasons"]["counts"]["timeout"]), fmt_intervention(o)])
    return rows


def _report(suite, results, figs, desc, outcomes, limit) -> str:
    n = results["expert"]["n_entries"]
    parts = [f"# Policy comparison on {suite}", "",
             f"{n} entries{'' if limit is None else f' (the first {limit})'}; every policy flies the same "
             "encounters. Value [95 % interval] (n = entries that have the metric). Rates: Wilson score "
             "interval; means: percentile bootstrap over entries (2,000 resamples, seed 0).", "",
             "Metrics: success = every UAV arrives (its goal region, or under the v1 formation rule its slot once "
             "its leader has arrived) with no loss of separation; separation "
             "loss = a UAV within d_C of an obstacle or two UAVs within the friendly radius; min separation = "
             "mean over entries of the minimum UAV-obstacle distance; formation error = mean over entries "
             "(>= 2 UAVs) of the episode-mean formation shape error; time to goal = mean over successful "
             "entries; path efficiency = path length / (straight line - goal radius) over entries with an "
             "arrival; control effort = mean squared normalised action.", "",
             "## Safety and success", "", "Share of entries with a loss of separation to an obstacle (< d_C) and "
             "between UAVs (< the friendly radius), and on the entries some single manoeuvre keeps clear "
             "(label=feasible), beside success; value [95 % Wilson interval]. Shield overrides (shield:NAME "
             "policies): the share of UAV-decisions the search flew instead of the wrapped policy, and the "
             "share of entries with any override.", "",
             md_table(SAFETY_HEADER, safety_rows(results)), "",
             "## All entries", "", _policy_table({k: r["overall"] for k, r in results.items()}), "",
             f"![metrics]({figs['overall'].name})", ""]
    if "faster" in figs:
        parts += ["## Primary obstacle faster than the UAV", "",
                  "The stratum where the paper's method fails (spec section 9).", "",
                  _policy_table({k: r["by_speed_band"]["faster"] for k, r in results.items()}), "",
                  f"![faster]({figs['faster'].name})", ""]
    else:
        parts += ["No entry of this subset has a primary obstacle faster than the UAV.", ""]
    parts += ["## End reasons", "",
              "Why each episode ended, per policy and stratum: count (rate). A loss beats the arrival of other "
              "UAVs; an obstacle loss beats a friendly one in the same step; timeout = no loss and not every "
              "UAV arrived within the entry's time limit.", ""]
    for name, r in results.items():
        parts += [f"### {name}", "", md_table(END_REASON_HEADER, end_reason_rows(r)), ""]
    rows = []
    for name, r in results.items():
        norm = r["normalised"]
        s = norm["success_given_expert_success"]
        rows.append([name, "-" if norm["overall"]["success_rate"] is None else f"{norm['overall']['success_rate']:.3f}",
                     f"{fmt_stat(s, True)} {fmt_ci(s, True)} (n={s['n']})"])
    parts += ["## Normalised by the expert", "",
              md_table(["policy", "success rate / expert's", "success where the expert succeeds"], rows), ""]
    agree = {k: r["expert_agreement"] for k, r in results.items() if r.get("expert_agreement")}
    if agree:
        keys = ("mae_heading", "mae_flight_path", "same_side", "same_plane")
        parts += ["## Expert agreement (learned policies)", "",
                  "An expert shadow acts on the learner's states at every decision; mean |a - e| per channel, "
                  "and where the shadow avoids, the fraction with the same side and plane (training/evaluate.py).",
                  "", md_table(["policy"] + list(keys),
                                [[k] + [f"{fmt_stat(a[x], x.startswith('same'))} {fmt_ci(a[x], x.startswith('same'))}"
                                        for x in keys] for k, a in agree.items()]), ""]
    if "learning" in figs:
        parts += ["## Learning curves", "", f"![learning curves]({figs['learning'].name})", ""]
    else:
        parts += ["## Learning curves", "", "No learned policy with a progress.csv in this comparison.", ""]
    parts += ["## One encounter", "", f"{desc}: " + "; ".join(f"{k} {v}" for k, v in outcomes.items()) + ".", ""]
    parts += [f"![trajectories]({f.name})" for f in figs["trajectories"]]
    parts += ["", f"![encounter]({figs['gif'].name})", "",
              "Per-policy tables (overall, strata, agreement): " +
              ", ".join(f"[{k}]({k}/results.md)" for k in results) + ".", ""]
    return "\n".join(parts)


def cmd_compare(args) -> int:
    policies = _parse_policies(args.policies)
    res = compare(args.suite, out=args.out, workers=args.workers, limit=args.limit, policies=policies,
                  reuse=args.reuse)
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"compare on {args.suite}")
    table.add_column("policy")
    for m in SUMMARY_METRICS:
        table.add_column(METRIC_LABELS[m], justify="right")
    for name, r in res["results"].items():
        table.add_row(name, *[fmt_stat(r["overall"][m], m in RATE_METRICS) for m in SUMMARY_METRICS])
    Console(width=160).print(table)
    print("wrote " + ", ".join(str(f) for f in res["files"]))
    return 0


def register(subparsers) -> None:
    """Add ``uav-formation compare`` to the CLI's subparsers."""
    p = subparsers.add_parser("compare", help="evaluate every available policy on a suite; report.md with figures")
    p.add_argument("--suite", default=DEFAULT_SUITE,
                   help=f"one of {', '.join(SUITES)} (default {DEFAULT_SUITE})")
    p.add_argument("--out", default="reports/compare", help="output folder (default reports/compare)")
    p.add_argument("--workers", type=int, default=2, help="processes per evaluation (default 2)")
    p.add_argument("--limit", type=int, default=None, help="only the first N entries")
    p.add_argument("--policies", default=None,
                   help="comma-separated names or model paths (default: every available policy; the expert is "
                        "always included as the reference)")
    p.add_argument("--reuse", action="store_true",
                   help="take a policy's rows from OUT/<policy>/rows.json of an earlier run on the same entries "
                        "instead of flying them again (add a policy to a comparison; re-run after a code change)")
    p.set_defaults(func=cmd_compare)
