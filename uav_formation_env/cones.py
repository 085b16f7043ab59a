"""Collision-cone analysis of a world state (spec.md 5.2 and 5.4-5.8), shared by the expert, the
encounter labels and the observation's cone features.

``relative_geometry`` is Eq. (8)-(9) for every (UAV, obstacle) pair; ``analyze_cones`` projects
onto the horizontal (XY) and vertical (XZ) planes, builds the cones on the guidance radius, merges
the blocked intervals of the obstacles being avoided (Eq. 10-18), turns the escape rotations into
steering changes (exact heading solver, first-order flight-path mapping) and evaluates the
margins S_paper (Eq. 26) and S_dec (spec 5.8). Everything is batched: ``analyze_cones`` hands the 3-D
vectors (or, for the "relvel" plane, their NumPy projections) to the compiled one-pass kernel
:func:`cone_kernels.cone_analysis` over envs and UAVs, where the equations are defined.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .cone_kernels import (
    ConeInputs,
    ConeOutputs,
    ConeParams,
    GeometryInputs,
    GeometryOutputs,
    cone_analysis,
    cone_half_angle,
    geometry_cells,
    joint_cells,
)
from .dynamics import velocity
from .geometry import PLANE_H, PLANE_V, norm, project_planes
from .state import WorldState

H, V = PLANE_H, PLANE_V
#: The joint heading's step past a cone edge [rad].
PUSH = 1e-4
#: ``ConeInputs.axes``: the planes' (a, b) components of 3-D vectors (XY, XZ) and of packed in-plane coordinates.
_XZ, _PACKED = np.array([[0, 1], [0, 2]]), np.array([[0, 1], [2, 3]])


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


#: Per-plane cone quantities (the kernel's outputs): leading axis P (H, V), side axis s (left/up,
#: right/down); fields in :class:`~uav_formation_env.cone_kernels.ConeOutputs`.
ConeAnalysis = ConeOutputs


def take_along(a, idx, axis):
    """``take_along_axis`` that drops the taken axis."""
    return np.squeeze(np.take_along_axis(a, np.expand_dims(idx, axis), axis), axis)


def _cells(x, name, shape):
    """``x`` as a bool array of ``shape`` (itself, or a read-only broadcast view), or a ValueError naming it."""
    if isinstance(x, np.ndarray) and x.dtype == np.bool_ and x.shape == shape:
        return x    # the expert's masks: no broadcast view to build
    x = np.asarray(x, dtype=bool)
    try:
        return np.broadcast_to(x, shape)
    except ValueError:
        dims = "(B, N, K)" if len(shape) == 3 else "(B, N)"
        raise ValueError(f"analyze_cones: {name} must broadcast to {dims} = {shape}, got {x.shape}") from None


def joint_heading_change(r_h, vo_h, v_h, psi, block, d_g, push=PUSH):
    """Per side, the smallest heading change that keeps w outside every blocking cone at once.

    The expert's resolution of spec 9.2 (the most-demanding obstacle of 5.6 can need the opposite
    turn of another and the turns cancel): among all headings, the one nearest the current heading
    on each side (left: delta >= 0, right: delta <= 0) for which the relative velocity to every
    obstacle in ``block`` lies outside its cone on ``d_g`` (the union of all blocked sets, not only
    the component around 0). Such a heading is 0 or an edge of a blocked set, i.e. a heading whose
    w lies on a tangent of a cone: both roots of the exact solver (5.6) for both tangents of each
    obstacle in ``block``, pushed ``push`` outwards, are the candidates (at most 1 + 4 K; a slot outside
    ``block``, padded or not blocking, gives none, so the answer does not depend on the padding).

    Args:
        r_h: (B,N,K,2) horizontal line of sight [m]; vo_h: (B,N,K,2) obstacle velocity [m/s].
        v_h: (B,N) UAV horizontal speed [m/s]; psi: (B,N) heading [rad].
        block: (B,N,K) bool, the obstacles whose cones must be cleared.
        d_g: guidance radius of the cones [m]; push: step past a cone edge [rad].

    Returns:
        (delta, found): (2,B,N) heading changes [rad] for the left and right side, and whether
        that side has a clear heading (delta is 0 where it has none). Compiled:
        :func:`cone_kernels.joint_cell` per UAV.
    """
    block = np.asarray(block, dtype=bool)
    b, n, k = block.shape
    r_h, vo_h = (np.broadcast_to(np.asarray(x, dtype=float), (b, n, k, 2)) for x in (r_h, vo_h))
    beta = cone_half_angle(norm(r_h), d_g)                               # (B,N,K)
    m = b * n
    out = (np.empty((2, m)), np.empty((2, m), bool))
    joint_cells(r_h.reshape(m, k, 2), vo_h.reshape(m, k, 2), beta.reshape(m, k),
                np.broadcast_to(np.asarray(v_h, dtype=float), (b, n)).ravel(),
                np.broadcast_to(np.asarray(psi, dtype=float), (b, n)).ravel(), block.reshape(m, k), float(push), out)
    return out[0].reshape(2, b, n), out[1].reshape(2, b, n)


def relative_geometry(state: WorldState, vel=None, lean=False, uavs=None) -> Geometry:
    """Line of sight, relative velocity, distance and detection angle, Eq. (8)-(9) (5.2), in one compiled pass
    (:func:`~uav_formation_env.cone_kernels.geometry_cells`); ``vel``: (B,N,3) the UAVs' velocity if the caller
    has it (Eq. 3 of the state otherwise) [m/s]; ``lean``: only the UAVs ``uavs`` ((B,N) bool, default
    ``state.alive``; the others' cells NaN), ``phi`` only on their real obstacle slots with ``|w| > EPS`` and
    ``cos(phi) >= 0``, NaN elsewhere (a reader of r and w only)."""
    return _geometry(state, vel, None, lean, uavs)[0]


def detection_geometry(state: WorldState, d_c: float, vel=None, lean=False) -> tuple[Geometry, np.ndarray, np.ndarray]:
    """:func:`relative_geometry` and, in the same pass, its tests: (geo, threat, opening), threat (B,N,K) bool
    ``|w| > EPS`` and Eq. (19)-(20) with the collision radius ``d_c`` [m] (``geometry.is_threat``), opening
    (B,N,K) bool Def. 3.3's ``cos(phi) < 0`` (``geometry.is_opening``). ``lean`` (the expert's call): ``threat`` only
    on the valid cells (a real obstacle slot, an alive UAV), False elsewhere, and ``phi`` only where that test reads
    it (valid, ``|w| > EPS``, closing), NaN elsewhere; the cells of UAVs not alive NaN (tests False)."""
    return _geometry(state, vel, d_c, lean)


def _geometry(state: WorldState, vel, d_c, lean, uavs=None):
    """(Geometry, threat, opening) of :func:`detection_geometry`; without ``d_c`` the tests are empty (0,N,K)."""
    b, n, k = state.batch_size, state.n_uavs, state.n_obstacles
    if vel is None:
        vel = velocity(state.uav_speed, state.uav_psi, state.uav_gamma)
    cells, tests = (b, n, k), (b if d_c is not None else 0, n, k)
    out = GeometryOutputs(np.empty(cells + (3,)), np.empty(cells + (3,)), np.empty(cells), np.empty(cells),
                          np.empty(cells), np.empty(cells), np.empty(tests, bool), np.empty(tests, bool))
    inp = GeometryInputs(np.asarray(state.uav_pos, dtype=float), vel, np.asarray(state.obs_pos, dtype=float),
                         np.asarray(state.obs_vel, dtype=float), state.obs_mask,
                         state.alive if uavs is None else _cells(uavs, "uavs", (b, n)))
    geometry_cells(inp, 0.0 if d_c is None else d_c, lean, out)
    return Geometry(out.r, out.w, vel, out.dist, out.wn, out.cphi, out.phi), out.threat, out.opening


def analyze_cones(state: WorldState, geo: Geometry, avoiding, d_c, d_g, dynamics,
                  heading_solver="exact", vertical_plane="xz", block=None, full=True,
                  heading_cones=False, uavs=None, margins=True) -> ConeAnalysis:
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
        full: every output on every cell (observations, labels); False: only the cells the expert reads, the
            others' angles and cones skipped (see :class:`~uav_formation_env.cone_kernels.ConeOutputs`).
        heading_cones: with ``full=False``, also the heading plane's cone half-angle of every real cell: with
            ``margins`` (the default) the lean analysis then holds every cell the observation's cone features read
            for the UAVs ``uavs`` (``BatchedEnv.observe`` passes the UAVs it observes).
        uavs: with ``full=False``, (B,N) bool, the UAVs analysed (default: ``state.alive``); the others are
            written as UAVs with no obstacle (see :class:`~uav_formation_env.cone_kernels.ConeOutputs`).
        margins: with ``full=False``, also S_paper on every real closing cell and the angles it reads (False: the
            cells the expert's decisions read only; S_paper NaN).
    """
    b, n, k = state.batch_size, state.n_uavs, state.n_obstacles
    if block is not None and heading_solver != "exact":
        raise ValueError(f"analyze_cones: block needs heading_solver='exact', got {heading_solver!r}")
    # 5.4 projections: the XY and XZ planes are components of the 3-D vectors, the kernel reads them in place
    vu = np.broadcast_to(geo.vel[:, :, None, :], geo.w.shape)
    if vertical_plane == "xz":
        r_p, w_p, vu_p, axes = geo.r, geo.w, vu, _XZ
    else:  # in-plane coordinates, (B,N,K,4): (a, b) of the heading plane, then of the vertical one
        r_p, w_p, vu_p = (np.moveaxis(project_planes(v, geo.w, vertical_plane), 0, -2).reshape(b, n, k, 4)
                          for v in (geo.r, geo.w, vu))
        axes = _PACKED
    avoiding = _cells(avoiding, "avoiding", (b, n, k))
    uavs = _cells(state.alive if uavs is None else uavs, "uavs", (b, n))
    inp = ConeInputs(r_p, w_p, vu_p, axes, state.uav_psi, state.uav_gamma, state.uav_speed, state.obs_mask, avoiding,
                     avoiding if block is None else _cells(block, "block", (b, n, k)), uavs)
    params = ConeParams(float(d_c), float(d_g), float(dynamics.r_lim), float(dynamics.q_lim),
                        float(dynamics.gamma_max), heading_solver == "exact", block is not None, PUSH,
                        bool(full), bool(heading_cones), bool(margins))
    f, t = (2, b, n, k), (2, 2, b, n)
    cells, flags, sides = np.empty((6,) + f), np.empty((3,) + f, bool), np.empty((3,) + t)   # few allocations
    out = ConeOutputs(*cells[:5], *flags, sides[0], np.empty((2, b, n), np.int64), sides[1], np.empty(t, bool),
                      cells[5], sides[2])
    cone_analysis(inp, params, out)
    return out
