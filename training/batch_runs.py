"""Batched encounter runs that resume (``montecarlo`` and ``sweep``): the presets, drawing a batch,
the argument checks, and the rows file.

Batch i draws from ``np.random.default_rng([seed, i])``, so any batch can be drawn again alone. Each
finished batch appends its rows to ``rows.jsonl`` in one fsync'd write; the rows file is the record
of what is done (a batch counts once all its rows are there), ``state.json`` the run's settings.
"""

from __future__ import annotations

import bisect
import dataclasses
import json
import math
import os
import subprocess
import time
import warnings
from collections import defaultdict
from pathlib import Path

import numpy as np

from uav_formation_env.config import EncounterConfig
from uav_formation_env.scenarios import label_encounters, sample_encounter
from uav_formation_env.suites import _GENERATORS, base_config

#: ``--preset`` names: the suites' generators (variants with their shares); ``dense`` / ``vertical``
#: are the v1 ones. The vertical suite's filter (a climb or dive needed) is not applied here.
PRESETS = {**{name: name for name in _GENERATORS}, "dense": "dense_v1", "vertical": "vertical_v1"}
DEFAULT_PRESET = "encounters_v1"
#: Per-encounter columns kept from the evaluation rows (episode metrics and strata).
ROW_KEYS = ("success", "separation_loss", "separation_loss_obstacle", "separation_loss_friendly",
            "min_separation_obstacle_m", "min_separation_uav_m", "friendly_loss_obstacle_m", "splits", "end_reason",
            "episode_length_s", "time_to_goal_s", "envelope_label", "counterfactual_loss", "S_paper_h", "S_paper_v",
            "S_dec", "n_uavs", "n_obstacles", "approach", "speed_band")
ROWS_FILE, STATE_FILE = "rows.jsonl", "state.json"
MAX_ENCOUNTERS = 10_000_000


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


def draw_batch(seed: int, batch: int, size: int, gen: dict, start: int, label: bool = True) -> tuple[list, float]:
    """The encounters of one batch, labelled, as (ScenarioConfig, overrides) entries; and the seconds
    spent labelling them (:func:`label_entries`, the whole batch at once). Deterministic in (seed, batch).
    ``label`` False leaves the labels to :func:`label_entries` (in the worker that flies them, say; the
    labels do not depend on how the encounters are grouped) and gives 0 seconds."""
    rng = np.random.default_rng([seed, batch])
    config = base_config(gen["overrides"])
    variants = [enc for _, enc in gen["variants"]]
    cdf = np.array([s for s, _ in gen["variants"]]).cumsum()
    cdf = (cdf / cdf[-1]).tolist()    # Generator.choice(p=shares)'s cdf: one rng.random() a draw, as it takes
    entries = [(sample_encounter(rng, variants[bisect.bisect_right(cdf, rng.random())], config,
                                 name=f"mc_{start + j:07d}"), gen["overrides"]) for j in range(size)]
    return entries, (label_entries(entries, gen) if label else 0.0)


def label_entries(entries: list, gen: dict) -> float:
    """Label :func:`draw_batch`'s entries of ``gen`` in place, all at once (``scenarios.label_encounters``):
    each encounter's ``info`` gets its labels. Returns the seconds it took."""
    t0 = time.perf_counter()
    scenarios = [sc for sc, _ in entries]
    labels = label_encounters(scenarios, base_config(gen["overrides"]), label_names=gen["labels"])
    for sc, lab in zip(scenarios, labels):
        sc.info.update(lab)  # the encounter's own dict: no second validation of a ScenarioConfig
    return time.perf_counter() - t0


def check_batch_args(encounters, seed, workers, batch, rows=None) -> None:
    """The checks a batched run shares (montecarlo, sweep): a ValueError naming the argument and its range
    (``rows``: env rows in flight per worker, None for one per encounter)."""
    if not (_is_int(encounters, 1) and encounters <= MAX_ENCOUNTERS):
        raise ValueError(f"--encounters must be an integer in [1, {MAX_ENCOUNTERS}], got {encounters!r}")
    if not (_is_int(seed, 0) and seed < 2**63):
        raise ValueError(f"--seed must be an integer in [0, 2**63), got {seed!r}")
    if not _is_int(workers, 1):
        raise ValueError(f"--workers must be an integer >= 1, got {workers!r}")
    if not _is_int(batch, 1):
        raise ValueError(f"--batch must be an integer >= 1, got {batch!r}")
    if not (rows is None or _is_int(rows, 1)):
        raise ValueError(f"--rows must be an integer >= 1, got {rows!r}")


