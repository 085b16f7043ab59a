"""Paired Monte Carlo over the encounter model: ``uav-formation montecarlo``.

Every encounter is drawn on the fly (``scenarios.sample_encounter`` + ``encounter_labels``) and flown
twice on the same draw: by the policy and by the no-avoidance counterfactual ``goal``. The report
gives the loss-of-separation probability with a Clopper-Pearson 95 % interval, the risk ratio
against the counterfactual with a 95 % interval, success and time-out rates, per stratum (label,
approach, speed band, obstacle count, formation size), the label table (S_paper / S_dec at
detection against the outcome) and the friendly-separation losses. See docs/montecarlo.md.

Determinism and resume: batch i draws from ``np.random.default_rng([seed, i])``, so any batch can be
drawn again alone. Each finished batch appends the rows of both runs to ``rows.jsonl`` in one
fsync'd write; the rows file is the record of what is done (a batch counts once all its
2 x size rows are there), ``state.json`` the run's settings. ``--resume`` keeps the complete
batches, drops a torn tail and flies the rest; the report is computed from the rows alone, so a
resumed run writes the same report as an uninterrupted one (a test).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from uav_formation_env.config import EncounterConfig
from uav_formation_env.scenarios import encounter_labels, sample_encounter
from uav_formation_env.suites import _GENERATORS, base_config

from .cli_args import add_batch_args, parse_set, run_resumable
from .policies import policy_choices, resolve_policy
from .report_md import md_table
from .runner import BACKENDS, run_suite_entries

COUNTERFACTUAL = "goal"
#: ``--preset`` names: the suites' generators (variants with their shares); ``dense`` / ``vertical``
#: are the v1 ones. The vertical suite's filter (a climb or dive needed) is not applied here.
PRESETS = {**{name: name for name in _GENERATORS}, "dense": "dense_v1", "vertical": "vertical_v1"}
DEFAULT_PRESET = "encounters_v1"
#: Per-encounter columns kept from the evaluation rows (episode metrics and strata).
ROW_KEYS = ("success", "separation_loss", "separation_loss_obstacle", "separation_loss_friendly",
            "min_separation_obstacle_m", "min_separation_uav_m", "splits", "end_reason", "episode_length_s",
            "time_to_goal_s", "envelope_label", "counterfactual_loss", "S_paper_h", "S_paper_v", "S_dec",
            "n_uavs", "n_obstacles", "approach", "speed_band")
#: Report strata: name -> row column.
STRATA = {"label": "envelope_label", "approach": "approach", "speed_band": "speed_band",
          "obstacles": "n_obstacles", "formation_size": "n_uavs"}
ALPHA = 0.05
Z95 = 1.959963984540054
ROWS_FILE, STATE_FILE = "rows.jsonl", "state.json"
MAX_ENCOUNTERS = 10_000_000


# ---------------------------------------------------------------------------------------------
# statistics (pure functions)
def _betacf(a: float, b: float, x: float) -> float:
    """Continued fraction of the regularized incomplete beta (modified Lentz)."""
    tiny, qab, qap, qam = 1e-300, a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 1000):
        m2 = 2 * m
        for num in (m * (b - m) * x / ((qam + m2) * (a + m2)), -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))):
            d = 1.0 + num * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + num / c
            c = c if abs(c) > tiny else tiny
            h *= d * c
        if abs(d * c - 1.0) < 1e-15:
            break
    return h


def betainc(a: float, b: float, x: float) -> float:
    """Regularized incomplete beta I_x(a, b) for a, b > 0, x in [0, 1]."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    ln = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)
    if x < (a + 1.0) / (a + b + 2.0):
        return math.exp(ln) * _betacf(a, b, x) / a
    return 1.0 - math.exp(ln) * _betacf(b, a, 1.0 - x) / b


def beta_ppf(q: float, a: float, b: float) -> float:
    """Quantile of Beta(a, b) by bisection on :func:`betainc` (to 1e-12 in x)."""
    lo, hi = 0.0, 1.0
    while hi - lo > 1e-12:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if betainc(a, b, mid) < q else (lo, mid)
    return 0.5 * (lo + hi)


