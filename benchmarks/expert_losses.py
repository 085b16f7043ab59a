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
  (``after``: Eq. 44's domain), whether the two were in different groups / split, and whether
  one was copying the other (the leader's command);
* time-out: the leader came within the goal radius of the goal (followers never reached their
  slot) or not.

Run: ``python benchmarks/expert_losses.py [--n 300] [--seed 777] [--workers 2] [--config JSON]``.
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
                                                           "friendly_guard", "reachable_escape")},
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
    return (f"friendly/{'during' if during else 'after'}/{'split' if apart else 'same_group'}"
            f"{'/copying' if copy else ''}/{'leader' if 0 in (i, j) else 'followers'}")


def _replay(task):
    expert_config, items = task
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
                out.append((idx, classify(pol.log, b, sc, row, cfg.sensor.d_c, cfg.episode.friendly_radius,
                                              cfg.dynamics.dt, cfg.episode.goal_radius)))
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=300)
    parser.add_argument("--seed", type=int, default=777)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--config", default="{}", help="ExpertConfig fields as JSON (default: the default expert)")
    parser.add_argument("--rows", help="a JSON file of the expert's rows on this set (skips the first run)")
    args = parser.parse_args()
    config = ExpertConfig(**json.loads(args.config))
    entries = validation_entries(args.n, args.seed)
    if args.rows:
        with open(args.rows) as f:
            rows = json.load(f)
    else:
        rows = run_suite_entries(ExpertPolicy(config), entries, workers=args.workers)
    failed = [(i, entries[i], r) for i, r in enumerate(rows) if r["end_reason"] != "arrived"]
    tasks = [(config, failed[w::args.workers]) for w in range(args.workers)]
    with ProcessPoolExecutor(args.workers) as pool:
        causes = dict(c for chunk in pool.map(_replay, tasks) for c in chunk)
    for label in ("all", "feasible"):
        keep = [i for i, _, r in failed if label == "all" or r["envelope_label"] == "feasible"]
        counts = collections.Counter(causes[i] for i in keep)
        print(f"## {label} entries: {len(keep)} failures")
        for cause, c in sorted(counts.items()):
            print(f"{c:4d}  {cause}  {[i for i in keep if causes[i] == cause][:12]}")


if __name__ == "__main__":
    main()
