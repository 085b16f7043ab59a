"""The compiled equations of the collision-cone analysis (spec 5.4-5.8), written once.

Scalar numba functions, ufuncs and gufuncs: the pairs' line of sight and relative velocity (Eq. 1, 8), the
detection angle's cosine (Eq. 8), the cone half-angle (Eq. 29), the signed detection angle (Eq. 8 in a
plane), the entry distance and margin (Eq. 26), the exact heading solver (5.6), the cone merge (Eq. 12-18) and
the joint heading (spec 9.2); and :func:`cone_analysis`, the one-pass kernel of
:func:`~uav_formation_env.cones.analyze_cones` over envs and UAVs that calls them. The array API that
other code calls (``geometry.line_of_sight``, ``geometry.relative_velocity``, ``geometry.detection_angle``,
``geometry.cone_half_angle``, ``geometry.signed_angle``, ``geometry.heading_change``,
``geometry.escape_union``, ``envelope.margin``, ``cones.joint_heading_change``) is these functions or a
thin wrapper around their compiled loops. Every compiled function that another one calls lives in
this file: numba's on-disk cache only notices edits to the file that defines a function.

Each function keeps the operation order of the NumPy code it replaced, so the results are the same
bits (the libm NumPy and numba call is the same).
"""

from __future__ import annotations

from typing import NamedTuple

import numba
import numpy as np

#: Small positive floor of norms and divisors (also ``geometry.EPS``).
EPS = 1e-9


@numba.guvectorize(["void(float64[:, :], float64[:, :], float64[:, :, :])"], "(n,c),(k,c)->(n,k,c)", cache=True)
def line_of_sight(uav_pos, obs_pos, out):
    """Line of sight ``r = r_o - r_u`` of every (UAV, obstacle) pair (Def. 2.1, Eq. 1), a gufunc:
    (..., N, C), (..., K, C) -> (..., N, K, C) [m] (see :func:`~uav_formation_env.geometry.line_of_sight`)."""
    for i in range(uav_pos.shape[0]):
        for k in range(obs_pos.shape[0]):
            for c in range(uav_pos.shape[1]):
                out[i, k, c] = obs_pos[k, c] - uav_pos[i, c]


@numba.guvectorize(["void(float64[:, :], float64[:, :], float64[:, :, :])"], "(n,c),(k,c)->(n,k,c)", cache=True)
def relative_velocity(uav_vel, obs_vel, out):
    """Relative velocity ``w = v_u - v_o`` of every (UAV, obstacle) pair, a gufunc: (..., N, C), (..., K, C) ->
    (..., N, K, C) [m/s] (see :func:`~uav_formation_env.geometry.relative_velocity`)."""
    for i in range(uav_vel.shape[0]):
        for k in range(obs_vel.shape[0]):
            for c in range(uav_vel.shape[1]):
                out[i, k, c] = uav_vel[i, c] - obs_vel[k, c]


@numba.vectorize(["float64(float64, float64, float64, float64, float64, float64, float64, float64)"], cache=True)
def cos_detection(rx, ry, rz, wx, wy, wz, r_norm, w_norm):
    """cos(phi) of Eq. (8), ``r.w / (|r||w|)`` clipped to [-1, 1], 0 when |r| or |w| <= EPS (spec A4), a ufunc
    (see :func:`~uav_formation_env.geometry.detection_angle`; 2-D vectors with rz = wz = 0).

    r.w is added in order from 0.0, as NumPy's ``np.sum(r * w, axis=-1)`` adds a short axis (bit for bit);
    the norms come from the caller (einsum's summation order is its own).
    """
    if r_norm > EPS and w_norm > EPS:
        c = (((0.0 + rx * wx) + ry * wy) + rz * wz) / (r_norm * w_norm)
        return -1.0 if c < -1.0 else (1.0 if c > 1.0 else c)  # np.clip's values, NaN kept
    return 0.0


@numba.njit(cache=True)
def norm3(x, y, z):
    """|(x, y, z)| as NumPy's ``sqrt(einsum("...i,...i->...", v, v))`` adds it on this build (its pairwise SIMD loop:
    (x^2 + z^2) + y^2, checked against ``geometry.norm`` on millions of vectors and on the recorded streams) [m].
    Other builds may add in another order: tests compare the two within 1e-12 relative, not bit for bit."""
    return np.sqrt((x * x + z * z) + y * y)


