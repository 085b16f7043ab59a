"""What a teacher's labels look like in each action mode: ``search`` flown in its own closed loop.

Flies ``search`` through the env in rate and in setpoint mode (``EnvConfig.action_mode``) over every
``--every``-th entry of the validation set (``benchmarks/validation.py``, v1 rules) and records, at every
decision of every UAV in its episode while an obstacle is detected (shared detection, Eq. 2), the
command the imitation pipeline would learn (``SetpointPolicy.commands``, clipped to [-1, 1]).
Prints per mode: the flight's success and losses; the heading and flight-path channels' share of
|a| >= 0.5 and mean |a|; the share beyond the range before the clip (|c| > 1); sign flips between
consecutive decisions of a UAV (both |a| >= 0.05); and the mean length of a run of hard commands
(|a| >= 0.5 with one sign) [decisions].
With ``--learner PATH`` (a model zip, flown in its own action mode) the learner flies instead and
``search`` shadows it (acts on every decision, never applied, as DAgger's relabelling): where the
shadow commands |a| >= 0.5, the share and mean |a| of the learner's command, and how often its sign
agrees.
Run: ``python benchmarks/label_stats.py [--every 10] [--modes rate setpoint] [--learner runs/X/model.zip]``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from baselines.search import SearchPolicy
from benchmarks.validation import loss_summary, validation_entries
from training.runner import run_entries
from uav_formation_env.suites import base_config


class RecordingSearch(SearchPolicy):
    """``search`` in a given action mode, recording its commands while an obstacle is detected."""

    def __init__(self, mode: str):
        super().__init__()
        self.mode = mode
        self.records = []   # per decision: (commands (B, N, 2) before the clip, (B, N) recorded)

    def env_config(self, config):
        return config.replace(action_mode=self.mode)

    def act(self, env, obs):
        c = self.commands(env, obs)
        ws = env.world_state
        d = np.linalg.norm(ws.obs_pos[:, None] - ws.uav_pos[:, :, None], axis=-1)               # (B, N, K)
        seen = (ws.obs_mask[:, None] & ws.alive[..., None] & (d < env.config.sensor.d_rg)).any((1, 2))
        self.records.append((c.copy(), env.active & seen[:, None]))
        return np.clip(c, -1.0, 1.0)


class ShadowedLearner:
    """A learned policy flown with ``search`` shadowing it; records (learner, shadow) commands."""

    def __init__(self, learner):
        self.learner, self.name, self.needs_obs = learner, learner.name, True
        self.shadow = RecordingSearch(learner.action_mode)
        self.flown = []

    def env_config(self, config):
        return self.learner.env_config(config)

    def reset(self, env, rows):
        self.learner.reset(env, rows)
        self.shadow.reset(env, rows)

    def act(self, env, obs):
        self.shadow.act(env, None)
        a = self.learner.act(env, obs)
        self.flown.append(a)
        return a


def shadow_stats(flown, records) -> dict:
    """The learner's heading command where the shadow's is hard (|a| >= 0.5), over detected decisions."""
    a = np.stack(flown)[..., 0]
    s = np.clip(np.stack([r[0] for r in records]), -1.0, 1.0)[..., 0]
    on = np.stack([r[1] for r in records]) & (np.abs(s) >= 0.5)
    return {"shadow_hard": int(on.sum()), "learner_below_0_2": float(np.mean(np.abs(a[on]) < 0.2)),
            "learner_hard": float(np.mean(np.abs(a[on]) >= 0.5)), "learner_mean_abs": float(np.mean(np.abs(a[on]))),
            "same_sign": float(np.mean(np.sign(a[on]) == np.sign(s[on])))}


def label_stats(records) -> dict:
    """Statistics of the recorded commands (see the module docstring), per channel (heading, flight path)."""
    c = np.stack([r[0] for r in records])            # (T, B, N, 2)
    on = np.stack([r[1] for r in records])           # (T, B, N)
    a = np.clip(c, -1.0, 1.0)
    out = {"decisions": int(on.sum())}
    for ch, name in ((0, "heading"), (1, "flight_path")):
        x, raw = a[..., ch][on], c[..., ch][on]
        out[f"{name}_hard"] = float(np.mean(np.abs(x) >= 0.5))
        out[f"{name}_mean_abs"] = float(np.mean(np.abs(x)))
        out[f"{name}_beyond_range"] = float(np.mean(np.abs(raw) > 1.0))
        prev, cur = a[:-1, ..., ch], a[1:, ..., ch]
        both = on[:-1] & on[1:] & (np.abs(prev) >= 0.05) & (np.abs(cur) >= 0.05)
        out[f"{name}_sign_flips"] = float(np.mean(np.sign(prev[both]) != np.sign(cur[both]))) if both.any() else None
        # runs of hard commands of one sign, per UAV along time
        hard = np.sign(a[..., ch]) * (np.abs(a[..., ch]) >= 0.5) * on                       # (T, B, N) in {-1, 0, 1}
        flat = hard.reshape(hard.shape[0], -1).T                                             # (B * N, T)
        padded = np.concatenate([np.zeros((flat.shape[0], 1)), flat, np.zeros((flat.shape[0], 1))], 1)
        starts = (padded[:, 1:] != padded[:, :-1]) & (padded[:, 1:] != 0)
        n_runs = int(starts.sum())
        out[f"{name}_hard_run_mean"] = float(np.count_nonzero(flat) / n_runs) if n_runs else None
    out["either_hard"] = float(np.mean((np.abs(a) >= 0.5).any(-1)[on]))
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--every", type=int, default=10, help="every k-th of the 300 validation entries")
    parser.add_argument("--modes", nargs="+", default=["rate", "setpoint"], choices=["rate", "setpoint"])
    parser.add_argument("--learner", nargs="*", default=[], help="model zips to fly with search shadowing")
    args = parser.parse_args()
    entries = validation_entries(300, 777)[::args.every]
    scenarios, overrides = [sc for sc, _ in entries], entries[0][1]
    if args.learner:
        from training.learned import load_policy

        for path in args.learner:
            t0 = time.perf_counter()
            pol = ShadowedLearner(load_policy(path))
            rows = run_entries(pol, scenarios, base_config(overrides), shadow=False)
            s, sh = loss_summary(rows), shadow_stats(pol.flown, pol.shadow.records)
            ls = label_stats([(f, r[1]) for f, r in zip(pol.flown, pol.shadow.records)])
            print(f"{path} ({pol.learner.action_mode}): n {s['n']}, success {s['success']:.3f}, loss {s['loss']:.3f}; "
                  f"where search shadowing commands |a| >= 0.5 ({sh['shadow_hard']} UAV-decisions): learner < 0.2 "
                  f"{sh['learner_below_0_2']:.3f}, >= 0.5 {sh['learner_hard']:.3f}, "
                  f"mean |a| {sh['learner_mean_abs']:.3f}, "
                  f"same sign {sh['same_sign']:.3f}; learner heading |a| >= 0.5 over all detected decisions "
                  f"{ls['heading_hard']:.3f}, shadow's {label_stats(pol.shadow.records)['heading_hard']:.3f}; "
                  f"{time.perf_counter() - t0:.0f} s", flush=True)
        return
    for mode in args.modes:
        t0 = time.perf_counter()
        pol = RecordingSearch(mode)
        rows = run_entries(pol, scenarios, base_config(overrides), shadow=False)
        s, ls = loss_summary(rows), label_stats(pol.records)
        print(f"{mode}: n {s['n']}, success {s['success']:.3f}, loss {s['loss']:.3f} (obstacle "
              f"{s['loss_obstacle']:.3f}, friendly {s['loss_friendly']:.3f}); labels over {ls['decisions']} "
              f"UAV-decisions with an obstacle detected:", flush=True)
        for ch in ("heading", "flight_path"):
            flips = ls[f"{ch}_sign_flips"]
            run = ls[f"{ch}_hard_run_mean"]
            print(f"  {ch}: |a| >= 0.5 {ls[f'{ch}_hard']:.3f}, mean |a| {ls[f'{ch}_mean_abs']:.3f}, beyond the range "
                  f"{ls[f'{ch}_beyond_range']:.3f}, sign flips {'-' if flips is None else f'{flips:.3f}'}, "
                  f"hard run {'-' if run is None else f'{run:.1f}'} decisions")
        print(f"  either channel |a| >= 0.5: {ls['either_hard']:.3f}; {time.perf_counter() - t0:.0f} s", flush=True)


if __name__ == "__main__":
    main()
