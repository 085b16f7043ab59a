"""Throughput of ``uav-formation montecarlo`` against issue 14's targets on 2 cores: the expert at least 170
encounters/s (100,000 in 10 minutes), ``search`` at least 30, a shipped learned model at least 150.

Run: ``python benchmarks/bench_montecarlo.py [--policy expert] [--policy ppo ...] [--encounters 1000]
[--workers W] [--rows R] [--batch B] [--repeats K]``. Each run is the command's own ``run_montecarlo`` with the
CLI's defaults (workers: the CPUs this process may use; 250 rows per worker) into a temporary folder, report and
plots included. Prints per run: the wall time, encounters/s, the minutes 100,000 encounters take at that rate, the
parts of ``timing.json`` (drawing, labels, the part of them waited for, the policy's flight, the ``goal``
counterfactual's after it), the load average
before the run, and the target. The first run of a fresh checkout compiles numba's cache: do not count it.

The targets were set on the machine of docs/performance.md's core table, whose dynamics step (``bench_core.py``'s
(a)) made 29.6 million UAV-steps/s at B = 1,024. ``--calibrate`` first measures that step here and prints each rate
also scaled by the two machines' ratio (the flights are compiled passes, which scale about alike; the scaled rate is
an estimate, the measured one is what this machine does; on a noisy VM the step's rate varies too: 4.4-9.8 million
over four runs of one session's).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

from bench_core import bench as core_step_rate

from training.cli_args import available_cpus
from training.montecarlo import DEFAULT_ROWS, run_montecarlo

#: issue 14's targets on 2 cores [encounters/s]; any other policy is a learned model (150)
TARGETS = {"expert": 170.0, "search": 30.0}
LEARNED_TARGET = 150.0
#: bench_core.py's (a) at B = 1,024 on the machine the targets were set on [UAV-steps/s] (docs/performance.md)
REFERENCE_CORE_RATE = 29.6e6


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", action="append", help="policy name or model path (repeatable; default expert)")
    parser.add_argument("--encounters", type=int, default=1000)
    parser.add_argument("--batch", type=int, default=1000)
    parser.add_argument("--workers", type=int, default=available_cpus())
    parser.add_argument("--rows", type=int, default=DEFAULT_ROWS)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--calibrate", action="store_true",
                        help="measure the core step first and print the rates scaled to the targets' machine")
    args = parser.parse_args()
    factor = None
    if args.calibrate:
        core = max(core_step_rate(1024, 20, 5, with_expert=False) for _ in range(3))   # best of 3: a noisy VM
        factor = REFERENCE_CORE_RATE / core
        print(f"core step here: {core / 1e6:.1f} million UAV-steps/s at B = 1,024 (the targets' machine: "
              f"{REFERENCE_CORE_RATE / 1e6:.1f}): scaled rates x {factor:.2f}", flush=True)
    for policy in args.policy or ["expert"]:
        for _ in range(args.repeats):
            with tempfile.TemporaryDirectory() as tmp:
                load = os.getloadavg()[0]
                t0 = time.perf_counter()
                run_montecarlo(policy, args.encounters, Path(tmp) / "mc", workers=args.workers, batch=args.batch,
                               rows_in_flight=args.rows, progress=False)
                wall = time.perf_counter() - t0
                t = json.loads((Path(tmp) / "mc" / "timing.json").read_text())
            rate = args.encounters / wall
            target = TARGETS.get(policy, LEARNED_TARGET)
            print(f"{policy}: {args.encounters} encounters, {args.workers} workers, {args.rows} rows: {wall:.1f} s "
                  f"({rate:.1f} enc/s, 100,000 in {1e5 / rate / 60:.0f} min; target {target:.0f} enc/s) | draw "
                  f"{t['draw_s']:.1f} s, labels {t['labels_s']:.1f} s (waited for {t['draw_wait_s']:.1f} s), policy "
                  f"{t['policy_s']:.1f} s, goal "
                  f"{t['goal_s']:.1f} s | load before {load:.2f}"
                  + ("" if factor is None else f" | scaled to the targets' machine: {rate * factor:.0f} enc/s"),
                  flush=True)


if __name__ == "__main__":
    main()
