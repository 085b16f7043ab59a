"""What every command shares: ``--set KEY=VALUE`` parsing and the ``--out`` folder check."""

from __future__ import annotations

import json
import os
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
