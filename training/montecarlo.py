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
resumed run writes the same report as an uninterrupted one (a test). ``--resume`` with more encounters
extends a run whose batches were all full (its batches are the longer run's first ones: a test).

This module is the run and the command; the batches and the rows file are
:mod:`training.batch_runs`, the report :mod:`training.mc_report`, the intervals
:mod:`training.intervals` (their names are re-exported here).
"""

from __future__ import annotations

import functools
import json
import math
import threading
import time
from pathlib import Path

from uav_formation_env.suites import base_config

from .batch_runs import (
    DEFAULT_PRESET,
    PRESETS,
    ROW_KEYS,
    ROWS_FILE,
    STATE_FILE,
    append_rows,
    check_batch_args,
    draw_batch,
    generator,
    open_rows,
    read_rows,
    write_atomic,
)
from .cli_args import add_batch_args, parse_set, run_resumable
from .intervals import betainc, clopper_pearson, paired_risk_ratio, rate
from .mc_report import markdown_report, pct, risk_ratio_text, summarise, write_report
from .policies import policy_choices, resolve_policy
from .runner import BACKENDS, run_suite_entries, submit_suite_entries, worker_pool

COUNTERFACTUAL = "goal"
#: the CLI's env rows in flight per worker: the expert's CPU over 500 encounters, one process, was 17.6-18.3 s at
#: 250 rows against 19.3 at 150, 20.2 at 350 and 18.4 at 500 (one row each, then the batch waits for its longest
#: episode); docs/performance.md, "Defaults of the batched runs, the observation's cone block, ..."
DEFAULT_ROWS = 250


def check_args(policy, encounters, seed, workers, batch, backend, rows=None) -> None:
    """Raise ValueError naming the first bad argument and its allowed range."""
    if not (isinstance(policy, str) and policy.strip()):
        raise ValueError(f"--policy must be one of {policy_choices()} or a model zip path, got {policy!r}")
    check_batch_args(encounters, seed, workers, batch, rows)
    if backend not in BACKENDS:
        raise ValueError(f"--backend must be one of {list(BACKENDS)}, got {backend!r}")
    if backend == "ray":
        from .ray_tasks import import_ray

        import_ray()  # RayUnavailableError (a ValueError) with the install hint


def _settings(policy, encounters, seed, batch, preset, sets) -> dict:
    return {"policy": policy, "counterfactual": COUNTERFACTUAL, "encounters": encounters, "seed": seed,
            "batch": batch, "preset": preset, "set": {k: list(v) if isinstance(v, tuple) else v
                                                      for k, v in sorted((sets or {}).items())}}


def _row(role: str, batch: int, r: dict, sc) -> dict:
    return {"index": int(r["index"]), "batch": batch, "role": role, "scenario": sc.name,
            **{k: r.get(k) for k in ROW_KEYS}, "shape": sc.info.get("shape"), "three_d": sc.info.get("three_d"),
            "t_detect": sc.info.get("t_detect")}


def run_montecarlo(policy: str, encounters: int, out, seed: int = 0, workers: int = 1, batch: int = 1000,
                   preset: str | None = DEFAULT_PRESET, sets: dict | None = None, resume: bool = False,
                   backend: str = "process", progress: bool = True, plots: bool = True, on_batch=None,
                   rows_in_flight: int | None = None) -> dict:
    """Fly ``encounters`` encounters with ``policy`` and ``goal``, stream the rows, write the report.

    Args:
        policy: a policy name or model path (``training.policies.resolve_policy``).
        rows_in_flight: env rows in flight per worker (default: one per encounter of the worker's share of a
            batch); fewer rows refill each ended row with the next encounter (``runner.run_entries``),
            the same rows whatever ``rows_in_flight`` (a learned policy's torch kernels: to the last bits).
        out: output folder: rows.jsonl, state.json, timing.json, report.json, report.md, plots.
        resume: keep the finished batches of a run with the same settings in ``out`` (or with fewer
            encounters, all its batches full: the run is extended); without it, a folder holding rows is refused.
        plots: also draw the report's PNG figures.
        on_batch: called with the batch index after each batch is on disk (tests inject a crash).

    Returns:
        The report (also in ``report.json``).
    """
    check_args(policy, encounters, seed, workers, batch, backend, rows_in_flight)
    gen = generator(preset, sets)
    resolve_policy(policy)  # an unknown name or a bad model file fails here, before any drawing
    out = Path(out)
    settings = _settings(policy, encounters, seed, batch, preset, sets)
    n_batches = math.ceil(encounters / batch)
    done = open_rows(out, settings, resume, batch, encounters, extendable=True)
    timing = {"draw_s": 0.0, "labels_s": 0.0, "draw_wait_s": 0.0, "policy_s": 0.0, "goal_s": 0.0,
              "encounters_flown": 0}
    todo = [i for i in range(n_batches) if i not in done]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=encounters, initial=encounters - sum(min(batch, encounters - i * batch) for i in todo),
                   unit="enc", desc=f"montecarlo {policy}")
    pool = worker_pool(workers, backend) if todo else None   # one pool for every batch: its workers stay warm

    def draw(i):
        t0 = time.perf_counter()
        entries, t_lab = draw_batch(seed, i, min(batch, encounters - i * batch), gen, i * batch)
        return entries, t_lab, time.perf_counter() - t0

    # with a worker pool the next batch is drawn in a thread while the workers fly this one (the draw is
    # deterministic in (seed, batch): nothing of it is lost or changed by drawing early). The pool's workers fork at
    # the first submit, after the first draw's thread has ended: no thread is running when they do.
    nxt = _DrawAhead(draw, todo[0]) if pool is not None and todo else None
    try:
        for j, i in enumerate(todo):
            size = min(batch, encounters - i * batch)
            t0 = time.perf_counter()
            entries, t_lab, t_draw = nxt.result() if nxt is not None else draw(i)
            t_wait = time.perf_counter() - t0    # the part of the draw the flights did not hide
            # no expert shadow: its agreement columns are not among the rows' ROW_KEYS (for a learned policy it
            # was more than half of the flight)
            if pool is not None:   # both runs queued at once: a worker done with its policy chunk flies goal's
                rows_p = submit_suite_entries(policy, entries, workers, pool, rows_in_flight, shadow=False)
                rows_g = submit_suite_entries(COUNTERFACTUAL, entries, workers, pool, rows_in_flight)
                nxt = _DrawAhead(draw, todo[j + 1]) if j + 1 < len(todo) else None
            else:                  # one after the other, when called
                rows_p = functools.partial(run_suite_entries, policy, entries, workers, backend, rows=rows_in_flight,
                                           shadow=False)
                rows_g = functools.partial(run_suite_entries, COUNTERFACTUAL, entries, workers, backend,
                                           rows=rows_in_flight)
            t1 = time.perf_counter()
            rows_p = rows_p()
            t2 = time.perf_counter()
            rows_g = rows_g()
            t3 = time.perf_counter()
            lines = []
            for role, rows in (("policy", rows_p), ("goal", rows_g)):
                lines += [_row(role, i, {**r, "index": i * batch + r["index"]}, entries[r["index"]][0]) for r in rows]
            append_rows(out, lines)
            timing["draw_s"] += t_draw - t_lab
            timing["labels_s"] += t_lab
            timing["draw_wait_s"] += t_wait
            timing["policy_s"] += t2 - t1
            timing["goal_s"] += t3 - t2
            timing["encounters_flown"] += size
            if bar is not None:
                bar.update(size)
            if on_batch is not None:
                on_batch(i)
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
        if bar is not None:
            bar.close()
        if timing["encounters_flown"]:
            write_atomic(out / "timing.json", json.dumps(_timing(timing, workers), indent=1))
    rows = read_rows(out, batch, n_batches, encounters)
    all_rows = [r for i in sorted(rows) for r in rows[i]]
    report = summarise(all_rows, settings, base_config(gen["overrides"]))
    write_report(report, all_rows, out, plots)
    return report


class _DrawAhead:
    """``fn(*args)`` in a daemon thread: :meth:`result` waits for its value (or raises its exception). An
    interrupted run exits without waiting for a draw in flight (its batch is drawn again on ``--resume``)."""

    def __init__(self, fn, *args):
        self._out = None
        self._thread = threading.Thread(target=self._run, args=(fn, args), daemon=True)
        self._thread.start()

    def _run(self, fn, args):
        try:
            self._out = (fn(*args), None)
        except BaseException as exc:   # handed to the main thread by result()
            self._out = (None, exc)

    def result(self):
        self._thread.join()
        value, exc = self._out
        if exc is not None:
            raise exc
        return value


def _timing(t: dict, workers: int) -> dict:
    """timing.json: ``draw_s`` / ``labels_s`` the seconds of drawing and labelling the batches, ``draw_wait_s`` the
    part of them the flights did not hide (with a worker pool the next batch is drawn while this one flies),
    ``policy_s`` the wall until the policy's rows of each batch were in, ``goal_s`` the wall after that until the
    counterfactual's were (its chunks are queued with the policy's: a worker done early flies them);
    ``total_s`` = draw_wait_s + policy_s + goal_s, the batches' wall; ``labels_share`` labels_s / total_s (the
    labelling's seconds against the wall, most of them hidden with a pool); ``encounters_per_s``: the encounters
    over total_s, policy_s and goal_s (with a pool the last is over goal's unhidden wall only)."""
    total = t["draw_wait_s"] + t["policy_s"] + t["goal_s"]
    n = t["encounters_flown"]
    return {**{k: round(v, 3) for k, v in t.items()}, "workers": workers, "total_s": round(total, 3),
            "labels_share": round(t["labels_s"] / total, 4) if total else None,
            "encounters_per_s": {"total": n / total if total else None,
                                 "policy": n / t["policy_s"] if t["policy_s"] else None,
                                 "goal": n / t["goal_s"] if t["goal_s"] else None}}


def cmd_montecarlo(args) -> int:

    sets = dict(parse_set(args.set or []))
    out = Path(args.out) if args.out else Path("reports/montecarlo") / f"{args.policy}_{args.preset or 'custom'}"
    rep = run_resumable(lambda: run_montecarlo(args.policy, args.encounters, out, seed=args.seed,
                                               workers=args.workers, batch=args.batch, preset=args.preset,
                                               sets=sets, resume=args.resume, backend=args.backend,
                                               rows_in_flight=args.rows), out, ROWS_FILE)
    if rep is None:
        return 130
    o = rep["overall"]
    print(f"P(loss) {pct(o['loss'])}, goal {pct(o['goal_loss'])}, risk ratio {risk_ratio_text(o['risk_ratio'])}, "
          f"success {pct(o['success'])}")
    print(f"wrote {out}/report.md, report.json, rows.jsonl, plots")
    return 0


def register(subparsers) -> None:
    """Add ``uav-formation montecarlo`` to the CLI's subparsers."""
    p = subparsers.add_parser("montecarlo", help="paired Monte Carlo of a policy against goal over the encounter model")
    p.add_argument("--policy", required=True, help=f"one of {', '.join(policy_choices())}, or a model zip path; "
                                                   "shield:NAME: any of them behind the safety shield")
    p.add_argument("--encounters", type=int, required=True, help="number of encounters")
    add_batch_args(p, 1000, DEFAULT_PRESET, PRESETS)
    p.add_argument("--rows", type=int, default=DEFAULT_ROWS,
                   help=f"env rows in flight per worker (default {DEFAULT_ROWS}, or the worker's share of a batch if "
                        "that is smaller); fewer rows than encounters refill each ended row with the next one: the "
                        "same rows, fewer idle ones")
    p.add_argument("--set", action="append", metavar="FIELD=VALUE",
                   help="override an EncounterConfig field in every variant, e.g. --set n_obstacles=[2,4] "
                        "(JSON; repeatable)")
    p.add_argument("--backend", choices=BACKENDS, default="process", help="process (default) or ray (the ray extra)")
    p.add_argument("--out", default=None, help="output folder (default reports/montecarlo/<policy>_<preset>)")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted run in --out (or extend it with more --encounters)")
    p.set_defaults(func=cmd_montecarlo)


__all__ = ["COUNTERFACTUAL", "DEFAULT_PRESET", "PRESETS", "ROWS_FILE", "ROW_KEYS", "STATE_FILE", "base_config",
           "betainc", "clopper_pearson", "draw_batch", "markdown_report", "paired_risk_ratio", "rate",
           "run_montecarlo", "summarise"]