class GeometryInputs(NamedTuple):
    """What :func:`geometry_cells` reads: uav_pos, vel (B,N,3) UAV positions [m] and velocities [m/s]; obs_pos,
    obs_vel (B,K,3) [m], [m/s]; obs_mask (B,K) bool, alive (B,N) bool (read by a lean pass)."""

    uav_pos: np.ndarray
    vel: np.ndarray
    obs_pos: np.ndarray
    obs_vel: np.ndarray
    obs_mask: np.ndarray
    alive: np.ndarray


class GeometryOutputs(NamedTuple):
    """What :func:`geometry_cells` writes, (B,N,K) cells: r, w (B,N,K,3) line of sight [m] and relative velocity
    [m/s]; dist, wn: their norms; cphi, phi: Eq. (8)'s cos(phi) and phi [rad]; threat: bool, |w| > EPS and
    Eq. (19)-(20) (closing, CPA below d_c); opening: bool, Def. 3.3's cos(phi) < 0 (threat and opening are
    written only if they have B rows: pass empty (0, N, K) arrays for none).

    A lean pass writes ``phi`` only on the valid cells (a real obstacle slot and an alive UAV: the cells the expert's
    detection reads the threat test on) with |w| > EPS and cos(phi) >= 0 (where the test reads phi), NaN elsewhere,
    and ``threat`` on the valid cells, False elsewhere; the UAVs not alive it skips (every float NaN, every test
    False); every other output on every cell."""

    r: np.ndarray
    w: np.ndarray
    dist: np.ndarray
    wn: np.ndarray
    cphi: np.ndarray
    phi: np.ndarray
    threat: np.ndarray
    opening: np.ndarray


def geometry_cells(inp: GeometryInputs, d_c: float, lean: bool, out: GeometryOutputs) -> None:
    """The relative geometry of every (env, UAV, obstacle) cell into ``out`` in one pass (spec 5.2: Eq. 1, 8, 9,
    the threat test of Eq. 19-20 and Def. 3.3's opening test), the operations of ``geometry.line_of_sight``,
    ``relative_velocity``, ``norm``, ``detection_angle``, ``is_threat`` and ``is_opening`` in their order.

    Args:
        inp: see :class:`GeometryInputs`; d_c: collision radius of the threat test [m]; lean: skip the arccos and
            the threat test where they are not read (see :class:`GeometryOutputs`); out: see :class:`GeometryOutputs`.
    """
    _geometry_cells(tuple(inp), float(d_c), bool(lean), tuple(out))


@numba.njit(cache=True)
def _geometry_cells(inp_t, d_c, lean, out_t):
    inp, out = GeometryInputs(*inp_t), GeometryOutputs(*out_t)
    uav_pos, vel, obs_pos, obs_vel = inp.uav_pos, inp.vel, inp.obs_pos, inp.obs_vel
    n_env, n, k_n = out.dist.shape
    tests = out.threat.shape[0] > 0
    for b in range(n_env):
        for i in range(n):
            if lean and not inp.alive[b, i]:   # a UAV nobody reads
                for k in range(k_n):
                    for x in range(3):
                        out.r[b, i, k, x] = out.w[b, i, k, x] = np.nan
                    out.dist[b, i, k] = out.wn[b, i, k] = out.cphi[b, i, k] = out.phi[b, i, k] = np.nan
                    if tests:
                        out.threat[b, i, k] = out.opening[b, i, k] = False
                continue
            for k in range(k_n):
                rx, ry, rz = obs_pos[b, k, 0] - uav_pos[b, i, 0], obs_pos[b, k, 1] - uav_pos[b, i, 1], \
                    obs_pos[b, k, 2] - uav_pos[b, i, 2]
                wx, wy, wz = vel[b, i, 0] - obs_vel[b, k, 0], vel[b, i, 1] - obs_vel[b, k, 1], \
                    vel[b, i, 2] - obs_vel[b, k, 2]
                dist, wn = norm3(rx, ry, rz), norm3(wx, wy, wz)
                cphi = cos_detection(rx, ry, rz, wx, wy, wz, dist, wn)
                # a lean pass: phi where the threat test reads it (a valid cell, |w| > EPS, closing)
                read = not lean or (inp.obs_mask[b, k] and inp.alive[b, i] and wn > EPS and cphi >= 0.0)
                phi = np.arccos(cphi) if read else np.nan
                out.r[b, i, k, 0], out.r[b, i, k, 1], out.r[b, i, k, 2] = rx, ry, rz
                out.w[b, i, k, 0], out.w[b, i, k, 1], out.w[b, i, k, 2] = wx, wy, wz
                out.dist[b, i, k], out.wn[b, i, k], out.cphi[b, i, k], out.phi[b, i, k] = dist, wn, cphi, phi
                if tests:   # is_threat's CPA |r| sin(phi) only where the other tests pass (same booleans)
                    out.threat[b, i, k] = read and wn > EPS and cphi >= 0.0 and dist * np.sin(phi) < d_c
                    out.opening[b, i, k] = cphi < 0.0