def clopper_pearson(k: int, n: int, alpha: float = ALPHA) -> tuple[float, float] | None:
    """Exact (Clopper-Pearson) interval of a proportion k / n: the beta quantiles
    (B(alpha/2; k, n - k + 1), B(1 - alpha/2; k + 1, n - k)); 0 / 1 at k = 0 / n; None for n = 0."""
    if n == 0:
        return None
    if not 0 <= k <= n:
        raise ValueError(f"k must be in [0, n = {n}], got {k}")
    lo = 0.0 if k == 0 else beta_ppf(alpha / 2, k, n - k + 1)
    hi = 1.0 if k == n else beta_ppf(1 - alpha / 2, k + 1, n - k)
    return (lo, hi)


def paired_risk_ratio(policy_loss, goal_loss, z: float = Z95) -> dict:
    """Risk ratio P(loss | policy) / P(loss | goal) over paired encounters, with a 95 % interval.

    Log method with the matched-pairs variance (the paired analogue of Katz's): with a = both
    lost, b = only the policy lost, c = only ``goal`` lost, RR = (a + b) / (a + c) and
    var(log RR) = (b + c) / ((a + b) (a + c)). A zero in a + b or in b + c (no policy loss, or
    identical outcomes) gets 0.5 added to every cell for the interval only (Haldane), so the
    interval stays finite and not degenerate; the estimate is the raw one, and with no policy loss
    the interval's lower end is 0. Without a counterfactual
    loss (a + c = 0) the ratio is undefined: None, with the reason.

    Args:
        policy_loss, goal_loss: (n,) booleans, one per encounter, in the same order.
    """
    p, g = np.asarray(policy_loss, bool), np.asarray(goal_loss, bool)
    if p.shape != g.shape or p.ndim != 1:
        raise ValueError(f"policy_loss and goal_loss must be 1-D of one length, got {p.shape} and {g.shape}")
    a, b, c = int(np.sum(p & g)), int(np.sum(p & ~g)), int(np.sum(~p & g))
    out = {"n": int(p.size), "both": a, "policy_only": b, "goal_only": c, "estimate": None, "ci": None, "note": None}
    if a + c == 0:
        out["note"] = "undefined: the counterfactual lost no separation"
        return out
    out["estimate"] = (a + b) / (a + c)
    no_policy_loss = a + b == 0
    if no_policy_loss or b + c == 0:
        a, b, c = a + 0.5, b + 0.5, c + 0.5
        out["note"] = "interval with 0.5 added to each cell (a zero count)"
    log_rr, se = math.log((a + b) / (a + c)), math.sqrt((b + c) / ((a + b) * (a + c)))
    # no policy loss: the estimate is 0, so the interval starts there
    out["ci"] = (0.0 if no_policy_loss else math.exp(log_rr - z * se), math.exp(log_rr + z * se))
    return out


def rate(flags) -> dict:
    """k, n, k / n and its Clopper-Pearson interval for a list of booleans."""
    k, n = int(sum(bool(f) for f in flags)), len(flags)
    return {"k": k, "n": n, "rate": k / n if n else None, "ci": clopper_pearson(k, n)}


# ---------------------------------------------------------------------------------------------
# drawing encounters
def _is_int(v, low: int) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= low


