"""Frozen evaluation suites: versioned JSON files in ``uav_formation_env/suites/``.

A suite is a list of entries ``{"scenario": ScenarioConfig dict, "overrides": {config field: value}}``
with the encounter's labels (S_paper and S_dec at detection, the reachability label, the
counterfactual) in ``scenario["info"]``. A published suite never changes: a new generator means a
new version (``_v1``), and a test regenerates the head of every random suite to prove the file and
the generator still agree.

Suites:
    ``paper_v0``: the ten paper scenarios with their parameters, flown for 650 s (PAPER_T_END).
    ``encounters_v0``: 1,000 random encounters from a pool of 3,000 (1,800 with 1-4 obstacles,
        1,200 harder ones with 4-8 obstacles starting just outside d_RG): every marginal and
        infeasible one (up to 150 of each), then an equal share per primary approach type x obstacle
        speed band (slower / about equal / faster than the UAV) cell.
    ``dense_v0``: 200 encounters with 6 to 8 obstacles and 3 to 6 UAVs.
    ``vertical_v0``: 200 encounters of a sluggish-yaw UAV (r_lim = 0.5 deg/s, gamma_max = 40 deg, as
        the paper's vertical unit case) where no heading manoeuvre keeps d_C but a climb or dive does.
    ``encounters_v1``, ``dense_v1``, ``vertical_v1``: the same generators and seeds under the v1
        rules: episodes of 2 x the straight time + 60 s (v0: 1.3 x + 60 s, shorter than ``search``'s
        own successes), the ``formation`` arrival rule (v0: ``own_goal``, see
        ``config.EpisodeConfig``), and the label ``no_simple_escape`` for what v0 called
        ``infeasible`` (no single manoeuvre of ``reachability`` keeps d_C, which a closed loop can
        still beat). The v0 -> v1 differences are the rules' alone.

Rules: a file records its ``version`` (and from v1 its ``rules``); every v1 entry carries
``arrival_rule`` in its overrides, and :func:`load_suite` adds ``arrival_rule = "own_goal"`` to the
entries of a version-0 file (written before the field existed), so v0 results reproduce.

Write them with ``python -m uav_formation_env.suites`` (minutes; only for a new version).
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np

from .config import APPROACHES, EncounterConfig, EnvConfig, ScenarioConfig
from .dynamics import velocity
from .reachability import LABELS, V0_LABELS, best_separation, manoeuvres
from .scenarios import SCENARIOS, encounter_labels, make_scenario, sample_encounter

SUITE_DIR = Path(__file__).parent / "suites"
SUITES = ("paper_v0", "encounters_v0", "dense_v0", "vertical_v0", "encounters_v1", "dense_v1", "vertical_v1")
#: The suite ``compare`` runs by default.
DEFAULT_SUITE = "encounters_v1"
#: Episode-rule overrides of a version-0 suite's entries (added by :func:`load_suite`).
V0_RULES = {"arrival_rule": "own_goal"}
SPEED_BANDS = ("slower", "equal", "faster")
#: Episode length of the paper_v0 entries [s]: the formation reaches its goal region at about
#: 527 s, after the 500 s the paper reproduction flies, so evaluation episodes can end in success.
PAPER_T_END = 650.0

#: The generator variants of each random suite family (EncounterConfig fields; v1 adds nothing).
_VARIANTS = {
    "encounters": [(1800, {"n_uavs": (1, 6), "n_obstacles": (1, 4)}),
                   (1200, {"n_uavs": (1, 6), "n_obstacles": (4, 8), "start_range": (1.0, 1.1), "fast_fraction": 0.7})],
    "dense": [(200, {"n_uavs": (3, 6), "n_obstacles": (6, 8)})],
    "vertical": [(800, {"n_uavs": (1, 3), "n_obstacles": (1, 2), "p_3d": 0.0, "fast_fraction": 0.0,
                        "max_speed_ratio": 1.0, "approach_weights": (0.2, 0.1, 0.2, 0.0, 0.5)})],
}
_FAMILIES = {"encounters": (20261212, 1000, {}), "dense": (20261213, 200, {}),
             "vertical": (20261214, 200, {"r_lim": math.radians(0.5), "gamma_max": math.radians(40.0)})}
#: v0's time limit: t_end = 1.3 x the straight time + 60 s (EncounterConfig.time_limit).
_V0_TIME_LIMIT = (1.3, 60.0)


def _generator(family: str, version: int) -> dict:
    seed, size, overrides = _FAMILIES[family]
    extra = {"time_limit": _V0_TIME_LIMIT} if version == 0 else {}
    return {"family": family, "version": version, "seed": seed, "size": size,
            "overrides": dict(overrides) if version == 0 else {**overrides, "arrival_rule": "formation"},
            "labels": V0_LABELS if version == 0 else LABELS,
            "variants": [(n, {**enc, **extra}) for n, enc in _VARIANTS[family]]}


#: The generator settings of each random suite (recorded in the file too).
_GENERATORS = {f"{family}_v{v}": _generator(family, v) for v in (0, 1) for family in _VARIANTS}
#: Non-feasible encounters kept per label before the cells are filled (encounters_v0).
_LABEL_QUOTA = 150


def base_config(overrides: dict | None = None) -> EnvConfig:
    """The EnvConfig every suite entry runs with: spec section 2 parameters, a decision every
    0.5 s, plus the entry's overrides."""
    return make_scenario("paper_iv_b", **{"decision_interval": 10, **(overrides or {})})


