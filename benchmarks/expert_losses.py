"""Why the expert loses separation or times out on the validation set: one cause per failed entry.

Replays the failed entries of ``benchmarks/validation.py`` (v1 rules) with the expert's decisions
recorded at every step, and classifies each failure by what happened at its first loss
(docs/expert.md, "Causes of the remaining losses"):

* obstacle: ``reachable_escape`` (the lost UAV was flying the label family's manoeuvre of
  ``ExpertConfig.reachable_escape``), ``no_escape`` (the lost UAV's last decision had no reachable escape:
  S_dec = -inf on both sides of the chosen plane, or it was flagged unavoidable), ``idle`` (it was not avoiding
  that obstacle when it was lost), ``chatter`` (its heading command changed turn direction at
  least 4 times in the last 60 s), else ``avoiding`` (flying a decided escape that fell short);
  and whether the lost UAV was its group's leader, a member copying a leader, or on its own;
* friendly: whether either UAV of the pair was in an avoidance episode (``during``) or not
  (``after``: Eq. 44's domain), whether the two were in different groups / split (and then whether,
  when the pair first flew in different groups, their turns ``crossing``: the one on the left of the
  pair's mean track turning right, the other left, or ``diverging``), whether one was copying the
  other (the leader's command), and whether one was on its reachable escape (``escape``);
* time-out: the leader came within the goal radius of the goal (followers never reached their
  slot) or not.

``--trace 195 56`` replays those entries and prints, every second from the first decision to the
loss, the lost pair's distance and each UAV's decisions (episode, group, leader, turn, margins S_dec
of the chosen and the other side, friendly-guard copy source, reachable escape, ordered-split flip,
heading and command).

Run: ``python benchmarks/expert_losses.py [--n 300] [--seed 777] [--workers 2] [--config JSON] [--trace I ...]``.
"""

from __future__ import annotations

import argparse
import collections
import json
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from baselines.expert import BOTH, IDLE, ExpertConfig, H, V
from baselines.policy import ExpertPolicy
from benchmarks.validation import validation_entries
from training.runner import run_entries, run_suite_entries
from uav_formation_env.suites import base_config

#: Turn-direction changes of the heading command within the window that count as chatter.
CHATTER_FLIPS, CHATTER_WINDOW_S = 4, 60.0
#: Entries replayed in one batch.
BATCH = 8


class RecordingExpert(ExpertPolicy):
    """The expert, logging per decision the true state and the controller's decisions."""

    def reset(self, env, rows) -> None:
        super().reset(env, rows)
        self.log = []

    def setpoints(self, env, state):
        u = super().setpoints(env, state)
        st, info = env.state, self.expert.info
        self.log.append({"t": st.t.copy(), "pos": st.uav_pos.copy(), "obs": st.obs_pos.copy(), "alive": st.alive.copy(),
                         "psi": st.uav_psi.copy(), "u": u[..., 0].copy(),
                         **{k: np.array(info[k]) for k in ("episode", "plane", "group", "lead", "split", "avoiding",
                                                           "unavoidable", "friendly_active", "turn_dir",
                                                           "friendly_guard", "reachable_escape", "side_h")},
                         "split_flip": np.array(info.get("split_flip", np.zeros_like(info["episode"]))),
                         "s_dec": np.array(info["S_dec"])})
        return u


def _first_below(d, limit):
    """(step, i, j) of the first recorded d < limit, else of the smallest d (the loss is in the last
    physics step, after the last recorded decision)."""
    hit = np.argwhere(d < limit)
    return tuple(hit[0]) if len(hit) else np.unravel_index(np.argmin(d), d.shape)


