"""Fly a policy over suite entries: one batched env per chunk, in this process, a process pool or Ray.

How entries run: the entries are grouped by their config overrides (``suites.base_config``;
``vertical_v0`` has an ``r_lim`` override, ``paper_v0`` a decision interval and delays). Each group
is split into ``workers`` strided chunks; a chunk is ONE :class:`BatchedEnv` with one row per
entry (UAVs and obstacles padded to the group's maxima, over the whole group so that the padding
does not depend on ``workers``), every row reset to its entry, stepped until no row is active; or,
with ``rows``, fewer rows than entries, each row reset to the next entry when its episode ends.
Rows are independent and do not depend on the padding (a row's per-obstacle columns hold its real
obstacles), so the results are identical whatever ``workers`` or ``rows`` (tests; a learned policy's torch
kernels may differ in the last bits with the batch's shape).
"""

from __future__ import annotations

import copy
import json
import math
import os
import signal
import sys
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

import numpy as np

from baselines.expert import BOTH, IDLE, V
from baselines.policy import ExpertPolicy
from uav_formation_env.batch_env import BatchedEnv, residual_applied
from uav_formation_env.cones import take_along
from uav_formation_env.suites import base_config, primary_obstacle, speed_band, stratum

from .policies import is_learned, needs_obs, resolve_policy


def entry_stratum(sc, speed: float) -> tuple[str, str]:
    """(primary approach, speed band) of a suite entry; entries without generator labels (paper_v0)
    get approach ``unlabelled`` and the band of the primary obstacle's speed ratio."""
    if "approach" in sc.info and "speed_ratio" in sc.info:
        return stratum(sc, speed)
    k = primary_obstacle(sc, speed)
    if k < 0:
        return ("none", "none")
    ratio = float(np.linalg.norm(sc.obs_vel[k])) / speed
    return ("unlabelled", "static" if ratio == 0 else speed_band(ratio))


class ExpertShadow:
    """An ExpertPolicy acting on the same env as a learner, never applied: agreement statistics.

    Call :meth:`update` with the learner's actions before every ``env.step``; :meth:`row` gives one
    env's statistics at its episode end (definitions in the module docstring).
    """

    def __init__(self, env):
        b = env.n_envs
        self.policy = ExpertPolicy()
        self.n = np.zeros(b)
        self.abs = np.zeros((b, 2))
        self.sq = np.zeros((b, 2))
        self.n_avoid, self.n_side = np.zeros(b), np.zeros(b)
        self.n_planar, self.n_plane = np.zeros(b), np.zeros(b)
        self.reset(env, np.arange(b))

    def reset(self, env, rows) -> None:
        """Start the rows' statistics (and the shadow expert's state) for new episodes."""
        self.policy.reset(env, rows)
        for acc in (self.n, self.abs, self.sq, self.n_avoid, self.n_side, self.n_planar, self.n_plane):
            acc[rows] = 0.0

    def update(self, env, actions: np.ndarray) -> None:
        """Score the learner's (B, N, 2) actions against the shadow's at this decision."""
        e = self.policy.act(env, None)
        info = self.policy.expert.info
        on = env.active
        a = np.clip(actions, -1.0, 1.0)
        if env.config.action_mode == "residual":  # the learner's actions correct the expert's: compare what is flown
            a = residual_applied(a, e, self.policy.expert, env.config)
        err = np.where(on[..., None], a - e, 0.0)
        self.n += on.sum(-1)
        self.abs += np.abs(err).sum(1)
        self.sq += (err * err).sum(1)
        plane = info["plane"]
        avoid = on & (plane != IDLE)
        channel = np.where(plane == V, 1, 0)
        side = np.sign(take_along(a, channel, -1)) == np.sign(take_along(e, channel, -1))
        planar = avoid & (plane != BOTH)
        dominant = np.where(np.abs(a[..., 1]) > np.abs(a[..., 0]), 1, 0)
        self.n_avoid += avoid.sum(-1)
        self.n_side += (avoid & side).sum(-1)
        self.n_planar += planar.sum(-1)
        self.n_plane += (planar & (dominant == plane)).sum(-1)

    def row(self, b: int) -> dict:
        """Env b's agreement columns (``agree_*``; fractions None without a decision to count)."""
        n = self.n[b]
        frac = lambda k, d: float(k / d) if d else None
        return {"agree_decisions": int(n), "agree_mae_heading": frac(self.abs[b, 0], n),
                "agree_mae_flight_path": frac(self.abs[b, 1], n),
                "agree_rms_heading": math.sqrt(self.sq[b, 0] / n) if n else None,
                "agree_rms_flight_path": math.sqrt(self.sq[b, 1] / n) if n else None,
                "agree_avoid_decisions": int(self.n_avoid[b]), "agree_same_side": frac(self.n_side[b], self.n_avoid[b]),
                "agree_plane_decisions": int(self.n_planar[b]),
                "agree_same_plane": frac(self.n_plane[b], self.n_planar[b])}


