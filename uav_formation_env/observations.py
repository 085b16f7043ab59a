"""Ego-centric observations with named slices (ObsLayout) and ``observe``.

Vectors are expressed in each UAV's heading frame (forward, left, up): rotated by -psi about z.
Relative positions and distances are divided by P = position_scale x d_RG and relative
velocities by W = velocity_scale x v_ref (ObsConfig, defaults 4 d_RG and 2.5 v: the span of a
large formation plus detection, and a head-on closing speed with a 1.5 x obstacle), so they do
not saturate; every entry is clipped to [-1, 1],
the declared Box, so an observation is always inside its space. Obstacles are the k nearest
*detected* ones (within d_RG of any UAV of the formation, Assumption 2), nearest first; other UAVs
are the nearest alive ones. Empty slots are zeros with their ``valid`` flag 0.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import NamedTuple

import numba
import numpy as np

from .config import EnvConfig
from .dynamics import velocity
from .formation import formation_slots
from .geometry import line_of_sight, relative_velocity
from .state import WorldState

#: Rows of the README observation table: (block, entries per item, description).
_BLOCKS = {
    "own": ("gamma / gamma_max, speed / v_ref, psi_rate / r_lim, gamma_rate / q_lim", 4),
    "goal": ("unit vector to the own goal (forward, left, up), distance / (10 d_RG)", 4),
    "slot": ("offset to the own formation slot (forward, left, up) / P, is_leader", 4),
    "obstacle": ("relative position / P (3), relative velocity / W (3), distance / P, valid", 8),
    "cone": ("phi_s_H / pi, beta_H / (pi/2), CPA / d_RG, S_H / d_RG, S_V / d_RG (0 where undefined)", 5),
    "margin": ("(d - d_C) / (0.1 d_C), (CPA - d_C) / (0.1 d_C), time to CPA / 60 s (3-D, 0 when not closing)", 3),
    "other": ("relative position / P (3), relative velocity / W (3), distance / P, valid", 8),
    "time": ("remaining fraction of the episode's time limit, 1 - t / t_limit (1 at reset, 0 at the limit)", 1),
}


@dataclass(frozen=True)
class ObsLayout:
    """Where each named block sits in the flat observation vector.

    ``layout["obstacle", 2]`` is the slice of the third observed obstacle; ``layout["goal"]`` the
    goal block. Read observations by name, never by literal index.
    """

    k_obstacles: int
    n_others: int
    cone_features: bool
    margin_features: bool = False
    time_feature: bool = False

    @classmethod
    def from_config(cls, config: EnvConfig) -> ObsLayout:
        o = config.obs
        return cls(o.k_obstacles, o.n_others, o.cone_features, o.margin_features, o.time_feature)

    @cached_property
    def blocks(self) -> tuple[tuple[str, int, int], ...]:
        """(name, count, width) in order."""
        out = [("own", 1, 4), ("goal", 1, 4), ("slot", 1, 4), ("obstacle", self.k_obstacles, 8)]
        if self.cone_features:
            out.append(("cone", self.k_obstacles, 5))
        if self.margin_features:
            out.append(("margin", self.k_obstacles, 3))
        out.append(("other", self.n_others, 8))
        if self.time_feature:  # last: the other blocks keep their indices
            out.append(("time", 1, 1))
        return tuple(out)

    @cached_property
    def size(self) -> int:
        return sum(c * w for _, c, w in self.blocks)

    @cached_property
    def starts(self) -> dict[str, int]:
        """Start index of each block by name."""
        return {name: self[name].start for name, _, _ in self.blocks}

    @cached_property
    def offsets(self) -> np.ndarray:
        """Starts of own, goal, slot, obstacle, cone, other and margin (cone, margin: 0 without them), as the
        kernel takes them."""
        return np.array([self.starts.get(name, 0)
                         for name in ("own", "goal", "slot", "obstacle", "cone", "other", "margin")])

    def __getitem__(self, key) -> slice:
        name, item = (key, None) if isinstance(key, str) else key
        start = 0
        for block, count, width in self.blocks:
            if block == name:
                if item is None:
                    return slice(start, start + count * width)
                if not 0 <= item < count:
                    raise IndexError(f"ObsLayout: {name} item {item} outside [0, {count})")
                return slice(start + item * width, start + (item + 1) * width)
            start += count * width
        raise KeyError(f"ObsLayout has no block {name!r}; blocks: {[b for b, _, _ in self.blocks]}")

    def table(self) -> str:
        """Markdown table of the layout (the README's observation table is made by this)."""
        rows = ["| indices | block | items x width | entries |", "|---|---|---|---|"]
        for name, count, width in self.blocks:
            s = self[name]
            rows.append(f"| {s.start}-{s.stop - 1} | `{name}` | {count} x {width} | {_BLOCKS[name][0]} |")
        return "\n".join(rows)


_F32 = np.float32
_F64_MAX = np.finfo(np.float64).max
_NO_CONE = np.zeros((0, 1, 1, 1))  # the margin argument without those features
_NO_CONE_CELLS = (np.zeros((0, 1, 1)),) * 6  # the cone argument without those features
#: Scales of the margin block: the band d_C .. 1.1 d_C maps to 0 .. 1, time to CPA in minutes.
MARGIN_BAND = 0.1
MARGIN_TIME_S = 60.0


@numba.njit(cache=True, inline="always")
def _stable_order(key, order, n):
    """``order[:n]`` = the stable argsort of ``key[:n]`` (insertion sort: ties keep index order)."""
    for j in range(n):
        order[j] = j
    for j in range(1, n):
        cur, t = order[j], j - 1
        while t >= 0 and key[order[t]] > key[cur]:
            order[t + 1] = order[t]
            t -= 1
        order[t + 1] = cur


class ObsUavs(NamedTuple):
    """The UAV arrays an observation reads, (B, N, ...) each.

    Attributes:
        pos: (B, N, 3) [m]; psi, gamma: (B, N) [rad]; speed: (B, N) [m/s]; psi_rate, gamma_rate: (B, N)
        [rad/s]; vel: (B, N, 3) velocities [m/s] (``dynamics.velocity``); goal: (B, N, 3) [m];
        slot: (B, N, 3) slot positions around the leader and lead: (B,) the leader
        (``formation.formation_slots``); mask: (B, N) bool, the UAVs observed.
    """

    pos: np.ndarray
    psi: np.ndarray
    gamma: np.ndarray
    speed: np.ndarray
    psi_rate: np.ndarray
    gamma_rate: np.ndarray
    vel: np.ndarray
    goal: np.ndarray
    slot: np.ndarray
    lead: np.ndarray
    mask: np.ndarray


class ObsObstacles(NamedTuple):
    """The obstacle arrays an observation reads.

    Attributes:
        pos, vel: (B, K, 3) [m], [m/s]; mask: (B, K) bool, the real obstacle slots; cone: six (B, N, K)
        float64 arrays of the heading plane's cone analysis (phi_s, beta, d_p, |phi|, then S_paper of the heading
        and the vertical plane), from which :func:`_cone_entries` makes the features of the cells observed; margin:
        (3, B, N, K) margin entries, float64 (each empty, ``_NO_CONE_CELLS`` / ``_NO_CONE``, without its block).
    """

    pos: np.ndarray
    vel: np.ndarray
    mask: np.ndarray
    cone: np.ndarray
    margin: np.ndarray


class ObsParams(NamedTuple):
    """The observation's scales and layout.

    Attributes:
        own_scale: (4,) gamma_max, v_ref, r_lim, q_lim; d_rg: detection range [m]; p_scale, v_scale:
        P [m] and W [m/s]; starts: (7,) ``ObsLayout.offsets``; k_obs, n_oth: items observed.
    """

    own_scale: np.ndarray
    d_rg: float
    p_scale: float
    v_scale: float
    starts: np.ndarray
    k_obs: int
    n_oth: int


@numba.njit(cache=True, inline="always")
def _put_item(out, at, d, w, dist, ok, frame, scale):
    """One item's 8 entries at ``out[b, i, o:o + 8]`` (``at`` = (b, i, o)): relative position ``d`` / P and
    velocity ``w`` / W in the heading frame (``frame`` = (cos psi, sin psi): rotated by -psi), distance / P
    and the valid flag; zeros when not ok (``scale`` = (P, W))."""
    b, i, o = at
    (dx, dy, dz), (wx, wy, wz), (c, s), (p_sc, v_sc) = d, w, frame, scale
    okf = _F32(1.0) if ok else _F32(0.0)
    cc, ss = c * okf, s * okf
    out[b, i, o] = (cc * dx + ss * dy) / p_sc
    out[b, i, o + 1] = (cc * dy - ss * dx) / p_sc
    out[b, i, o + 2] = dz * okf / p_sc
    out[b, i, o + 3] = (cc * wx + ss * wy) / v_sc
    out[b, i, o + 4] = (cc * wy - ss * wx) / v_sc
    out[b, i, o + 5] = wz * okf / v_sc
    out[b, i, o + 6] = dist * okf / p_sc
    out[b, i, o + 7] = okf


@numba.njit(cache=True, inline="always")
def _finite(x):
    """``np.nan_to_num`` of one float64: NaN -> 0, +-inf -> +-the largest float64."""
    if x != x:
        return 0.0
    if x == np.inf:
        return _F64_MAX
    if x == -np.inf:
        return -_F64_MAX
    return x


@numba.njit(cache=True, inline="always")
def _cone_entries(cone, b, i, j, r0, f):
    """Entry f of the cone block for cell (b, i, j): phi_s_H / pi, beta_H / (pi/2), CPA = d_p sin|phi| / d_RG,
    S_H / d_RG and S_V / d_RG (0 where undefined), float64 (``cone``: see :class:`ObsObstacles`)."""
    if f == 0:
        return cone[0][b, i, j] / np.pi
    if f == 1:
        return cone[1][b, i, j] / (np.pi / 2)
    if f == 2:
        return cone[2][b, i, j] * np.sin(cone[3][b, i, j]) / r0
    return _finite(cone[f + 1][b, i, j] / r0)


@numba.njit(cache=True)
def _observe_kernel(uav_t, obs_t, params_t, out):
    """Fill ``out`` (B, N, D) float32 from the plain tuples of :class:`ObsUavs`, :class:`ObsObstacles` and
    :class:`ObsParams`; see :func:`observe` for the entries.

    Float32 where the observation is float32 (relative vectors, rotations, distances), float64 for the
    slot positions before their cast. Compiled loops over envs, UAVs and items.
    """
    uav, obs, prm = ObsUavs(*uav_t), ObsObstacles(*obs_t), ObsParams(*params_t)
    # the arrays as locals: each read of an array from a tuple in the loops would count a reference
    uav_pos, uav_psi, uav_gamma, uav_speed, uav_vel = uav.pos, uav.psi, uav.gamma, uav.speed, uav.vel
    psi_rate, gamma_rate, uav_goal, slot_pos, leads, mask = (uav.psi_rate, uav.gamma_rate, uav.goal, uav.slot,
                                                             uav.lead, uav.mask)
    obs_pos, obs_vel, obs_mask, cone, margin = obs.pos, obs.vel, obs.mask, obs.cone, obs.margin
    own_scale, starts = prm.own_scale, prm.starts
    n_env, n = uav_psi.shape
    k = obs_mask.shape[1]
    one, zero, inf = _F32(1.0), _F32(0.0), _F32(np.inf)
    p_sc, v_sc, d_rg32, goal_sc = _F32(prm.p_scale), _F32(prm.v_scale), _F32(prm.d_rg), _F32(10 * prm.d_rg)
    scale = (p_sc, v_sc)
    m_obs, m_oth = min(prm.k_obs, k), min(prm.n_oth, n - 1)  # a UAV is never its own other
    i_own, i_goal, i_slot, i_obs, i_cone, i_oth = starts[0], starts[1], starts[2], starts[3], starts[4], starts[5]
    i_mar = starts[6]
    c, s = np.empty(n, np.float32), np.empty(n, np.float32)
    p, v = np.empty((n, 3), np.float32), np.empty((n, 3), np.float32)
    op, ov = np.empty((k, 3), np.float32), np.empty((k, 3), np.float32)
    d_obs = np.empty((n, k), np.float32)
    detected = np.empty(k, np.bool_)
    key = np.empty(max(k, n), np.float32)
    order = np.empty(max(k, n), np.int64)
    for b in range(n_env):
        out[b] = zero
        lead = leads[b]  # the formation's leader: its first observed UAV (0 if none)
        for i in range(n):
            c[i], s[i] = _F32(np.cos(uav_psi[b, i])), _F32(np.sin(uav_psi[b, i]))
            for x in range(3):
                p[i, x], v[i, x] = _F32(uav_pos[b, i, x]), _F32(uav_vel[b, i, x])
        for j in range(k):
            detected[j] = False
            for x in range(3):
                op[j, x], ov[j, x] = _F32(obs_pos[b, j, x]), _F32(obs_vel[b, j, x])
        for i in range(n):
            for j in range(k):
                dx, dy, dz = op[j, 0] - p[i, 0], op[j, 1] - p[i, 1], op[j, 2] - p[i, 2]
                d_obs[i, j] = np.sqrt(dx * dx + dy * dy + dz * dz)
                if mask[b, i] and d_obs[i, j] < d_rg32:
                    detected[j] = True  # detected by any UAV of the formation (Assumption 2)
        for i in range(n):
            ci, si = c[i], s[i]
            out[b, i, i_own] = _F32(uav_gamma[b, i] / own_scale[0])
            out[b, i, i_own + 1] = _F32(uav_speed[b, i] / own_scale[1])
            out[b, i, i_own + 2] = _F32(psi_rate[b, i] / own_scale[2])
            out[b, i, i_own + 3] = _F32(gamma_rate[b, i] / own_scale[3])
            g0 = _F32(uav_goal[b, i, 0] - uav_pos[b, i, 0])
            g1 = _F32(uav_goal[b, i, 1] - uav_pos[b, i, 1])
            gx, gy, gz = ci * g0 + si * g1, ci * g1 - si * g0, _F32(uav_goal[b, i, 2] - uav_pos[b, i, 2])
            dist = np.sqrt(gx * gx + gy * gy + gz * gz)
            inv = one / max(dist, _F32(1e-9))
            out[b, i, i_goal], out[b, i, i_goal + 1], out[b, i, i_goal + 2] = gx * inv, gy * inv, gz * inv
            out[b, i, i_goal + 3] = dist / goal_sc
            q0 = _F32(slot_pos[b, i, 0] - uav_pos[b, i, 0])
            q1 = _F32(slot_pos[b, i, 1] - uav_pos[b, i, 1])
            q2 = _F32(slot_pos[b, i, 2] - uav_pos[b, i, 2])
            out[b, i, i_slot] = (ci * q0 + si * q1) / p_sc
            out[b, i, i_slot + 1] = (ci * q1 - si * q0) / p_sc
            out[b, i, i_slot + 2] = q2 / p_sc
            out[b, i, i_slot + 3] = one if i == lead else zero
            if m_obs:  # the nearest detected real obstacles, nearest first
                for j in range(k):
                    key[j] = d_obs[i, j] if detected[j] and obs_mask[b, j] else inf
                _stable_order(key, order, k)
                for r in range(m_obs):
                    j = order[r]
                    ok = key[j] < inf
                    _put_item(out, (b, i, i_obs + 8 * r), (op[j, 0] - p[i, 0], op[j, 1] - p[i, 1], op[j, 2] - p[i, 2]),
                              (ov[j, 0] - v[i, 0], ov[j, 1] - v[i, 1], ov[j, 2] - v[i, 2]), d_obs[i, j], ok, (ci, si),
                              scale)
                    if cone[0].shape[0]:  # only the observed UAVs' detected cells are read (the analysis skips others)
                        for f in range(5):
                            out[b, i, i_cone + 5 * r + f] = (_F32(_cone_entries(cone, b, i, j, prm.d_rg, f))
                                                             if ok and mask[b, i] else zero)
                    if margin.shape[0]:
                        okd = 1.0 if ok else 0.0
                        for f in range(3):
                            out[b, i, i_mar + 3 * r + f] = _F32(margin[f, b, i, j] * okd)
            if m_oth:  # the nearest other observed UAVs
                for j in range(n):
                    dx, dy, dz = p[j, 0] - p[i, 0], p[j, 1] - p[i, 1], p[j, 2] - p[i, 2]
                    key[j] = np.sqrt(dx * dx + dy * dy + dz * dz) if mask[b, j] and j != i else inf
                _stable_order(key, order, n)
                for r in range(m_oth):
                    j = order[r]
                    dx, dy, dz = p[j, 0] - p[i, 0], p[j, 1] - p[i, 1], p[j, 2] - p[i, 2]
                    _put_item(out, (b, i, i_oth + 8 * r), (dx, dy, dz), (v[j, 0] - v[i, 0], v[j, 1] - v[i, 1],
                              v[j, 2] - v[i, 2]), np.sqrt(dx * dx + dy * dy + dz * dz), key[j] < inf, (ci, si), scale)
            a = one if mask[b, i] else zero  # UAVs not observed are zeros; every entry to the Box
            for x in range(out.shape[2]):
                out[b, i, x] = min(max(out[b, i, x] * a, -one), one)
    return out


def observe(state: WorldState, config: EnvConfig, layout: ObsLayout, cone=None, mask=None,
            time_left=None) -> np.ndarray:
    """Observation of every UAV, (B, N, layout.size) float32 in [-1, 1].

    Args:
        state: the state the policy sees (the delayed snapshot with a command delay).
        config: the env config (scales, limits, d_RG).
        layout: the ObsLayout.
        cone: optional :class:`uav_formation_env.cones.ConeAnalysis` of ``state`` (required when
            ``layout.cone_features``): a full analysis, or a lean one with ``heading_cones`` and ``margins`` of at
            least the UAVs of ``mask`` (its cells of other UAVs are not read).
        mask: (B, N) bool, the UAVs to observe and to count as present (default ``state.alive``;
            the env passes the UAVs that were in the episode at the start of the decision, so the
            last observation of a UAV that just left is a real one).
        time_left: (B,) the remaining fraction of each env's time limit (required when
            ``layout.time_feature``; clipped to [0, 1]).

    The entries are computed by one compiled pass (:func:`_observe_kernel`); the slots are
    ``formation.formation_slots`` around the first UAV of ``mask``.
    """
    d, sen = config.dynamics, config.sensor
    state.check_shapes()
    b, n = state.uav_psi.shape
    k = state.n_obstacles
    mask = state.alive if mask is None else np.asarray(mask, dtype=bool)
    if mask.shape != (b, n):  # the kernel does not check bounds: (1, N) broadcasts, other shapes raise
        try:
            mask = np.broadcast_to(mask, (b, n))
        except ValueError:
            raise ValueError(f"observe: mask must have shape (B, N) = {(b, n)}, got {mask.shape}") from None
    cone_f = _NO_CONE_CELLS
    if layout.cone_features and min(layout.k_obstacles, k):
        if cone is None:
            raise ValueError("observe: cone features need the ConeAnalysis of the state (cone=)")
        cone_f = tuple(np.ascontiguousarray(a, dtype=float) for a in (
            cone.phi_s[0], cone.beta[0], cone.d_p[0], cone.aphi[0], cone.s_paper[0], cone.s_paper[1]))
    vel = velocity(state.uav_speed, state.uav_psi, state.uav_gamma)
    margin_f = _NO_CONE
    if layout.margin_features and min(layout.k_obstacles, k):
        margin_f = margin_entries(state.uav_pos, vel, state.obs_pos, state.obs_vel, sen.d_c)
    slot, lead = formation_slots(state.uav_pos, state.uav_psi, state.slots, mask)
    uav = (state.uav_pos, state.uav_psi, state.uav_gamma, state.uav_speed, state.psi_rate, state.gamma_rate, vel,
           state.uav_goal, slot, lead, mask)
    params = (np.array([d.gamma_max, d.speed, d.r_lim, d.q_lim]), sen.d_rg, sen.d_rg * config.obs.position_scale,
              d.speed * config.obs.velocity_scale, layout.offsets, layout.k_obstacles, layout.n_others)
    if layout.time_feature:
        if time_left is None:
            raise ValueError("observe: the time feature needs the remaining fraction of the time limit (time_left=)")
        time_left = np.asarray(time_left, dtype=float)
        if time_left.shape != (b,) or not np.isfinite(time_left).all():
            raise ValueError(f"observe: time_left must be a finite ({b},) array, got {time_left!r}")
    # plain tuples: numba types a NamedTuple argument in Python, a plain tuple in C (dynamics.physics_step)
    out = _observe_kernel(uav, (state.obs_pos, state.obs_vel, state.obs_mask, cone_f, margin_f), params,
                          np.empty((b, n, layout.size), np.float32))
    if layout.time_feature:  # the kernel left the entry 0; UAVs not observed keep it 0, as their other entries
        out[..., layout["time"].start] = np.where(mask, np.clip(time_left, 0.0, 1.0)[:, None], 0.0)
    return out


def margin_entries(uav_pos, uav_vel, obs_pos, obs_vel, d_c: float) -> np.ndarray:
    """The margin block of every (UAV, obstacle) pair: (3, B, N, K) float64 in [-1, 1].

    Entries (ObsConfig.margin_features), in units that resolve the band where the decision is made:
    ``(d - d_C) / (0.1 d_C)`` (the band d_C .. 1.1 d_C is 0 .. 1, inside d_C negative),
    ``(CPA - d_C) / (0.1 d_C)`` with the 3-D closest approach under constant velocities, and the time
    to that approach / 60 s; an obstacle that is not closing (r . w <= 0) is at its CPA now (CPA = d,
    time 0). Each entry is clipped to [-1, 1].

    Args:
        uav_pos, uav_vel: (B, N, 3) UAV positions [m] and velocities [m/s].
        obs_pos, obs_vel: (B, K, 3) obstacle positions [m] and velocities [m/s].
        d_c: the collision radius d_C [m].
    """
    r = line_of_sight(uav_pos, obs_pos)                              # (B, N, K, 3)
    w = relative_velocity(uav_vel, obs_vel)                          # of the UAV to the obstacle
    ww = np.sum(w * w, -1)
    t = np.maximum(np.sum(r * w, -1), 0.0) / np.maximum(ww, 1e-12)  # time to CPA [s], 0 when not closing
    cpa = np.linalg.norm(r - w * t[..., None], axis=-1)
    band = MARGIN_BAND * d_c
    return np.clip(np.stack([(np.linalg.norm(r, axis=-1) - d_c) / band, (cpa - d_c) / band, t / MARGIN_TIME_S]),
                   -1.0, 1.0)