def classify(log, b, sc, row, d_c, friendly_radius, dt, goal_radius):
    """One cause label (str) for env b of a recorded run."""
    t = np.array([f["t"][b] for f in log])
    keep = np.concatenate([[True], np.diff(t) > 0])
    get = lambda k: np.array([f[k][b] for f in log])[keep]
    n, k = sc.n_uavs, sc.n_obstacles
    pos, obs, alive = get("pos")[:, :n], get("obs")[:, :k], get("alive")[:, :n]
    t = t[keep] * dt
    if row["end_reason"] == "timeout":
        lead_in = np.linalg.norm(pos[:, 0] - sc.goal, axis=-1).min() < goal_radius
        return "timeout/leader_arrived" if lead_in else "timeout/leader_not_arrived"
    d_obs = np.linalg.norm(pos[:, :, None] - obs[:, None], axis=-1)
    d_obs = np.where(alive[..., None], d_obs, np.inf)
    d_uav = np.linalg.norm(pos[:, :, None] - pos[:, None], axis=-1)
    d_uav = np.where(alive[:, :, None] & alive[:, None] & ~np.eye(n, dtype=bool), d_uav, np.inf)
    episode, group, lead = get("episode")[:, :n], get("group")[:, :n], get("lead")[:, :n]
    split, plane = get("split")[:, :n], get("plane")[:, :n]
    if row["end_reason"] == "obstacle_loss":
        s, i, j = _first_below(d_obs, d_c)
        avoiding = get("avoiding")[:, :n, :k]
        s_dec = get("s_dec")[:, :n]                                      # (T,N,P,s)
        dec = np.flatnonzero(episode[: s + 1, i])
        role = ("leader" if lead[s, i] == i else "member") if group[s, i] > 0 else "alone"
        p = plane[s, i]
        if p == IDLE:
            p = plane[dec[-1], i] if dec.size else H
        planes = (H, V) if p == BOTH else (p,)
        no_esc = any(np.all(np.isneginf(s_dec[s, i, q])) for q in planes) or get("unavoidable")[: s + 1, i].any()
        u = get("u")[:, :n]
        du = np.diff(u[:, i])
        du = np.sign(np.arctan2(np.sin(du), np.cos(du)))
        du = du[np.maximum(0, s - int(CHATTER_WINDOW_S / (t[1] - t[0]))): s]
        flips = int(np.sum(np.abs(np.diff(du[du != 0])) > 0))
        if get("reachable_escape")[s, i]:
            cause = "reachable_escape"
        elif no_esc:
            cause = "no_escape"
        elif not avoiding[s, i, j]:
            cause = "idle"
        elif flips >= CHATTER_FLIPS:
            cause = "chatter"
        else:
            cause = "avoiding"
        return f"obstacle/{cause}/{role}"
    s, i, j = _first_below(d_uav, friendly_radius)
    during = episode[s, i] or episode[s, j]
    apart = (group[s, i] != group[s, j]) or split[s, i] or split[s, j]
    copy = (lead[s, i] == j) or (lead[s, j] == i) or (group[s, i] > 0 and group[s, i] == group[s, j])
    esc = get("reachable_escape")[s, [i, j]].any()
    turns = ""
    if apart:
        q = np.flatnonzero(episode[: s + 1, i] & episode[: s + 1, j] & (group[: s + 1, i] != group[: s + 1, j]))
        if q.size:
            turns = "/crossing" if crossing(pos[q[0], [i, j]], get("psi")[q[0], [i, j]],
                                            get("turn_dir")[q[0], [i, j]]) else "/diverging"
    return (f"friendly/{'during' if during else 'after'}/{'split' if apart else 'same_group'}{turns}"
            f"{'/copying' if copy else ''}{'/escape' if esc else ''}/{'leader' if 0 in (i, j) else 'followers'}")


def crossing(pos, psi, turn) -> bool:
    """Whether two UAVs' turns close them: the one on the left of their mean track turns right and the other
    left (pos (2,3) [m], psi (2,) [rad], turn (2,) +1 left / -1 right)."""
    ref = np.arctan2(np.sin(psi).sum(), np.cos(psi).sum())
    y = np.cos(ref) * pos[:, 1] - np.sin(ref) * pos[:, 0]
    left = int(np.argmax(y))
    return bool(turn[left] < 0 < turn[1 - left])


