"""Per-decision trace of ``search`` (alone or as a shield's fallback), for diagnosing its losses of separation.

Replays validation entries (``benchmarks/validation.py``, v1 rules) one at a time and prints, for
every check or search of the UAV that comes nearest to an obstacle in the episode: the distance
to the nearest detected obstacle, what the search did (``nominal`` / ``kept`` plan / full
``search``), the rule that set the requirement at the obstacle nearest now (``keep``: inside
d_C (1 + sep_margin), never nearer than now; ``norm``: beyond it), that requirement, the chosen plan's
predicted minimum and its predicted distance one model step (``plan_dt``) ahead beside the realised one;
for a full search also the env's mode (F formation, S split), the UAV's best candidate separation, whether the chosen
candidate meets the requirement, how many of the UAV's candidates do, and how many formation
manoeuvres are safe. Diagnostic only (issue 13, docs/shield.md).
Run: ``python benchmarks/search_creep.py search shield:ppo --entries 272 297 [--band 3045]``.
"""

from __future__ import annotations

import argparse

import numpy as np

from baselines.search import C_NOM, C_PREV, FORMATION, SPLIT, SearchPolicy, _take
from baselines.search_model import clears, nearest
from baselines.shield import ShieldPolicy
from benchmarks.validation import validation_entries
from training.policies import resolve_policy
from training.runner import run_entries
from uav_formation_env.suites import base_config


class TracedSearch(SearchPolicy):
    """A SearchPolicy that logs every check and search per UAV in ``log`` (dicts keyed by name)."""

    def reset(self, env, rows):
        super().reset(env, rows)
        self.log = []

    @staticmethod
    def _next(model, tpsi, tgam, hold, choice):
        """(P, n) predicted nearest-obstacle distance one model step ahead on the chosen candidates [m]."""
        pick = lambda a: np.take_along_axis(a, choice[..., None], 2)
        pos, _ = model.trajectories(pick(tpsi), pick(tgam), pick(hold))                  # (P,S,n,1,3)
        o = model.obs_pos + model.obs_vel * model.dt                                           # (P,K,3)
        d = np.linalg.norm(o[:, None] - pos[:, 0, :, 0, None], axis=-1)                        # (P,n,K)
        return np.where(model.valid[:, None], d, np.inf).min(-1, initial=np.inf)

    def _record(self, kind, slot, model, req, pred_min, pred_next, now, extra=None):
        """One log line per alive UAV; req (P, n, K): the chosen candidates' thresholds per obstacle, printed
        for the obstacle nearest now."""
        d_all = model.obstacle_distances()
        near = d_all.argmin(-1, keepdims=True) if d_all.shape[-1] else np.zeros(d_all.shape[:2] + (1,), int)
        d_now = np.take_along_axis(d_all, near, -1)[..., 0] if d_all.shape[-1] else np.full(d_all.shape[:2], np.inf)
        req_now = np.take_along_axis(req, near, -1)[..., 0] if req.shape[-1] else np.full(d_all.shape[:2], np.inf)
        band = self._env_config.sensor.d_c * (1.0 + self.config.sep_margin)
        for p in range(len(slot)):
            for j, i in enumerate(slot[p]):
                if model.alive[p, j]:
                    self.log.append({"t": float(now[p]), "uav": int(i), "kind": str(kind[p]),
                                     "rule": "keep" if d_now[p, j] < band else "norm", "d": float(d_now[p, j]),
                                     "req": float(req_now[p, j]), "pred_min": float(pred_min[p, j]),
                                     "pred_next": float(pred_next[p, j]), **(extra(p, j) if extra else {})})

    def _plan(self, state, rows, det, new, psi_nom, gam_nom, now, check=True):
        self._state = state     # _check needs the UAV slots of the compacted model
        return super()._plan(state, rows, det, new, psi_nom, gam_nom, now, check)

    def _check(self, rows, model, tpsi, tgam, hold, req, fr_safe, new, now):
        out = super()._check(rows, model, tpsi, tgam, hold, req, fr_safe, new, now)
        done = np.flatnonzero(~np.isin(rows, out))          # nominal or kept: no search follows
        if done.size:
            sub = model.take(done)
            slot = np.argsort(~self._state.alive[rows[done]], axis=1, kind="stable")[:, :sub.alive.shape[1]]
            nominal = self._mode[rows[done]] == 0
            choice = np.where(nominal, C_NOM, C_PREV)[:, None].repeat(tpsi.shape[1], 1)
            sep, _, _ = sub.fly(tpsi[done], tgam[done], hold[done])
            self._record(np.where(nominal, "nominal", "kept"), slot, sub, _take(req[done], choice),
                         _take(nearest(sep), choice), self._next(sub, tpsi[done], tgam[done], hold[done], choice),
                         now[done])
        return out

    def _search(self, rows, slot, model, tpsi, tgam, hold, req, fr_safe, psi_nom, gam_nom, now):
        super()._search(rows, slot, model, tpsi, tgam, hold, req, fr_safe, psi_nom, gam_nom, now)
        choice = self.info["choice"]
        sep, fr, _ = model.fly(tpsi, tgam, hold)                # again: the search keeps no per-candidate arrays
        ok = clears(sep, req)
        n_form = (((ok & (fr >= fr_safe)) | ~model.alive[..., None]).all(1)).sum(-1)
        mode, best = self._mode[rows], nearest(sep).max(-1)
        extra = lambda p, j: {"mode": "F" if mode[p] == FORMATION else "S" if mode[p] == SPLIT else "N",
                              "best": float(best[p, j]), "chosen_ok": bool(ok[p, j, choice[p, j]]),
                              "n_ok": int(ok[p, j].sum()), "n_form": int(n_form[p])}
        self._record(["search"] * len(rows), slot, model, _take(req, choice), self.info["sep"],
                     self._next(model, tpsi, tgam, hold, choice), now, extra)