def speed_band(ratio: float) -> str:
    return "slower" if ratio < 0.8 else ("equal" if ratio <= 1.05 else "faster")


def primary_obstacle(sc: ScenarioConfig, speed: float) -> int:
    """Index of the obstacle with the smallest straight-flight closest approach to any UAV (-1: none)."""
    if sc.n_obstacles == 0:
        return -1
    vel = velocity(np.full(sc.n_uavs, speed), sc.uav_psi, sc.uav_gamma)
    r0 = sc.obs_pos[None] - sc.uav_pos[:, None]
    w = vel[:, None] - sc.obs_vel[None]
    t = np.clip(np.sum(r0 * w, -1) / np.maximum(np.sum(w * w, -1), 1e-12), 0.0, None)
    cpa = np.linalg.norm(r0 - w * t[..., None], axis=-1)
    return int(np.argmin(cpa.min(0)))


def stratum(sc: ScenarioConfig, speed: float) -> tuple[str, str]:
    """(primary approach, speed band) of an encounter."""
    k = primary_obstacle(sc, speed)
    if k < 0:
        return ("none", "none")
    approach = sc.info["approach"][k]
    return (approach, "static" if approach == "static" else speed_band(sc.info["speed_ratio"][k]))


def _vertical_needed(sc: ScenarioConfig, config: EnvConfig) -> bool:
    """No heading manoeuvre keeps d_C (+5 %) from detection, but a climb or dive does."""
    t = sc.info.get("t_detect")
    if t is None:
        return False
    n = sc.n_uavs
    vel = velocity(np.full(n, config.dynamics.speed), sc.uav_psi, sc.uav_gamma)
    best = best_separation((sc.uav_pos + vel * t)[None], sc.uav_psi[None], sc.uav_gamma[None],
                           np.full((1, n), config.dynamics.speed), (sc.obs_pos + sc.obs_vel * t)[None],
                           sc.obs_vel[None], np.ones((1, sc.n_obstacles), bool), config.dynamics,
                           min(sc.t_end - t, 600.0), dt=1.0)[0]
    n_turn = len(manoeuvres(config.dynamics.gamma_max)) - 4
    d = config.sensor.d_c * 1.05
    return bool((best[:, :n_turn].max(-1) <= d).any() and (best.max(-1) > d).all())


def build_suite(name: str, progress=None) -> dict:
    """Generate a suite (deterministic). Slow for the random suites: use the published files."""
    if name == "paper_v0":
        entries = []
        for scen in SCENARIOS:
            cfg = make_scenario(scen)
            over = {"delay_s": cfg.delay_s} if cfg.delay_s else {}
            if scen == "unit_vertical":
                over.update(r_lim=cfg.dynamics.r_lim, gamma_max=cfg.dynamics.gamma_max)
            over["decision_interval"] = 1
            # 650 s instead of the simulate job's 500 s: the goal region is ~527 s of flight away
            sc = dataclasses.replace(cfg.scenario, t_end=PAPER_T_END)
            sc = dataclasses.replace(sc, info={**sc.info, **encounter_labels(sc, cfg)})
            entries.append({"scenario": sc.to_dict(), "overrides": over})
        return {"name": name, "version": 0, "generator": "paper scenarios, spec.md section 7",
                "entries": entries}
    if name not in _GENERATORS:
        raise ValueError(f"unknown suite {name!r}; expected one of {SUITES}")
    gen = _GENERATORS[name]
    config = base_config(gen["overrides"])
    rng = np.random.default_rng(gen["seed"])
    pool = []
    for count, enc_kwargs in gen["variants"]:
        enc = EncounterConfig(**enc_kwargs)
        for _ in range(count):
            sc = sample_encounter(rng, enc, config, name=f"{name}_{len(pool):05d}")
            sc = dataclasses.replace(sc, info={**sc.info, **encounter_labels(sc, config, label_names=gen["labels"])})
            if gen["family"] != "vertical" or _vertical_needed(sc, config):
                pool.append(sc)
            if progress:
                progress(1)
    chosen = (_select(pool, gen["size"], config, rng, gen["labels"]) if gen["family"] == "encounters"
              else pool[:gen["size"]])
    listed = lambda e: {k: list(v) if isinstance(v, tuple) else v for k, v in e.items()}
    out = {"name": name, "version": gen["version"],
           "generator": {"seed": gen["seed"], "overrides": gen["overrides"],
                         "variants": [[n, listed(e)] for n, e in gen["variants"]]}}
    if gen["version"] >= 1:
        out["rules"] = {"arrival_rule": gen["overrides"]["arrival_rule"],
                        "time_limit": list(EncounterConfig().time_limit),
                        "labels": list(gen["labels"])}
    return {**out, "strata": _counts(chosen, config),
            "entries": [{"scenario": sc.to_dict(), "overrides": gen["overrides"]} for sc in chosen]}


