"""Wall time of ``evaluate`` over a whole frozen suite (target: the expert on the 1,000 entries of
``encounters_v0`` in under 60 s on 2 cores).

Run: ``python benchmarks/bench_eval.py [--policy expert] [--suite encounters_v0] [--workers 2]``.
Prints the wall time, the entries per second and the success rate (a check that it ran the suite).
"""

from __future__ import annotations

import argparse
import time

from training.evaluate import evaluate


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default="expert")
    parser.add_argument("--suite", default="encounters_v0")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=1)
    args = parser.parse_args()
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        res = evaluate(args.policy, args.suite, workers=args.workers, normalised=False)
        wall = time.perf_counter() - t0
        n = len(res["rows"])
        print(f"{args.policy} on {args.suite}: {n} entries, {args.workers} workers: {wall:.1f} s "
              f"({n / wall:.1f} entries/s), success rate {res['overall']['success_rate']['value']:.3f}")


if __name__ == "__main__":
    main()