def run_entries(policy, scenarios: list, config, max_uavs: int | None = None, max_obstacles: int | None = None,
                record: bool = False, shadow: bool | None = None, batch: int | None = None) -> list[dict]:
    """Run one episode per scenario in ONE BatchedEnv (all with the same config).

    Args:
        policy: an object of the policy protocol (a fresh or reusable one; it is reset here).
        scenarios: ScenarioConfigs with their labels in ``info`` (B of them).
        config: the EnvConfig (``suites.base_config(overrides)``); a learned policy's own
            observation config replaces its ``obs`` (``policy.env_config``).
        max_uavs, max_obstacles: padding (default: the maxima of ``scenarios``).
        record: also return each env's trajectory (positions at every decision) under ``"trajectory"``.
        shadow: run the expert shadow for agreement statistics (default: for learned policies).
        batch: rows in flight (default: one row per scenario). With fewer rows than scenarios, a row
            whose episode ends is reset at once to the next scenario (its policy state and shadow
            too), so the batch stays full until the last episodes; a row depends only on its
            scenario, so the rows are the same whatever ``batch`` (a test). The longest time limits
            (``t_end``) fly first, so the short episodes fill the rows at the end and the batch waits
            less for its last ones. Not with ``record``.

    Returns:
        One dict per scenario: the env's episode metrics, ``approach`` / ``speed_band`` (primary
        obstacle), the agreement columns with a shadow, and the trajectory when recorded.
    """
    if not scenarios:
        raise ValueError("scenarios must not be empty")
    n_total = len(scenarios)
    if batch is not None and not (isinstance(batch, (int, np.integer)) and not isinstance(batch, bool) and batch >= 1):
        raise ValueError(f"batch must be an integer >= 1 or None, got {batch!r}")
    b_total = n_total if batch is None else min(int(batch), n_total)
    if record and b_total < n_total:
        raise ValueError("record=True needs one row per scenario (batch=None)")
    if hasattr(policy, "env_config"):
        config = policy.env_config(config)
    if config.action_mode == "residual" and not is_learned(policy):
        raise ValueError(f"policy {getattr(policy, 'name', policy)!r} computes whole commands; action_mode = "
                         f"'residual' takes corrections to the expert's (a learned residual policy): fly it in "
                         f"action_mode 'rate'")
    # flight order: with refilled rows, the longest time limits first (stable; the rows do not depend on it)
    order = list(range(n_total)) if b_total == n_total else sorted(range(n_total), key=lambda i: -scenarios[i].t_end)
    env = BatchedEnv(scenarios[order[0]], b_total, config=config, labels=False,
                     max_uavs=max_uavs or max(sc.n_uavs for sc in scenarios),
                     max_obstacles=max(sc.n_obstacles for sc in scenarios) if max_obstacles is None else max_obstacles)
    # an entry's "seed" (set by the sweep) seeds its env's generator, which draws config.perturb's randomness
    seeds = [sc.info.get("seed") for sc in scenarios]
    first = order[0]
    env.reset(seeds=[seeds[first]] + [None] * (b_total - 1), options={"scenario": scenarios[first]}, observe=False)
    for b in range(1, b_total):  # reset time, one row each
        i = order[b]
        env.reset(rows=[b], seeds=[seeds[i]], options={"scenario": scenarios[i]}, observe=False)
    policy.reset(env, np.arange(b_total))
    use_obs = needs_obs(policy)
    shade = ExpertShadow(env) if (is_learned(policy) if shadow is None else shadow) else None
    columns = getattr(policy, "episode_columns", None)   # a policy's own per-episode columns (the shield's)
    columns = columns if callable(columns) else None
    obs = env.observe() if use_obs else None
    metrics: list[dict | None] = [None] * n_total
    extra: list[dict] = [{} for _ in range(n_total)]
    entry_of = np.array(order[:b_total])   # the scenario each row flies
    queued = b_total                       # the next scenario to start
    frames = [_frame(env)] if record else None
    while env.active.any():
        actions = np.asarray(policy.act(env, obs), dtype=float)
        if shade is not None:
            shade.update(env, actions)
        obs, _, _, _, info = env.step(actions, observe=use_obs)
        ended = info["ended"]
        for b in ended:
            i = entry_of[b]
            metrics[i] = info["episode_metrics"][b]
            if shade is not None:
                extra[i].update(shade.row(b))
            if columns is not None:
                extra[i].update(columns(b))
        if record:
            frames.append(_frame(env))
        refill = np.asarray(ended[:max(0, n_total - queued)], dtype=int)
        if refill.size:   # the next scenarios, one per ended row
            new = order[queued:queued + refill.size]
            entry_of[refill] = new
            env.reset(rows=refill, seeds=[seeds[i] for i in new], options=[{"scenario": scenarios[i]} for i in new],
                      observe=False)
            queued += refill.size
            policy.reset(env, refill)
            if shade is not None:
                shade.reset(env, refill)
            obs = env.observe() if use_obs else None
    missing = [sc.name for sc, m in zip(scenarios, metrics) if m is None]
    if missing:
        raise RuntimeError(f"episodes that never ran (no active UAV after reset): {missing}")
    speed = config.dynamics.speed
    rows = []
    for i, (sc, m) in enumerate(zip(scenarios, metrics)):
        approach, band = entry_stratum(sc, speed)
        row = {"scenario": sc.name, **{k: v for k, v in m.items() if k not in ("approach", "speed_ratio", "scenario")},
               "approach": approach, "speed_band": band,
               "obstacle_approaches": m["approach"][:sc.n_obstacles],
               "obstacle_speed_ratios": m["speed_ratio"][:sc.n_obstacles], **extra[i]}
        if record:
            row["trajectory"] = _trajectory(frames, i, sc, env.config.dynamics.dt)
        rows.append(row)
    return rows


