"""Train a new clone on the data parts an imitation run already recorded (no new roll-outs).

A ``train bc`` / ``train dagger`` run folder keeps every collection's samples in ``data/part_NNN.npz``
(observations, continuous teacher labels). This fits a fresh policy of the run's network and
observation normaliser (fitted to ``part_000``'s observations, as the run fitted its own) to the
aggregate of all parts, with the run's env config changed by ``--set`` (e.g. ``action_bins=21``: a
discrete head trained by cross-entropy on the labels' nearest levels; ``loss`` follows: ``ce`` with
bins, else the run's), for ``--epochs`` epochs, and saves it as a model zip with the metadata
``load_policy`` reads. ``--init MODEL.zip`` (one this script wrote) trains that model further instead,
with a fresh optimiser. Prints the loss per epoch and the 64-encounter held-out success of the run.
Run: ``python benchmarks/retrain_parts.py RUN_FOLDER --out MODEL.zip --set action_bins=21 --epochs 12``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from training.cli_args import parse_set
from training.imitation import as_tensors
from training.learned import META_ATTR, load_model, model_metadata
from training.train_loops import _bc_model, _evaluate, _trainer, env_configs


def load_parts(run: Path) -> tuple[np.ndarray, np.ndarray]:
    """(obs (M, D), labels (M, 2)) of every ``data/part_NNN.npz`` of ``run``, in order.

    Raises:
        FileNotFoundError: the run holds no data part.
    """
    files = sorted((run / "data").glob("part_*.npz"))
    if not files:
        raise FileNotFoundError(f"{run / 'data'}: no part_NNN.npz (a train bc / dagger run folder)")
    parts = [np.load(f) for f in files]
    return np.concatenate([d["obs"] for d in parts]), np.concatenate([d["labels"] for d in parts])


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a train bc / dagger run folder with data/part_NNN.npz")
    parser.add_argument("--out", required=True, type=Path, help="model zip to write")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="env config overrides")
    parser.add_argument("--epochs", type=int, default=12)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--init", type=Path, default=None, help="continue training this model zip")
    args = parser.parse_args()
    config = json.loads((args.run / "config.json").read_text())
    env = {**config["env_overrides"], **dict(parse_set(args.set))}
    env_config, encounter = env_configs(env, config["encounter_overrides"])
    p = {**config["params"], "seed": args.seed, "loss": "ce" if env_config.action_bins else config["params"]["loss"]}
    torch.set_num_threads(p["threads"])
    t0 = time.perf_counter()
    obs, labels = load_parts(args.run)
    first = np.load(args.run / "data" / "part_000.npz")["obs"]
    model = _bc_model(env_config, p, "dagger", first) if args.init is None else load_model(args.init)
    trainer = _trainer(model, p)
    before = 0 if args.init is None else getattr(model, META_ATTR).get("epochs", 0)
    print(f"{len(obs):,} samples from {args.run}, env overrides {env}, loss {p['loss']}, "
          f"net {p['net_arch']}, {time.perf_counter() - t0:.0f} s to load", flush=True)
    obs_t, lab_t = as_tensors(obs, labels)
    for e in range(args.epochs):
        loss = trainer.epoch(obs_t, lab_t)
        print(f"epoch {e + 1}: loss {loss:.4f}, {time.perf_counter() - t0:.0f} s", flush=True)
    setattr(model, META_ATTR, {**model_metadata("dagger", env_config), "retrained_from": str(args.run),
                               "epochs": before + args.epochs, "samples": len(obs)})
    args.out.parent.mkdir(parents=True, exist_ok=True)
    model.save(args.out)
    sr = _evaluate(model, {**p, "eval_episodes": p.get("eval_episodes") or 64}, env_config, encounter)
    print(f"wrote {args.out}; held-out success on 64 random encounters {sr:.3f}; "
          f"{time.perf_counter() - t0:.0f} s in all (action_bins = {env_config.action_bins})")


if __name__ == "__main__":
    main()
