"""Relative geometry of the collision-cone method (Sec. II-A, III-A of the paper).

Conventions (spec.md section 4): right-handed frame, x forward/east, y left/north, z up; heading
psi counter-clockwise from +x (psi increasing = left turn); gamma > 0 climbs.
Line of sight ``r = r_o - r_u`` (UAV to obstacle) and relative velocity ``w = v_u - v_o``; this is
the paper's (r_s, v_ou) pair with both vectors negated, which leaves every angle unchanged.

Every function is pure and batched over any leading axes; vectors sit on the last axis. The pairs'
vectors (``line_of_sight``, ``relative_velocity``), cos(phi) of ``detection_angle`` and the cone equations
the compiled cone analysis calls (``cone_half_angle``, ``signed_angle``, ``escape_union``,
``heading_change``) are defined in :mod:`~uav_formation_env.cone_kernels`; here they are its ufuncs and
gufuncs or thin wrappers around its compiled loops.
"""

from __future__ import annotations

import functools

import numpy as np

from .cone_kernels import EPS, cone_half_angle, cos_detection, escape_cells, heading_changes, signed_angle_xy
from .cone_kernels import line_of_sight as _line_of_sight
from .cone_kernels import relative_velocity as _relative_velocity
from .dynamics import wrap_angle  # defined with the compiled physics that calls it

__all__ = ["EPS", "PLANE_H", "PLANE_V", "clip", "cone_half_angle", "cpa_distance", "cross2", "detection_angle",
           "escape_union", "heading_change", "heading_for_relative_velocity", "is_opening", "is_threat",
           "line_of_sight", "norm", "off_diagonal", "plane_axes", "project", "project_planes", "reduce_last",
           "relative_velocity", "signed_angle", "stack", "wrap_angle"]

#: Plane indices used on stacked plane axes: horizontal (XY, heading) and vertical (XZ, gamma).
PLANE_H, PLANE_V = 0, 1


def clip(x, lo, hi, out=None):
    """``np.clip(x, lo, hi, out=out)``, same values (NaN too), without its Python dispatch: a few
    microseconds a call, which add up in a step at B = 1."""
    return np.minimum(np.maximum(x, lo, out=out), hi, out=out)


@functools.cache
def off_diagonal(n: int) -> np.ndarray:
    """(n, n) read-only bool, False on the diagonal (pairs of distinct UAVs); cached."""
    out = ~np.eye(n, dtype=bool)
    out.flags.writeable = False
    return out


def stack(arrays, axis=0):
    """``np.stack(arrays, axis)`` for a tuple or list of NumPy arrays (or NumPy scalars) of one shape:
    same values, dtype and layout, without np.stack's Python dispatch (several microseconds a call
    at B = 1). Unlike np.stack it does not check the shapes (a smaller array would broadcast)."""
    first = np.asarray(arrays[0])
    ax = axis if axis >= 0 else first.ndim + 1 + axis
    out = np.empty(first.shape[:ax] + (len(arrays),) + first.shape[ax:], np.result_type(*arrays))
    lead = (slice(None),) * ax
    for i, a in enumerate(arrays):  # a few arrays
        out[lead + (i,)] = a
    return out


def reduce_last(ufunc, x, initial=None):
    """``ufunc.reduce(x, axis=-1)`` (e.g. ``np.minimum``, ``np.add``, ``np.logical_or``), same values.

    NumPy reduces a short trailing axis (obstacles, UAVs, coordinates) one outer element at a time,
    10 to 40 times slower at B = 1024 than a leading axis, which it reduces with whole-array
    operations. So this reduces a contiguous transposed copy along axis 0.
    """
    x = np.asarray(x)
    if x.size <= 64:  # few outer elements (B = 1): the copy would cost more than it saves
        return ufunc.reduce(x, axis=-1) if initial is None else ufunc.reduce(x, axis=-1, initial=initial)
    xt = np.ascontiguousarray(np.moveaxis(x, -1, 0))
    return ufunc.reduce(xt, axis=0) if initial is None else ufunc.reduce(xt, axis=0, initial=initial)