def _frame(env) -> tuple:
    st = env.state
    return st.t.copy(), st.uav_pos.copy(), st.alive.copy(), st.obs_pos.copy()


def _trajectory(frames, b: int, sc, dt: float) -> dict:
    """Env b's recorded decisions: t (T,) [s], uav_pos (T, N, 3), alive (T, N), obs_pos (T, K, 3) [m]."""
    t = np.array([f[0][b] for f in frames]) * dt
    keep = np.concatenate([[True], np.diff(t) > 0])  # an ended env stays frozen: drop its repeats
    return {"t": t[keep], "uav_pos": np.array([f[1][b, :sc.n_uavs] for f in frames])[keep],
            "alive": np.array([f[2][b, :sc.n_uavs] for f in frames])[keep],
            "obs_pos": np.array([f[3][b, :sc.n_obstacles] for f in frames])[keep]}


def _single_thread_torch() -> None:
    """One torch thread per worker: the cores are shared and the MLP is small."""
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(1)


#: A worker's resolved policies by name: a task flies a copy, as the in-process path does, so a
#: reused worker (``worker_pool``) loads a model once, not once a task (about 2 s for ``ppo``).
_PROTOTYPES: dict = {}


def _run_task(task) -> list[dict]:
    """Worker: one chunk of one override group -> its rows (with their suite indices)."""
    policy, indices, scenarios, overrides, n_max, k_max, rows_in_flight, shadow = task
    if isinstance(policy, str):
        if policy not in _PROTOTYPES:
            _PROTOTYPES[policy] = resolve_policy(policy)
        policy = copy.deepcopy(_PROTOTYPES[policy])
    _single_thread_torch()
    rows = run_entries(policy, scenarios, base_config(overrides), n_max, k_max, shadow=shadow, batch=rows_in_flight)
    return [{"index": i, **r} for i, r in zip(indices, rows)]


def _tasks(policy, entries: list, workers: int, rows: int | None = None, shadow: bool | None = None) -> list[tuple]:
    """Chunks: per override group (in first-appearance order), ``workers`` strided slices."""
    groups: dict[str, list] = {}
    for i, (sc, over) in enumerate(entries):
        groups.setdefault(json.dumps(over, sort_keys=True), []).append((i, sc, over))
    tasks = []
    for members in groups.values():
        n_max = max(sc.n_uavs for _, sc, _ in members)
        k_max = max(sc.n_obstacles for _, sc, _ in members)
        for w in range(min(workers, len(members))):
            part = members[w::workers]
            tasks.append((policy, [i for i, _, _ in part], [sc for _, sc, _ in part], part[0][2], n_max, k_max, rows,
                          shadow))
    return tasks