@numba.vectorize(["float64(float64, float64)"], cache=True)
def cone_half_angle(distance, radius):
    """Collision-cone half-angle beta+ of Eq. (29) (beta- = -beta+, Eq. 32) [rad], a ufunc.

    ``beta = arcsin(radius / D)``, clamped to pi/2 inside the circle (D <= radius).
    """
    return np.arcsin(np.minimum(np.maximum(radius / np.maximum(distance, EPS), 0.0), 1.0))


@numba.vectorize(["float64(float64, float64, float64, float64)"], cache=True)
def signed_angle_xy(px, py, qx, qy):
    """Signed angle from p = (px, py) to q = (qx, qy), ``atan2(cross(p, q), dot(p, q))`` in (-pi, pi], a ufunc
    (see :func:`~uav_formation_env.geometry.signed_angle`)."""
    return np.arctan2(px * qy - py * qx, px * qx + py * qy)


@numba.vectorize(["float64(float64, float64, float64)"], cache=True)
def entry_distance(distance, phi, d_c):
    """Distance along w to the collision circle, ``D cos(phi) - sqrt(d_C^2 - D^2 sin^2 phi)`` [m]
    (the first terms of Eq. 26), a ufunc."""
    s = distance * np.sin(phi)
    return distance * np.cos(phi) - np.sqrt(np.maximum(d_c * d_c - s * s, 0.0))


@numba.vectorize(["float64(float64, float64, float64, float64, float64)"], cache=True)
def margin(distance, phi, w, rate, d_c):
    """Collision-avoidance margin S, Eq. (26) (= Eq. 33 horizontal, Eq. 34 vertical) [m], a ufunc.

    ``S = D cos(phi) - sqrt(d_C^2 - D^2 sin^2 phi) - |w| (asin(d_C/D) - phi) / rate``.
    Defined on a collision course outside the circle (``D sin(phi) < d_C < D``, phi < pi/2);
    NaN elsewhere.
    """
    if distance > d_c and distance * np.sin(phi) < d_c and phi < np.pi / 2:
        return entry_distance(distance, phi, d_c) - w * (cone_half_angle(distance, d_c) - phi) / rate
    return np.nan


@numba.njit(cache=True)
def heading_change_xy(ex, ey, vx, vy, v_h, psi):
    """Exact heading change for a desired direction e = (ex, ey) of w (spec 5.6, A12-A13), one UAV.

    See :func:`~uav_formation_env.geometry.heading_change`; (vx, vy) is the horizontal obstacle
    velocity [m/s]. Returns (d_psi [rad], reachable).
    """
    return _heading_change_cs(ex, ey, vx, vy, v_h, np.cos(psi), np.sin(psi))