def generator(preset: str | None, sets: dict | None = None) -> dict:
    """Variants (share, EncounterConfig), config overrides and label names of a preset, with ``sets``
    (EncounterConfig fields) applied to every variant. ``preset`` None: one EncounterConfig with the
    v1 rules.

    Raises:
        ValueError: unknown preset or EncounterConfig field, or a value EncounterConfig refuses.
    """
    sets = dict(sets or {})
    fields = {f.name for f in dataclasses.fields(EncounterConfig)}
    bad = sorted(set(sets) - fields)
    if bad:
        raise ValueError(f"--set {bad[0]}: not an EncounterConfig field; expected one of {sorted(fields)}")
    if preset is None:
        gen = {**_GENERATORS[DEFAULT_PRESET], "variants": [(1, {})]}
    elif preset in PRESETS:
        gen = _GENERATORS[PRESETS[preset]]
    else:
        raise ValueError(f"--preset must be one of {sorted(PRESETS)}, got {preset!r}")
    sets = {k: tuple(v) if isinstance(v, list) else v for k, v in sets.items()}
    total = sum(n for n, _ in gen["variants"])
    variants = [(n / total, EncounterConfig(**{**enc, **sets})) for n, enc in gen["variants"]]
    return {"variants": variants, "overrides": dict(gen["overrides"]), "labels": gen["labels"]}


def draw_batch(seed: int, batch: int, size: int, gen: dict, start: int) -> tuple[list, float]:
    """The encounters of one batch, labelled, as (ScenarioConfig, overrides) entries; and the seconds
    spent in ``encounter_labels``. Deterministic in (seed, batch)."""
    rng = np.random.default_rng([seed, batch])
    config = base_config(gen["overrides"])
    shares = np.array([s for s, _ in gen["variants"]])
    entries, t_labels = [], 0.0
    for j in range(size):  # generation time, not the step
        enc = gen["variants"][int(rng.choice(len(shares), p=shares))][1]
        sc = sample_encounter(rng, enc, config, name=f"mc_{start + j:07d}")
        t0 = time.perf_counter()
        labels = encounter_labels(sc, config, label_names=gen["labels"])
        t_labels += time.perf_counter() - t0
        entries.append((dataclasses.replace(sc, info={**sc.info, **labels}), gen["overrides"]))
    return entries, t_labels


# ---------------------------------------------------------------------------------------------
# the run
def check_args(policy, encounters, seed, workers, batch, backend) -> None:
    """Raise ValueError naming the first bad argument and its allowed range."""
    if not (isinstance(policy, str) and policy.strip()):
        raise ValueError(f"--policy must be one of {policy_choices()} or a model zip path, got {policy!r}")
    check_batch_args(encounters, seed, workers, batch)
    if backend not in BACKENDS:
        raise ValueError(f"--backend must be one of {list(BACKENDS)}, got {backend!r}")
    if backend == "ray":
        from .ray_backend import _import_ray

        _import_ray()  # RayUnavailableError (a ValueError) with the install hint


def check_batch_args(encounters, seed, workers, batch) -> None:
    """The checks a batched run shares (montecarlo, sweep): a ValueError naming the argument and its range."""
    if not (_is_int(encounters, 1) and encounters <= MAX_ENCOUNTERS):
        raise ValueError(f"--encounters must be an integer in [1, {MAX_ENCOUNTERS}], got {encounters!r}")
    if not (_is_int(seed, 0) and seed < 2**63):
        raise ValueError(f"--seed must be an integer in [0, 2**63), got {seed!r}")
    if not _is_int(workers, 1):
        raise ValueError(f"--workers must be an integer >= 1, got {workers!r}")
    if not _is_int(batch, 1):
        raise ValueError(f"--batch must be an integer >= 1, got {batch!r}")


