"""Evaluate a policy on a frozen suite: per-entry metrics, aggregates with 95 % intervals, strata.

``uav-formation evaluate --policy NAME|PATH --suite NAME`` runs every entry of the suite once and
writes ``results.csv`` (one row per entry), ``results.json`` and ``results.md`` (aggregates).

How entries run: :mod:`training.runner`; the metrics, intervals, strata and expert agreement:
:mod:`training.metrics`; the files and tables: :mod:`training.report_md`.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path

from baselines.policy import ExpertPolicy
from uav_formation_env.suites import SUITE_DIR, SUITES, load_suite

from .metrics import BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED, summarise
from .policies import policy_label, resolve_policy
from .report_md import print_tables, write_results
from .runner import BACKENDS, run_suite_entries


def check_args(suite, workers, limit):
    """Raise ValueError naming a bad suite name, worker count or limit."""
    if suite not in SUITES:
        raise ValueError(f"unknown suite {suite!r}; expected one of {list(SUITES)}")
    if not (isinstance(workers, int) and not isinstance(workers, bool) and workers >= 1):
        raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
    if limit is not None and not (isinstance(limit, int) and not isinstance(limit, bool) and limit >= 1):
        raise ValueError(f"limit must be None or an integer >= 1, got {limit!r}")


def suite_entries(suite: str, limit: int | None = None) -> list:
    """The first ``limit`` entries of a suite (all with None)."""
    entries = load_suite(suite)
    return entries[:limit] if limit is not None else entries


def _suite_hash(suite: str) -> str:
    return hashlib.sha256((SUITE_DIR / f"{suite}.json").read_bytes()).hexdigest()


def _rows_key(suite: str, n_entries: int, policy: str | None = None) -> dict:
    """What a stored rows file must match: the suite file's hash, the entries and (if given) the policy."""
    key = {"suite": suite, "suite_sha256": _suite_hash(suite), "indices": list(range(n_entries))}
    return key if policy is None else {**key, "policy": policy}


def load_rows(path: Path, key: dict) -> dict | None:
    """The stored ``{rows, seconds}`` of ``path`` if its key matches ``key`` (else None: recompute)."""
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
        if {k: data.get(k) for k in key} == key and isinstance(data["rows"], list):
            return {"rows": data["rows"], "seconds": data.get("seconds")}
    except (ValueError, KeyError, TypeError, AttributeError):
        pass  # a damaged file (not UTF-8, not JSON, not the file's shape) is recomputed
    return None


def save_rows(path: Path, key: dict, rows: list[dict], seconds: float | None = None) -> Path:
    """Write ``rows`` with their key; a crash mid-write leaves the old file, not a torn one."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps({**key, "seconds": seconds, "rows": rows}))
    os.replace(tmp, path)
    return path


def _expert_code_hash() -> str:
    """sha256 of the sources the reference expert's rows depend on (``baselines`` and ``uav_formation_env``)."""
    import baselines
    import uav_formation_env

    h = hashlib.sha256()
    for pkg in (baselines, uav_formation_env):
        for path in sorted(Path(pkg.__file__).parent.glob("*.py")):
            h.update(path.name.encode() + path.read_bytes())
    return h.hexdigest()


def expert_reference(suite: str, limit: int | None = None, workers: int = 1, cache: Path | None = None,
                     backend: str = "process") -> list[dict]:
    """The expert's rows on the suite's first ``limit`` entries, read from / written to ``cache`` (keyed by
    the suite and the expert's code, so a changed expert is flown again, not read stale)."""
    entries = suite_entries(suite, limit)
    key = {**_rows_key(suite, len(entries)), "expert_code_sha256": _expert_code_hash()}
    stored = None if cache is None else load_rows(cache, key)
    if stored is not None:
        return stored["rows"]
    rows = run_suite_entries("expert", entries, workers, backend)
    if cache is not None:
        save_rows(cache, key, rows)
    return rows


def _is_reference_expert(policy) -> bool:
    from baselines.expert import ExpertConfig

    return type(policy) is ExpertPolicy and policy.expert_config == ExpertConfig()


