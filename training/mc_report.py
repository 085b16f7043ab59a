"""The Monte Carlo report: from a run's rows (policy and ``goal`` on each encounter) to report.json,
report.md and the plots, deterministic in the rows (see docs/montecarlo.md).

Overall and per stratum (label, approach, speed band, obstacle count, formation size): the
loss-of-separation probability with a Clopper-Pearson 95 % interval, the paired risk ratio against
``goal``, success and time-out rates; the label table (S_paper / S_dec at detection against the
outcome) and the friendly-separation losses.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np

from .intervals import paired_risk_ratio, rate
from .report_md import md_table

#: Report strata: name -> row column.
STRATA = {"label": "envelope_label", "approach": "approach", "speed_band": "speed_band",
          "obstacles": "n_obstacles", "formation_size": "n_uavs"}


def _pairs(rows: list[dict]) -> list[tuple[dict, dict]]:
    """(policy row, goal row) per encounter, in encounter order."""
    by = defaultdict(dict)
    for r in rows:
        by[r["index"]][r["role"]] = r
    return [(by[i]["policy"], by[i]["goal"]) for i in sorted(by)]


def _block(pairs: list[tuple[dict, dict]]) -> dict:
    p_loss = [p["separation_loss"] for p, _ in pairs]
    g_loss = [g["separation_loss"] for _, g in pairs]
    return {"n": len(pairs), "loss": rate(p_loss), "goal_loss": rate(g_loss),
            "risk_ratio": paired_risk_ratio(p_loss, g_loss),
            "success": rate([p["success"] for p, _ in pairs]),
            "timeout": rate([p["end_reason"] == "timeout" for p, _ in pairs]),
            "obstacle_loss": rate([p["separation_loss_obstacle"] > 0 for p, _ in pairs]),
            "friendly_loss": rate([p["separation_loss_friendly"] > 0 for p, _ in pairs])}


def _sign(v) -> str:
    return "undefined" if v is None else ("> 0" if v > 0 else "<= 0")


def label_table(pairs: list[tuple[dict, dict]]) -> dict:
    """Per avoidability label: n, solved by the policy / by the policy or goal, lost by the policy /
    by goal; and confusion tables of S_paper_h and S_dec at detection (> 0, <= 0, undefined)
    against a loss by the policy."""
    labels = defaultdict(list)
    for p, g in pairs:
        labels[p["envelope_label"]].append((p, g))
    per_label = {lab: {"n": len(ps), "solved": sum(p["success"] for p, _ in ps),
                       "solved_by_either": sum(p["success"] or g["success"] for p, g in ps),
                       "lost": sum(p["separation_loss"] for p, _ in ps),
                       "goal_lost": sum(g["separation_loss"] for _, g in ps)} for lab, ps in sorted(labels.items())}
    confusion = {}
    for key in ("S_paper_h", "S_dec"):
        cells = defaultdict(lambda: {"loss": 0, "no_loss": 0})
        for p, _ in pairs:
            cells[_sign(p[key])]["loss" if p["separation_loss"] else "no_loss"] += 1
        confusion[key] = {s: {**c, "loss_rate": rate([True] * c["loss"] + [False] * c["no_loss"])}
                          for s, c in sorted(cells.items())}
    return {"per_label": per_label, "confusion": confusion}


def friendly_section(pairs: list[tuple[dict, dict]], d_fs: float, radius: float, d_rg: float) -> dict:
    """Friendly-separation losses (UAV-UAV < EpisodeConfig.friendly_radius) of the policy: where
    (strata; in open sky, no obstacle within ``d_rg`` of the UAV at its loss, or beside one: the row's
    ``friendly_loss_obstacle_m``), whether the episode had a split (an avoidance in progress or done), whether
    ``goal`` lost friendly separation on the same encounter (else the avoidance caused it), and how many
    formation encounters came within d_FS."""
    multi = [(p, g) for p, g in pairs if p["n_uavs"] >= 2]
    lost = [(p, g) for p, g in multi if p["separation_loss_friendly"] > 0]
    strata = {name: dict(sorted(_count(lost, col).items(), key=lambda kv: str(kv[0])))
              for name, col in STRATA.items()}
    within = lambda rows: [r["min_separation_uav_m"] is not None and r["min_separation_uav_m"] < d_fs for r in rows]
    return {"formation_encounters": len(multi), "friendly_radius_m": radius, "d_fs_m": d_fs,
            "lost": rate([p["separation_loss_friendly"] > 0 for p, _ in multi]),
            "goal_lost": rate([g["separation_loss_friendly"] > 0 for _, g in multi]),
            "end_reason_friendly": sum(p["end_reason"] == "friendly_loss" for p, _ in lost),
            "with_split": sum(p["splits"] > 0 for p, _ in lost),
            "goal_also_lost": sum(g["separation_loss_friendly"] > 0 for _, g in lost),
            "loss_time_after_detection_s": _after_detection(lost),
            "where": _where(lost, d_rg),
            "policy_within_d_fs": rate(within([p for p, _ in multi])),
            "goal_within_d_fs": rate(within([g for _, g in multi])),
            "by_stratum": strata}


def _where(lost, d_rg: float) -> dict:
    """How many friendly losses happened in open sky (the UAV's nearest obstacle at or beyond ``d_rg`` at its
    loss, or no obstacle at all: None), beside an obstacle (within ``d_rg``), or unknown (rows written before the
    column existed: no such key)."""
    key = "friendly_loss_obstacle_m"
    d = [p[key] for p, _ in lost if key in p]
    return {"d_rg_m": d_rg, "open_sky": sum(x is None or x >= d_rg for x in d),
            "near_obstacle": sum(x is not None and x < d_rg for x in d), "unknown": len(lost) - len(d)}


def _after_detection(lost) -> dict:
    """When the friendly losses that ended an episode happened (with terminate_on_loss the episode
    ends at the loss, so its length is the loss time): before the first detection, within 60 s
    after it, later; and the median time after detection [s]."""
    dt = [p["episode_length_s"] - p["t_detect"] for p, _ in lost
          if p["end_reason"] == "friendly_loss" and p["t_detect"] is not None]
    return {"n": len(dt), "before_detection": sum(d < 0 for d in dt), "within_60_s": sum(0 <= d <= 60 for d in dt),
            "later": sum(d > 60 for d in dt), "median_s": round(float(np.median(dt)), 1) if dt else None}


def _count(pairs, col) -> dict:
    out: dict = defaultdict(int)
    for p, _ in pairs:
        out[p[col]] += 1
    return dict(out)


def summarise(rows: list[dict], settings: dict, config) -> dict:
    """The report of a run's rows (deterministic in the rows)."""
    pairs = _pairs(rows)
    strata = {}
    for name, col in STRATA.items():
        groups = defaultdict(list)
        for pair in pairs:
            groups[pair[0][col]].append(pair)
        strata[name] = {str(k): _block(v) for k, v in sorted(groups.items(), key=lambda kv: str(kv[0]))}
    min_sep = lambda role: [r["min_separation_obstacle_m"] for p, g in pairs for r in ((p, g)[role],)
                            if r["min_separation_obstacle_m"] is not None]
    return {"settings": settings, "d_c_m": config.sensor.d_c, "overall": _block(pairs), "strata": strata,
            "labels": label_table(pairs),
            "friendly": friendly_section(pairs, config.formation.d_fs, config.episode.friendly_radius,
                                         config.sensor.d_rg),
            "min_separation_quantiles_m": {role: _quantiles(min_sep(i)) for i, role in enumerate(("policy", "goal"))}}


