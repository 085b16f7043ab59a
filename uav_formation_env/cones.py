"""Collision-cone analysis of a world state (spec.md 5.2 and 5.4-5.8), shared by the expert, the
encounter labels and the observation's cone features.

``relative_geometry`` is Eq. (8)-(9) for every (UAV, obstacle) pair; ``analyze_cones`` projects
onto the horizontal (XY) and vertical (XZ) planes, builds the cones on the guidance radius, merges
the blocked intervals of the obstacles being avoided (Eq. 10-18), turns the escape rotations into
steering changes (exact heading solver, first-order flight-path mapping) and evaluates the
margins S_paper (Eq. 26) and S_dec (spec 5.8). Everything is batched; the only loop is the
cone-merge passes of :func:`escape_union`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .dynamics import velocity
from .envelope import margin
from .geometry import (
    EPS,
    PLANE_H,
    PLANE_V,
    cone_half_angle,
    cross2,
    detection_angle,
    escape_union,
    heading_change,
    line_of_sight,
    norm,
    project_planes,
    relative_velocity,
)
from .state import WorldState

H, V = PLANE_H, PLANE_V


@dataclass(frozen=True)
class Geometry:
    """Relative geometry (5.2). r, w: (B,N,K,3); vel: (B,N,3); dist, wn, cphi, phi: (B,N,K)."""

    r: np.ndarray
    w: np.ndarray
    vel: np.ndarray
    dist: np.ndarray
    wn: np.ndarray
    cphi: np.ndarray
    phi: np.ndarray


@dataclass(frozen=True)
class ConeAnalysis:
    """Per-plane cone quantities. Leading axis P (H, V); side axis s (left/up, right/down).

    Attributes:
        phi_s, aphi, d_p, w_pn, beta: (P,B,N,K) signed / unsigned detection angle, in-plane
            distance and relative speed, cone half-angle on the guidance radius.
        closing, ontrack, use: (P,B,N,K) bool; ``use`` = avoided, closing and real.
        sigma: (P,s,B,N) escape rotations; n_int: (P,B,N) cones merged.
        delta: (P,s,B,N) steering change (delta psi, delta gamma) [rad]; reach: (P,s,B,N) bool.
        s_paper: (P,B,N,K) Eq. (26) with d_C, NaN where undefined; s_dec: (P,s,B,N) [m].
    """

    phi_s: np.ndarray
    aphi: np.ndarray
    d_p: np.ndarray
    w_pn: np.ndarray
    beta: np.ndarray
    closing: np.ndarray
    ontrack: np.ndarray
    use: np.ndarray
    sigma: np.ndarray
    n_int: np.ndarray
    delta: np.ndarray
    reach: np.ndarray
    s_paper: np.ndarray
    s_dec: np.ndarray


def take_along(a, idx, axis):
    """``take_along_axis`` that drops the taken axis."""
    return np.squeeze(np.take_along_axis(a, np.expand_dims(idx, axis), axis), axis)


def _most_demanding(delta, use):
    """Per side, the change of the obstacle that needs the largest one (5.6): (..., K) -> (...)."""
    if delta.shape[-1] == 0:
        return np.zeros(np.broadcast_shapes(delta.shape, use.shape)[:-1])
    k = np.argmax(np.where(use, np.abs(delta), -1.0), axis=-1)
    return np.where(use.any(-1), take_along(delta, k, -1), 0.0)


def joint_heading_change(r_h, vo_h, v_h, psi, block, d_g, push=1e-4):
    """Per side, the smallest heading change that keeps w outside every blocking cone at once.

    The expert's resolution of spec 9.2 (the most-demanding obstacle of 5.6 can need the opposite
    turn of another and the turns cancel): among all headings, the one nearest the current heading
    on each side (left: delta >= 0, right: delta <= 0) for which the relative velocity to every
    obstacle in ``block`` lies outside its cone on ``d_g`` (the union of all blocked sets, not only
    the component around 0). Such a heading is 0 or an edge of a blocked set, i.e. a heading whose
    w lies on a tangent of a cone: both roots of the exact solver (5.6) for both tangents of each
    obstacle, pushed ``push`` outwards, are the candidates (1 + 4 K of them, a fixed count).

    Args:
        r_h: (B,N,K,2) horizontal line of sight [m]; vo_h: (B,N,K,2) obstacle velocity [m/s].
        v_h: (B,N) UAV horizontal speed [m/s]; psi: (B,N) heading [rad].
        block: (B,N,K) bool, the obstacles whose cones must be cleared.
        d_g: guidance radius of the cones [m]; push: step past a cone edge [rad].

    Returns:
        (delta, found): (2,B,N) heading changes [rad] for the left and right side, and whether
        that side has a clear heading (delta is 0 where it has none).
    """
    b, n, k = block.shape
    dist = norm(r_h)
    beta = cone_half_angle(dist, d_g)                                    # (B,N,K)
    los = np.arctan2(r_h[..., 1], r_h[..., 0])
    tangent = los[None] + np.array([-1.0, 1.0])[:, None, None, None] * beta[None]   # (2,B,N,K)
    vo_t = np.broadcast_to(vo_h, (2,) + vo_h.shape)
    cands = [np.zeros((1, b, n))]
    for flip in (0.0, np.pi):  # the root nearest the heading and the other one
        d, _ = heading_change(np.cos(tangent), np.sin(tangent), vo_t, v_h[None, ..., None],
                              psi[None, ..., None] + flip)
        d = np.arctan2(np.sin(d + flip), np.cos(d + flip))                # relative to psi again
        cands.append(np.moveaxis(d, -1, 1).reshape(2 * k, b, n))
    cand = np.concatenate(cands)                                        # (C,B,N)
    cand = np.clip(cand + np.sign(cand) * push, -np.pi, np.pi)
    head = psi[None] + cand
    vel = v_h[None, ..., None, None] * np.stack([np.cos(head), np.sin(head)], -1)[..., None, :]
    w = vel - vo_h[None]                                                # (C,B,N,K,2)
    dot = np.sum(r_h[None] * w, axis=-1)
    ang = np.abs(np.arctan2(cross2(r_h[None], w), dot))
    blocked = (block[None] & (dot > 0.0) & (ang < beta[None])).any(-1)   # (C,B,N)
    left = np.where(~blocked & (cand >= 0.0), cand, np.inf).min(0)
    right = np.where(~blocked & (cand <= 0.0), cand, -np.inf).max(0)
    found = np.stack([np.isfinite(left), np.isfinite(right)])
    return np.where(found, np.stack([left, right]), 0.0), found


def relative_geometry(state: WorldState) -> Geometry:
    """Line of sight, relative velocity, distance and detection angle, Eq. (8)-(9) (5.2)."""
    vel = velocity(state.uav_speed, state.uav_psi, state.uav_gamma)
    r = line_of_sight(state.uav_pos, state.obs_pos)
    w = relative_velocity(vel, state.obs_vel)
    dist, wn = norm(r), norm(w)
    cphi, phi = detection_angle(r, w)
    return Geometry(r, w, vel, dist, wn, cphi, phi)


def analyze_cones(state: WorldState, geo: Geometry, avoiding, d_c, d_g, dynamics,
                  heading_solver="exact", vertical_plane="xz", block=None) -> ConeAnalysis:
    """Planes, cones, escape rotations, steering changes and margins (spec 5.4-5.8).

    Args:
        state: the world state the guidance sees; geo: its :func:`relative_geometry`.
        avoiding: (B,N,K) bool, the obstacles each UAV is avoiding (the cones that are merged).
        d_c: collision radius (margins); d_g: guidance radius (cones) [m].
        dynamics: DynamicsConfig (rate limits, gamma_max).
        heading_solver: "exact" (5.6) or "rotate_sigma" (paper-literal: delta psi = sigma).
        vertical_plane: "xz" or "relvel" (see :func:`geometry.plane_axes`).
        block: None (spec 5.6: the most demanding obstacle's heading change per side) or (B,N,K)
            bool, the obstacles whose cones the heading must clear at once (exact solver only,
            :func:`joint_heading_change`; a side without a clear heading keeps the 5.6 change).
    """
    psi, gam = state.uav_psi, state.uav_gamma
    b, n = psi.shape
    valid = state.obs_mask[:, None, :]
    # 5.4 projections: axis 0 is the plane
    vu = np.broadcast_to(geo.vel[:, :, None, :], geo.w.shape)
    r_p = project_planes(geo.r, geo.w, vertical_plane)                 # (P,B,N,K,2)
    w_p = project_planes(geo.w, geo.w, vertical_plane)
    vu_p = project_planes(vu, geo.w, vertical_plane)
    vo_p = vu_p - w_p
    d_p, w_pn = norm(r_p), norm(w_p)
    dot_p = np.sum(r_p * w_p, axis=-1)
    phi_s = np.arctan2(cross2(r_p, w_p), dot_p)
    aphi = np.abs(phi_s)
    closing = dot_p > 0.0
    cpa_p = d_p * np.sin(aphi)
    ontrack = closing & (cpa_p < d_c)
    entry = d_p * np.cos(aphi) - np.sqrt(np.maximum(d_c * d_c - cpa_p * cpa_p, 0.0))
    # 5.5 cones on the guidance radius and the union of the blocked intervals
    beta = cone_half_angle(d_p, d_g)
    use = avoiding & closing & valid
    s_l, s_r, n_int = escape_union(-beta - phi_s, beta - phi_s, use)
    sigma = np.stack([s_l, s_r], axis=1)                               # (P,s,B,N)
    # 5.6 steering change per plane and side
    if heading_solver == "exact":
        wx, wy = w_p[H, ..., 0], w_p[H, ..., 1]
        inv = 1.0 / np.maximum(w_pn[H], EPS)
        cs, sn = np.cos(sigma[H])[..., None], np.sin(sigma[H])[..., None]   # w_H rotated by sigma
        d_psi_k, reach_k = heading_change((cs * wx - sn * wy) * inv, (sn * wx + cs * wy) * inv,
                                          vo_p[H], (state.uav_speed * np.cos(gam))[..., None],
                                          psi[..., None])
        d_psi = _most_demanding(d_psi_k, use[H][None])
        reach_h = (reach_k | ~use[H][None]).all(-1)
    else:
        d_psi, reach_h = sigma[H].copy(), np.ones((2, b, n), bool)
    d_psi = np.where(sigma[H] == 0.0, 0.0, d_psi)
    if block is not None:
        if heading_solver != "exact":
            raise ValueError(f"analyze_cones: block needs heading_solver='exact', got {heading_solver!r}")
        # with one cone to clear, the 5.6 change is already the nearest tangent, and its side is the
        # side of w (the overtaking case turns the heading the other way, A12): keep it
        block = block & valid
        block &= (block.sum(-1) >= 2)[..., None]
        multi = block.any(-1)
        # solved only where there are cones to clear (cells are independent); elsewhere the current
        # heading is clear on both sides, which is what the solver gives there
        joint, found = np.zeros((2, b, n)), np.ones((2, b, n), bool)
        cell = np.nonzero(multi)
        if cell[0].size:
            joint[:, *cell], found[:, *cell] = (x[:, :, 0] for x in joint_heading_change(
                r_p[H][cell][:, None], vo_p[H][cell][:, None], (state.uav_speed * np.cos(gam))[cell][:, None],
                psi[cell][:, None], block[cell][:, None], d_g))
        d_psi = np.where(found & multi, joint, d_psi)
        reach_h = reach_h | (found & multi)
    g = np.sum(w_p[V] * vu_p[V], axis=-1) / np.maximum(w_pn[V] ** 2, EPS)   # d(theta_w)/d(gamma)
    safe_g = np.where(np.abs(g) > EPS, g, 1.0)
    d_gam_k = np.where(np.abs(g) > EPS, sigma[V][..., None] / safe_g, np.inf)
    d_gam_k = np.where(sigma[V][..., None] == 0.0, 0.0, d_gam_k)
    d_gam = _most_demanding(d_gam_k, use[V][None])
    reach_v = np.abs(gam[None] + d_gam) <= dynamics.gamma_max + 1e-12
    delta = np.stack([d_psi, d_gam])
    reach = np.stack([reach_h, reach_v])
    # 5.8 margins: S_paper (Eq. 26, with d_C) and S_dec (the actual steering change)
    rate = np.array([dynamics.r_lim, dynamics.q_lim])
    s_paper = np.where(valid & closing, margin(d_p, aphi, w_pn, rate[:, None, None, None], d_c), np.nan)
    on = (use & ontrack)[:, None]
    finite_delta = np.where(np.isfinite(delta), np.abs(delta), 0.0)
    term = entry[:, None] - w_pn[:, None] * finite_delta[..., None] / rate[:, None, None, None, None]
    s_dec = np.where(reach, np.where(on, term, np.inf).min(-1, initial=np.inf), -np.inf)
    return ConeAnalysis(phi_s, aphi, d_p, w_pn, beta, closing, ontrack, use, sigma, n_int, delta,
                        reach, s_paper, s_dec)