@numba.njit(cache=True)
def _heading_change_cs(ex, ey, vx, vy, v_h, cp, sp):
    """:func:`heading_change_xy` given (cp, sp) = (cos psi, sin psi): callers that solve many directions for one
    heading compute them once."""
    b = vx * ex + vy * ey
    vo2 = vx * vx + vy * vy
    disc = b * b - (vo2 - v_h * v_h)
    sq = np.sqrt(np.maximum(disc, 0.0))
    lam1, lam2 = -b + sq, -b - sq  # lam1 >= lam2: a valid lam2 implies a valid lam1
    reachable = disc >= 0.0 and lam1 > EPS
    # Both candidates have speed v_h, so the one nearer the heading has the larger dot product.
    along = cp * ex + sp * ey
    lam = lam2 if (disc >= 0.0 and lam2 > EPS) and lam2 * along > lam1 * along else lam1
    ux, uy = vx + lam * ex, vy + lam * ey
    if not reachable:  # the boundary of the reachable cone of w, asin(v_h / |v_o|) off the backward direction
        vo_n = np.sqrt(vo2)
        ang_back = np.arctan2(-vy, -vx)
        half = cone_half_angle(vo_n, v_h)
        eb = ang_back + (half if ex * np.sin(ang_back) - ey * np.cos(ang_back) <= 0.0 else -half)
        ebx, eby = np.cos(eb), np.sin(eb)
        lam_b = -(vx * ebx + vy * eby)
        if vo_n > v_h + EPS:
            ux, uy = vx + lam_b * ebx, vy + lam_b * eby
        else:
            ux, uy = vx, vy
    return np.arctan2(cp * uy - sp * ux, cp * ux + sp * uy), reachable


@numba.njit(cache=True)
def heading_changes(e, obs_vel_h, v_h, psi, d_psi, reachable):
    """:func:`heading_change_xy` of M rows: e, obs_vel_h (M, 2); v_h, psi (M,); into d_psi, reachable (M,)."""
    for j in range(psi.size):
        d_psi[j], reachable[j] = heading_change_xy(e[j, 0], e[j, 1], obs_vel_h[j, 0], obs_vel_h[j, 1], v_h[j],
                                                   psi[j])


@numba.njit(cache=True)
def escape_cell(lo, hi, use):
    """Escape rotations from the union of blocked intervals (Eq. 12-18, spec 5.5, A7-A8), one UAV.

    lo, hi: (K,) interval bounds [rad]; use: (K,) bool. Returns (sigma_L, sigma_R, n_used); see
    :func:`~uav_formation_env.geometry.escape_union`. Each pass can add one more chained cone (K at most).
    """
    s_l = s_r = 0.0
    for _ in range(lo.size):
        new_l, new_r = -np.inf, np.inf
        for k in range(lo.size):
            if use[k]:
                if lo[k] < s_l and s_l < hi[k] and hi[k] > new_l:
                    new_l = hi[k]
                if lo[k] < s_r and s_r < hi[k] and lo[k] < new_r:
                    new_r = lo[k]
        grown = new_l > s_l or new_r < s_r
        s_l, s_r = np.maximum(s_l, new_l), np.minimum(s_r, new_r)
        if not grown:
            break
    n_used = 0
    for k in range(lo.size):
        if use[k] and lo[k] < s_l and hi[k] > s_r and s_l > s_r:
            n_used += 1
    return s_l, s_r, n_used


@numba.njit(cache=True)
def escape_cells(lo, hi, use, out):
    """:func:`escape_cell` of M rows: lo, hi, use (M, K); out: (sigma_L (M,), sigma_R (M,), n_used (M,) int)."""
    for j in range(lo.shape[0]):
        out[0][j], out[1][j], out[2][j] = escape_cell(lo[j], hi[j], use[j])


@numba.njit(cache=True)
def _clear(head, r_h, vo_h, beta, v_h, block):
    """Whether heading ``head`` puts w outside the cone (half-angle beta, (K,)) of every obstacle in ``block``."""
    vx, vy = v_h * np.cos(head), v_h * np.sin(head)
    for k in range(block.size):
        if block[k]:
            wx, wy = vx - vo_h[k, 0], vy - vo_h[k, 1]
            if (r_h[k, 0] * wx + r_h[k, 1] * wy > 0.0
                    and np.abs(signed_angle_xy(r_h[k, 0], r_h[k, 1], wx, wy)) < beta[k]):
                return False
    return True


