"""What every command shares: ``--set KEY=VALUE`` parsing, the ``--out`` folder check, the batched-run flags."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path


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


def available_cpus() -> int:
    """The CPUs this process may run on (its affinity mask where the OS has one, else ``os.cpu_count()``)."""
    if hasattr(os, "sched_getaffinity"):
        return max(len(os.sched_getaffinity(0)), 1)
    return max(os.cpu_count() or 1, 1)


def add_batch_args(parser, batch_default: int, preset_default: str, presets) -> None:
    """``--seed``, ``--workers``, ``--batch``, ``--preset`` of the batched-run commands (montecarlo, sweep).

    ``--workers`` defaults to :func:`available_cpus`: the rows do not depend on it (a test), so a batched run uses
    the machine unless told otherwise. Argparse's own errors (not an int, a bad choice) then print one line naming
    the command, not the usage.
    """
    parser.add_argument("--seed", type=int, default=0, help="seed (default 0); batch i draws from rng([seed, i])")
    parser.add_argument("--workers", type=int, default=available_cpus(),
                        help=f"processes (default: the CPUs this process may use, {available_cpus()} here)")
    parser.add_argument("--batch", type=int, default=batch_default,
                        help=f"encounters per batch, one fsync'd write each (default {batch_default})")
    parser.add_argument("--preset", default=preset_default,
                        help=f"generator preset, one of {', '.join(sorted(presets))} (default {preset_default})")

    def one_line_error(message: str):
        print(f"{parser.prog}: error: {message}", file=sys.stderr)
        sys.exit(2)

    parser.error = one_line_error


def run_resumable(run, out: Path, rows_file: str):
    """``run()`` of a batched command that streams its rows to ``out / rows_file``; on Ctrl-C, says where
    the finished batches are kept and returns None (the command then exits 130)."""
    try:
        return run()
    except KeyboardInterrupt:
        print(f"interrupted: finished batches are kept in {out / rows_file}; rerun with --resume", file=sys.stderr)
        return None