def _quiet_worker() -> None:
    """Pool initializer: Ctrl-C, sent to the whole process group, ends a worker at once and without a
    traceback; the parent alone reports the interrupt. A run that ignores SIGINT (a shell's background job)
    keeps ignoring it in its workers: before, they died and the parent, deaf to it, failed with a broken pool."""
    if signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:
        signal.signal(signal.SIGINT, lambda signum, frame: os._exit(128 + signum))


#: How chunks run: ``process`` (this process or a ProcessPoolExecutor), ``ray`` (Ray tasks, the ray extra).
BACKENDS = ("process", "ray")


def worker_pool(workers: int, backend: str = "process") -> ProcessPoolExecutor | None:
    """A process pool to pass to several :func:`run_suite_entries` calls (None: no pool is needed, for one
    worker or Ray). Its workers stay up between the calls: a fresh spawned worker pays about 4.5 s of imports,
    and a learned model about 2 s of loading, once, not once a call. Fork, unless torch is imported
    (its thread pools are not fork-safe): then spawn. Use it as a context manager (``with``) or shut it down."""
    if workers == 1 or backend != "process":
        return None
    ctx = get_context("fork" if "torch" not in sys.modules else "spawn")
    return ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_quiet_worker)


def submit_suite_entries(policy, entries: list, workers: int, pool: ProcessPoolExecutor, rows: int | None = None,
                         shadow: bool | None = None):
    """:func:`run_suite_entries`' chunks handed to ``pool`` at once, without waiting: returns the function that
    waits for them and returns the rows (in entry order). Chunks of several calls queued together keep the
    workers busy: one that finishes its chunk early takes the next call's."""
    futures = [pool.submit(_run_task, t) for t in _tasks(policy, entries, workers, rows, shadow)]

    def rows_of_entries() -> list[dict]:
        rows_ = [r for f in futures for r in f.result()]
        return sorted(rows_, key=lambda r: r["index"])

    return rows_of_entries


def run_suite_entries(policy, entries: list, workers: int = 1, backend: str = "process",
                      rows: int | None = None, shadow: bool | None = None,
                      pool: ProcessPoolExecutor | None = None) -> list[dict]:
    """Rows of every entry (``load_suite`` pairs), in entry order, with ``workers`` processes.

    Args:
        policy: a policy name / path (resolved in every worker) or a policy object (each chunk gets
            its own copy, so no state leaks between chunks whatever ``workers``).
        backend: ``process``, or ``ray``: the same chunks as Ray tasks on a local Ray instance of
            ``workers`` CPUs (``training.ray_backend.ray_map``; same rows).
        rows: env rows in flight per chunk (``run_entries``' ``batch``; default: one per entry). Fewer
            rows than a chunk's entries refill each ended row with the next entry: 300 expert entries
            at 100 rows took 85 s against 124-134 s as three batches of 100 (docs/performance.md).
        shadow: run the expert shadow (``run_entries``; default: for learned policies), whose ``agree_*``
            columns cost a whole expert decision per decision: False where nothing reads them.
        pool: a :func:`worker_pool` to run the chunks in (with the process backend and ``workers`` > 1);
            by default a pool is made for this call and shut down after it.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {list(BACKENDS)}, got {backend!r}")
    tasks = _tasks(policy, entries, workers, rows, shadow)
    if backend == "ray":
        from .ray_backend import ray_map

        results = ray_map(_run_task, tasks, num_cpus=workers)
    elif workers == 1 or len(tasks) == 1:
        own = resolve_policy(policy) if isinstance(policy, str) else policy
        results = [_run_task((copy.deepcopy(own),) + t[1:]) for t in tasks]
    elif pool is not None:
        return submit_suite_entries(policy, entries, workers, pool, rows, shadow)()
    else:
        with worker_pool(min(workers, len(tasks))) as own_pool:
            results = list(own_pool.map(_run_task, tasks))
    rows = [r for chunk in results for r in chunk]
    return sorted(rows, key=lambda r: r["index"])