@numba.njit(cache=True)
def joint_cell(r_h, vo_h, beta, v_h, psi, block, push):
    """The joint heading change of one UAV (spec 9.2), see :func:`~uav_formation_env.cones.joint_heading_change`.

    r_h, vo_h: (K, 2) [m], [m/s]; beta: (K,) cone half-angles on d_g [rad]; v_h [m/s]; psi [rad];
    block: (K,) bool; push [rad]. Returns (delta_L, delta_R, found_L, found_R).

    Each side's answer is the smallest clear candidate (no candidate is -0.0: ``d + 0.0`` and the push make
    every zero +0.0), so the order of the candidates does not matter: they are taken per obstacle, each
    obstacle's direction and tangents computed once.
    """
    if _clear(psi + 0.0, r_h, vo_h, beta, v_h, block):  # the current heading (psi + 0: NumPy's -0.0 -> 0.0)
        return 0.0, 0.0, True, True                       # no candidate beats 0 on either side
    left, right = np.inf, -np.inf
    flips = (0.0, np.pi)  # the root nearest the heading and the other one
    cps, sps = (np.cos(psi + flips[0]), np.cos(psi + flips[1])), (np.sin(psi + flips[0]), np.sin(psi + flips[1]))
    for k in range(block.size):
        if not block[k]:   # only the edges of the blocked set (a masked slot's junk cone is not one)
            continue
        ang = np.arctan2(r_h[k, 1], r_h[k, 0])
        for side in (-1.0, 1.0):
            tangent = ang + side * beta[k]
            ex, ey = np.cos(tangent), np.sin(tangent)
            for f in range(2):
                d, _ = _heading_change_cs(ex, ey, vo_h[k, 0], vo_h[k, 1], v_h, cps[f], sps[f])
                d = np.arctan2(np.sin(d + flips[f]), np.cos(d + flips[f]))            # relative to psi again
                cand = np.minimum(np.maximum(d + np.sign(d) * push, -np.pi), np.pi)
                if (cand < left and cand >= 0.0 or cand > right and cand <= 0.0) and _clear(
                        psi + cand, r_h, vo_h, beta, v_h, block):
                    if cand >= 0.0:
                        left = np.minimum(left, cand)
                    if cand <= 0.0:
                        right = np.maximum(right, cand)
    found_l, found_r = np.isfinite(left), np.isfinite(right)
    return left if found_l else 0.0, right if found_r else 0.0, found_l, found_r


@numba.njit(cache=True)
def joint_cells(r_h, vo_h, beta, v_h, psi, block, push, out):
    """:func:`joint_cell` of M rows: r_h, vo_h (M, K, 2); beta, block (M, K); v_h, psi (M,);
    out: (delta (2, M), found (2, M) bool)."""
    delta, found = out
    for j in range(psi.size):
        delta[0, j], delta[1, j], found[0, j], found[1, j] = joint_cell(r_h[j], vo_h[j], beta[j], v_h[j], psi[j],
                                                                        block[j], push)


class ConeInputs(NamedTuple):
    """What the cone analysis reads. Plane axis P (H, V) first.

    Attributes:
        r, w, vu: (B,N,K,C) line of sight [m], relative and UAV velocity [m/s], or their in-plane coordinates.
        axes: (P,2) int, the components of r, w, vu that are each plane's (a, b) coordinates: (0, 1) for the
            heading plane (XY), (0, 2) for the XZ plane of 3-D vectors, (2, 3) for packed coordinates.
        psi, gamma, speed: (B,N) heading, flight-path angle [rad], speed [m/s].
        obs_mask: (B,K) bool; avoiding: (B,N,K) bool, the cones that are merged;
        block: (B,N,K) bool, the cones the joint heading must clear (read with ``ConeParams.joint``);
        uavs: (B,N) bool, the UAVs a lean analysis analyses (read without ``ConeParams.full``; see
        :class:`ConeOutputs`).
    """

    r: np.ndarray
    w: np.ndarray
    vu: np.ndarray
    axes: np.ndarray
    psi: np.ndarray
    gamma: np.ndarray
    speed: np.ndarray
    obs_mask: np.ndarray
    avoiding: np.ndarray
    block: np.ndarray
    uavs: np.ndarray


