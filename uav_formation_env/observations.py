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

import numpy as np

from .config import EnvConfig
from .dynamics import velocity
from .formation import slot_positions
from .geometry import clip, off_diagonal, stack
from .state import WorldState

#: Rows of the README observation table: (block, entries per item, description).
_BLOCKS = {
    "own": ("gamma / gamma_max, speed / v_ref, psi_rate / r_lim, gamma_rate / q_lim", 4),
    "goal": ("unit vector to the own goal (forward, left, up), distance / (10 d_RG)", 4),
    "slot": ("offset to the own formation slot (forward, left, up) / P, is_leader", 4),
    "obstacle": ("relative position / P (3), relative velocity / W (3), distance / P, valid", 8),
    "cone": ("phi_s_H / pi, beta_H / (pi/2), CPA / d_RG, S_H / d_RG, S_V / d_RG (0 where undefined)", 5),
    "other": ("relative position / P (3), relative velocity / W (3), distance / P, valid", 8),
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

    @classmethod
    def from_config(cls, config: EnvConfig) -> ObsLayout:
        o = config.obs
        return cls(o.k_obstacles, o.n_others, o.cone_features)

    @cached_property
    def blocks(self) -> tuple[tuple[str, int, int], ...]:
        """(name, count, width) in order."""
        out = [("own", 1, 4), ("goal", 1, 4), ("slot", 1, 4), ("obstacle", self.k_obstacles, 8)]
        if self.cone_features:
            out.append(("cone", self.k_obstacles, 5))
        out.append(("other", self.n_others, 8))
        return tuple(out)

    @cached_property
    def size(self) -> int:
        return sum(c * w for _, c, w in self.blocks)

    @cached_property
    def starts(self) -> dict[str, int]:
        """Start index of each block by name."""
        return {name: self[name].start for name, _, _ in self.blocks}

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


def _env_last(a, dtype=None):
    """C-contiguous copy of ``a`` with its axes reversed, e.g. (B, N, 3) -> (3, N, B)."""
    return np.ascontiguousarray(a.T, dtype=dtype)


def _relative(pos_t, vel_t, item_pos_t, item_vel_t):
    """(6, K, N, B) relative positions and velocities (x, y, z, vx, vy, vz) of K items seen from N
    UAVs, and the (K, N, B) distances; inputs env-last: (3, N, B) UAVs, (3, K, B) items.

    With the env axis last every operation runs over contiguous rows of B (a short trailing
    axis of K or N would make NumPy loop over tiny rows: several times slower at B = 1024).
    """
    comp = np.empty((6, item_pos_t.shape[1]) + pos_t.shape[1:], pos_t.dtype)
    np.subtract(item_pos_t[:, :, None], pos_t[:, None], out=comp[:3])
    np.subtract(item_vel_t[:, :, None], vel_t[:, None], out=comp[3:])
    return comp, np.sqrt(comp[0] * comp[0] + comp[1] * comp[1] + comp[2] * comp[2])


def _nearest(key, count):
    """Flat indices into ``key`` (K, N, B) of the ``count`` smallest keys per UAV, smallest
    first, (count, N, B): the order of a stable ``argsort`` over the item axis (ties by index).

    With few (UAV, env) rows (B = 1) that sort is one cheap call. With many, it sorts each short
    row of K at about 40 ns a row, so the order comes from pairwise ranks instead: with items
    leading, a few whole-array operations.
    """
    k, m = key.shape[0], key[0].size
    if m <= 64:
        order = key.reshape(k, m).argsort(axis=0, kind="stable")[:count]
        return (order * m + np.arange(m)).reshape((count,) + key.shape[1:])
    item = np.arange(k)
    before = (key[:, None] < key[None]) | ((key[:, None] == key[None]) & (item[:, None] < item)[:, :, None, None])
    rank = before.sum(0)  # (K, N, B): how many items come before item j
    flat = np.empty(key.size, np.intp)
    flat[(rank * m + np.arange(m).reshape(key.shape[1:])).ravel()] = np.arange(key.size)  # the m-th is ...
    return flat[:count * m].reshape((count,) + key.shape[1:])


def _item_features(comp, dist, key, groups, c, s, p_scale, v_scale):
    """Features of the nearest items of several groups, nearest first, in one pass.

    Args:
        comp, dist: (6, I, N, B) and (I, N, B) from :func:`_relative`, the I items being the
            groups one after the other.
        key: (I, N, B) distance where an item may be observed, inf where not.
        groups: ((start, stop, count), ...): each group's items and how many of them to report.
        c, s: (N, B) cos and sin of the headings; p_scale, v_scale: position and velocity scales.

    Returns:
        (feat, flat, ok): feat (C, 8, N, B) float32 with C the sum of the groups' counts, for each item the
        relative position / p_scale and velocity / v_scale in the heading frame, distance /
        p_scale and valid, zeros for empty slots; flat (C, N, B), the flat indices of the chosen
        items into a (I, N, B) array; ok (C, N, B), their validity.
    """
    _, _, n, b = comp.shape
    m = n * b
    flat = np.concatenate([_nearest(key[i0:i1], cnt) + i0 * m for i0, i1, cnt in groups])  # a few groups
    total = flat.shape[0]
    ok = key.reshape(-1).take(flat) < np.inf
    okf = ok.astype(comp.dtype)
    g = comp.reshape(6, -1).take(flat.ravel(), axis=1).reshape(6, total, n, b)
    cc, ss = c * okf, s * okf  # the rotation also zeroes the empty slots
    feat = np.empty((total, 8, n, b), comp.dtype)
    res = feat.transpose(1, 0, 2, 3)  # (8, C, N, B) view
    scale = np.array([p_scale, v_scale], comp.dtype)[:, None, None, None]
    x, y = g[0:6:3], g[1:6:3]  # (x, vx), (y, vy): rotate by -psi, then scale
    res[0:6:3] = (cc * x + ss * y) / scale
    res[1:6:3] = (cc * y - ss * x) / scale
    res[2:6:3] = g[2:6:3] * okf / scale
    res[6] = dist.reshape(-1).take(flat) * okf / p_scale
    res[7] = okf
    return feat, flat, ok


def observe(state: WorldState, config: EnvConfig, layout: ObsLayout, cone=None, mask=None) -> np.ndarray:
    """Observation of every UAV, (B, N, layout.size) float32 in [-1, 1].

    Args:
        state: the state the policy sees (the delayed snapshot with a command delay).
        config: the env config (scales, limits, d_RG).
        layout: the ObsLayout.
        cone: optional :class:`uav_formation_env.cones.ConeAnalysis` of ``state`` (required when
            ``layout.cone_features``).
        mask: (B, N) bool, the UAVs to observe and to count as present (default ``state.alive``;
            the env passes the UAVs that were in the episode at the start of the decision, so the
            last observation of a UAV that just left is a real one).

    Computed env-last, (entries, N, B), and transposed once at the end (see :func:`_relative`).
    """
    d, sen = config.dynamics, config.sensor
    b, n = state.uav_psi.shape
    d_rg, v_ref = sen.d_rg * config.obs.position_scale, d.speed * config.obs.velocity_scale
    f32 = np.float32  # observations are float32: compute them so (half the memory traffic)
    alive = state.alive if mask is None else mask
    alive_t = _env_last(alive)
    out = np.zeros((layout.size, n, b), f32)
    own = layout.starts["own"]
    out[own:own + 4] = (stack([state.uav_gamma, state.uav_speed, state.psi_rate, state.gamma_rate])
                        / np.array([d.gamma_max, d.speed, d.r_lim, d.q_lim])[:, None, None]).transpose(0, 2, 1)
    psi = _env_last(state.uav_psi)
    c, s = np.cos(psi).astype(f32), np.sin(psi).astype(f32)
    vel_t = velocity(state.uav_speed.T, state.uav_psi.T, state.uav_gamma.T, axis=0).astype(f32)  # (3, N, B)
    rows = np.arange(b)
    lead = alive.argmax(axis=1)
    slots = slot_positions(state.uav_pos[rows, lead], state.uav_psi[rows, lead],
                           state.slots - state.slots[rows, lead][:, None])
    # goal and slot offsets together, (3, 2, N, B), rotated into the heading frame
    vec = _env_last(stack([state.uav_goal - state.uav_pos, slots - state.uav_pos], axis=2), f32)
    x, y, z = c * vec[0] + s * vec[1], c * vec[1] - s * vec[0], vec[2]
    i = layout.starts["goal"]
    dist = np.sqrt(x[0] * x[0] + y[0] * y[0] + z[0] * z[0])
    inv = 1.0 / np.maximum(dist, 1e-9)
    out[i], out[i + 1], out[i + 2] = x[0] * inv, y[0] * inv, z[0] * inv
    out[i + 3] = dist / (10 * sen.d_rg)
    i = layout.starts["slot"]
    out[i], out[i + 1], out[i + 2] = x[1] / d_rg, y[1] / d_rg, z[1] / d_rg
    out[i + 3] = np.arange(n)[:, None] == lead
    pos_t = _env_last(state.uav_pos, f32)
    k = state.n_obstacles
    m_obs = min(layout.k_obstacles, k)
    m_oth = min(layout.n_others, n - 1)  # a UAV is never its own other
    if m_obs or m_oth:  # obstacles and the other UAVs as one list of items: one pass for both
        comp, dist = _relative(pos_t, vel_t, np.concatenate([_env_last(state.obs_pos, f32), pos_t], 1),
                               np.concatenate([_env_last(state.obs_vel, f32), vel_t], 1))
        detected = np.logical_or.reduce((dist[:k] < sen.d_rg) & alive_t, axis=1, keepdims=True)  # by any UAV
        valid = np.empty((k + n, n, b), bool)
        valid[:k] = detected & _env_last(state.obs_mask)[:, None]
        valid[k:] = alive_t[:, None] & off_diagonal(n)[:, :, None]
        groups = [g for g in ((0, k, m_obs), (k, k + n, m_oth)) if g[2]]  # (items, how many to report)
        feat, flat, ok = _item_features(comp, dist, np.where(valid, dist, np.inf), groups, c, s, d_rg, v_ref)
        if m_obs:
            i = layout.starts["obstacle"]
            out[i:i + m_obs * 8] = feat[:m_obs].reshape(m_obs * 8, n, b)
        if m_oth:
            i = layout.starts["other"]
            out[i:i + m_oth * 8] = feat[m_obs:].reshape(m_oth * 8, n, b)
        if m_obs and layout.cone_features:
            if cone is None:
                raise ValueError("observe: cone features need the ConeAnalysis of the state (cone=)")
            r0 = sen.d_rg
            cf = (cone.phi_s[0] / np.pi, cone.beta[0] / (np.pi / 2), cone.d_p[0] * np.sin(cone.aphi[0]) / r0,
                  np.nan_to_num(cone.s_paper[0] / r0), np.nan_to_num(cone.s_paper[1] / r0))
            i = layout.starts["cone"]
            res = out[i:i + m_obs * 5].reshape(m_obs, 5, n, b).transpose(1, 0, 2, 3)
            o_idx, o_ok = flat[:m_obs], ok[:m_obs]
            for j, f in enumerate(cf):
                res[j] = _env_last(f).reshape(-1).take(o_idx) * o_ok
    out *= alive_t.astype(f32)
    clip(out, -1.0, 1.0, out=out)  # to the Box
    return np.ascontiguousarray(out.T)
