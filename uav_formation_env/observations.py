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

    @property
    def blocks(self) -> list[tuple[str, int, int]]:
        """(name, count, width) in order."""
        out = [("own", 1, 4), ("goal", 1, 4), ("slot", 1, 4), ("obstacle", self.k_obstacles, 8)]
        if self.cone_features:
            out.append(("cone", self.k_obstacles, 5))
        out.append(("other", self.n_others, 8))
        return out

    @property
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
    first, (count, N, B).

    The order of a stable ``argsort`` over the item axis (ties by index), from pairwise ranks:
    with items leading this is a few whole-array operations, where a sort of each short row
    of K costs about 40 ns per row.
    """
    k, m = key.shape[0], key[0].size
    item = np.arange(k)
    before = (key[:, None] < key[None]) | ((key[:, None] == key[None]) & (item[:, None] < item)[:, :, None, None])
    rank = before.sum(0)  # (K, N, B): how many items come before item j
    flat = np.empty(key.size, np.intp)
    flat[(rank * m + np.arange(m).reshape(key.shape[1:])).ravel()] = np.arange(key.size)  # the m-th is ...
    return flat[:count * m].reshape((count,) + key.shape[1:])


def _nearest_features(comp, dist, valid, count, c, s, p_scale, v_scale, out):
    """Features of the ``count`` nearest valid items per UAV, nearest first, into ``out``.

    ``out`` (count * 8, N, B): for each item relative position / p_scale and velocity / v_scale
    in the heading frame, distance / p_scale, valid; zeros for empty slots. ``comp`` and
    ``dist`` come from :func:`_relative`, ``valid`` broadcasts to ``dist``; ``c``, ``s`` (N, B)
    are cos and sin of the headings. Returns the flat indices of the chosen items into a
    (K, N, B) array and their validity, both (count, N, B).
    """
    _, k, n, b = comp.shape
    flat = _nearest(np.where(valid, dist, np.inf), count).ravel()
    g = comp.reshape(6, -1).take(flat, axis=1).reshape(6, count, n, b)
    ok = (valid | np.zeros(dist.shape, bool)).reshape(-1).take(flat).reshape(count, n, b)  # valid, full shape
    okf = ok.astype(comp.dtype)
    cc, ss = c * okf, s * okf  # the rotation also zeroes the empty slots
    res = out.reshape(count, 8, n, b).transpose(1, 0, 2, 3)  # (8, count, N, B) view of out
    for j, scale in ((0, p_scale), (3, v_scale)):  # position, velocity: rotate by -psi, then scale
        x, y = g[j], g[j + 1]
        res[j] = (cc * x + ss * y) / scale
        res[j + 1] = (cc * y - ss * x) / scale
        res[j + 2] = g[j + 2] * okf / scale
    res[6] = dist.reshape(-1).take(flat).reshape(count, n, b) * okf / p_scale
    res[7] = okf
    return flat.reshape(count, n, b), ok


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
    out[own] = state.uav_gamma.T / d.gamma_max
    out[own + 1] = state.uav_speed.T / d.speed
    out[own + 2] = state.psi_rate.T / d.r_lim
    out[own + 3] = state.gamma_rate.T / d.q_lim
    psi = _env_last(state.uav_psi)
    c, s = np.cos(psi).astype(f32), np.sin(psi).astype(f32)
    vel_t = _env_last(velocity(state.uav_speed, state.uav_psi, state.uav_gamma), f32)
    rows = np.arange(b)
    lead = np.argmax(alive, axis=1)
    slots = slot_positions(state.uav_pos[rows, lead], state.uav_psi[rows, lead],
                           state.slots - state.slots[rows, lead][:, None])
    for block, vec in (("goal", _env_last(state.uav_goal - state.uav_pos, f32)),
                       ("slot", _env_last(slots - state.uav_pos, f32))):
        x, y, z = c * vec[0] + s * vec[1], c * vec[1] - s * vec[0], vec[2]
        i = layout.starts[block]
        if block == "goal":
            dist = np.sqrt(x * x + y * y + z * z)
            inv = 1.0 / np.maximum(dist, 1e-9)
            out[i], out[i + 1], out[i + 2] = x * inv, y * inv, z * inv
            out[i + 3] = dist / (10 * sen.d_rg)
        else:
            out[i], out[i + 1], out[i + 2] = x / d_rg, y / d_rg, z / d_rg
            out[i + 3] = np.arange(n)[:, None] == lead
    pos_t = _env_last(state.uav_pos, f32)
    m_obs = min(layout.k_obstacles, state.n_obstacles)
    if m_obs:
        comp, dist = _relative(pos_t, vel_t, _env_last(state.obs_pos, f32), _env_last(state.obs_vel, f32))
        detected = ((dist < sen.d_rg) & alive_t).any(1, keepdims=True)  # by any UAV of the env
        i = layout.starts["obstacle"]
        o_idx, o_ok = _nearest_features(comp, dist, detected & _env_last(state.obs_mask)[:, None], m_obs, c, s,
                                        d_rg, v_ref, out[i:i + m_obs * 8])
        if layout.cone_features:
            if cone is None:
                raise ValueError("observe: cone features need the ConeAnalysis of the state (cone=)")
            r0 = sen.d_rg
            cf = (cone.phi_s[0] / np.pi, cone.beta[0] / (np.pi / 2), cone.d_p[0] * np.sin(cone.aphi[0]) / r0,
                  np.nan_to_num(cone.s_paper[0] / r0), np.nan_to_num(cone.s_paper[1] / r0))
            i = layout.starts["cone"]
            res = out[i:i + m_obs * 5].reshape(m_obs, 5, n, b).transpose(1, 0, 2, 3)
            for j, f in enumerate(cf):
                res[j] = _env_last(f).reshape(-1).take(o_idx) * o_ok
    m_oth = min(layout.n_others, n) if n > 1 else 0
    if m_oth:
        comp, dist = _relative(pos_t, vel_t, pos_t, vel_t)
        i = layout.starts["other"]
        _nearest_features(comp, dist, alive_t[:, None] & ~np.eye(n, dtype=bool)[:, :, None], m_oth, c, s,
                          d_rg, v_ref, out[i:i + m_oth * 8])
    out *= alive_t.astype(f32)
    np.clip(out, -1.0, 1.0, out=out)
    return np.ascontiguousarray(out.T)