def norm(v):
    """Euclidean norm over the last axis (faster than ``np.linalg.norm`` for short vectors)."""
    return np.sqrt(np.einsum("...i,...i->...", v, v))


def line_of_sight(uav_pos, obs_pos):
    """Line-of-sight vectors r = r_o - r_u for every (UAV, obstacle) pair (Def. 2.1, Eq. 1).

    Args:
        uav_pos: (..., N, 3) UAV positions [m].
        obs_pos: (..., K, 3) obstacle positions [m].

    Returns:
        (..., N, K, 3) float64 vectors from each UAV to each obstacle [m] (:func:`cone_kernels.line_of_sight`).
    """
    return _line_of_sight(uav_pos, obs_pos)


def relative_velocity(uav_vel, obs_vel):
    """Relative velocity w = v_u - v_o for every (UAV, obstacle) pair (the v_ou of Eq. 8, 19, 26,
    both vectors negated: spec section 4).

    Args:
        uav_vel: (..., N, 3) UAV velocities [m/s].
        obs_vel: (..., K, 3) obstacle velocities [m/s].

    Returns:
        (..., N, K, 3) float64 [m/s] (:func:`cone_kernels.relative_velocity`).
    """
    return _relative_velocity(uav_vel, obs_vel)


def detection_angle(r, w, r_norm=None, w_norm=None):
    """Collision detection angle, Eq. (8) (Def. 3.1).

    ``phi = arccos(r.w / (|r||w|))``; ``phi := pi/2`` when r = 0 *or* w = 0 (the paper's "and" is
    a typo, spec A4).

    Args:
        r: (..., 3) or (..., 2) line of sight.
        w: same shape, relative velocity.
        r_norm, w_norm: (...,) ``norm(r)`` and ``norm(w)`` if the caller has them (computed otherwise).

    Returns:
        (cos_phi, phi): both (...,); cos_phi is 0 in the zero-vector cases (:func:`cone_kernels.cos_detection`).
    """
    r, w = np.asarray(r, dtype=float), np.asarray(w, dtype=float)
    if r.ndim == 0 or r.shape[-1] not in (2, 3) or w.shape[-1:] != r.shape[-1:]:
        raise ValueError(f"detection_angle: r and w must have shape (..., 3) or (..., 2), got {r.shape} and {w.shape}")
    r_norm = norm(r) if r_norm is None else r_norm
    w_norm = norm(w) if w_norm is None else w_norm
    rz, wz = (r[..., 2], w[..., 2]) if r.shape[-1] == 3 else (0.0, 0.0)
    cphi = cos_detection(r[..., 0], r[..., 1], rz, w[..., 0], w[..., 1], wz, r_norm, w_norm)
    return cphi, np.arccos(cphi)


def cpa_distance(distance, phi):
    """Closest point of approach, Eq. (9) (Def. 3.2): ``delta_c = |r| sin(phi)`` [m]."""
    return distance * np.sin(phi)


def is_threat(cos_phi, distance, phi, d_c):
    """Threat test of Eq. (19)-(20): closing (r.w >= 0) and CPA below the collision radius."""
    return (cos_phi >= 0.0) & (cpa_distance(distance, phi) < d_c)


def is_opening(cos_phi):
    """Completion test of Def. 3.3 / Eq. (21): Proj_w r < 0, i.e. cos(phi) < 0 (spec A9)."""
    return cos_phi < 0.0


def cross2(p, q):
    """Scalar cross product ``p_a q_b - p_b q_a`` of 2-D vectors on the last axis."""
    return p[..., 0] * q[..., 1] - p[..., 1] * q[..., 0]