def open_rows(out: Path, settings: dict, resume: bool, batch: int, encounters: int, per_encounter: int = 2,
              kind: str = "montecarlo", extendable: bool = False) -> dict:
    """Start or resume the row stream of a batched run in ``out``; returns the finished batches.

    A new run refuses a folder that holds rows. ``resume`` checks that ``state.json`` holds the same
    ``settings`` (with ``extendable``, more encounters may extend a run whose batches were all full:
    batch i is drawn alike either way), keeps only the complete batches of ``rows.jsonl`` (so it never
    holds a batch twice) and returns them as {batch index: rows}. Either way ``state.json`` is written.
    """
    state_path, rows_path = out / STATE_FILE, out / ROWS_FILE
    if resume:
        if not state_path.exists():
            raise ValueError(f"--resume: no {state_path} (nothing to resume); run without --resume")
        try:
            old = json.loads(state_path.read_text())["settings"]
        except (json.JSONDecodeError, KeyError, TypeError) as exc:
            raise ValueError(f"--resume: {state_path} is not a {kind} state file ({exc!r})") from exc
        extend = extendable and _is_int(old.get("encounters"), 1) and old["encounters"] % batch == 0 \
            and encounters >= old["encounters"]
        diff = sorted(k for k in settings if old.get(k) != settings[k] and not (k == "encounters" and extend))
        if diff:
            raise ValueError(f"--resume: {state_path} was written with other settings ({', '.join(diff)}: "
                             f"{[old.get(k) for k in diff]}); use the same arguments or another --out")
        done = read_rows(out, batch, math.ceil(encounters / batch), encounters, per_encounter)
        _write_atomic(rows_path, "".join(json.dumps(r) + "\n" for i in sorted(done) for r in done[i]))
    else:
        if rows_path.exists() and rows_path.stat().st_size > 0:
            raise ValueError(f"--out {out} already holds {ROWS_FILE}; pass --resume or choose another folder")
        out.mkdir(parents=True, exist_ok=True)
        rows_path.write_text("")
        done = {}
    _write_atomic(state_path, json.dumps({"settings": settings}, indent=1))
    return done


def append_rows(out: Path, lines: list[dict]) -> None:
    """Append one batch's rows to ``rows.jsonl`` in one write, on disk before the next batch starts."""
    with open(out / ROWS_FILE, "a") as f:
        f.write("".join(json.dumps(r) + "\n" for r in lines))
        f.flush()
        os.fsync(f.fileno())


def _settings(policy, encounters, seed, batch, preset, sets) -> dict:
    return {"policy": policy, "counterfactual": COUNTERFACTUAL, "encounters": encounters, "seed": seed,
            "batch": batch, "preset": preset, "set": {k: list(v) if isinstance(v, tuple) else v
                                                      for k, v in sorted((sets or {}).items())}}


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def read_rows(out: Path, batch: int, n_batches: int, n_total: int, per_encounter: int = 2) -> dict[int, list[dict]]:
    """The complete batches of ``out/rows.jsonl``: batch index -> its rows (a torn last line and
    batches without all their ``per_encounter`` x size rows are dropped)."""
    path = out / ROWS_FILE
    by_batch: dict[int, list[dict]] = defaultdict(list)
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue  # a write torn by a crash: that batch is flown again
            by_batch[row["batch"]].append(row)
    size = lambda i: min(batch, n_total - i * batch)
    return {i: rows for i, rows in by_batch.items() if i < n_batches and len(rows) == per_encounter * size(i)}


def _row(role: str, batch: int, r: dict, sc) -> dict:
    return {"index": int(r["index"]), "batch": batch, "role": role, "scenario": sc.name,
            **{k: r.get(k) for k in ROW_KEYS}, "shape": sc.info.get("shape"), "three_d": sc.info.get("three_d"),
            "t_detect": sc.info.get("t_detect")}


