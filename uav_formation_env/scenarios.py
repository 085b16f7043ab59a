"""The paper's scenarios by name (spec.md section 7, our reconstruction of Table II).

``make_scenario(name, **overrides)`` returns an :class:`EnvConfig`; any field of the config or of
its sub-configs can be overridden by name, e.g. ``make_scenario("paper_iv_b", d_rg=5550.0)``.
"""

from __future__ import annotations

import bisect
import math

import numpy as np

from .cones import analyze_cones, relative_geometry
from .config import APPROACHES, DynamicsConfig, EncounterConfig, EnvConfig, ScenarioConfig
from .dynamics import velocity
from .formation import FIXED_SIZE, slot_offsets
from .geometry import is_threat
from .reachability import LABELS, best_and_hold, label
from .state import initial_state

GOAL = (30000.0, 0.0, 0.0)

#: One line per scenario: what it reproduces.
SCENARIOS = {
    "paper_iv_b": "S1, Sec. IV-B, Fig. 11-15: head-on and crossing moving obstacles, 1,800 m",
    "paper_right_front": "S2, Fig. 16: right-frontward obstacle at 56 m/s, 1,800 m",
    "paper_left_back": "S3, Fig. 17: left-backward (overtaking) obstacle at 84 m/s, 1,800 m",
    "paper_delay_1_5": "S4, Sec. IV-C, Fig. 18a/19: S3 with a 1.5 s command delay",
    "paper_delay_3_0": "S5, Sec. IV-C, Fig. 18b/20: S3 with a 3.0 s command delay",
    "paper_iv_d": "S6, Sec. IV-D, Fig. 21-25: formation split, 3,600 m spacing",
    "paper_iv_d_1800": "S6b, Sec. IV-D: formation split, 1,800 m reading",
    "paper_keep_1800": "S7, Sec. IV-D comparison: formation keeping (S1 without obstacle 2)",
    "unit_vertical": "S8: single UAV, static obstacle, vertical plane (r_lim 0.5 deg/s)",
    "unit_head_on_tie": "S9: single UAV, exactly head-on 56 m/s obstacle, right-turn tie rule",
}

_S3_OBS = ([[-6837.5, 6929.6, 0.0]], [[80.383, -24.383, 0.0]])
_TABLE = {  # name: (formation spacing or None for one UAV, obstacle positions, velocities, delay)
    "paper_iv_b": (1800.0, [[14000, 1200, 0], [8000, -9000, 0]], [[-56, 0, 0], [0, 56, 0]], 0.0),
    "paper_right_front": (1800.0, [[10330.0, -5386.7, 0]], [[-28.0, 48.497, 0]], 0.0),
    "paper_left_back": (1800.0, *_S3_OBS, 0.0),
    "paper_delay_1_5": (1800.0, *_S3_OBS, 1.5),
    "paper_delay_3_0": (1800.0, *_S3_OBS, 3.0),
    "paper_iv_d": (3600.0, [[14000, 900, 0]], [[-56, 0, 0]], 0.0),
    "paper_iv_d_1800": (1800.0, [[14000, 450, 0]], [[-56, 0, 0]], 0.0),
    "paper_keep_1800": (1800.0, [[14000, 1200, 0]], [[-56, 0, 0]], 0.0),
    "unit_vertical": (None, [[12000, 0, 0]], [[0, 0, 0]], 0.0),
    "unit_head_on_tie": (None, [[14000, 0, 0]], [[-56, 0, 0]], 0.0),
}


def scenario_names():
    """Names accepted by :func:`make_scenario`, in the spec's order."""
    return list(SCENARIOS)


