"""Ego-centric observations with named slices (ObsLayout) and ``observe``.

Vectors are expressed in each UAV's heading frame (forward, left, up): rotated by -psi about z.
Positions are divided by d_RG, velocities by the UAV speed; every entry is clipped to [-1, 1],
the declared Box, so an observation is always inside its space. Obstacles are the k nearest
*detected* ones (within d_RG of any UAV of the formation, Assumption 2), nearest first; other UAVs
are the nearest alive ones. Empty slots are zeros with their ``valid`` flag 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import EnvConfig
from .dynamics import velocity
from .formation import slot_positions
from .state import WorldState

#: Rows of the README observation table: (block, entries per item, description).
_BLOCKS = {
    "own": ("gamma / gamma_max, speed / v_ref, psi_rate / r_lim, gamma_rate / q_lim", 4),
    "goal": ("unit vector to the own goal (forward, left, up), distance / (10 d_RG)", 4),
    "slot": ("offset to the own formation slot (forward, left, up) / d_RG, is_leader", 4),
    "obstacle": ("relative position / d_RG (3), relative velocity / v_ref (3), distance / d_RG, valid", 8),
    "cone": ("phi_s_H / pi, beta_H / (pi/2), CPA / d_RG, S_H / d_RG, S_V / d_RG (0 where undefined)", 5),
    "other": ("relative position / d_RG (3), relative velocity / v_ref (3), distance / d_RG, valid", 8),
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


def _nearest(rel, valid, count):
    """Indices (B, N, count) of the ``count`` nearest valid items per UAV, their distances and flags."""
    dist = np.sqrt(np.einsum("...i,...i->...", rel, rel))
    key = np.where(valid, dist, np.inf)
    order = np.argsort(key, axis=-1, kind="stable")[..., :count]
    b, n = key.shape[:2]
    d = key[np.arange(b)[:, None, None], np.arange(n)[None, :, None], order]
    return order, d, np.isfinite(d)


def observe(state: WorldState, config: EnvConfig, layout: ObsLayout, cone=None) -> np.ndarray:
    """Observation of every UAV, (B, N, layout.size) float32 in [-1, 1].

    Args:
        state: the state the policy sees (the delayed snapshot with a command delay).
        config: the env config (scales, limits, d_RG).
        layout: the ObsLayout.
        cone: optional :class:`uav_formation_env.cones.ConeAnalysis` of ``state`` (required when
            ``layout.cone_features``).
    """
    d, sen = config.dynamics, config.sensor
    b, n = state.uav_psi.shape
    d_rg, v_ref = sen.d_rg, d.speed
    bi, ni = np.arange(b)[:, None, None], np.arange(n)[None, :, None]
    alive, pos = state.alive, state.uav_pos
    out = np.zeros((b, n, layout.size))
    out[..., layout["own"]] = np.stack([state.uav_gamma / d.gamma_max, state.uav_speed / v_ref,
                                        state.psi_rate / d.r_lim, state.gamma_rate / d.q_lim], -1)
    vel = velocity(state.uav_speed, state.uav_psi, state.uav_gamma)
    lead = np.argmax(alive, axis=1)
    rows = np.arange(b)
    slots = slot_positions(pos[rows, lead], state.uav_psi[rows, lead], state.slots - state.slots[rows, lead][:, None])
    # every vector to express in the heading frame, (B, N, M, 3), rotated at once; scaled after
    vecs = [(state.uav_goal - pos)[:, :, None], (slots - pos)[:, :, None]]
    m_obs = min(layout.k_obstacles, state.n_obstacles)
    m_oth = min(layout.n_others, n) if n > 1 else 0
    if m_obs:
        rel = state.obs_pos[:, None] - pos[:, :, None]                  # (B,N,K,3)
        detected = ((np.einsum("...i,...i->...", rel, rel) < d_rg * d_rg) & alive[:, :, None]).any(1, keepdims=True)
        o_idx, o_dist, o_ok = _nearest(rel, detected & state.obs_mask[:, None, :], m_obs)
        vecs += [rel[bi, ni, o_idx], (state.obs_vel[:, None] - vel[:, :, None])[bi, ni, o_idx]]
    if m_oth:
        rel_u = pos[:, None] - pos[:, :, None]                            # (B,N,N,3): j seen from i
        u_idx, u_dist, u_ok = _nearest(rel_u, alive[:, None, :] & ~np.eye(n, dtype=bool)[None], m_oth)
        vecs += [rel_u[bi, ni, u_idx], (vel[:, None] - vel[:, :, None])[bi, ni, u_idx]]
    v = np.concatenate(vecs, axis=2)
    c, s = np.cos(state.uav_psi)[..., None], np.sin(state.uav_psi)[..., None]
    body = np.stack([c * v[..., 0] + s * v[..., 1], c * v[..., 1] - s * v[..., 0], v[..., 2]], -1)
    goal = body[:, :, 0]
    dist_goal = np.sqrt(np.einsum("...i,...i->...", goal, goal))[..., None]
    out[..., layout["goal"]] = np.concatenate([goal / np.maximum(dist_goal, 1e-9), dist_goal / (10 * d_rg)], -1)
    out[..., layout["slot"]] = np.concatenate([body[:, :, 1] / d_rg, (np.arange(n) == lead[:, None])[..., None]], -1)
    j = 2
    for count, dist, ok, block in ((m_obs, o_dist if m_obs else None, o_ok if m_obs else None, "obstacle"),
                                   (m_oth, u_dist if m_oth else None, u_ok if m_oth else None, "other")):
        if not count:
            continue
        feats = np.concatenate([body[:, :, j:j + count] / d_rg, body[:, :, j + count:j + 2 * count] / v_ref,
                                np.where(ok, dist, 0.0)[..., None] / d_rg, ok[..., None]], -1)
        out[..., layout[block]][..., : count * 8] = np.where(ok[..., None], feats, 0.0).reshape(b, n, count * 8)
        j += 2 * count
    if layout.cone_features and m_obs:
        if cone is None:
            raise ValueError("observe: cone features need the ConeAnalysis of the state (cone=)")
        cf = np.stack([cone.phi_s[0] / np.pi, cone.beta[0] / (np.pi / 2), cone.d_p[0] * np.sin(cone.aphi[0]) / d_rg,
                       np.nan_to_num(cone.s_paper[0] / d_rg), np.nan_to_num(cone.s_paper[1] / d_rg)], -1)[bi, ni, o_idx]
        out[..., layout["cone"]][..., : m_obs * 5] = np.where(o_ok[..., None], cf, 0.0).reshape(b, n, m_obs * 5)
    out *= alive[..., None]
    return np.clip(out, -1.0, 1.0).astype(np.float32)