def _select(pool, size, config, rng, labels=LABELS):
    """Non-feasible encounters first (up to _LABEL_QUOTA per label), then an equal share per
    (approach, speed band) cell, the remainder drawn at random."""
    chosen = []
    for lab in (labels[2], labels[1]):
        chosen += [s for s in pool if s.info["label"] == lab][:_LABEL_QUOTA]
    taken = {s.name for s in chosen}
    cells: dict[tuple, list] = {}
    for sc in pool:
        if sc.name not in taken:
            cells.setdefault(stratum(sc, config.dynamics.speed), []).append(sc)
    quota = (size - len(chosen)) // max(len(cells), 1)
    for key in sorted(cells):
        chosen += cells[key][:quota]
    rest = [s for key in sorted(cells) for s in cells[key][quota:]]
    idx = rng.permutation(len(rest))[: size - len(chosen)]
    chosen += [rest[i] for i in sorted(idx)]
    return sorted(chosen, key=lambda s: s.name)


def _counts(entries, config) -> dict:
    out: dict[str, int] = {}
    for sc in entries:
        a, band = stratum(sc, config.dynamics.speed)
        for key in (f"approach={a}", f"speed={band}", f"label={sc.info['label']}", f"{a}/{band}"):
            out[key] = out.get(key, 0) + 1
    return dict(sorted(out.items()))


def load_suite(name: str) -> list[tuple[ScenarioConfig, dict]]:
    """The entries of a published suite as (ScenarioConfig, config overrides) pairs.

    Raises:
        ValueError: unknown suite name, or a file that is not a valid suite.
    """
    if name not in SUITES:
        raise ValueError(f"unknown suite {name!r}; expected one of {SUITES}")
    path = SUITE_DIR / f"{name}.json"
    try:
        data = json.loads(path.read_text())
        entries = [(ScenarioConfig.from_dict(e["scenario"]), dict(e["overrides"])) for e in data["entries"]]
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:  # ValueError: not UTF-8 or JSON too
        raise ValueError(f"suite file {path} is missing or not a valid suite: {type(exc).__name__}: {exc}") from exc
    return _with_rules(entries, data.get("version", 0))


def _with_rules(entries: list, version: int) -> list:
    """A version-0 suite's entries run under the v0 episode rules (V0_RULES, unless an entry sets them)."""
    return [(sc, {**V0_RULES, **over}) for sc, over in entries] if version == 0 else entries


def main():
    from tqdm import tqdm

    SUITE_DIR.mkdir(exist_ok=True)
    for name in SUITES:
        path = SUITE_DIR / f"{name}.json"
        if path.exists():
            print(f"{path} exists: published suites never change (make a new version instead)")
            continue
        total = sum(n for n, _ in _GENERATORS[name]["variants"]) if name in _GENERATORS else len(SCENARIOS)
        with tqdm(total=total, desc=name) as bar:
            suite = build_suite(name, progress=bar.update)
        path.write_text(json.dumps(suite, separators=(",", ":")))
        print(f"wrote {path}: {len(suite['entries'])} entries {suite.get('strata', '')}")


if __name__ == "__main__":
    main()


__all__ = ["APPROACHES", "DEFAULT_SUITE", "SPEED_BANDS", "SUITES", "V0_RULES", "base_config", "build_suite",
           "load_suite", "stratum"]