def trace(spec: str, index: int, entries) -> tuple[dict, TracedSearch, np.ndarray, np.ndarray]:
    """Fly entry ``index`` with ``spec`` (its search traced).

    Returns:
        (row, search, times (T,) [s], distances (T, N) to the nearest obstacle at every decision [m]).
    """
    sc, over = entries[index]
    policy = resolve_policy(spec)
    if isinstance(policy, ShieldPolicy):
        policy.search = search = TracedSearch(policy.search.config)
    else:
        policy = search = TracedSearch(policy.config)
    times, dist = [], []

    class Probe:
        """The policy, recording the true nearest-obstacle distance before every decision."""

        name, needs_obs = policy.name, getattr(policy, "needs_obs", False)

        def reset(self, env, rows):
            policy.reset(env, rows)

        def act(self, env, obs):
            ws = env.world_state
            d = np.linalg.norm(ws.obs_pos[0, None] - ws.uav_pos[0, :, None], axis=-1)
            times.append(float(ws.t[0] * env.config.dynamics.dt))
            dist.append(np.where(ws.alive[0], np.where(ws.obs_mask[0], d, np.inf).min(-1), np.inf))
            return policy.act(env, obs)

        def env_config(self, config):
            own = getattr(policy, "env_config", None)
            return own(config) if callable(own) else config

    row = run_entries(Probe(), [sc], base_config(over))[0]
    return row, search, np.array(times), np.array(dist)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("policies", nargs="+", help="search, or shield:NAME (its fallback is traced)")
    parser.add_argument("--entries", type=int, nargs="+", default=[272, 297], help="validation entry indices")
    parser.add_argument("--band", type=float, default=3045.0, help="print decisions nearer than this [m]")
    args = parser.parse_args()
    entries = validation_entries(300, 777)
    for spec in args.policies:
        for idx in args.entries:
            row, search, times, d = trace(spec, idx, entries)
            worst = int(np.argmin(d.min(0)))
            print(f"\n== {spec} entry {idx}: min separation {row['min_separation_obstacle_m']:.2f} m, obstacle loss "
                  f"{row['separation_loss_obstacle']}, success {row['success']}; nearest UAV {worst}")
            for r in search.log:
                if r["uav"] != worst or r["d"] >= args.band:
                    continue
                k = np.flatnonzero(np.abs(times - r["t"] - search.config.plan_dt) < 1e-6)
                real = d[k[0], worst] if k.size else np.nan
                tail = (f" {r['mode']} best {r['best']:7.1f} chosen_ok {r['chosen_ok']!s:5} n_ok {r['n_ok']:3d} "
                        f"n_form {r['n_form']:3d}") if "mode" in r else ""
                print(f"t {r['t']:6.1f} d {r['d']:7.1f} {r['kind']:7s} {r['rule']} req {r['req']:7.1f} pred_min "
                      f"{r['pred_min']:7.1f} next: pred {r['pred_next']:7.1f} real {real:7.1f}{tail}")


if __name__ == "__main__":
    main()