def run_montecarlo(policy: str, encounters: int, out, seed: int = 0, workers: int = 1, batch: int = 1000,
                   preset: str | None = DEFAULT_PRESET, sets: dict | None = None, resume: bool = False,
                   backend: str = "process", progress: bool = True, plots: bool = True, on_batch=None) -> dict:
    """Fly ``encounters`` encounters with ``policy`` and ``goal``, stream the rows, write the report.

    Args:
        policy: a policy name or model path (``training.policies.resolve_policy``).
        out: output folder: rows.jsonl, state.json, timing.json, report.json, report.md, plots.
        resume: keep the finished batches of a run with the same settings in ``out``; without it,
            a folder holding rows is refused.
        plots: also draw the report's PNG figures.
        on_batch: called with the batch index after each batch is on disk (tests inject a crash).

    Returns:
        The report (also in ``report.json``).
    """
    check_args(policy, encounters, seed, workers, batch, backend)
    gen = generator(preset, sets)
    resolve_policy(policy)  # an unknown name or a bad model file fails here, before any drawing
    out = Path(out)
    settings = _settings(policy, encounters, seed, batch, preset, sets)
    n_batches = math.ceil(encounters / batch)
    done = open_rows(out, settings, resume, batch, encounters)
    timing = {"draw_s": 0.0, "labels_s": 0.0, "policy_s": 0.0, "goal_s": 0.0, "encounters_flown": 0}
    todo = [i for i in range(n_batches) if i not in done]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=encounters, initial=encounters - sum(min(batch, encounters - i * batch) for i in todo),
                   unit="enc", desc=f"montecarlo {policy}")
    try:
        for i in todo:
            size = min(batch, encounters - i * batch)
            t0 = time.perf_counter()
            entries, t_lab = draw_batch(seed, i, size, gen, i * batch)
            t1 = time.perf_counter()
            rows_p = run_suite_entries(policy, entries, workers, backend)
            t2 = time.perf_counter()
            rows_g = run_suite_entries(COUNTERFACTUAL, entries, workers, backend)
            t3 = time.perf_counter()
            lines = []
            for role, rows in (("policy", rows_p), ("goal", rows_g)):
                lines += [_row(role, i, {**r, "index": i * batch + r["index"]}, entries[r["index"]][0]) for r in rows]
            append_rows(out, lines)
            timing["draw_s"] += t1 - t0 - t_lab
            timing["labels_s"] += t_lab
            timing["policy_s"] += t2 - t1
            timing["goal_s"] += t3 - t2
            timing["encounters_flown"] += size
            if bar is not None:
                bar.update(size)
            if on_batch is not None:
                on_batch(i)
    finally:
        if bar is not None:
            bar.close()
        if timing["encounters_flown"]:
            _write_atomic(out / "timing.json", json.dumps(_timing(timing, workers), indent=1))
    rows = read_rows(out, batch, n_batches, encounters)
    all_rows = [r for i in sorted(rows) for r in rows[i]]
    report = summarise(all_rows, settings, base_config(gen["overrides"]))
    write_report(report, all_rows, out, plots)
    return report


def _timing(t: dict, workers: int) -> dict:
    total = t["draw_s"] + t["labels_s"] + t["policy_s"] + t["goal_s"]
    n = t["encounters_flown"]
    return {**{k: round(v, 3) for k, v in t.items()}, "workers": workers, "total_s": round(total, 3),
            "labels_share": round(t["labels_s"] / total, 4) if total else None,
            "encounters_per_s": {"total": n / total if total else None,
                                 "policy": n / t["policy_s"] if t["policy_s"] else None,
                                 "goal": n / t["goal_s"] if t["goal_s"] else None}}


# ---------------------------------------------------------------------------------------------
# the report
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