def trace(log, b, sc, dt, every_s=1.0):
    """Lines of the lost (closest) pair's decisions for env b of a recorded run (see the module docstring)."""
    t = np.array([f["t"][b] for f in log])
    keep = np.concatenate([[True], np.diff(t) > 0])
    n = sc.n_uavs
    get = lambda k: np.array([f[k][b] for f in log])[keep][:, :n]
    t, pos = t[keep] * dt, get("pos")
    d = np.linalg.norm(pos[:, :, None] - pos[:, None], axis=-1) + np.where(np.eye(n, dtype=bool), np.inf, 0.0)
    s, i, j = np.unravel_index(np.argmin(d), d.shape)
    episode, side, s_dec = get("episode"), get("side_h"), get("s_dec")[:, :, H]         # s_dec: (T,N,side)
    own = np.take_along_axis(s_dec, side[..., None], -1)[..., 0]
    other = np.take_along_axis(s_dec, 1 - side[..., None], -1)[..., 0]
    cols = {k: get(k) for k in ("group", "lead", "turn_dir", "friendly_guard", "reachable_escape", "split_flip")}
    psi, u = np.degrees(get("psi")), np.degrees(get("u"))
    start = np.flatnonzero(episode.any(1))
    start = start[0] if start.size else 0
    step = max(1, int(round(every_s / max(t[1] - t[0], 1e-9)))) if len(t) > 1 else 1
    lines = [f"pair ({i}, {j}): closest {d[s, i, j]:.0f} m at t = {t[s]:.1f} s; per UAV: episode group leader turn "
             "S_own/S_other [m] guard-source escape flip psi/u [deg]"]
    for q in sorted(set(range(start, s + 1, step)) | {s}):
        c = {k: v[q] for k, v in cols.items()}
        cells = [f"{m}: {int(episode[q, m])} g{c['group'][m]} L{c['lead'][m]} t{c['turn_dir'][m]:+d} "
                 f"{own[q, m]:.0f}/{other[q, m]:.0f} gd{c['friendly_guard'][m]} e{int(c['reachable_escape'][m])} "
                 f"f{int(c['split_flip'][m])} {psi[q, m]:.0f}/{u[q, m]:.0f}" for m in (i, j)]
        lines.append(f"t = {t[q]:6.1f}  d = {d[q, i, j]:6.0f}  | " + " | ".join(cells))
    return lines


def _replay(task):
    expert_config, items, show = task
    by_over = collections.defaultdict(list)
    for idx, (sc, over), row in items:
        by_over[json.dumps(over, sort_keys=True)].append((idx, sc, row))
    out = []
    for over, members in by_over.items():
        cfg = base_config(json.loads(over))
        for start in range(0, len(members), BATCH):  # small batches: the log holds every step
            group = members[start:start + BATCH]
            pol = RecordingExpert(expert_config)
            run_entries(pol, [sc for _, sc, _ in group], cfg)
            for b, (idx, sc, row) in enumerate(group):
                cause = classify(pol.log, b, sc, row, cfg.sensor.d_c, cfg.episode.friendly_radius, cfg.dynamics.dt,
                                 cfg.episode.goal_radius)
                out.append((idx, cause, trace(pol.log, b, sc, cfg.dynamics.dt) if idx in show else None))
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=300)
    parser.add_argument("--seed", type=int, default=777)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--config", default="{}", help="ExpertConfig fields as JSON (default: the default expert)")
    parser.add_argument("--rows", help="a JSON file of the expert's rows on this set (skips the first run)")
    parser.add_argument("--trace", nargs="+", type=int, default=[],
                        help="print the lost pair's decisions of these failed entries")
    args = parser.parse_args()
    config = ExpertConfig(**json.loads(args.config))
    entries = validation_entries(args.n, args.seed)
    if args.rows:
        with open(args.rows) as f:
            rows = json.load(f)
    else:
        rows = run_suite_entries(ExpertPolicy(config), entries, workers=args.workers)
    failed = [(i, entries[i], r) for i, r in enumerate(rows) if r["end_reason"] != "arrived"]
    if args.trace:
        failed = [f for f in failed if f[0] in args.trace]
    tasks = [(config, failed[w::args.workers], set(args.trace)) for w in range(args.workers)]
    with ProcessPoolExecutor(args.workers) as pool:
        results = [c for chunk in pool.map(_replay, tasks) for c in chunk]
    causes = {i: c for i, c, _ in results}
    for i, c, lines in sorted(results):
        if lines:
            print(f"## entry {i}: {c}", *lines, sep="\n")
    for label in ("all", "feasible"):
        keep = [i for i, _, r in failed if label == "all" or r["envelope_label"] == "feasible"]
        counts = collections.Counter(causes[i] for i in keep)
        print(f"## {label} entries: {len(keep)} failures")
        for cause, c in sorted(counts.items()):
            print(f"{c:4d}  {cause}  {[i for i in keep if causes[i] == cause][:12]}")


if __name__ == "__main__":
    main()
