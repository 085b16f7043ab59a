"""Success of policies on a validation set drawn like ``encounters_v1``, for choosing between models.

``encounters_v1`` is the test suite: models are chosen on this set instead. It uses the suite's two
generator variants (60 % with 1-4 obstacles, 40 % with 4-8 obstacles starting at 1.0-1.1 d_RG, 70 %
of them faster than the UAV) with another seed and without the suite's stratified selection, under
the v1 rules (time limit 2 x straight + 60 s, formation arrival); ``--rules v0`` draws it as before
(1.3 x + 60 s, own-goal arrival).
Run: ``python benchmarks/validation.py expert bc_dagger runs/NAME/model.zip [--n 300] [--seed 777]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import time
from pathlib import Path

import numpy as np

from training.metrics import intervention
from training.runner import run_suite_entries
from uav_formation_env.config import EncounterConfig
from uav_formation_env.reachability import LABELS, V0_LABELS
from uav_formation_env.scenarios import encounter_labels, sample_encounter
from uav_formation_env.suites import V0_RULES, base_config

#: The generator variants of encounters_v0 / v1 (uav_formation_env.suites._GENERATORS), as shares.
VARIANTS = ((0.6, {"n_uavs": (1, 6), "n_obstacles": (1, 4)}),
            (0.4, {"n_uavs": (1, 6), "n_obstacles": (4, 8), "start_range": (1.0, 1.1), "fast_fraction": 0.7}))


#: Per rules version: (EncounterConfig extras, entry overrides, label names), as the suites of that version.
RULES = {"v0": ({"time_limit": (1.3, 60.0)}, V0_RULES, V0_LABELS), "v1": ({}, {"arrival_rule": "formation"}, LABELS)}


def validation_entries(n: int = 300, seed: int = 777, rules: str = "v1") -> list:
    """``n`` (ScenarioConfig, overrides) pairs, labelled like the entries of the ``rules`` suites."""
    if rules not in RULES:
        raise ValueError(f"rules must be one of {list(RULES)}, got {rules!r}")
    extra, overrides, names = RULES[rules]
    config, rng, out = base_config(overrides), np.random.default_rng(seed), []
    for share, kwargs in VARIANTS:
        enc = EncounterConfig(**kwargs, **extra)
        for _ in range(round(n * share)):
            sc = sample_encounter(rng, enc, config, name=f"validation_{len(out):05d}")
            labels = encounter_labels(sc, config, label_names=names)
            out.append((dataclasses.replace(sc, info={**sc.info, **labels}), dict(overrides)))
    return out


def loss_summary(rows: list[dict]) -> dict:
    """Success and separation-loss rates of evaluation rows, overall and on ``label=feasible``.

    Returns:
        dict: ``n``, ``success``, ``success_faster`` (primary obstacle faster than the UAV; NaN if
        none), ``loss`` (any), ``loss_obstacle``, ``loss_friendly`` (fractions of entries), and the
        same three losses on the feasible entries (``n_feasible``, ``feasible_loss``, ...).
    """
    success = np.array([r["success"] for r in rows], bool)
    faster = np.array([r["speed_band"] == "faster" for r in rows], bool)
    feasible = np.array([r["envelope_label"] == "feasible" for r in rows], bool)
    lost_o = np.array([r["separation_loss_obstacle"] > 0 for r in rows], bool)
    lost_f = np.array([r["separation_loss_friendly"] > 0 for r in rows], bool)
    rate = lambda a, m: float(a[m].mean()) if m.any() else float("nan")
    every = np.ones(len(rows), bool)
    return {"n": len(rows), "success": rate(success, every), "success_faster": rate(success, faster),
            "n_faster": int(faster.sum()), "loss": rate(lost_o | lost_f, every), "loss_obstacle": rate(lost_o, every),
            "loss_friendly": rate(lost_f, every), "n_feasible": int(feasible.sum()),
            "feasible_loss": rate(lost_o | lost_f, feasible), "feasible_loss_obstacle": rate(lost_o, feasible),
            "feasible_loss_friendly": rate(lost_f, feasible)}


def summary_line(rows: list[dict]) -> str:
    """One line of :func:`loss_summary` (rates as fractions); for a shielded policy also how often
    the shield overrode it (share of UAV-decisions, share of entries)."""
    s = loss_summary(rows)
    line = (f"success {s['success']:.3f} (n = {s['n']}), primary obstacle faster {s['success_faster']:.3f} "
            f"(n = {s['n_faster']}), separation loss {s['loss']:.3f} (obstacle {s['loss_obstacle']:.3f}, "
            f"friendly {s['loss_friendly']:.3f}); on feasible (n = {s['n_feasible']}): loss {s['feasible_loss']:.3f} "
            f"(obstacle {s['feasible_loss_obstacle']:.3f}, friendly {s['feasible_loss_friendly']:.3f})")
    shield = intervention(rows)
    if shield is not None:
        line += (f"; shield overrides {shield['override_share']['value']:.3f} of UAV-decisions, "
                 f"{shield['intervened_rate']['value']:.3f} of entries")
    return line


def fly_and_report(label: str, policy, entries: list, workers: int, rows_file: str | None = None) -> list[dict]:
    """Fly ``policy`` (a name, path or policy object) over ``entries``, print ``label: summary_line, seconds``
    and, with ``rows_file``, write the per-entry rows there (JSON); returns the rows."""
    t0 = time.perf_counter()
    rows = run_suite_entries(policy, entries, workers=workers)
    print(f"{label}: {summary_line(rows)}, {time.perf_counter() - t0:.0f} s", flush=True)
    if rows_file:
        Path(rows_file).write_text(json.dumps(rows))
    return rows


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("policies", nargs="+", help="policy names or model paths (as for evaluate --policy)")
    parser.add_argument("--n", type=int, default=300)
    parser.add_argument("--seed", type=int, default=777)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--rules", choices=sorted(RULES), default="v1", help="episode rules (default v1)")
    parser.add_argument("--rows", default=None, help="write each policy's per-entry rows to ROWS_<policy>.json")
    args = parser.parse_args()
    entries = validation_entries(args.n, args.seed, args.rules)
    for spec in args.policies:
        fly_and_report(spec, spec, entries, args.workers,
                       args.rows and f"{args.rows}_{re.sub(r'[^A-Za-z0-9_.-]', '_', spec)}.json")


if __name__ == "__main__":
    main()