def signed_angle(p, q):
    """Signed angle from p to q in a plane, in (-pi, pi] (spec section 4).

    ``phi_s = atan2(cross(p, q), dot(p, q))``; positive is counter-clockwise: left in the XY plane,
    up in the XZ plane. With p = r and q = w, ``|phi_s|`` is Eq. (8) in that plane and the sign is
    the one Eq. (10) needs (spec A5). p, q: (..., 2); returns (...,) (:func:`cone_kernels.signed_angle_xy`).
    """
    p, q = np.asarray(p, dtype=float), np.asarray(q, dtype=float)
    return signed_angle_xy(p[..., 0], p[..., 1], q[..., 0], q[..., 1])


def plane_axes(w, vertical_plane="xz"):
    """Unit axes (a, b) of the horizontal and vertical avoidance planes (Sec. III-A-2).

    The horizontal plane is XY. The vertical plane is XZ (paper-literal, default) or, with
    ``vertical_plane="relvel"``, spanned by the horizontal direction of ``w`` and z, which equals
    XZ when w lies along +x.

    Args:
        w: (..., 3) relative velocity (only used by "relvel").
        vertical_plane: "xz" or "relvel".

    Returns:
        (2, ..., 2, 3) array: ``axes[P, ..., 0]`` is the plane's a-axis and ``axes[P, ..., 1]``
        its b-axis, P in (PLANE_H, PLANE_V).
    """
    shape = np.shape(w)[:-1]
    axes = np.zeros((2,) + shape + (2, 3))
    axes[PLANE_H, ..., 0, 0] = 1.0
    axes[PLANE_H, ..., 1, 1] = 1.0
    axes[PLANE_V, ..., 1, 2] = 1.0
    if vertical_plane == "xz":
        axes[PLANE_V, ..., 0, 0] = 1.0
    elif vertical_plane == "relvel":
        wh = norm(w[..., :2])
        ok = wh > EPS
        axes[PLANE_V, ..., 0, 0] = np.where(ok, w[..., 0] / np.where(ok, wh, 1.0), 1.0)
        axes[PLANE_V, ..., 0, 1] = np.where(ok, w[..., 1] / np.where(ok, wh, 1.0), 0.0)
    else:
        raise ValueError(f"vertical_plane must be 'xz' or 'relvel', got {vertical_plane!r}")
    return axes


def project(v, axes):
    """Coordinates of 3-D vectors in the planes given by :func:`plane_axes`.

    Args:
        v: (..., 3) vectors, broadcastable against the axes' leading shape.
        axes: (2, ..., 2, 3) from :func:`plane_axes`.

    Returns:
        (2, ..., 2) in-plane coordinates (a, b) for the horizontal and vertical planes.
    """
    return np.einsum("...ij,...j->...i", axes, v)


def project_planes(v, w, vertical_plane="xz"):
    """In-plane coordinates of v in the horizontal and vertical planes, (2, ..., 2).

    Same as ``project(v, plane_axes(w, vertical_plane))``; the default XZ plane is a plain
    component selection (x, y) and (x, z).
    """
    if vertical_plane == "xz":
        return np.moveaxis(v[..., [[0, 1], [0, 2]]], -2, 0)
    return project(v, plane_axes(w, vertical_plane))


