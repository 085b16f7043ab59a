"""``uav-formation simulate``: the paper's scenarios flown by the expert, with their trajectories
(the format of trajectory.npz), summaries, figures and the spec section 7 checks as PASS / FAIL.

The time loop is the only loop; each step is one batched expert decision and one core step.
"""

from __future__ import annotations

import dataclasses
import json
import time

import numpy as np

from baselines.expert import CollisionConeExpert, ExpertConfig
from uav_formation_env.config import EnvConfig
from uav_formation_env.core import FormationSim, separations
from uav_formation_env.scenarios import SCENARIOS, make_scenario, scenario_names

from .cli_args import check_out_dir, parse_set
from .paper_checks import REFERENCES, scenario_checks

PLANE_NAMES = {-1: "idle", 0: "H", 1: "V", 2: "BOTH"}

#: Per-step expert decisions copied into the trajectory, as (trajectory key, info key).
EXPERT_LOG = (("S_H", "S_paper_h"), ("S_V", "S_paper_v"), ("split", "split"),
              ("friendly_active", "friendly_active"), ("plane", "plane"), ("side_h", "side_h"),
              ("side_v", "side_v"), ("turn_dir", "turn_dir"), ("episode", "episode"),
              ("avoiding", "avoiding"), ("decide", "decide"), ("done", "done"),
              ("unavoidable", "unavoidable"), ("S_dec", "S_dec"), ("delta", "delta"),
              ("phi_s_h", "phi_s_h"), ("n_intervals", "n_intervals"), ("group", "group"),
              ("lead", "lead"), ("main", "main"), ("first_done", "first_done"))


def run_scenario(scenario: str | EnvConfig, expert_config: ExpertConfig | None = None,
                 progress=None) -> dict[str, np.ndarray]:
    """Fly the expert through one scenario (B = 1) and return the trajectory as arrays.

    Row i of every per-step array is the state at ``t[i]``, the decisions taken from it and the
    rates realised over the following step.

    Args:
        scenario: a scenario name or an EnvConfig.
        expert_config: controller parameters (defaults: spec section 2).
        progress: optional callable ``progress(steps_done)`` called every 100 steps.

    Returns:
        dict with the keys documented in the README (trajectory.npz), arrays without the env axis.
    """
    config = make_scenario(scenario) if isinstance(scenario, str) else scenario
    sim = FormationSim(config)
    expert = CollisionConeExpert(config, expert_config)
    state = sim.reset(1)
    expert.reset(state)
    n_steps = config.n_steps
    log: dict[str, list] = {k: [] for k in ("uav_pos", "uav_psi", "uav_gamma", "psi_rate",
                                            "gamma_rate", "obs_pos", "d_obs", "d_uav", "u")}
    for key, _ in EXPERT_LOG:
        log[key] = []
    d_obs, d_uav = separations(state)
    for i in range(n_steps):
        u = expert.act(sim.observed(state))
        tr = sim.step(state, u)
        for key, val in (("uav_pos", state.uav_pos), ("uav_psi", state.uav_psi),
                         ("uav_gamma", state.uav_gamma), ("psi_rate", tr.state.psi_rate),
                         ("gamma_rate", tr.state.gamma_rate), ("obs_pos", state.obs_pos),
                         ("d_obs", d_obs), ("d_uav", d_uav), ("u", u)):
            log[key].append(val[0])
        for key, ikey in EXPERT_LOG:
            log[key].append(expert.info[ikey][0])
        state, d_obs, d_uav = tr.state, tr.d_obs, tr.d_uav
        if progress is not None and (i + 1) % 100 == 0:
            progress(100)
    out = {k: np.asarray(v) for k, v in log.items()}
    d, s = config.dynamics, config.sensor
    out.update(
        t=np.arange(n_steps) * d.dt, obs_vel=np.repeat(config.scenario.obs_vel[None], n_steps, 0),
        d_C=np.float64(s.d_c), d_RG=np.float64(s.d_rg), r_lim=np.float64(d.r_lim),
        q_lim=np.float64(d.q_lim), gamma_max=np.float64(d.gamma_max),
        d_FS=np.float64(config.formation.d_fs), dt=np.float64(d.dt),
        delay_s=np.float64(config.delay_s), goal=np.asarray(config.scenario.goal),
        slots=np.asarray(config.scenario.slots))
    return out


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

    out = check_out_dir(args.out)
    names = scenario_names() if args.scenario == "all" else [args.scenario]
    if names[0] not in SCENARIOS:
        raise ValueError(f"unknown scenario {args.scenario!r}; expected 'all' or one of {scenario_names()}")
    env_over, expert_over = _split_overrides(args.set or [])
    base = ExpertConfig.paper() if args.policy == "paper" else ExpertConfig()
    expert_cfg = dataclasses.replace(base, **expert_over)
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

def register(subparsers) -> None:
    """Add ``uav-formation simulate`` to the CLI's subparsers."""
    sim = subparsers.add_parser("simulate", help="reproduce the paper's scenarios with the expert")
    sim.add_argument("--scenario", default="all", help=f"'all' or one of: {', '.join(scenario_names())}")
    sim.add_argument("--policy", default="expert", choices=["expert", "paper"],
                     help="expert: the default ExpertConfig (docs/expert.md); paper: ExpertConfig.paper(), "
                          "spec section 5 as written")
    sim.add_argument("--out", default="reports/paper", help="output folder (default reports/paper)")
    sim.add_argument("--set", action="append", metavar="KEY=VALUE",
                     help="override a config or expert parameter, e.g. --set d_rg=5550 "
                          "--set heading_solver=rotate_sigma (repeatable)")
    sim.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    sim.set_defaults(func=cmd_simulate)
