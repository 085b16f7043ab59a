"""Output of an evaluation: results.csv / .json / .md, the markdown tables and the terminal tables.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

from uav_formation_env.batch_env import END_REASONS

from .metrics import AGREEMENT_KEYS, METRICS, RATE_METRICS


def fmt_intervention(agg: dict) -> str:
    """'overridden x % of UAV-decisions, y % of entries' of an aggregate ('-' for an unshielded policy)."""
    iv = agg.get("intervention")
    if iv is None:
        return "-"
    return (f"{fmt_stat(iv['override_share'], True)} of UAV-decisions, {fmt_stat(iv['intervened_rate'], True)} "
            f"{fmt_ci(iv['intervened_rate'], True)} of entries")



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
