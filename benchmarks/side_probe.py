"""Is the side ``search`` turns to in the observation? A probe of sign(a_heading) from what a policy sees.

Flies ``search`` in the setpoint action mode (``EnvConfig.action_mode = "setpoint"``) over every
``--every``-th validation entry (``benchmarks/validation.py``, v1 rules) with the observation of
``--obs`` (default ``cone_features=true``) and records, at every UAV-decision with an obstacle detected
and a hard heading label (|a_heading| >= 0.5, clipped command), the observation, the label's sign, the
entry and, beside them, quantities the observation does not hold: the per-side escape rotations,
heading changes and margins S_dec (left, right) of the horizontal cone analysis with the threatening
obstacles (closing, CPA < d_C) avoided (``cones.analyze_cones``). Then fits classifiers of the sign,
trained on the entries of one part and tested on the others (split by ENTRY, not by decision):

* the sign of the nearest observed obstacle's phi_s_H entry alone (its orientation fixed on the
  training entries);
* logistic regression and an MLP (2 x 128, ReLU) on the observation, on the observation plus the
  per-side block above, and on the observation plus the margin block of ``ObsConfig.margin_features``
  (derived from the observation's obstacle entries, which hold it to float32 precision);
* the MLP on the observation trained on a quarter, a half and all of the training entries (is the
  failure one of data?).

Run: ``python benchmarks/side_probe.py [--every 4] [--offset 0] [--save probe.npz] [--load probe.npz ...]``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from baselines.search import SearchPolicy
from benchmarks.validation import loss_summary, validation_entries
from training.runner import run_entries
from uav_formation_env.cones import analyze_cones, relative_geometry
from uav_formation_env.config import SensorConfig
from uav_formation_env.observations import MARGIN_BAND, MARGIN_TIME_S, ObsLayout
from uav_formation_env.suites import base_config


class ProbedSearch(SearchPolicy):
    """``search`` in setpoint mode with an observation, recording (obs, heading command, side block)."""

    needs_obs = True

    def __init__(self, obs_changes: dict):
        super().__init__()
        self.obs_changes = obs_changes
        self.rows = []   # per decision: obs (M, D), label (M,), env index (M,), side block (M, 8), leader (M,)

    def env_config(self, config):
        return config.replace(action_mode="setpoint", **self.obs_changes)

    def act(self, env, obs):
        c = np.clip(self.commands(env, obs), -1.0, 1.0)
        ws = env.world_state
        d = np.linalg.norm(ws.obs_pos[:, None] - ws.uav_pos[:, :, None], axis=-1)               # (B, N, K)
        seen = (ws.obs_mask[:, None] & ws.alive[..., None] & (d < env.config.sensor.d_rg)).any((1, 2))
        on = env.active & seen[:, None] & (np.abs(c[..., 0]) >= 0.5)
        if on.any():
            side = side_block(env)
            lay = env.layout
            self.rows.append((obs[on], np.sign(c[..., 0][on]).astype(np.int8), np.nonzero(on)[0], side[on],
                              obs[..., lay["slot"]][..., 3][on]))
        return c


def side_block(env) -> np.ndarray:
    """(B, N, 8) per-side quantities of the horizontal plane, threatening obstacles avoided: escape
    rotation sigma (left, right) / pi, heading change (left, right) / pi, S_dec (left, right) / d_RG
    clipped to [-10, 10], reachable (left, right)."""
    ws, cfg = env.world_state, env.config
    geo = relative_geometry(ws)
    d_c = cfg.sensor.d_c
    first = analyze_cones(ws, geo, np.zeros(geo.dist.shape, bool), d_c, 1.05 * d_c, cfg.dynamics)
    threat = first.ontrack[0] & ws.obs_mask[:, None] & (geo.dist < cfg.sensor.d_rg)
    cone = analyze_cones(ws, geo, threat, d_c, 1.05 * d_c, cfg.dynamics)
    s = np.clip(np.nan_to_num(cone.s_dec[0] / cfg.sensor.d_rg, posinf=10.0, neginf=-10.0), -10.0, 10.0)
    return np.concatenate([np.moveaxis(x, 0, -1) for x in (cone.sigma[0] / np.pi, np.nan_to_num(cone.delta[0]) / np.pi,
                                                          s, cone.reach[0].astype(float))], -1)


def derived_margins(x: np.ndarray, layout: ObsLayout, p_scale: float, v_scale: float, d_c: float) -> np.ndarray:
    """(M, 3 k) the margin block (``observations.margin_entries``) recomputed from the obstacle entries of
    observations x (M, D): relative position / P and velocity / W in the heading frame (norms and dot
    products are frame-free); empty slots stay 0."""
    out = []
    for i in range(layout.k_obstacles):
        o = x[:, layout["obstacle", i]].astype(np.float64)
        r, w = o[:, :3] * p_scale, -o[:, 3:6] * v_scale          # w: the UAV's velocity relative to the obstacle
        t = np.maximum(np.sum(r * w, -1), 0.0) / np.maximum(np.sum(w * w, -1), 1e-12)
        cpa = np.linalg.norm(r - w * t[:, None], axis=-1)
        band = MARGIN_BAND * d_c
        m = np.clip(np.stack([(np.linalg.norm(r, axis=-1) - d_c) / band, (cpa - d_c) / band, t / MARGIN_TIME_S], 1),
                    -1.0, 1.0)
        out.append(m * o[:, 7:8])
    return np.concatenate(out, 1)


def fit(x_tr, y_tr, x_te, y_te, hidden: int, epochs: int = 60, seed: int = 0, groups=None) -> tuple:
    """Train a logistic regression (hidden 0) or an MLP on standardised features; (train, test) accuracy,
    then the test accuracy within each boolean mask (over the test rows) of ``groups``."""
    torch.manual_seed(seed)
    mu, sd = x_tr.mean(0), x_tr.std(0) + 1e-6
    xt, xe = torch.tensor((x_tr - mu) / sd, dtype=torch.float32), torch.tensor((x_te - mu) / sd, dtype=torch.float32)
    yt = torch.tensor(y_tr > 0, dtype=torch.float32)
    d = xt.shape[1]
    net = torch.nn.Linear(d, 1) if hidden == 0 else torch.nn.Sequential(
        torch.nn.Linear(d, hidden), torch.nn.ReLU(), torch.nn.Linear(hidden, hidden), torch.nn.ReLU(),
        torch.nn.Linear(hidden, 1))
    opt = torch.optim.Adam(net.parameters(), lr=1e-3, weight_decay=1e-4)
    gen = torch.Generator().manual_seed(seed)
    for _ in range(epochs):
        for idx in torch.randperm(len(xt), generator=gen).split(512):
            loss = torch.nn.functional.binary_cross_entropy_with_logits(net(xt[idx])[:, 0], yt[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
    with torch.no_grad():
        acc = lambda x, y: float(np.mean((net(x)[:, 0].numpy() > 0) == (y > 0)))
        hit = (net(xe)[:, 0].numpy() > 0) == (y_te > 0)
        return (acc(xt, y_tr), acc(xe, y_te), *(float(hit[g].mean()) for g in groups or ()))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--every", type=int, default=4, help="every k-th of the 300 validation entries")
    parser.add_argument("--offset", type=int, default=0, help="start at this entry (entries offset::every)")
    parser.add_argument("--test-share", type=float, default=0.3, help="share of the entries held out")
    parser.add_argument("--save", help="write the recorded samples to this .npz")
    parser.add_argument("--load", nargs="+", help="read recorded samples (one or more .npz) instead of flying")
    parser.add_argument("--ablate", action="store_true",
                        help="only the logistic regression: leaders / followers, and without each observation block")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of the classifier fits")
    parser.add_argument("--set", nargs="*", default=["cone_features=true"], help="observation changes KEY=VALUE")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    changes = {k: v.lower() == "true" if v.lower() in ("true", "false") else v
               for k, v in (s.split("=", 1) for s in args.set)}
    if args.load:
        zs = [np.load(f) for f in args.load]   # entries of later files are numbered after the earlier ones'
        base = np.cumsum([0] + [int(z["entry"].max()) + 1 for z in zs[:-1]])
        x, y, side, lead = (np.concatenate([z[k] for z in zs]) for k in ("x", "y", "side", "lead"))
        entry = np.concatenate([z["entry"] + o for z, o in zip(zs, base)])
    else:
        entries = validation_entries(300, 777)[args.offset::args.every]
        t0 = time.perf_counter()
        pol = ProbedSearch(changes)
        rows = run_entries(pol, [sc for sc, _ in entries], base_config(entries[0][1]), shadow=False)
        s = loss_summary(rows)
        print(f"search (setpoint) over {s['n']} entries: success {s['success']:.3f}, loss {s['loss']:.3f}; "
              f"{time.perf_counter() - t0:.0f} s", flush=True)
        x, y, entry, side, lead = (np.concatenate([r[i] for r in pol.rows]) for i in range(5))
        if args.save:
            np.savez_compressed(args.save, x=x, y=y, entry=entry, side=side, lead=lead)
    layout = ObsLayout.from_config(base_config({}).replace(**changes))
    rng = np.random.default_rng(0)
    ids = np.unique(entry)
    test_ids = rng.choice(ids, size=max(1, round(args.test_share * len(ids))), replace=False)
    te = np.isin(entry, test_ids)
    tr = ~te
    print(f"{len(y)} UAV-decisions with |a_heading| >= 0.5 in {len(ids)} entries (train {tr.sum()} in "
          f"{len(ids) - len(test_ids)}, test {te.sum()} in {len(test_ids)}); share a > 0: {np.mean(y > 0):.3f}; "
          f"leader share {np.mean(lead > 0):.3f}")
    if args.ablate:
        # not turning yet: |psi_rate| < 0.2 r_lim, where the own rate does not give the side away
        calm = np.abs(x[:, layout["own"].start + 2]) < 0.2
        groups = (lead[te] > 0, lead[te] == 0, calm[te])
        print(f"  not turning yet (|psi_rate| < 0.2 r_lim): {calm[te].mean():.3f} of the test decisions")
        for drop in (None, *(name for name, _, _ in layout.blocks)):
            keep = np.ones(x.shape[1], bool)
            if drop is not None:
                keep[layout[drop]] = False
            a_tr, a_te, a_lead, a_fol, a_calm = fit(x[tr][:, keep], y[tr], x[te][:, keep], y[te], 0, groups=groups)
            print(f"  logistic on observation{'' if drop is None else ' without ' + drop}: train {a_tr:.3f}, "
                  f"test {a_te:.3f} (leaders {a_lead:.3f}, followers {a_fol:.3f}, not turning {a_calm:.3f})",
                  flush=True)
        return
    majority = float(max(np.mean(y[te] > 0), np.mean(y[te] < 0)))
    print(f"  majority class on test: {majority:.3f}")
    if layout.cone_features:
        phi = x[:, layout["cone", 0].start]
        orient = 1.0 if np.mean(np.sign(phi[tr]) == y[tr]) >= 0.5 else -1.0
        acc = lambda m: float(np.mean(orient * np.sign(phi[m]) == y[m]))
        print(f"  sign of the nearest obstacle's phi_s_H (x {orient:+.0f}): train {acc(tr):.3f}, test {acc(te):.3f}; "
              f"test leaders {acc(te & (lead > 0)):.3f}, followers {acc(te & (lead == 0)):.3f}")
    s_l, s_r = side[:, 4], side[:, 5]
    rule = np.where(s_l >= s_r, 1.0, -1.0)
    orient = 1.0 if np.mean(rule[tr] == y[tr]) >= 0.5 else -1.0
    print(f"  larger S_dec side (x {orient:+.0f}, the expert's Remark 3.2 rule): "
          f"test {np.mean(orient * rule[te] == y[te]):.3f}")
    cfg = base_config({}).replace(**changes)
    margins = derived_margins(x, layout, cfg.obs.position_scale * cfg.sensor.d_rg,
                              cfg.obs.velocity_scale * cfg.dynamics.speed, SensorConfig().d_c)
    for name, feats in (("observation", x), ("observation + side block", np.concatenate([x, side], 1)),
                        ("side block alone", side), ("observation + margin block", np.concatenate([x, margins], 1))):
        for hidden in (0, 128):
            a_tr, a_te = fit(feats[tr], y[tr], feats[te], y[te], hidden)
            print(f"  {'logistic' if hidden == 0 else 'MLP 2x128'} on {name}: train {a_tr:.3f}, test {a_te:.3f}",
                  flush=True)
    train_ids = np.setdiff1d(ids, test_ids)
    for share in (0.25, 0.5):
        sub = np.isin(entry, rng.choice(train_ids, size=max(1, round(share * len(train_ids))), replace=False))
        a_tr, a_te = fit(x[sub], y[sub], x[te], y[te], 128)
        print(f"  MLP 2x128 on observation, {share:.0%} of the training entries ({sub.sum()} decisions): "
              f"train {a_tr:.3f}, test {a_te:.3f}", flush=True)


if __name__ == "__main__":
    main()