def make_scenario(name: str, **overrides) -> EnvConfig:
    """The named paper scenario with spec section 2 parameters, optionally overridden.

    Raises:
        ValueError: unknown name or override field, or an invalid parameter value.
    """
    if not isinstance(name, str) or name not in _TABLE:  # a list or dict is not hashable: no TypeError
        raise ValueError(f"unknown scenario {name!r}; expected one of {scenario_names()}")
    spacing, obs_pos, obs_vel, delay = _TABLE[name]
    if spacing is None:
        slots = slot_offsets("single", 1, 1.0)
    else:
        slots = slot_offsets("triangle", 3, spacing)
    n = len(slots)
    scenario = ScenarioConfig(
        name=name, uav_pos=slots.copy(), uav_psi=np.zeros(n), uav_gamma=np.zeros(n),
        obs_pos=np.array(obs_pos, float), obs_vel=np.array(obs_vel, float),
        goal=np.array(GOAL), slots=slots)
    dyn = DynamicsConfig()
    if name == "unit_vertical":
        dyn = DynamicsConfig(r_lim=math.radians(0.5), gamma_max=math.radians(40.0))
    return EnvConfig(scenario=scenario, dynamics=dyn, delay_s=delay).replace(**overrides)


# ------------------------------------------------------------------------------------------------
# Random encounters (scenario="random")

#: The approach cones' bounds [rad], np.radians of the degrees as the draws always took them.
_DEG = {d: float(np.radians(d)) for d in (10, 20, 45, 50, 135)}
_SIGNS = np.array([-1.0, 1.0])


def _obstacle_velocity(rng, approach, enc, v):
    """Obstacle velocity (x, y, z) [m/s] for an approach type, relative to a formation flying along +x, and its
    speed ratio."""
    if approach == "static":
        return (0.0, 0.0, 0.0), 0.0
    # _SIGNS[rng.integers(2)] is rng.choice(_SIGNS): Generator.choice draws its index by rng.integers(0, 2)
    if approach == "overtaking":
        chi, ratio = rng.uniform(-_DEG[20], _DEG[20]), rng.uniform(0.2, 0.6)
    elif approach == "from_behind":
        chi = _SIGNS[rng.integers(2)] * rng.uniform(_DEG[10], _DEG[50])
        ratio = rng.uniform(1.2, max(enc.max_speed_ratio, 1.2))
    else:
        chi = (np.pi + rng.uniform(-_DEG[20], _DEG[20]) if approach == "head_on"
               else _SIGNS[rng.integers(2)] * rng.uniform(_DEG[45], _DEG[135]))
        fast = rng.random() < enc.fast_fraction
        ratio = rng.uniform(1.0, enc.max_speed_ratio) if fast else rng.uniform(0.3, 1.0)
    speed = ratio * v
    return (speed * float(np.cos(chi)), speed * float(np.sin(chi)), speed * 0.0), ratio


def _clear_of(pos, slot_rows, slots, radius) -> bool:
    """``np.linalg.norm(pos - slots, axis=-1).min() > radius``, NumPy's answer: Python's sums of squares decide
    when they are clear of the threshold by far more than the last bits a summation order can move (1e-12
    relative); NumPy is asked only in between."""
    d2 = min((pos[0] - q[0]) * (pos[0] - q[0]) + (pos[1] - q[1]) * (pos[1] - q[1]) + (pos[2] - q[2]) * (pos[2] - q[2])
             for q in slot_rows)
    r2 = radius * radius
    if d2 > r2 * (1.0 + 1e-12) or d2 < r2 * (1.0 - 1e-12):
        return d2 > r2
    return bool(np.linalg.norm(np.array(pos) - slots, axis=-1).min() > radius)