def evaluate(policy_spec, suite: str, workers: int = 1, limit: int | None = None, out=None,
             expert_rows: list[dict] | None = None, normalised: bool = True, backend: str = "process",
             reuse: bool = False) -> dict:
    """Run a policy on every entry of a suite and aggregate.

    Args:
        policy_spec: a name or path for :func:`~training.policies.resolve_policy`, or a policy object.
        suite: a suite name (``suites.SUITES``).
        workers: processes (entries are split into ``workers`` chunks per override group).
        limit: only the first ``limit`` entries.
        out: folder for results.csv / results.json / results.md (None: write nothing).
        expert_rows: the expert's rows on the same entries (skips computing them).
        normalised: compute the expert-normalised scores (runs the expert once if needed).
        backend: ``process`` or ``ray`` (:func:`run_suite_entries`).
        reuse: take the rows of an earlier run of the same policy on the same suite entries from
            ``out/rows.json`` (written by every run with ``out``) instead of flying them again.

    Returns:
        The content of results.json (policy, suite, n_entries, intervals, overall, by_label,
        by_approach, by_speed_band, normalised, expert_agreement) plus ``rows`` (per entry),
        ``seconds`` (the policy's run), ``reused`` (rows taken from ``out/rows.json``) and ``files``.

    Raises:
        ValueError: unknown suite or policy, bad workers / limit.
    """
    check_args(suite, workers, limit)
    if out is not None:  # before the run, not after it
        from .cli_args import check_out_dir

        out = check_out_dir(out)
    policy = resolve_policy(policy_spec) if isinstance(policy_spec, str) else policy_spec
    name = policy_label(policy_spec) if isinstance(policy_spec, str) else getattr(policy, "name", type(policy).__name__)
    entries = suite_entries(suite, limit)
    out = None if out is None else Path(out)
    key = _rows_key(suite, len(entries), name)
    stored = load_rows(out / "rows.json", key) if reuse and out is not None else None
    if stored is not None:
        rows, seconds = stored["rows"], stored["seconds"]
    else:
        t0 = time.perf_counter()
        # workers resolve a name themselves (no pickled model); one process reuses the resolved policy
        source = policy_spec if isinstance(policy_spec, str) and workers > 1 else policy
        rows = run_suite_entries(source, entries, workers, backend)
        seconds = time.perf_counter() - t0
    if normalised and expert_rows is None:
        if _is_reference_expert(policy):
            expert_rows = rows
        else:
            cache = None if out is None else out / "expert_reference.json"
            expert_rows = expert_reference(suite, limit, workers, cache, backend)
    result = {"policy": name, "suite": suite, "n_entries": len(rows), "limit": limit,
              "intervals": {"rates": "Wilson score, z = 1.96",
                            "means": f"percentile bootstrap over entries, {BOOTSTRAP_RESAMPLES} resamples, "
                                     f"seed {BOOTSTRAP_SEED}"},
              **summarise(rows, expert_rows if normalised else None)}
    files = write_results(result, rows, out) if out is not None else []
    if out is not None and stored is None:
        files.append(save_rows(out / "rows.json", key, rows, seconds))
    return {**result, "rows": rows, "seconds": seconds, "reused": stored is not None, "files": files}


# ---------------------------------------------------------------------------------------------
# command line
def cmd_evaluate(args) -> int:
    from .cli_args import check_out_dir

    check_args(args.suite, args.workers, args.limit)
    out = check_out_dir(args.out if args.out else Path("reports/eval") / f"{policy_label(args.policy)}_{args.suite}")
    result = evaluate(args.policy, args.suite, workers=args.workers, limit=args.limit, out=out, backend=args.backend)
    print_tables(result)
    print(f"{result['n_entries']} entries in {result['seconds']:.1f} s with {args.workers} worker(s)")
    print("wrote " + ", ".join(str(f) for f in result["files"]))
    return 0


def register(subparsers) -> None:
    """Add ``uav-formation evaluate`` to the CLI's subparsers."""
    from .policies import policy_choices

    p = subparsers.add_parser("evaluate", help="run a policy on a frozen suite: metrics with 95 %% intervals")
    p.add_argument("--policy", required=True, help=f"one of {', '.join(policy_choices())}, or a model zip path; "
                                                   "shield:NAME: any of them behind the safety shield")
    p.add_argument("--suite", required=True, help=f"one of {', '.join(SUITES)}")
    p.add_argument("--workers", type=int, default=1, help="processes (default 1)")
    p.add_argument("--backend", choices=BACKENDS, default="process",
                   help="process (default) or ray: chunks as Ray tasks (needs the ray extra)")
    p.add_argument("--limit", type=int, default=None, help="only the first N entries")
    p.add_argument("--out", default=None, help="output folder (default reports/eval/<policy>_<suite>)")
    p.set_defaults(func=cmd_evaluate)