def escape_union(lo, hi, use):
    """Escape rotations from the union of blocked intervals (Eq. 12-18, spec 5.5 and A7-A8).

    Rotating w by any angle in ``(lo_k, hi_k)`` leaves it inside cone k. The escape rotations are
    the outer edges of the connected component of the union of the used intervals that contains
    0: the outermost left (sigma_L >= 0) and right (sigma_R <= 0) tangents of overlapping cones.
    For one obstacle this is Eq. (10) with the signed angle; when no cone contains w both are 0
    ("no change", Eq. 7). Compiled: :func:`cone_kernels.escape_cell` per row.

    Args:
        lo, hi: (..., K) interval bounds [rad], lo < hi.
        use: (..., K) bool, which intervals take part.

    Returns:
        (sigma_L, sigma_R, n_used): (...,) escape rotations [rad] and the number of intervals
        that form the component (0 when w is in no cone).
    """
    lo, hi, use = np.broadcast_arrays(np.asarray(lo, dtype=float), np.asarray(hi, dtype=float),
                                      np.asarray(use, dtype=bool))
    if lo.ndim == 0:
        raise ValueError(f"escape_union: lo, hi and use must have shape (..., K), got {lo.shape}")
    shape, k = lo.shape[:-1], lo.shape[-1]
    m = int(np.prod(shape))
    out = (np.empty(m), np.empty(m), np.empty(m, np.int64))
    escape_cells(lo.reshape(m, k), hi.reshape(m, k), use.reshape(m, k), out)
    return tuple(x.reshape(shape) for x in out)


def heading_change(ex, ey, obs_vel_h, v_h, psi):
    """Heading change that gives a desired relative-velocity direction, exact (spec 5.6, A12-A13).

    Solves ``v_u - v_o = lam * e`` with ``|v_u| = v_h`` and ``lam > 0`` for the UAV velocity, where
    ``e = (ex, ey)`` is a unit vector: ``lam = -b +- sqrt(b^2 - c)`` with ``b = v_o.e`` and
    ``c = |v_o|^2 - v_h^2``. Of the valid roots the one nearest the current heading is taken (the
    larger ``v_u . (cos psi, sin psi)``). When no root exists (an obstacle at least as fast as the
    UAV) the boundary of the reachable relative-velocity cone nearest e is flown, where v_u is
    perpendicular to it, and the result is flagged unreachable. Compiled:
    :func:`cone_kernels.heading_change_xy` per element (all arguments broadcast together).

    Args:
        ex, ey: (...,) unit vector of the desired direction of w in the XY plane.
        obs_vel_h: (..., 2) horizontal obstacle velocity [m/s].
        v_h: (...,) UAV horizontal speed v cos(gamma) [m/s].
        psi: (...,) current heading [rad].

    Returns:
        (d_psi, reachable): the heading change ``wrap(psi* - psi)`` [rad] and a bool flag.
    """
    ex, ey, v_h, psi = (np.asarray(x, dtype=float) for x in (ex, ey, v_h, psi))
    obs_vel_h = np.asarray(obs_vel_h, dtype=float)
    if obs_vel_h.ndim == 0 or obs_vel_h.shape[-1] != 2:
        raise ValueError(f"heading_change: obs_vel_h must have shape (..., 2), got {obs_vel_h.shape}")
    shape = np.broadcast_shapes(ex.shape, ey.shape, obs_vel_h.shape[:-1], v_h.shape, psi.shape)
    e = np.stack([np.broadcast_to(ex, shape), np.broadcast_to(ey, shape)], -1).reshape(-1, 2)
    d_psi, reachable = np.empty(e.shape[0]), np.empty(e.shape[0], bool)
    heading_changes(e, np.broadcast_to(obs_vel_h, shape + (2,)).reshape(-1, 2), np.broadcast_to(v_h, shape).ravel(),
                    np.broadcast_to(psi, shape).ravel(), d_psi, reachable)
    return d_psi.reshape(shape), reachable.reshape(shape)


def heading_for_relative_velocity(direction, obs_vel_h, v_h, psi):
    """Commanded heading psi* for a desired direction of w [rad]; see :func:`heading_change`.

    Args:
        direction: (...,) desired direction of w in the XY plane [rad]; other args as there.

    Returns:
        (psi_star, reachable), both (...,).
    """
    direction = np.asarray(direction, dtype=float)
    psi = np.asarray(psi, dtype=float)
    d_psi, reachable = heading_change(np.cos(direction), np.sin(direction), obs_vel_h, v_h, psi)
    return wrap_angle(psi + d_psi), reachable