def sample_encounter(rng: np.random.Generator, enc: EncounterConfig, config: EnvConfig,
                     name: str = "random", max_tries: int = 200) -> ScenarioConfig:
    """Draw one random encounter (see :class:`EncounterConfig`); deterministic given ``rng``.

    The formation starts with its leader at the origin flying +x (observations are ego-centric, so
    the frame costs nothing); each obstacle is aimed at a point on one member's straight path and
    starts beyond d_RG of every UAV. The result's ``info`` holds the approach types, speed ratios
    and, from :func:`encounter_labels`, the margins at detection and the avoidability label.

    The draws and the arithmetic are those of the published streams (6ec61bf), written on Python floats where
    NumPy's were elementwise (the same IEEE operations in the same order); the 3-vector norm stays NumPy's dot.
    """
    v, d_rg = config.dynamics.speed, config.sensor.d_rg
    n = int(rng.integers(enc.n_uavs[0], enc.n_uavs[1] + 1))
    if n == 1:
        shape, spacing = "single", 0.0
        slots = slot_offsets("single", 1, 1.0)
    else:
        shapes = [s for s in enc.shapes if FIXED_SIZE.get(s, n) == n] or ["v"]
        shape, spacing = str(rng.choice(shapes)), float(rng.uniform(*enc.spacing))
        slots = slot_offsets(shape, n, spacing)
    k = int(rng.integers(enc.n_obstacles[0], enc.n_obstacles[1] + 1))
    three_d = bool(rng.random() < enc.p_3d)
    # rng.choice(APPROACHES, p=weights) is one rng.random() against this cdf (Generator.choice's own)
    cdf = (np.asarray(enc.approach_weights, float) / np.sum(enc.approach_weights)).cumsum()
    cdf = (cdf / cdf[-1]).tolist()
    slot_rows = slots.tolist()
    obs_pos, obs_vel, approaches, ratios, times = [], [], [], [], []
    for _ in range(k):  # generation time, not the step: a loop over obstacles is fine here
        for _ in range(max_tries):
            approach = APPROACHES[bisect.bisect_right(cdf, rng.random())]
            vel, ratio = _obstacle_velocity(rng, approach, enc, v)
            w = (v - vel[0], 0.0 - vel[1], 0.0 - vel[2])              # v_u - vel, v_u = (v, 0, 0)
            w_arr = np.array(w)
            wn = math.sqrt(w_arr.dot(w_arr))                            # np.linalg.norm(w)
            t_c = rng.uniform(*enc.start_range) * d_rg / max(wn, 1e-9)
            if wn < 1.0 or t_c > enc.max_encounter_time:
                continue
            h = max(float(np.hypot(w[0], w[1])), 1e-9)
            c = rng.uniform(*enc.cpa_offset)
            offset = [-w[1] / h * c, w[0] / h * c, 0.0 / h * c]
            if three_d:
                offset[2] = rng.uniform(*enc.altitude_offset)
            target = slot_rows[int(rng.integers(n))]
            pos = [target[i] + u * t_c + offset[i] - vel[i] * t_c for i, u in enumerate((v, 0.0, 0.0))]
            if _clear_of(pos, slot_rows, slots, 1.05 * d_rg):
                break
        else:
            raise RuntimeError(f"could not place obstacle {len(obs_pos)} in {max_tries} tries; "
                               "widen EncounterConfig.max_encounter_time or start_range")
        obs_pos.append(pos)
        obs_vel.append(vel)
        approaches.append(approach)
        ratios.append(round(float(ratio), 4))
        times.append(float(t_c))
    t_last = max(times, default=60.0)
    goal = np.array([v * (t_last + enc.goal_margin), 0.0, 0.0])
    t_end = float(np.ceil((goal[0] / v) * enc.time_limit[0] + enc.time_limit[1]))
    info = {"shape": shape, "spacing": round(spacing, 2), "three_d": three_d,
            "approach": approaches, "speed_ratio": ratios}
    return ScenarioConfig(name=name, uav_pos=slots.copy(), uav_psi=np.zeros(n), uav_gamma=np.zeros(n),
                          obs_pos=np.array(obs_pos, float).reshape(k, 3),
                          obs_vel=np.array(obs_vel, float).reshape(k, 3), goal=goal, slots=slots,
                          t_end=t_end, info=info)