def _quantiles(x: list[float]) -> dict | None:
    if not x:
        return None
    q = np.quantile(np.asarray(x), [0.01, 0.05, 0.5])
    return {"p01": round(float(q[0]), 1), "p05": round(float(q[1]), 1), "median": round(float(q[2]), 1)}


def pct(stat: dict) -> str:
    if stat["rate"] is None:
        return "-"
    lo, hi = stat["ci"]
    return f"{100 * stat['rate']:.2f} % [{100 * lo:.2f}, {100 * hi:.2f}] ({stat['k']}/{stat['n']})"


def risk_ratio_text(rr: dict) -> str:
    if rr["estimate"] is None:
        return "undefined (goal: no loss)"
    lo, hi = rr["ci"]
    return f"{rr['estimate']:.3f} [{lo:.3f}, {hi:.3f}]"


def _block_cells(b: dict) -> list[str]:
    return [str(b["n"]), pct(b["loss"]), pct(b["goal_loss"]), risk_ratio_text(b["risk_ratio"]), pct(b["success"]),
            pct(b["timeout"])]


BLOCK_HEADER = ["n", "P(loss) policy [95 % CP]", "P(loss) goal [95 % CP]", "risk ratio [95 %]", "success",
                "timeout"]


def markdown_report(rep: dict) -> str:
    """report.md: the numbers of report.json as tables, with the plots."""
    s = rep["settings"]
    lines = [f"# Monte Carlo: {s['policy']} against {s['counterfactual']}", "",
             f"{s['encounters']} encounters, preset `{s['preset']}`, --set {s['set'] or 'none'}, seed {s['seed']}, "
             f"batches of {s['batch']}. Loss of separation: a UAV within d_C = {rep['d_c_m']:.0f} m of an obstacle "
             f"or two UAVs within {rep['friendly']['friendly_radius_m']:.0f} m. Intervals: Clopper-Pearson 95 %; "
             "risk ratio: paired log method (docs/montecarlo.md).", "", "## Overall", "",
             md_table(BLOCK_HEADER, [_block_cells(rep["overall"])]), ""]
    for name, groups in rep["strata"].items():
        lines += [f"## By {name.replace('_', ' ')}", "",
                  md_table([name] + BLOCK_HEADER, [[k] + _block_cells(b) for k, b in groups.items()]), ""]
    lines += ["![loss per stratum](loss_by_stratum.png)", "", "## Minimum separation", "",
              md_table(["run", "1 %", "5 %", "median"],
                       [[r] + ([f"{q[k]:.0f} m" for k in ("p01", "p05", "median")] if q else ["-"] * 3)
                        for r, q in rep["min_separation_quantiles_m"].items()]),
              "", "![minimum separation](min_separation.png)", ""]
    lab = rep["labels"]
    lines += ["## Avoidability label", "",
              md_table(["label", "n", "solved (policy)", "solved (policy or goal)", "lost (policy)", "lost (goal)"],
                       [[k, str(v["n"]), str(v["solved"]), str(v["solved_by_either"]), str(v["lost"]),
                         str(v["goal_lost"])] for k, v in lab["per_label"].items()]), ""]
    for key, cells in lab["confusion"].items():
        lines += [f"{key} at detection against a loss by the policy:", "",
                  md_table([key, "loss", "no loss", "P(loss) [95 % CP]"],
                           [[k, str(c["loss"]), str(c["no_loss"]), pct(c["loss_rate"])] for k, c in cells.items()]),
                  ""]
    fr = rep["friendly"]
    ad = fr["loss_time_after_detection_s"]
    lines += ["## Friendly separation", "",
              f"Of {fr['formation_encounters']} encounters with two or more UAVs, the policy lost friendly separation "
              f"(< {fr['friendly_radius_m']:.0f} m) in {pct(fr['lost'])}, goal in {pct(fr['goal_lost'])}. "
              f"Of the policy's {fr['lost']['k']}: {fr['end_reason_friendly']} ended the episode as a friendly loss, "
              f"{fr['with_split']} had a split (a member split off to avoid), {fr['goal_also_lost']} were lost "
              f"under goal too (so {fr['lost']['k'] - fr['goal_also_lost']} come from the avoidance, not from "
              f"straight formation flight). Within d_FS = {fr['d_fs_m']:.0f} m: policy "
              f"{pct(fr['policy_within_d_fs'])}, goal {pct(fr['goal_within_d_fs'])}.", "",
              "When (the losses that ended an episode, from the first detection in straight flight): "
              f"{ad['before_detection']} before it, {ad['within_60_s']} within 60 s after it, {ad['later']} later "
              f"(median {ad['median_s']} s after).", ""]
    wh = fr["where"]
    unknown = f", {wh['unknown']} unknown (rows without the column)" if wh["unknown"] else ""
    lines += [f"Where (the UAV's nearest obstacle at its loss): {wh['open_sky']} in open sky (none within d_RG = "
              f"{wh['d_rg_m']:.0f} m: formation flight, a rejoin, a new leader's turn), {wh['near_obstacle']} "
              f"beside an obstacle (an avoidance or split in progress){unknown}.", ""]
    for name, counts in fr["by_stratum"].items():
        if counts:
            lines.append(f"- by {name.replace('_', ' ')}: " + ", ".join(f"{k}: {v}" for k, v in counts.items()))
    return "\n".join(lines) + "\n"


