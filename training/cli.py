"""The ``uav-formation`` command line: one subcommand per module (simulate, evaluate, compare,
montecarlo, sweep, train), each adding itself with ``register(subparsers)``."""

from __future__ import annotations

import argparse
import sys

from . import compare, evaluate, montecarlo, simulate, sweep, train


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="uav-formation", description="UAV formation collision avoidance: "
                                     "paper scenarios, evaluation, comparison, Monte Carlo and training")
    sub = parser.add_subparsers(dest="command", required=True)
    for module in (simulate, evaluate, compare, montecarlo, sweep, train):
        module.register(sub)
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