def _padded(scenarios: list) -> dict:
    """The encounters' arrays padded to the largest N and K (copies of UAV 0 / obstacle 0, so every value stays
    finite) with the masks of the real ones: uav_pos, slots (B, N, 3), uav_psi, uav_gamma, uav (B, N),
    obs_pos, obs_vel (B, K, 3), obs (B, K), t_end (B,)."""
    n, k = max(sc.n_uavs for sc in scenarios), max(sc.n_obstacles for sc in scenarios)
    b = len(scenarios)
    uav, obs = np.zeros((b, n), bool), np.zeros((b, k), bool)
    out = {name: np.empty((b, n, 3)) for name in ("uav_pos", "slots")}
    out.update({name: np.empty((b, n)) for name in ("uav_psi", "uav_gamma")})
    out.update({name: np.empty((b, k, 3)) for name in ("obs_pos", "obs_vel")})
    for j, sc in enumerate(scenarios):  # generation time, not the step
        nj, kj = sc.n_uavs, sc.n_obstacles
        uav[j, :nj], obs[j, :kj] = True, True
        for name, size in (("uav_pos", nj), ("slots", nj), ("uav_psi", nj), ("uav_gamma", nj), ("obs_pos", kj),
                           ("obs_vel", kj)):
            a = getattr(sc, name)
            out[name][j, :size] = a
            out[name][j, size:] = a[0] if size else 0.0
    return {**out, "uav": uav, "obs": obs, "t_end": np.array([sc.t_end for sc in scenarios], float)}


def _detection_times(p: dict, speed: float, d_rg: float) -> np.ndarray:
    """(B,) first time any UAV comes within d_RG of any obstacle in straight flight (inf if never) [s];
    ``p`` from :func:`_padded` (padding never counts)."""
    vel = velocity(np.full(p["uav_psi"].shape, speed), p["uav_psi"], p["uav_gamma"])
    r0 = p["obs_pos"][:, None] - p["uav_pos"][:, :, None]           # (B,N,K,3)
    w = vel[:, :, None] - p["obs_vel"][:, None]
    a = np.sum(w * w, -1)
    b = np.sum(r0 * w, -1)
    c = np.sum(r0 * r0, -1) - d_rg * d_rg
    disc = b * b - a * c
    ok = (a > 1e-12) & (disc >= 0)
    t = np.where(ok, (b - np.sqrt(np.maximum(disc, 0))) / np.where(a > 1e-12, a, 1.0), np.inf)
    t = np.where(c <= 0, 0.0, np.where(t >= 0, t, np.inf))
    t = np.where(p["uav"][:, :, None] & p["obs"][:, None], t, np.inf)
    return t.min(axis=(1, 2)) if t.size else np.full(len(t), np.inf)


def encounter_labels(scenario: ScenarioConfig, config: EnvConfig, guidance_margin: float = 1.05,
                     label_names: tuple = LABELS) -> dict:
    """The margins at detection and the avoidability label of an encounter (spec section 9).

    From the state at first detection in straight flight: ``S_paper_h`` / ``S_paper_v`` (Eq. 26,
    smallest over the threatened UAV-obstacle pairs), ``S_dec`` (spec 5.8, the best plane and side
    of the most constrained threatened UAV), the best minimum distance over the rate-limited
    manoeuvres of :mod:`reachability` per UAV, the label (``feasible`` / ``marginal`` /
    ``no_simple_escape``, worst UAV; ``label_names`` renames them, the v0 suites use
    ``reachability.V0_LABELS``) and ``counterfactual_loss`` (straight flight loses separation).
    S values are None where no pair is threatened or the margin is undefined.
    """
    return label_encounters([scenario], config, guidance_margin, label_names)[0]