def plot_report(rep: dict, rows: list[dict], out: Path) -> list[Path]:
    """loss_by_stratum.png (loss rate with CP intervals, policy and goal) and min_separation.png
    (histograms of the minimum UAV-obstacle and UAV-UAV distances, policy and goal)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(rep["strata"])
    fig, axes = plt.subplots(1, len(names), figsize=(4 * len(names), 3.6), squeeze=False)
    for ax, name in zip(axes[0], names):
        groups = rep["strata"][name]
        x = np.arange(len(groups))
        for dx, key, lab in ((-0.15, "loss", "policy"), (0.15, "goal_loss", "goal")):
            r = np.array([b[key]["rate"] for b in groups.values()])
            ci = np.array([b[key]["ci"] for b in groups.values()]).reshape(-1, 2)
            ax.errorbar(x + dx, r, yerr=[r - ci[:, 0], ci[:, 1] - r], fmt="o", capsize=3, label=lab)
        ax.set_xticks(x, list(groups), rotation=45, ha="right", fontsize=8)
        ax.set_title(name.replace("_", " "))
        ax.set_ylim(0, 1)
    axes[0][0].set_ylabel("P(loss of separation)")
    axes[0][0].legend()
    fig.tight_layout()
    files = [out / "loss_by_stratum.png", out / "min_separation.png"]
    fig.savefig(files[0], dpi=90)
    plt.close(fig)
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6))
    fr = rep["friendly"]
    for ax, key, what, lines in (
            (axes[0], "min_separation_obstacle_m", "UAV-obstacle", {"d_C": rep["d_c_m"]}),
            (axes[1], "min_separation_uav_m", "UAV-UAV", {"friendly radius": fr["friendly_radius_m"],
                                                          "d_FS": fr["d_fs_m"]})):
        data = {role: np.array([r[key] for r in rows if r["role"] == role and r[key] is not None])
                for role in ("policy", "goal")}
        pooled = np.concatenate(list(data.values()))
        if pooled.size:
            # most encounters sit near the thresholds: the range spans the data up to its 99th percentile
            lo, hi = min(pooled.min(), *lines.values()), max(np.quantile(pooled, 0.99), *lines.values()) * 1.05
            for role, d in data.items():
                ax.hist(np.minimum(d, hi), bins=60, range=(lo, hi), histtype="step", label=f"{role} ({d.size})")
        for (name, x), ls in zip(lines.items(), ("--", ":")):
            ax.axvline(x, color="k", ls=ls, label=name)
        ax.set_xlabel(f"minimum {what} distance [m] (above the 99th percentile: last bin)")
        ax.set_ylabel("encounters")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(files[1], dpi=90)
    plt.close(fig)
    return files


def write_report(rep: dict, rows: list[dict], out: Path, plots: bool = True) -> list[Path]:
    """report.json, report.md and (with ``plots``) the figures in ``out``."""
    (out / "report.json").write_text(json.dumps(rep, indent=1))
    (out / "report.md").write_text(markdown_report(rep))
    return [out / "report.json", out / "report.md", *(plot_report(rep, rows, out) if plots else [])]