class ConeParams(NamedTuple):
    """Constants of the cone analysis: radii d_c (margins), d_g (cones) [m]; rate limits r_lim, q_lim
    [rad/s]; gamma_max [rad]; exact: the exact heading solver (else sigma); joint: clear ``block`` at once;
    push: joint heading's step past a cone edge [rad]; full: write every cell of every output, else (lean) only
    the cells :class:`~baselines.expert.CollisionConeExpert` reads (see :class:`ConeOutputs`); heading_cones:
    lean, and the heading plane's cone half-angle on every real cell too (with margins, what the observation's cone
    features read); margins: lean, and S_paper with the angles it reads on every real cell (the heading plane's
    angle too)."""

    d_c: float
    d_g: float
    r_lim: float
    q_lim: float
    gamma_max: float
    exact: bool
    joint: bool
    push: float
    full: bool
    heading_cones: bool
    margins: bool


class ConeOutputs(NamedTuple):
    """Per-plane cone quantities, what the cone analysis writes (``cones.ConeAnalysis`` is this class).
    Leading axis P (H, V); side axis s (left/up, right/down).

    Attributes:
        phi_s, aphi, d_p, w_pn, beta: (P,B,N,K) signed / unsigned detection angle, in-plane
            distance and relative speed, cone half-angle on the guidance radius.
        closing, ontrack, use: (P,B,N,K) bool; ``use`` = avoided, closing and real.
        sigma: (P,s,B,N) escape rotations; n_int: (P,B,N) int, cones merged.
        delta: (P,s,B,N) steering change (delta psi, delta gamma) [rad]; reach: (P,s,B,N) bool.
        s_paper: (P,B,N,K) Eq. (26) with d_C [m], NaN where undefined; s_dec: (P,s,B,N) [m].

    A lean analysis (``ConeParams.full`` False) writes the same values on the cells the expert reads and skips the
    others' transcendentals: ``phi_s`` / ``aphi`` only where used, and with ``ConeParams.margins`` on real slots
    too, in the vertical plane only where closing (NaN elsewhere); ``s_paper`` only with ``margins``; ``beta`` only
    where used or on the real slots of a UAV of a joint heading (horizontal plane; NaN elsewhere); ``ontrack``
    only where used (False elsewhere); and of the UAVs of ``ConeInputs.uavs`` only: any other UAV is written as a
    UAV with no obstacle slot at all (angles, distances, cones and S_paper NaN, flags False, sigma and delta 0,
    n_int 0, reach and S_dec of a straight flight: +inf where reachable, else -inf); every other output in full.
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


def cone_analysis(inp: ConeInputs, params: ConeParams, out: ConeOutputs) -> None:
    """Spec 5.4-5.8 for every env and UAV into ``out``: detection angles and cones per plane, the
    escape rotations (:func:`escape_cell`), the steering changes (:func:`heading_change_xy` for the
    most demanding obstacle, or :func:`joint_cell`; delta gamma = sigma / (d theta_w / d gamma)) and
    the margins S_paper (:func:`margin`, Eq. 26) and S_dec (spec 5.8)."""
    # NamedTuples cost numba a Python-side typing of every field: plain tuples in, names again inside
    _cone_analysis(tuple(inp), tuple(params), tuple(out))


@numba.njit(cache=True)
def _most_demanding(best_k, best, d):
    """One step of 5.6's argmax of |d| over the used obstacles (first maximum; NaN wins, as np.argmax)."""
    v = np.abs(d)
    if best_k < 0 or (not np.isnan(best) and (np.isnan(v) or v > best)):
        return True, v
    return False, best


@numba.njit(cache=True)
def _climb_reachable(gam, d_gam, gamma_max):
    """Whether the flight-path change ``d_gam`` keeps the angle within the limit (5.6's reach of the vertical plane)."""
    return np.abs(gam + d_gam) <= gamma_max + 1e-12


