"""Robustness sweeps: ``uav-formation sweep``.

For each value of one perturbation parameter (``PARAMS``: delay, sensing noise (raw, or through the
tracker of ``PerturbationConfig.track``), communication loss,
a UAV failure, manoeuvring obstacles), the same encounters (``batch_runs.draw_batch``: one seed
for every value and policy, so the comparison is paired) are flown by each policy. The report
gives per value and policy the loss-of-separation probability (any, obstacle, friendly) with
Clopper-Pearson 95 % intervals (``intervals.rate``), success and time-out rates, as a markdown
table, a JSON of the rows and one plot (loss rate against the value, one curve per policy).

Each encounter also carries a perturbation seed (``info["seed"]``, from (seed, encounter index)),
which seeds its env's generator: the noise, the stale messages, the failing UAV and the obstacles'
turn directions are the same for every policy. Resume as montecarlo's: batch i is complete once
its size x values x policies rows are in ``rows.jsonl``; ``--resume`` with more encounters extends a
run whose encounters were a multiple of the batch. See docs/sweeps.md.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path

import numpy as np

from uav_formation_env.suites import base_config

from . import batch_runs
from .cli_args import add_batch_args, run_resumable
from .intervals import rate
from .mc_report import pct
from .policies import policy_choices, policy_label, resolve_policy
from .report_md import md_table
from .runner import run_suite_entries, worker_pool

#: Sweep parameters: name -> (unit, (low, high), whether "none" is a value, the EnvConfig overrides of
#: a value). The first value of each range is the paper's assumption (none: no failure).
NOISE_POS_M, NOISE_VEL_MS = 100.0, 2.0  #: sensing-noise std per unit of the ``noise`` factor [m], [m/s]
PARAMS = {
    "delay": ("s", (0.0, 5.0), False, lambda v: {"delay_s": v}),
    "noise": (f"x ({NOISE_POS_M:g} m, {NOISE_VEL_MS:g} m/s) std", (0.0, 20.0), False,
              lambda v: {"noise_pos": NOISE_POS_M * v, "noise_vel": NOISE_VEL_MS * v}),
    "noise_tracked": (f"x ({NOISE_POS_M:g} m, {NOISE_VEL_MS:g} m/s) std, tracked", (0.0, 20.0), False,
                      lambda v: {"noise_pos": NOISE_POS_M * v, "noise_vel": NOISE_VEL_MS * v, "track": True}),
    "comm_loss": ("probability per decision", (0.0, 1.0), False, lambda v: {"comm_loss": v}),
    "uav_failure": ("s after reset (none: no failure)", (0.0, 1e6), True, lambda v: {"failure_t": v}),
    "manoeuvre": ("deg/s", (0.0, 30.0), False, lambda v: {"turn_rate": math.radians(v)}),
}
#: What a row keeps of the evaluation row (montecarlo's columns).
RATES = {"loss": "separation_loss", "obstacle_loss": "separation_loss_obstacle",
         "friendly_loss": "separation_loss_friendly", "success": "success"}


def parse_values(param: str, texts) -> list:
    """``--values`` as numbers (and None for ``none`` where the parameter allows it), checked
    against the parameter's range and its EnvConfig (e.g. a delay a multiple of dt).

    Raises:
        ValueError: unknown parameter, no values, a repeated value, or a value outside the range,
            naming ``--param`` / ``--values``.
    """
    if param not in PARAMS:
        raise ValueError(f"--param must be one of {list(PARAMS)}, got {param!r}")
    unit, (lo, hi), none_ok, overrides = PARAMS[param]
    if not texts:
        raise ValueError("--values needs at least one value")
    allowed = f"numbers in [{lo:g}, {hi:g}] ({unit})" + (" or none" if none_ok else "")
    values = []
    for text in texts:
        if none_ok and str(text).lower() in ("none", "null"):
            v = None
        else:
            try:
                v = float(text)
            except (TypeError, ValueError):
                raise ValueError(f"--values for --param {param} must be {allowed}, got {text!r}") from None
            if not (math.isfinite(v) and lo <= v <= hi):
                raise ValueError(f"--values for --param {param} must be {allowed}, got {text!r}")
        if v in values:
            raise ValueError(f"--values: {text!r} is given twice")
        values.append(v)
    for v in values:
        try:
            base_config(overrides(v))
        except ValueError as exc:
            raise ValueError(f"--values {v!r} for --param {param}: {exc}") from None
    return values


def check_args(policies, encounters, seed, workers, batch) -> None:
    """Raise ValueError naming the first bad argument and its allowed range."""
    if not (isinstance(policies, list) and policies):
        raise ValueError(f"--policy: give at least one of {policy_choices()} or a model zip path")
    if len(set(policies)) != len(policies):
        raise ValueError(f"--policy: a policy is given twice ({policies})")
    batch_runs.check_batch_args(encounters, seed, workers, batch)


def encounter_seed(seed: int, index: int) -> int:
    """The perturbation seed of encounter ``index`` (the same for every value and policy)."""
    return int(np.random.default_rng([seed, index, 14]).integers(2**63))


def run_sweep(policies: list[str], param: str, values, encounters: int, out, seed: int = 0, workers: int = 1,
              batch: int = 100, preset: str | None = batch_runs.DEFAULT_PRESET, resume: bool = False,
              progress: bool = True, plots: bool = True, on_batch=None) -> dict:
    """Fly ``encounters`` encounters per value of ``param`` with every policy; stream rows; report.

    Args:
        policies: policy names or model paths (``training.policies.resolve_policy``).
        values: the parameter's values (strings or numbers, :func:`parse_values`).
        out: output folder: rows.jsonl, state.json, timing.json, report.json, report.md, the plot.
        resume: keep the finished batches of a run with the same settings in ``out`` (or with fewer
            encounters, a multiple of ``batch``: the run is extended).
        on_batch: called with the batch index after each batch is on disk (tests inject a crash).

    Returns:
        The report (also in ``report.json``).
    """
    check_args(policies, encounters, seed, workers, batch)
    values = parse_values(param, values)
    gen = batch_runs.generator(preset)
    for p in policies:
        resolve_policy(p)  # an unknown name or a bad model file fails here, before any flight
    out = Path(out)
    settings = {"policies": list(policies), "param": param, "values": values, "encounters": encounters,
                "seed": seed, "batch": batch, "preset": preset}
    n_batches = math.ceil(encounters / batch)
    per_encounter = len(values) * len(policies)
    done = batch_runs.open_rows(out, settings, resume, batch, encounters, per_encounter, kind="sweep", extendable=True)
    todo = [i for i in range(n_batches) if i not in done]
    size = lambda i: min(batch, encounters - i * batch)
    seconds = {policy_label(p): 0.0 for p in policies}
    flown = 0
    bar = None
    if progress:
        from tqdm import tqdm

        total = encounters * per_encounter
        bar = tqdm(total=total, initial=total - sum(size(i) for i in todo) * per_encounter, unit="enc",
                   desc=f"sweep {param}")
    pool = worker_pool(workers) if todo else None   # one pool for every batch, value and policy
    try:
        for i in todo:
            entries, _ = batch_runs.draw_batch(seed, i, size(i), gen, i * batch)
            entries = [(dataclasses.replace(sc, info={**sc.info, "seed": encounter_seed(seed, i * batch + j)}), over)
                       for j, (sc, over) in enumerate(entries)]
            lines = []
            for vi, v in enumerate(values):
                over = {**gen["overrides"], **PARAMS[param][3](v)}
                for p in policies:
                    t0 = time.perf_counter()
                    rows = run_suite_entries(p, [(sc, over) for sc, _ in entries], workers, pool=pool)
                    seconds[policy_label(p)] += time.perf_counter() - t0
                    lines += [{"index": i * batch + r["index"], "batch": i, "value_index": vi, "value": v,
                               "policy": policy_label(p), "scenario": entries[r["index"]][0].name,
                               **{k: r.get(k) for k in batch_runs.ROW_KEYS}} for r in rows]
                    if bar is not None:
                        bar.update(len(rows))
            batch_runs.append_rows(out, lines)
            flown += size(i)
            if on_batch is not None:
                on_batch(i)
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
        if bar is not None:
            bar.close()
        if flown:
            batch_runs.write_atomic(out / "timing.json", json.dumps(
                {"encounters_flown": flown, "values": len(values), "workers": workers,
                 "policy_s": {k: round(s, 2) for k, s in seconds.items()},
                 "encounters_per_s": {k: round(flown * len(values) / s, 3) if s else None
                                      for k, s in seconds.items()}}, indent=1))
    got = batch_runs.read_rows(out, batch, n_batches, encounters, per_encounter)
    all_rows = [r for i in sorted(got) for r in got[i]]
    report = summarise(all_rows, settings)
    write_report(report, out, plots)
    return report


# ---------------------------------------------------------------------------------------------
# the report
def summarise(rows: list[dict], settings: dict) -> dict:
    """Per value and policy: n and the rates of ``RATES`` and time-outs (deterministic in the rows)."""
    labels = [policy_label(p) for p in settings["policies"]]
    table = []
    for vi, v in enumerate(settings["values"]):
        for lab in labels:
            sel = sorted((r for r in rows if r["value_index"] == vi and r["policy"] == lab), key=lambda r: r["index"])
            entry = {"value": v, "policy": lab, "n": len(sel)}
            entry.update({name: rate([bool(r[col]) for r in sel]) for name, col in RATES.items()})
            entry["timeout"] = rate([r["end_reason"] == "timeout" for r in sel])
            table.append(entry)
    unit = PARAMS[settings["param"]][0]
    return {"settings": settings, "unit": unit, "rows": table}


def _value(v) -> str:
    return "none" if v is None else f"{v:g}"


def markdown_report(rep: dict) -> str:
    """report.md: the table of report.json and the plot."""
    s = rep["settings"]
    lines = [f"# Sweep of {s['param']} ({rep['unit']})", "",
             f"{s['encounters']} encounters per value (the same ones for every value and policy), preset "
             f"`{s['preset']}`, seed {s['seed']}, batches of {s['batch']}; policies {', '.join(s['policies'])}. "
             "Loss of separation: a UAV within d_C of an obstacle or two UAVs within the friendly radius. "
             "Intervals: Clopper-Pearson 95 %.", "",
             md_table([s["param"], "policy", "n", "P(loss) [95 % CP]", "obstacle", "friendly", "success", "timeout"],
                      [[_value(e["value"]), e["policy"], str(e["n"]), pct(e["loss"]), pct(e["obstacle_loss"]),
                        pct(e["friendly_loss"]), pct(e["success"]), pct(e["timeout"])] for e in rep["rows"]]),
             "", f"![loss against {s['param']}](sweep_{s['param']}.png)", ""]
    return "\n".join(lines) + "\n"


def plot_report(rep: dict, path: Path) -> Path:
    """Loss probability (any, obstacle, friendly) against the value, one curve per policy, with
    the Clopper-Pearson intervals. Values are placed by number (``none`` first, on its own tick)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = rep["settings"]
    values = s["values"]
    numeric = [v for v in values if v is not None]
    span = (max(numeric) - min(numeric)) if len(numeric) > 1 else 1.0
    none_x = (min(numeric) if numeric else 0.0) - 0.15 * span
    xs = {_value(v): (none_x if v is None else v) for v in values}
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    labels = [policy_label(p) for p in s["policies"]]
    for ax, key, title in zip(axes, ("loss", "obstacle_loss", "friendly_loss"), ("any", "obstacle", "friendly")):
        for j, lab in enumerate(labels):
            ents = [e for e in rep["rows"] if e["policy"] == lab and e[key]["rate"] is not None]
            if not ents:
                continue
            x = np.array([xs[_value(e["value"])] for e in ents]) + (j - (len(labels) - 1) / 2) * 0.01 * span
            r = np.array([e[key]["rate"] for e in ents])
            ci = np.array([e[key]["ci"] for e in ents])
            ax.errorbar(x, r, yerr=[r - ci[:, 0], ci[:, 1] - r], fmt="o-", capsize=3, label=lab)
        ax.set_xticks(list(xs.values()), list(xs), fontsize=8)
        ax.set_xlabel(f"{s['param']} [{rep['unit']}]")
        ax.set_title(f"loss of separation: {title}")
        ax.set_ylim(0, 1)
    axes[0].set_ylabel("P(loss) [95 % CP]")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def write_report(rep: dict, out: Path, plots: bool = True) -> list[Path]:
    """report.json, report.md and (with ``plots``) sweep_<param>.png in ``out``."""
    (out / "report.json").write_text(json.dumps(rep, indent=1))
    (out / "report.md").write_text(markdown_report(rep))
    files = [out / "report.json", out / "report.md"]
    if plots:
        files.append(plot_report(rep, out / f"sweep_{rep['settings']['param']}.png"))
    return files