def friendly_section(pairs: list[tuple[dict, dict]], d_fs: float, radius: float) -> dict:
    """Friendly-separation losses (UAV-UAV < EpisodeConfig.friendly_radius) of the policy: where
    (strata), whether the episode had a split (an avoidance in progress or done), whether ``goal``
    lost friendly separation on the same encounter (else the avoidance caused it), and how many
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
            "policy_within_d_fs": rate(within([p for p, _ in multi])),
            "goal_within_d_fs": rate(within([g for _, g in multi])),
            "by_stratum": strata}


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
            "friendly": friendly_section(pairs, config.formation.d_fs, config.episode.friendly_radius),
            "min_separation_quantiles_m": {role: _quantiles(min_sep(i)) for i, role in enumerate(("policy", "goal"))}}


def _quantiles(x: list[float]) -> dict | None:
    if not x:
        return None
    q = np.quantile(np.asarray(x), [0.01, 0.05, 0.5])
    return {"p01": round(float(q[0]), 1), "p05": round(float(q[1]), 1), "median": round(float(q[2]), 1)}


def _pct(stat: dict) -> str:
    if stat["rate"] is None:
        return "-"
    lo, hi = stat["ci"]
    return f"{100 * stat['rate']:.2f} % [{100 * lo:.2f}, {100 * hi:.2f}] ({stat['k']}/{stat['n']})"


def _rr(rr: dict) -> str:
    if rr["estimate"] is None:
        return "undefined (goal: no loss)"
    lo, hi = rr["ci"]
    return f"{rr['estimate']:.3f} [{lo:.3f}, {hi:.3f}]"


def _block_cells(b: dict) -> list[str]:
    return [str(b["n"]), _pct(b["loss"]), _pct(b["goal_loss"]), _rr(b["risk_ratio"]), _pct(b["success"]),
            _pct(b["timeout"])]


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
                           [[k, str(c["loss"]), str(c["no_loss"]), _pct(c["loss_rate"])] for k, c in cells.items()]),
                  ""]
    fr = rep["friendly"]
    ad = fr["loss_time_after_detection_s"]
    lines += ["## Friendly separation", "",
              f"Of {fr['formation_encounters']} encounters with two or more UAVs, the policy lost friendly separation "
              f"(< {fr['friendly_radius_m']:.0f} m) in {_pct(fr['lost'])}, goal in {_pct(fr['goal_lost'])}. "
              f"Of the policy's {fr['lost']['k']}: {fr['end_reason_friendly']} ended the episode as a friendly loss, "
              f"{fr['with_split']} had a split (a member split off to avoid), {fr['goal_also_lost']} were lost "
              f"under goal too (so {fr['lost']['k'] - fr['goal_also_lost']} come from the avoidance, not from "
              f"straight formation flight). Within d_FS = {fr['d_fs_m']:.0f} m: policy "
              f"{_pct(fr['policy_within_d_fs'])}, goal {_pct(fr['goal_within_d_fs'])}.", "",
              "When (the losses that ended an episode, from the first detection in straight flight): "
              f"{ad['before_detection']} before it, {ad['within_60_s']} within 60 s after it, {ad['later']} later "
              f"(median {ad['median_s']} s after).", ""]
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


# ---------------------------------------------------------------------------------------------
# CLI
def cmd_montecarlo(args) -> int:

    sets = dict(parse_set(args.set or []))
    out = Path(args.out) if args.out else Path("reports/montecarlo") / f"{args.policy}_{args.preset or 'custom'}"
    rep = run_resumable(lambda: run_montecarlo(args.policy, args.encounters, out, seed=args.seed,
                                               workers=args.workers, batch=args.batch, preset=args.preset,
                                               sets=sets, resume=args.resume, backend=args.backend), out, ROWS_FILE)
    if rep is None:
        return 130
    o = rep["overall"]
    print(f"P(loss) {_pct(o['loss'])}, goal {_pct(o['goal_loss'])}, risk ratio {_rr(o['risk_ratio'])}, "
          f"success {_pct(o['success'])}")
    print(f"wrote {out}/report.md, report.json, rows.jsonl, plots")
    return 0


def register(subparsers) -> None:
    """Add ``uav-formation montecarlo`` to the CLI's subparsers."""
    p = subparsers.add_parser("montecarlo", help="paired Monte Carlo of a policy against goal over the encounter model")
    p.add_argument("--policy", required=True, help=f"one of {', '.join(policy_choices())}, or a model zip path; "
                                                   "shield:NAME: any of them behind the safety shield")
    p.add_argument("--encounters", type=int, required=True, help="number of encounters")
    add_batch_args(p, 1000, DEFAULT_PRESET, PRESETS)
    p.add_argument("--set", action="append", metavar="FIELD=VALUE",
                   help="override an EncounterConfig field in every variant, e.g. --set n_obstacles=[2,4] "
                        "(JSON; repeatable)")
    p.add_argument("--backend", choices=BACKENDS, default="process", help="process (default) or ray (the ray extra)")
    p.add_argument("--out", default=None, help="output folder (default reports/montecarlo/<policy>_<preset>)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run in --out")
    p.set_defaults(func=cmd_montecarlo)