def code_version() -> str:
    """The package version, and in a git checkout the last commit that changed the package's code
    (``0.1.0+4cc2220c1b2d``: ``uav_formation_env``, ``baselines``, ``training`` with its models; a commit of docs
    or tests alone does not count), ``+dirty`` with changes to that code not committed; ``state.json`` records it,
    so a resumed run says when other code flew its earlier rows (the rows do not record it)."""
    from uav_formation_env import __version__

    root, code = Path(__file__).resolve().parent.parent, ["uav_formation_env", "baselines", "training"]
    try:
        last = subprocess.run(["git", "-C", str(root), "log", "-1", "--format=%h", "--abbrev=12", "--", *code],
                              capture_output=True, text=True, timeout=10)
        if last.returncode or not last.stdout.strip():
            return __version__
        dirty = subprocess.run(["git", "-C", str(root), "diff", "--quiet", "HEAD", "--", *code],
                               capture_output=True, timeout=10).returncode
    except (OSError, subprocess.SubprocessError):
        return __version__
    return f"{__version__}+{last.stdout.strip()}" + ("+dirty" if dirty else "")


def open_rows(out: Path, settings: dict, resume: bool, batch: int, encounters: int, per_encounter: int = 2,
              kind: str = "montecarlo", extendable: bool = False) -> dict:
    """Start or resume the row stream of a batched run in ``out``; returns the finished batches.

    A new run refuses a folder that holds rows. ``resume`` checks that ``state.json`` holds the same
    ``settings`` (with ``extendable``, more encounters may extend a run whose batches were all full:
    batch i is drawn alike either way), keeps only the complete batches of ``rows.jsonl`` (so it never
    holds a batch twice) and returns them as {batch index: rows}. Either way ``state.json`` is written, with
    ``code``: the :func:`code_version` of every run that flew into the folder, in order; a resume by other code
    than the last warns (UserWarning) that the report will mix the two.
    """
    state_path, rows_path = out / STATE_FILE, out / ROWS_FILE
    now = code_version()
    code = [now]
    if resume:
        if not state_path.exists():
            raise ValueError(f"--resume: no {state_path} (nothing to resume); run without --resume")
        try:
            state = json.loads(state_path.read_text())
            old = state["settings"]
            before = list(state.get("code", []))
        except (json.JSONDecodeError, KeyError, TypeError, AttributeError) as exc:
            raise ValueError(f"--resume: {state_path} is not a {kind} state file ({exc!r})") from exc
        if before[-1:] not in ([], [now]):
            warnings.warn(f"--resume: the rows in {out} so far were flown by {before[-1]}, this run is {now}: "
                          f"the report will mix the two", UserWarning, stacklevel=2)
        code = before if before[-1:] == [now] else before + [now]
        extend = extendable and _is_int(old.get("encounters"), 1) and old["encounters"] % batch == 0 \
            and encounters >= old["encounters"]
        diff = sorted(k for k in settings if old.get(k) != settings[k] and not (k == "encounters" and extend))
        if diff:
            raise ValueError(f"--resume: {state_path} was written with other settings ({', '.join(diff)}: "
                             f"{[old.get(k) for k in diff]}); use the same arguments or another --out")
        done = read_rows(out, batch, math.ceil(encounters / batch), encounters, per_encounter)
        write_atomic(rows_path, "".join(json.dumps(r) + "\n" for i in sorted(done) for r in done[i]))
    else:
        if rows_path.exists() and rows_path.stat().st_size > 0:
            raise ValueError(f"--out {out} already holds {ROWS_FILE}; pass --resume or choose another folder")
        out.mkdir(parents=True, exist_ok=True)
        rows_path.write_text("")
        done = {}
    write_atomic(state_path, json.dumps({"settings": settings, "code": code}, indent=1))
    return done


def append_rows(out: Path, lines: list[dict]) -> None:
    """Append one batch's rows to ``rows.jsonl`` in one write, on disk before the next batch starts."""
    with open(out / ROWS_FILE, "a") as f:
        f.write("".join(json.dumps(r) + "\n" for r in lines))
        f.flush()
        os.fsync(f.fileno())


def write_atomic(path: Path, text: str) -> None:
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