# ---------------------------------------------------------------------------------------------
# CLI
def cmd_sweep(args) -> int:
    out = Path(args.out) if args.out else Path("reports/sweep") / args.param
    rep = run_resumable(lambda: run_sweep(args.policy or [], args.param, args.values, args.encounters, out,
                                          seed=args.seed, workers=args.workers, batch=args.batch,
                                          preset=args.preset, resume=args.resume), out, batch_runs.ROWS_FILE)
    if rep is None:
        return 130
    for e in rep["rows"]:
        print(f"{args.param} = {_value(e['value'])}, {e['policy']}: P(loss) {pct(e['loss'])}, "
              f"success {pct(e['success'])}")
    print(f"wrote {out}/report.md, report.json, rows.jsonl, sweep_{args.param}.png")
    return 0


def register(subparsers) -> None:
    """Add ``uav-formation sweep`` to the CLI's subparsers."""
    p = subparsers.add_parser("sweep", help="loss of separation against a perturbation of the paper's assumptions")
    p.add_argument("--policy", action="append", required=True,
                   help=f"one of {', '.join(policy_choices())}, or a model zip path (repeatable)")
    p.add_argument("--param", required=True, choices=list(PARAMS),
                   help="; ".join(f"{k}: {v[0]}, in [{v[1][0]:g}, {v[1][1]:g}]" for k, v in PARAMS.items()))
    p.add_argument("--values", nargs="+", required=True, help="the parameter's values, e.g. 0 1 2 5")
    p.add_argument("--encounters", type=int, required=True, help="encounters per value")
    add_batch_args(p, 100, batch_runs.DEFAULT_PRESET, batch_runs.PRESETS)
    p.add_argument("--out", default=None, help="output folder (default reports/sweep/<param>)")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted run in --out (or extend it with more --encounters)")
    p.set_defaults(func=cmd_sweep)