@numba.njit(cache=True)
def _no_cones(out, b, i, gam, gamma_max):
    """UAV i of env b in a lean analysis that skips it: the outputs of a UAV with no obstacle slot (nothing used,
    closing or on track; no escape rotation, no steering change, S_dec +inf where the flight is reachable)."""
    for q in range(2):
        for k in range(out.d_p.shape[3]):
            out.phi_s[q, b, i, k] = out.aphi[q, b, i, k] = out.d_p[q, b, i, k] = np.nan
            out.w_pn[q, b, i, k] = out.beta[q, b, i, k] = out.s_paper[q, b, i, k] = np.nan
            out.closing[q, b, i, k] = out.ontrack[q, b, i, k] = out.use[q, b, i, k] = False
        out.n_int[q, b, i] = 0
        for s in range(2):
            out.sigma[q, s, b, i] = out.delta[q, s, b, i] = 0.0
    out.reach[0, 0, b, i] = out.reach[0, 1, b, i] = True
    out.reach[1, 0, b, i] = out.reach[1, 1, b, i] = _climb_reachable(gam, 0.0, gamma_max)
    for q in range(2):
        for s in range(2):
            out.s_dec[q, s, b, i] = np.inf if out.reach[q, s, b, i] else -np.inf


@numba.njit(cache=True)
def _cone_analysis(inp_t, params_t, out_t):
    inp, p, out = ConeInputs(*inp_t), ConeParams(*params_t), ConeOutputs(*out_t)
    r_3, w_3, vu_3, axes, obs_mask, avoiding = inp.r, inp.w, inp.vu, inp.axes, inp.obs_mask, inp.avoiding
    phi_s, aphi, d_p, w_pn, beta = out.phi_s, out.aphi, out.d_p, out.w_pn, out.beta
    closing, ontrack, use, sigma, delta, reach = out.closing, out.ontrack, out.use, out.sigma, out.delta, out.reach
    n_env, n, k_n = inp.psi.shape[0], inp.psi.shape[1], obs_mask.shape[1]
    rates = (p.r_lim, p.q_lim)
    va, vb = axes[1, 0], axes[1, 1]
    lo, hi = np.empty(k_n), np.empty(k_n)
    vo_h, block = np.empty((k_n, 2)), np.empty(k_n, np.bool_)
    for b in range(n_env):
        for i in range(n):
            psi, gam = inp.psi[b, i], inp.gamma[b, i]
            if not p.full and not inp.uavs[b, i]:
                _no_cones(out, b, i, gam, p.gamma_max)
                continue
            count = 0  # the cones the joint heading clears (it solves with two or more)
            if p.joint:
                for k in range(k_n):
                    block[k] = inp.block[b, i, k] and obs_mask[b, k]
                    if block[k]:
                        count += 1
            any_h = False  # some cone is avoided in the heading plane
            for q in range(2):  # 5.4 planes; 5.5 cones on d_g and the union of their blocked intervals
                ca, cb = axes[q, 0], axes[q, 1]
                for k in range(k_n):
                    rx, ry, wx, wy = r_3[b, i, k, ca], r_3[b, i, k, cb], w_3[b, i, k, ca], w_3[b, i, k, cb]
                    d = np.sqrt(rx * rx + ry * ry)
                    close = rx * wx + ry * wy > 0.0
                    u = avoiding[b, i, k] and close and obs_mask[b, k]
                    # lean: phi_s where a cone is used, and with margins on real slots in the heading plane and
                    # where S_paper reads it
                    ph = signed_angle_xy(rx, ry, wx, wy) if p.full or u or (
                        p.margins and obs_mask[b, k] and (q == 0 or close)) else np.nan
                    a = np.abs(ph)
                    d_p[q, b, i, k], w_pn[q, b, i, k], phi_s[q, b, i, k], aphi[q, b, i, k] = d, np.sqrt(
                        wx * wx + wy * wy), ph, a
                    closing[q, b, i, k], use[q, b, i, k] = close, u
                    ontrack[q, b, i, k] = (p.full or u) and close and d * np.sin(a) < p.d_c
                    # lean: the cones merged, and every cone of a joint heading's UAV (its tangents are candidates)
                    bt = cone_half_angle(d, p.d_g) if p.full or u or (
                        q == 0 and obs_mask[b, k] and (count >= 2 or p.heading_cones)) else np.nan
                    beta[q, b, i, k] = bt
                    lo[k], hi[k] = -bt - ph, bt - ph
                    any_h |= u and q == 0
                sigma[q, 0, b, i], sigma[q, 1, b, i], out.n_int[q, b, i] = escape_cell(lo, hi, use[q, b, i])
            v_h = inp.speed[b, i] * np.cos(gam) if any_h or count >= 2 else 0.0  # read by the heading solvers only
            cp, sp = (np.cos(psi), np.sin(psi)) if p.exact and any_h else (0.0, 0.0)
            for s in range(2):  # 5.6 steering change per side: heading (exact solver or sigma) and flight path
                sig_h, sig_v = sigma[0, s, b, i], sigma[1, s, b, i]
                d_psi, reach_h = sig_h, True
                if p.exact and any_h:
                    cs, sn = np.cos(sig_h), np.sin(sig_h)  # w_H rotated by sigma
                    best_k, best, d_psi = -1, -1.0, 0.0
                    for k in range(k_n):
                        if use[0, b, i, k]:
                            wx, wy = w_3[b, i, k, 0], w_3[b, i, k, 1]
                            inv = 1.0 / np.maximum(w_pn[0, b, i, k], EPS)
                            d, ok = _heading_change_cs((cs * wx - sn * wy) * inv, (sn * wx + cs * wy) * inv,
                                                       vu_3[b, i, k, 0] - wx, vu_3[b, i, k, 1] - wy, v_h,
                                                       cp, sp)
                            reach_h &= ok
                            take, best = _most_demanding(best_k, best, d)
                            if take:
                                best_k, d_psi = k, d
                if sig_h == 0.0:
                    d_psi = 0.0
                best_k, best, d_gam = -1, -1.0, 0.0
                for k in range(k_n):
                    if use[1, b, i, k]:
                        wx, wy = w_3[b, i, k, va], w_3[b, i, k, vb]
                        g = (wx * vu_3[b, i, k, va] + wy * vu_3[b, i, k, vb]) / np.maximum(
                            w_pn[1, b, i, k] * w_pn[1, b, i, k], EPS)                   # d(theta_w)/d(gamma)
                        d = 0.0 if sig_v == 0.0 else (sig_v / g if np.abs(g) > EPS else np.inf)
                        take, best = _most_demanding(best_k, best, d)
                        if take:
                            best_k, d_gam = k, d
                delta[0, s, b, i], delta[1, s, b, i] = d_psi, d_gam
                reach[0, s, b, i], reach[1, s, b, i] = reach_h, _climb_reachable(gam, d_gam, p.gamma_max)
            if p.joint:
                # with one cone to clear, the 5.6 change is already the nearest tangent, and its side is the
                # side of w (the overtaking case turns the heading the other way, A12): keep it
                if count >= 2:
                    for k in range(k_n):
                        vo_h[k, 0] = vu_3[b, i, k, 0] - w_3[b, i, k, 0]
                        vo_h[k, 1] = vu_3[b, i, k, 1] - w_3[b, i, k, 1]
                    left, right, found_l, found_r = joint_cell(r_3[b, i, :, 0:2], vo_h, beta[0, b, i], v_h, psi,
                                                               block, p.push)
                    if found_l:
                        delta[0, 0, b, i], reach[0, 0, b, i] = left, True
                    if found_r:
                        delta[0, 1, b, i], reach[0, 1, b, i] = right, True
            for q in range(2):  # 5.8 margins: S_paper (Eq. 26, with d_C) and S_dec (the actual steering change)
                for k in range(k_n):
                    out.s_paper[q, b, i, k] = margin(d_p[q, b, i, k], aphi[q, b, i, k], w_pn[q, b, i, k], rates[q],
                                                     p.d_c) if (p.full or p.margins) and obs_mask[b, k] and closing[
                                                         q, b, i, k] else np.nan
                for s in range(2):
                    dl = delta[q, s, b, i]
                    turn = np.abs(dl) if np.isfinite(dl) else 0.0
                    s_dec = np.inf
                    for k in range(k_n):
                        if use[q, b, i, k] and ontrack[q, b, i, k]:
                            entry = entry_distance(d_p[q, b, i, k], aphi[q, b, i, k], p.d_c)
                            s_dec = np.minimum(s_dec, entry - w_pn[q, b, i, k] * turn / rates[q])
                    out.s_dec[q, s, b, i] = s_dec if reach[q, s, b, i] else -np.inf