def label_encounters(scenarios: list, config: EnvConfig, guidance_margin: float = 1.05,
                     label_names: tuple = LABELS) -> list[dict]:
    """:func:`encounter_labels` of every encounter of a list, computed for all of them at once: the encounters
    padded to the largest N and K, the padded obstacles outside ``obs_mask`` and the threats, the padded UAVs
    outside the shared detection and the reachability test, so each label is the one computed alone, bit for
    bit."""
    dyn, sen = config.dynamics, config.sensor
    outs = [{"t_detect": None, "threat": False, "S_paper_h": None, "S_paper_v": None, "S_dec": None,
             "best_min_distance": None, "label": "feasible", "counterfactual_loss": False} for _ in scenarios]
    if not scenarios:
        return outs
    p = _padded(scenarios)
    t_all = _detection_times(p, dyn.speed, sen.d_rg)
    seen = np.flatnonzero(np.isfinite(t_all))                          # detected at all: has obstacles
    if not seen.size:
        return outs
    p = {name: a[seen] for name, a in p.items()}
    t_det, uav, obs = t_all[seen], p["uav"], p["obs"]
    b, n = uav.shape
    vel = velocity(np.full((b, n), dyn.speed), p["uav_psi"], p["uav_gamma"])
    goal = np.array([scenarios[j].goal for j in seen], float)
    state = initial_state(p["uav_pos"] + vel * t_det[:, None, None], p["uav_psi"], p["uav_gamma"],
                          np.full((b, n), dyn.speed), p["obs_pos"] + p["obs_vel"] * t_det[:, None, None],
                          p["obs_vel"], obs, goal, p["slots"])
    geo = relative_geometry(state)
    pair = uav[:, :, None] & obs[:, None]
    detected = (pair & (geo.dist <= sen.d_rg + 1.0)).any(1, keepdims=True)   # shared detection (spec 5.3)
    threat = pair & detected & is_threat(geo.cphi, geo.dist, geo.phi, sen.d_c) & (geo.wn > 1e-9)
    cone = analyze_cones(state, geo, threat, sen.d_c, guidance_margin * sen.d_c, dyn)
    horizon = np.minimum(np.maximum(p["t_end"] - t_det, 1.0), 600.0)
    best, hold = best_and_hold(state.uav_pos, state.uav_psi, state.uav_gamma, state.uav_speed, state.obs_pos,
                               state.obs_vel, obs, dyn, horizon, dt=1.0, uav_mask=uav)   # (B, N)
    start = np.where(pair, np.linalg.norm(p["obs_pos"][:, None] - p["uav_pos"][:, :, None], axis=-1), np.inf)
    loss = ((np.minimum(hold, start.min(-1)) <= sen.d_c) & uav).any(-1)   # straight flight up to now, then hold
    level = np.where(uav, label(best, sen.d_c), 0).max(-1)
    s_p = np.where(threat, cone.s_paper, np.nan)                        # (P, B, N, K)
    s_p_min = np.where(np.isnan(s_p), np.inf, s_p).min(axis=(2, 3))    # nanmin over the threatened pairs
    s_p_any = np.isfinite(s_p).any(axis=(2, 3))
    threat_uav = threat.any(-1)
    s_dec = np.where(threat_uav, cone.s_dec.max(axis=(0, 1)), np.inf).min(-1)   # best plane/side, worst UAV
    for j, e in enumerate(seen):
        out = outs[e]
        nj = scenarios[e].n_uavs
        out.update(t_detect=round(float(t_det[j]), 3), threat=bool(threat_uav[j].any()),
                   best_min_distance=[round(float(x), 1) for x in best[j, :nj]],
                   label=label_names[int(level[j])], counterfactual_loss=bool(loss[j]))
        if out["threat"]:
            if s_p_any[0, j]:
                out["S_paper_h"] = round(float(s_p_min[0, j]), 1)
            if s_p_any[1, j]:
                out["S_paper_v"] = round(float(s_p_min[1, j]), 1)
            out["S_dec"] = float(np.clip(s_dec[j], -1e9, 1e9).round(1))
    return outs
