"""The ``uav-formation`` command line.

``uav-formation simulate`` reproduces the paper's scenarios with the expert, writes trajectories,
summaries and figures, and prints the spec section 7 checks as PASS / FAIL.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from baselines.expert import ExpertConfig
from uav_formation_env.scenarios import SCENARIOS, make_scenario, scenario_names

from . import compare, evaluate, montecarlo, sweep
from .paper_checks import REFERENCES, scenario_checks
from .simulate import run_scenario
from .train import register as register_train

PLANE_NAMES = {-1: "idle", 0: "H", 1: "V", 2: "BOTH"}


def _parse_value(text: str):
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def parse_set(pairs: list[str]) -> list[tuple[str, object]]:
    """``--set KEY=VALUE`` pairs as (key, value), the value parsed as JSON when it is JSON."""
    out = []
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise ValueError(f"--set expects KEY=VALUE, got {pair!r}")
        out.append((key, _parse_value(value)))
    return out


def check_out_dir(out, flag: str = "--out") -> Path:
    """``out`` as a Path if it is, or can be made, a writable folder; checked before any work starts.

    Raises:
        ValueError: ``out`` is a file, lies under a file, or its nearest existing folder is not writable.
    """
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{flag} {out} is a file, not a folder")
    existing = path
    while not existing.exists() and existing != existing.parent:  # mkdir starts at the nearest existing ancestor
        existing = existing.parent
    if not existing.is_dir():
        raise ValueError(f"{flag} {out} lies under {existing}, which is a file, not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ValueError(f"{flag} {out}: cannot write in {existing} (permission denied)")
    return path


def _split_overrides(pairs: list[str]):
    """``KEY=VALUE`` pairs into (env overrides, expert overrides)."""
    expert_fields = {f.name for f in dataclasses.fields(ExpertConfig)}
    env, expert = {}, {}
    for key, value in parse_set(pairs):
        (expert if key in expert_fields else env)[key] = value
    return env, expert


def _summary(name: str, config, tr: dict, checks, seconds: float) -> dict:
    dec = np.argwhere(tr["decide"])
    done = np.argwhere(tr["done"])
    n, k = tr["d_obs"].shape[1:]
    return {
        "scenario": name, "description": SCENARIOS[name], "passed": all(c.passed for c in checks),
        "checks": [c.as_dict() for c in checks], "runtime_s": round(seconds, 2),
        "config": json.loads(json.dumps(dataclasses.asdict(config), default=lambda a: np.asarray(a).tolist())),
        "min_distance_m": {f"uav{i + 1}_obs{j + 1}": round(float(tr["d_obs"][:, i, j].min()), 1)
                           for i in range(n) for j in range(k)},
        "inter_uav_m": {f"uav{i + 1}_uav{j + 1}": [round(float(tr["d_uav"][:, i, j].min()), 1),
                                                   round(float(tr["d_uav"][:, i, j].max()), 1)]
                        for i in range(n) for j in range(i + 1, n)},
        "decisions": [{"t": round(float(tr["t"][s]), 2), "uav": int(i) + 1, "obstacle": int(j) + 1,
                       "plane": PLANE_NAMES[int(tr["plane"][s, i])],
                       "side_h": "left" if tr["side_h"][s, i] == 0 else "right",
                       "turn_dir": int(tr["turn_dir"][s, i]),
                       "S_paper_h": None if np.isnan(tr["S_H"][s, i, j]) else round(float(tr["S_H"][s, i, j]), 1),
                       "S_paper_v": None if np.isnan(tr["S_V"][s, i, j]) else round(float(tr["S_V"][s, i, j]), 1)}
                      for s, i, j in dec],
        "completions": [{"t": round(float(tr["t"][s]), 2), "uav": int(i) + 1, "obstacle": int(j) + 1}
                        for s, i, j in done],
        "split": tr["split"].any(0).tolist(),
        "friendly_activations": int(tr["friendly_active"].sum()),
    }


def _print_table(rows):
    from rich.console import Console
    from rich.table import Table

    table = Table(title="Paper reproduction (spec.md section 7 checks)", show_lines=True)
    table.add_column("scenario", no_wrap=True)
    table.add_column("result", no_wrap=True)
    table.add_column("checks")
    for name, checks in rows:
        ok = sum(c.passed for c in checks)
        verdict = f"[green]PASS {ok}/{len(checks)}[/]" if ok == len(checks) else f"[red]FAIL {ok}/{len(checks)}[/]"
        lines = [("[green]PASS[/]" if c.passed else "[red]FAIL[/]") + f" {c.name}: {c.figure}" for c in checks]
        table.add_row(name, verdict, "\n".join(lines))
    Console(width=160).print(table)


def cmd_simulate(args) -> int:
    from tqdm import tqdm

    from uav_formation_env.plots import save_envelope_figure, save_scenario_figures

    if args.policy != "expert":
        raise ValueError(f"--policy must be 'expert', got {args.policy!r}")
    out = check_out_dir(args.out)
    names = scenario_names() if args.scenario == "all" else [args.scenario]
    if names[0] not in SCENARIOS:
        raise ValueError(f"unknown scenario {args.scenario!r}; expected 'all' or one of {scenario_names()}")
    env_over, expert_over = _split_overrides(args.set or [])
    expert_cfg = ExpertConfig(**expert_over)
    order = []
    for name in names:
        order += [r for r in REFERENCES.get(name, ()) if r not in order and r not in names]
    order += names
    configs = {name: make_scenario(name, **env_over) for name in order}
    out.mkdir(parents=True, exist_ok=True)
    trajs, rows, seconds = {}, [], {}
    with tqdm(total=sum(c.n_steps for c in configs.values()), unit="step", desc="simulate") as bar:
        for name in order:
            bar.set_postfix_str(name)
            t0 = time.perf_counter()
            trajs[name] = run_scenario(configs[name], expert_cfg, progress=bar.update)
            seconds[name] = time.perf_counter() - t0
    for name in names:
        tr = trajs[name]
        folder = out / name
        folder.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(folder / "trajectory.npz", **tr)
        if not args.no_figures:
            save_scenario_figures(tr, folder, title=f"{name}: {SCENARIOS[name]}")
        checks = scenario_checks(name, tr, {r: trajs[r] for r in REFERENCES.get(name, ())})
        rows.append((name, checks))
        (folder / "summary.json").write_text(
            json.dumps(_summary(name, configs[name], tr, checks, seconds[name]), indent=2))
    if not args.no_figures:
        save_envelope_figure(out / "envelope.png")
    _print_table(rows)
    failed = [name for name, checks in rows if not all(c.passed for c in checks)]
    print(f"wrote {out}/<scenario>/trajectory.npz, summary.json and figures"
          + ("" if args.no_figures else f", and {out}/envelope.png"))
    if failed:
        print(f"FAILED: {', '.join(failed)}")
    return 1 if failed else 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="uav-formation", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    sim = sub.add_parser("simulate", help="reproduce the paper's scenarios with the expert")
    sim.add_argument("--scenario", default="all", help=f"'all' or one of: {', '.join(scenario_names())}")
    sim.add_argument("--policy", default="expert", choices=["expert"])
    sim.add_argument("--out", default="reports/paper", help="output folder (default reports/paper)")
    sim.add_argument("--set", action="append", metavar="KEY=VALUE",
                     help="override a config or expert parameter, e.g. --set d_rg=5550 "
                          "--set heading_solver=rotate_sigma (repeatable)")
    sim.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    sim.set_defaults(func=cmd_simulate)
    evaluate.register(sub)
    compare.register(sub)
    montecarlo.register(sub)
    sweep.register(sub)
    register_train(sub)
    return parser


def main(argv=None) -> int:
    """Run one subcommand: 0 success, 1 failed checks (simulate) or an OS error, 2 bad input, 130 Ctrl-C."""
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ValueError as exc:
        print(f"uav-formation: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # disk full, a folder removed under us...: the message names the file
        print(f"uav-formation: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("\ninterrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
