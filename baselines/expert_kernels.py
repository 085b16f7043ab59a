"""The expert's per-decision bookkeeping as compiled passes over (env, UAV) cells (issue 14).

:class:`~baselines.expert.CollisionConeExpert` runs four kernels a decision around its NumPy and compiled
helpers: :func:`detect_cells` (spec 5.2-5.3 detection, latch, timers and completion), :func:`decide_cells`
(spec 5.9 plane and side with the latches, the ordered split's candidates, the reachable escape's plan mask,
Eq. 44's first UAV to complete and the 5.6 / 5.7 desired angles), :func:`command_cells` (spec 5.10 groups,
leaders with the hysteresis, the reachable escape's override, sharing, Eq. 44's copies with the distances to the
first UAV to complete, the memory's leader fields) and the friendly guard (spec 9.1: :func:`_friendly_conflicts`'
targets, then, only when some UAV has one, :func:`guard_cells`' copies). The rules' array loops of
:mod:`baselines.expert_rules` (groups, friendly conflicts, the ordered split, the re-entry test) are here too, on
the same scalar functions. What is written once in :mod:`uav_formation_env` (whose compiled functions a kernel
here may not call: numba's cache rule) or that the kernels cannot compute bit for bit as NumPy does stays NumPy
and comes in as inputs: the Eq. (23) setpoints (``guidance.eq23_setpoints`` of the desired angles
:func:`decide_cells` writes) and the velocities (Eq. 3), the threat test (its ``sin``), and the reachable
escape's manoeuvre (rare, :mod:`baselines.expert_rules`). The distance to the first UAV to complete is summed in
the order of NumPy's einsum here (:func:`_norm3`), the ordered split's mean heading in NumPy's pairwise order
(:func:`_pairwise_sum`).

Every comparison, ``max`` / ``min`` / ``clip`` and ``argmin`` follows NumPy's rules, NaN included
(``np.maximum`` / ``np.minimum`` propagate it, ``np.argmin`` returns the first NaN), so the decisions are
NumPy's. Every compiled function the kernels call is in this file (numba's cache rule).
"""

from __future__ import annotations

from typing import NamedTuple

import numba
import numpy as np

from .expert_memory import BOTH, IDLE, LEFT_UP, RIGHT_DOWN, H, V

#: ``leader`` modes of :class:`CommandParams`: spec 5.10's S_min every step, the incumbent kept, the hysteresis.
EVERY_STEP, KEPT, HYSTERESIS = 0, 1, 2


@numba.njit(cache=True)
def _turn(delta, side):
    """Turn direction (+1 left / up, -1 right / down) of a steering change ``delta`` [rad] on ``side``."""
    if delta > 0:
        return 1
    if delta < 0:
        return -1
    return 1 if side == LEFT_UP else -1


@numba.vectorize(["int64(float64, int64)"], cache=True)
def turn_direction(delta, side):
    """Turn direction (+1 left / up, -1 right / down) of steering changes ``delta`` [rad] on ``side``
    (the side's own direction when the change is 0), a ufunc (int64)."""
    return _turn(delta, side)


@numba.njit(cache=True)
def _max2(a, b):
    """``np.maximum(a, b)``: NaN propagates."""
    return a if (a >= b or a != a) else b


@numba.njit(cache=True)
def _min2(a, b):
    """``np.minimum(a, b)``: NaN propagates."""
    return a if (a <= b or a != a) else b


@numba.njit(cache=True)
def _clip(x, lo, hi):
    """``np.clip(x, lo, hi)``: NaN passes through."""
    if x < lo:
        return lo
    if x > hi:
        return hi
    return x


class DetectInputs(NamedTuple):
    """Inputs of :func:`detect_cells`: the relative geometry's tests (NumPy) and the memory."""

    dist: np.ndarray        #: (B,N,K) distances [m]
    threat: np.ndarray      #: (B,N,K) bool, the geometric threat test (Eq. 19-20, |w| > EPS)
    opening: np.ndarray     #: (B,N,K) bool, Def. 3.3's opening test
    r: np.ndarray           #: (B,N,K,3) lines of sight [m]
    vel_nom: np.ndarray     #: (B,N,3) velocity of the nominal angles (read with ``goal_clear`` only) [m/s]
    obs_vel: np.ndarray     #: (B,K,3) obstacle velocities [m/s]
    obs_mask: np.ndarray    #: (B,K) bool, obstacle slots in use
    alive: np.ndarray       #: (B,N) bool
    m_avoiding: np.ndarray  #: (B,N,K) bool, remembered latches
    m_timer: np.ndarray     #: (B,N,K) remembered opening timers [s]
    elapsed: np.ndarray     #: (B,) time since the last decision [s]


class DetectParams(NamedTuple):
    """Fields of :func:`detect_cells`."""

    d_rg: float          #: detection range [m]
    t_done: float        #: the completion's time margin less 1e-9 [s]
    shared: bool         #: a detection by one UAV is a detection by all (spec A17)
    goal_clear: bool     #: no completion while the nominal heading would turn back in
    d_g: float           #: guidance radius of the re-entry test [m]
    eps: float           #: the re-entry test's floor on |w| [m/s]


class DetectOutputs(NamedTuple):
    """What :func:`detect_cells` writes."""

    valid: np.ndarray     #: (B,N,K) bool, obstacle slot in use and UAV alive
    detected: np.ndarray  #: (B,N,K), or (B,1,K) when shared, bool
    new: np.ndarray       #: (B,N,K) bool, threat newly latched
    avoiding: np.ndarray  #: (B,N,K) bool, latched after the completions
    timer: np.ndarray     #: (B,N,K) opening timers [s]
    done: np.ndarray      #: (B,N,K) bool, completed now
    episode: np.ndarray   #: (B,N) bool, avoiding some obstacle
    event: np.ndarray     #: (B,N) bool, some obstacle newly latched
    lead0: np.ndarray     #: (B,) int64 formation leader, the first alive UAV


def detect_cells(inp: DetectInputs, params: DetectParams, out: DetectOutputs) -> None:
    """Spec 5.2-5.3 for every env, UAV and obstacle into ``out``: detection (Eq. 2, shared per spec A17), the
    threat latch (Eq. 19-21), the opening timers and the completion (Def. 3.3 plus t_m; with ``goal_clear`` not
    while the obstacle is within d_rg and the nominal velocity would turn back into its cone, :func:`_enters`,
    tested only for the completions pending)."""
    _detect_cells(tuple(inp), tuple(params), tuple(out))


@numba.njit(cache=True)
def _detect_cells(inp_t, params_t, out_t):
    inp, p, out = DetectInputs(*inp_t), DetectParams(*params_t), DetectOutputs(*out_t)
    n_env, n, k_n = inp.dist.shape
    for b in range(n_env):
        lead0 = -1
        for i in range(n):
            if lead0 < 0 and inp.alive[b, i]:
                lead0 = i
            for k in range(k_n):
                valid = inp.obs_mask[b, k] and inp.alive[b, i]
                out.valid[b, i, k] = valid
                seen = inp.dist[b, i, k] < p.d_rg and valid           # Eq. (2)
                if p.shared:
                    out.detected[b, 0, k] = seen or (i > 0 and out.detected[b, 0, k])
                else:
                    out.detected[b, i, k] = seen
        out.lead0[b] = max(lead0, 0)
        for i in range(n):
            episode, event = False, False
            for k in range(k_n):
                valid = out.valid[b, i, k]
                detected = out.detected[b, 0, k] if p.shared else out.detected[b, i, k]
                new = detected and valid and inp.threat[b, i, k] and not inp.m_avoiding[b, i, k]
                avoiding = (inp.m_avoiding[b, i, k] and valid) or new    # a masked slot drops out
                timer = inp.m_timer[b, i, k] + inp.elapsed[b] if (avoiding and inp.opening[b, i, k]) else 0.0
                done = avoiding and inp.opening[b, i, k] and timer >= p.t_done
                if p.goal_clear and done and inp.dist[b, i, k] < p.d_rg:
                    done = not _enters(inp.r[b, i, k], inp.vel_nom[b, i], inp.obs_vel[b, k], p.d_g, p.eps)
                out.new[b, i, k], out.done[b, i, k] = new, done
                out.avoiding[b, i, k] = avoiding and not done
                out.timer[b, i, k] = 0.0 if done else timer
                episode |= avoiding and not done
                event |= new
            out.episode[b, i], out.event[b, i] = episode, event


class DecideInputs(NamedTuple):
    """Inputs of :func:`decide_cells`: the cone analysis (P planes, s sides), the detection and the memory."""

    s_dec: np.ndarray       #: (P,s,B,N) margins S_dec [m]
    delta: np.ndarray       #: (P,s,B,N) steering changes [rad]
    use: np.ndarray         #: (P,B,N,K) bool, cones in use
    aphi: np.ndarray        #: (P,B,N,K) unsigned in-plane detection angles [rad]
    episode: np.ndarray     #: (B,N) bool, avoiding some obstacle
    event: np.ndarray       #: (B,N) bool, some obstacle newly latched
    alive: np.ndarray       #: (B,N) bool
    m_plane: np.ndarray     #: (B,N) remembered plane codes
    m_side: np.ndarray      #: (P,B,N) remembered sides
    m_turn: np.ndarray      #: (P,B,N) remembered turn directions
    m_episode: np.ndarray   #: (B,N) bool, remembered episodes
    m_esc: np.ndarray       #: (B,N) bool, remembered reachable escapes
    m_first: np.ndarray     #: (B,) remembered first UAV to complete, -1: none
    psi_nom: np.ndarray     #: (B,N) nominal heading (spec 5.12) [rad]
    gam_nom: np.ndarray     #: (B,N) nominal flight-path angle [rad]
    psi: np.ndarray         #: (B,N) heading [rad]
    gam: np.ndarray         #: (B,N) flight-path angle [rad]


class DecideParams(NamedTuple):
    """:class:`~baselines.expert_config.ExpertConfig` fields of :func:`decide_cells` (ordered_split: and N > 1)."""

    empty_v_guard: bool
    tie_tol_s: float
    tie_tol_phi: float
    side_latch: bool
    side_relatch: bool
    ordered_split: bool
    split_margin: float
    reachable_escape: bool
    escape_margin: float
    gamma_max: float  #: DynamicsConfig.gamma_max, the avoidance's flight-path angle limit [rad]


class DecideOutputs(NamedTuple):
    """What :func:`decide_cells` writes."""

    plane: np.ndarray        #: (B,N) int64 plane code, IDLE when not avoiding
    side: np.ndarray         #: (P,B,N) int64 side per plane (before the ordered split)
    turn: np.ndarray         #: (P,B,N) int64 turn direction per plane (before the ordered split)
    unavoidable: np.ndarray  #: (B,N) bool, event whose plane is BOTH
    s_best: np.ndarray       #: (P,B,N) best S_dec per plane [m]
    v_ok: np.ndarray         #: (B,N) bool, plane V has an escape
    part: np.ndarray         #: (B,N) bool, ordered split: avoiding in H
    can: np.ndarray          #: (B,N) bool, ordered split: may take its other turn
    s_own: np.ndarray        #: (B,N) S_dec of the chosen H side [m]
    s_alt: np.ndarray        #: (B,N) S_dec of the other H side [m]
    turn_alt: np.ndarray     #: (B,N) int64 turn direction of the other H side
    esc: np.ndarray          #: (B,N) bool, on the reachable escape (kept or planned now)
    plan: np.ndarray         #: (B,N) bool, reachable escape planned now
    first: np.ndarray        #: (B,) int64 first UAV to complete (Eq. 44), -1: none
    psi_hat: np.ndarray      #: (B,N) desired heading: avoiding in H on its side (spec 5.6), else nominal [rad]
    psi_alt: np.ndarray      #: (B,N) the desired heading of the other H side (the ordered split's flips) [rad]
    gam_hat: np.ndarray      #: (B,N) desired flight-path angle: avoiding in V (spec 5.7, within gamma_max) [rad]


def decide_cells(inp: DecideInputs, params: DecideParams, out: DecideOutputs) -> tuple[int, int]:
    """Spec 5.9 for every env and UAV into ``out``: the plane (Remark 3.1) and side (Remark 3.2) decisions with
    the side latch and re-latch, the ordered split's candidates (``part``, ``can``, margins and the other turn;
    the solve is :func:`~baselines.expert_rules.ordered_turns`), the reachable escape's kept and planned UAVs
    (the manoeuvre is :func:`~baselines.expert_rules.best_manoeuvre`), Eq. (44)'s first UAV to complete, and the
    desired angles the Eq. (23) setpoints fly (spec 5.6 / 5.7): in a plane avoided the override of the current
    angle on the chosen side (psi + delta psi; gamma + delta gamma clipped to gamma_max), else the nominal one.

    Returns:
        (UAVs allowed to flip, UAVs whose escape is planned now): the counts that call the NumPy rules.
    """
    # NamedTuples cost numba a Python-side typing of every field: plain tuples in, names again inside
    return _decide_cells(tuple(inp), tuple(params), tuple(out))


@numba.njit(cache=True)
def _decide_cells(inp_t, params_t, out_t):
    inp, p, out = DecideInputs(*inp_t), DecideParams(*params_t), DecideOutputs(*out_t)
    s_dec, delta, use, aphi, episode, event = inp.s_dec, inp.delta, inp.use, inp.aphi, inp.episode, inp.event
    n_env, n = episode.shape
    k_n = use.shape[3]
    n_can, n_plan = 0, 0
    for b in range(n_env):
        decide_h = False  # some UAV of the env (re)chooses its H side now
        for i in range(n):
            ep, ev = episode[b, i], event[b, i]
            best_h, best_v = _max2(s_dec[H, 0, b, i], s_dec[H, 1, b, i]), _max2(s_dec[V, 0, b, i], s_dec[V, 1, b, i])
            v_ok = best_v > 0 and (not p.empty_v_guard or np.isfinite(best_v))  # S_V = +inf: nothing on track in V
            plane_new = H if best_h > 0 else (V if v_ok else BOTH)
            for q in range(2):
                kept = inp.m_side[q, b, i]
                s_kept, s_other = s_dec[q, kept, b, i], s_dec[q, 1 - kept, b, i]
                if p.side_latch:  # later events keep the latched side unless its margin failed and the other's did not
                    decide = ev and (not inp.m_episode[b, i] or (s_kept <= 0 and s_other > 0))
                else:
                    decide = ev
                if p.side_relatch:  # an emptied side (its 5.6 fallback can turn the other way) is left at once
                    decide = decide or (ep and inp.m_episode[b, i] and s_kept == -np.inf and s_other > 0)
                if decide:  # Remark 3.2's side, with its ties
                    s_a, s_b = s_dec[q, LEFT_UP, b, i], s_dec[q, RIGHT_DOWN, b, i]
                    tie = np.abs(s_a - s_b) <= p.tie_tol_s or s_a == s_b
                    used, phi_max = False, -np.inf
                    for k in range(k_n):
                        if use[q, b, i, k]:
                            used, phi_max = True, _max2(phi_max, aphi[q, b, i, k])
                    tie = tie or (used and phi_max <= p.tie_tol_phi)
                    d_a, d_b = delta[q, LEFT_UP, b, i], delta[q, RIGHT_DOWN, b, i]
                    if q == H:
                        tie_side = LEFT_UP if (d_a <= 0 and d_b > 0) else RIGHT_DOWN
                    else:
                        tie_side = RIGHT_DOWN if (d_b >= 0 and d_a < 0) else LEFT_UP
                    side_new = tie_side if tie else (LEFT_UP if s_a >= s_b else RIGHT_DOWN)
                    out.side[q, b, i], out.turn[q, b, i] = side_new, _turn(delta[q, side_new, b, i], side_new)
                else:
                    out.side[q, b, i], out.turn[q, b, i] = kept, inp.m_turn[q, b, i]
                if q == H:
                    decide_h |= decide
            out.plane[b, i] = (plane_new if ev else inp.m_plane[b, i]) if ep else IDLE
            out.unavoidable[b, i] = ev and plane_new == BOTH
            out.s_best[H, b, i], out.s_best[V, b, i], out.v_ok[b, i] = best_h, best_v, v_ok
            esc = inp.m_esc[b, i] and ep
            plan = False
            if p.reachable_escape:
                short = not (best_h > p.escape_margin or (v_ok and best_v > p.escape_margin))
                plan = ep and short and (not esc or ev)
            out.esc[b, i], out.plan[b, i] = esc or plan, plan
            n_plan += plan
            # spec 5.6 / 5.7: the avoidance override of the nominal angles in the plane(s) avoided, on its side
            pl, s_h, s_v = out.plane[b, i], out.side[H, b, i], out.side[V, b, i]
            out.psi_alt[b, i] = inp.psi[b, i] + delta[H, 1 - s_h, b, i]
            out.psi_hat[b, i] = inp.psi[b, i] + delta[H, s_h, b, i] if (pl == H or pl == BOTH) else inp.psi_nom[b, i]
            out.gam_hat[b, i] = (_clip(inp.gam[b, i] + delta[V, s_v, b, i], -p.gamma_max, p.gamma_max)
                                 if (pl == V or pl == BOTH) else inp.gam_nom[b, i])
        for i in range(n):  # the ordered split's candidates need the env's decide_h
            side = out.side[H, b, i]
            alt = 1 - side
            part = p.ordered_split and episode[b, i] and out.plane[b, i] == H
            turn_alt = _turn(delta[H, alt, b, i], alt)
            s_alt = s_dec[H, alt, b, i]
            can = part and decide_h and turn_alt != out.turn[H, b, i] and s_alt > p.split_margin
            out.part[b, i], out.can[b, i], out.turn_alt[b, i] = part, can, turn_alt
            out.s_own[b, i], out.s_alt[b, i] = s_dec[H, side, b, i], s_alt
            n_can += can
        # Eq. (44): the first UAV to complete after the formation's first detection
        any_now, any_before = False, False
        for i in range(n):
            any_now |= episode[b, i]
            any_before |= inp.m_episode[b, i]
        first = -1 if (any_now and not any_before) else inp.m_first[b]
        if first < 0:
            for i in range(n):
                if inp.m_episode[b, i] and not episode[b, i] and inp.alive[b, i]:
                    first = i
                    break
        out.first[b] = first
    return n_can, n_plan


@numba.njit(cache=True)
def _groups(episode, event, plane, turn, lead0, group, main, split):
    """Spec 5.10 grouping (see :func:`~baselines.expert_rules.groups`) of (B,N) episode, event, plane codes,
    (2P,B,N) turns, (B,) formation leaders and the remembered (B,N) group keys, (B,) main keys, (B,N) split
    flags."""
    n_env, n = episode.shape
    group, main, split = group.copy(), main.copy(), split.copy()
    key, kept = np.zeros(n, np.int64), np.zeros(n, np.bool_)
    for b in range(n_env):
        env_event, any_episode = False, False
        for i in range(n):
            env_event |= event[b, i]
            any_episode |= episode[b, i]
            left, up = turn[0, b, i] > 0, turn[1, b, i] > 0
            p = plane[b, i]
            k = 1 + left if p == 0 else (3 + up if p == 1 else 5 + 2 * left + up)
            key[i] = k if episode[b, i] else 0
        main_idx, best = 0, -2
        for i in range(n):  # the first UAV with the most avoiding UAVs of its key
            count = -1
            if episode[b, i]:
                count = 0
                for j in range(n):
                    if episode[b, j] and key[j] == key[i]:
                        count += 1
            if count > best:
                main_idx, best = i, count
        if episode[b, lead0[b]]:
            main_idx = lead0[b]
        main_new = key[main_idx]
        if env_event:
            main[b] = main_new
            for i in range(n):
                if episode[b, i]:
                    group[b, i] = key[i]
                    split[b, i] |= key[i] != main_new
        for i in range(n):  # a group without avoiding members dissolves
            kept[i] = False
            if group[b, i] > 0:
                for j in range(n):
                    if group[b, j] == group[b, i] and episode[b, j]:
                        kept[i] = True
                        break
        main_kept = False
        for i in range(n):
            if not kept[i]:
                group[b, i] = 0
            main_kept |= group[b, i] == main[b] and episode[b, i]
        if not main_kept:
            main[b] = 0
        for i in range(n):
            split[b, i] &= any_episode
    return group, main, split


class CommandInputs(NamedTuple):
    """Inputs of :func:`command_cells`: the decisions, the candidate commands and the memory."""

    s_dec: np.ndarray        #: (P,s,B,N) margins S_dec [m]
    n_int: np.ndarray        #: (P,B,N) int, cones merged
    plane: np.ndarray        #: (B,N) plane codes
    side: np.ndarray         #: (P,B,N) sides (after the ordered split)
    turn: np.ndarray         #: (P,B,N) turn directions (after the ordered split)
    episode: np.ndarray      #: (B,N) bool
    event: np.ndarray        #: (B,N) bool
    alive: np.ndarray        #: (B,N) bool
    lead0: np.ndarray        #: (B,) formation leader
    u_eq23: np.ndarray       #: (B,N,2) Eq. (23) setpoints (u_psi, u_gamma) of the desired angles [rad]
    esc: np.ndarray          #: (B,N) bool, on the reachable escape
    esc_u: np.ndarray        #: (B,N,2) its setpoints [rad]
    first: np.ndarray        #: (B,) first UAV to complete, -1: none
    pos: np.ndarray          #: (B,N,3) positions [m]
    m_group: np.ndarray      #: (B,N) remembered group keys
    m_main: np.ndarray       #: (B,) remembered main keys
    m_split: np.ndarray      #: (B,N) bool, remembered split flags
    m_is_lead: np.ndarray    #: (B,N) bool, remembered leaders
    m_main_lead: np.ndarray  #: (B,) remembered main leader, -1: none
    m_first: np.ndarray      #: (B,) remembered first UAV to complete
    m_d_first: np.ndarray    #: (B,N) remembered distance to it [m]


class CommandParams(NamedTuple):
    """:class:`~baselines.expert_config.ExpertConfig` and formation fields of :func:`command_cells`."""

    leader: int                  #: EVERY_STEP, KEPT or HYSTERESIS
    leader_hysteresis: float     #: [m]
    d_fs: float                  #: Eq. (44) radius [m]
    friendly_requires_closing: bool
    eq44_leader_free: bool


class CommandOutputs(NamedTuple):
    """What :func:`command_cells` writes (B,N unless noted)."""

    group: np.ndarray        #: int64 group key, 0: none
    main: np.ndarray         #: (B,) int64 main key
    split: np.ndarray        #: bool split flag
    s_sel: np.ndarray        #: S_dec of each UAV's decision, clipped finite [m]
    lead: np.ndarray         #: int64 each UAV's group leader
    main_lead: np.ndarray    #: (B,) int64 the main group's leader
    in_main: np.ndarray      #: bool, avoiding in the main group
    margin: np.ndarray       #: the friendly guard's margin: s_sel, 1e300 when not avoiding [m]
    u: np.ndarray            #: (B,N,2) setpoints (u_psi, u_gamma) after the sharing and Eq. (44) [rad]
    friendly: np.ndarray     #: bool, copies the first UAV to complete (Eq. 44)
    is_lead: np.ndarray      #: bool, leads its group (memory)
    m_main_lead: np.ndarray  #: (B,) int64 the main leader to remember, -1: none
    lead_log: np.ndarray     #: int64 the leader of a grouped UAV, -1 otherwise
    turn_dir: np.ndarray     #: int64 turn direction in the decision's plane, 0 when not avoiding
    n_intervals: np.ndarray  #: int64 cones merged in the decision's plane
    d_first: np.ndarray      #: distance to the first UAV to complete (to UAV 0 when none) [m]


def command_cells(inp: CommandInputs, params: CommandParams, out: CommandOutputs) -> None:
    """Spec 5.10 to 5.11 for every env and UAV into ``out``: the groups (:func:`_groups`), the leaders (S_min of
    the members still avoiding, Eq. 38, with the incumbent kept or the hysteresis), each UAV's own command (its
    Eq. 23 setpoint, or the reachable escape's), the sharing
    (members copy their group leader, idle members the main group's leader), Eq. (44) (UAVs within d_FS of the
    first to complete copy it, at their distance to it, :func:`_norm3`) and the step's leader and log fields."""
    _command_cells(tuple(inp), tuple(params), tuple(out))


@numba.njit(cache=True)
def _norm3(x, y, z):
    """|(x, y, z)| summed as ``geometry.norm``'s einsum sums a 3-vector's squares on this machine's NumPy,
    (x^2 + z^2) + y^2 (measured; NumPy on another CPU may sum otherwise, a last-bit difference) [m]."""
    return np.sqrt((x * x + z * z) + y * y)


@numba.njit(cache=True)
def _argmin_masked(values, mask):
    """``np.argmin(np.where(mask, values, inf))`` of one row: first minimum, first NaN wins, 0 when none."""
    idx, best = 0, np.inf
    for j in range(values.size):
        if mask[j]:
            v = values[j]
            if v != v:
                return j
            if v < best:
                idx, best = j, v
    return idx


@numba.njit(cache=True)
def _command_cells(inp_t, params_t, out_t):
    inp, p, out = CommandInputs(*inp_t), CommandParams(*params_t), CommandOutputs(*out_t)
    episode, alive, plane, side = inp.episode, inp.alive, inp.plane, inp.side
    group, main, split = _groups(episode, inp.event, plane, inp.turn, inp.lead0, inp.m_group, inp.m_main,
                                 inp.m_split)
    n_env, n = episode.shape
    member, own_psi, own_gam = np.empty(n, np.bool_), np.empty(n), np.empty(n)
    shared_psi, shared_gam = np.empty(n), np.empty(n)
    for b in range(n_env):
        s_sel = out.s_sel[b]
        for i in range(n):
            out.group[b, i], out.split[b, i] = group[b, i], split[b, i]
            s_h, s_v = inp.s_dec[H, side[H, b, i], b, i], inp.s_dec[V, side[V, b, i], b, i]
            pl = plane[b, i]
            s_sel[i] = _clip(s_v if pl == V else (_min2(s_h, s_v) if pl == BOTH else s_h), -1e300, 1e300)
            out.margin[b, i] = s_sel[i] if episode[b, i] else 1e300
        out.main[b] = main[b]
        # leaders (Eq. 38): the S_min member still avoiding; the incumbent kept, or kept within the hysteresis
        for i in range(n):
            g, lead = group[b, i], 0   # not in a group: no members, np.argmin of no candidate is 0
            if g > 0:
                lead = -1
                for j in range(i):     # the group's leader is found once
                    if group[b, j] == g:
                        lead = out.lead[b, j]
                        break
            if lead < 0:
                inc = -1
                for j in range(n):
                    member[j] = group[b, j] == g and episode[b, j]
                    if inc < 0 and member[j] and inp.m_is_lead[b, j]:
                        inc = j
                lead = _argmin_masked(s_sel, member)
                if inc >= 0 and (p.leader == KEPT or (p.leader == HYSTERESIS
                                                      and s_sel[inc] <= s_sel[lead] + p.leader_hysteresis)):
                    lead = inc
            out.lead[b, i] = lead
        any_main = False
        for i in range(n):
            out.in_main[b, i] = group[b, i] == main[b] and episode[b, i] and main[b] > 0
            any_main |= out.in_main[b, i]
        main_lead = _argmin_masked(s_sel, out.in_main[b])
        old = inp.m_main_lead[b]
        if p.leader != EVERY_STEP and old >= 0 and out.in_main[b, old] and (
                p.leader == KEPT or s_sel[old] <= s_sel[main_lead] + p.leader_hysteresis):
            main_lead = old
        out.main_lead[b] = main_lead
        out.m_main_lead[b] = main_lead if (main[b] > 0 and any_main) else -1
        # each UAV's own command (spec 5.6 / 5.7, or the reachable escape's), then the sharing (spec 5.10)
        for i in range(n):
            own_psi[i], own_gam[i] = inp.u_eq23[b, i, 0], inp.u_eq23[b, i, 1]
            if inp.esc[b, i]:
                own_psi[i], own_gam[i] = inp.esc_u[b, i, 0], inp.esc_u[b, i, 1]
            out.is_lead[b, i] = False
        m_plane = (main[b] - 1) // 2
        for i in range(n):
            in_group = group[b, i] > 0
            g_plane = (group[b, i] - 1) // 2
            idle = alive[b, i] and not episode[b, i] and not in_group and not split[b, i] and main[b] > 0
            src = main_lead if idle else out.lead[b, i]
            on_esc = inp.esc[b, i]
            copy_h = ((in_group and g_plane != V) or (idle and m_plane != V)) and not on_esc
            copy_v = ((in_group and g_plane != H) or (idle and m_plane != H)) and not on_esc
            shared_psi[i] = own_psi[src] if copy_h else own_psi[i]
            shared_gam[i] = own_gam[src] if copy_v else own_gam[i]
            if in_group and episode[b, i]:
                out.is_lead[b, out.lead[b, i]] = True
            out.lead_log[b, i] = out.lead[b, i] if in_group else -1
            q = V if plane[b, i] == V else H  # the log's plane: BOTH and IDLE log as H
            out.turn_dir[b, i] = inp.turn[q, b, i] if episode[b, i] else 0
            out.n_intervals[b, i] = inp.n_int[q, b, i]
        # Eq. (44) (spec 5.11): after the first completion, UAVs within d_FS of the first to complete copy it
        first = inp.first[b]
        f_idx = max(first, 0)
        for i in range(n):
            d = _norm3(inp.pos[b, i, 0] - inp.pos[b, f_idx, 0], inp.pos[b, i, 1] - inp.pos[b, f_idx, 1],
                       inp.pos[b, i, 2] - inp.pos[b, f_idx, 2])
            out.d_first[b, i] = d
            friendly = alive[b, i] and first >= 0 and i != first and not episode[b, i] and d <= p.d_fs
            if p.friendly_requires_closing:
                friendly = friendly and d < inp.m_d_first[b, i] and first == inp.m_first[b]
            if p.eq44_leader_free:  # the formation leader copying a follower that tracks a slot on it: both lock
                friendly = friendly and i != inp.lead0[b]
            out.friendly[b, i] = friendly
            out.u[b, i, 0] = shared_psi[f_idx] if friendly else shared_psi[i]
            out.u[b, i, 1] = shared_gam[f_idx] if friendly else shared_gam[i]



# ---------------------------------------------------------------------------------------------------------
# The friendly guard (spec 9.1) and the nominal course's re-entry test: their scalar rules, the array loops of
# baselines.expert_rules and the guard's pass.


@numba.njit(cache=True)
def _dot3(a, b):
    """a . b of two 3-vectors, summed x, y, z in order."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@numba.njit(cache=True)
def _conflict(r, w, radius, horizon, eps):
    """Closing (r.w > 0) with a closest approach nearer than ``radius`` within ``horizon`` s, for the line of
    sight r = p_j - p_i and the relative velocity w = v_i - v_j (3-vectors) [m], [m/s], [s]."""
    rw = _dot3(r, w)
    t_cpa = rw / np.maximum(_dot3(w, w), eps)
    d = (r[0] - w[0] * t_cpa, r[1] - w[1] * t_cpa, r[2] - w[2] * t_cpa)
    return rw > 0.0 and t_cpa < horizon and np.sqrt(_dot3(d, d)) < radius


@numba.njit(cache=True)
def _target(pos, vels, alive, margin, b, i, params):
    """The UAV that UAV i of env b copies to resolve a friendly conflict, or -1 (:func:`friendly_conflicts`):
    vels (V,B,N,3), V = 1 or 2 velocity sets; params = (radius, horizon, eps)."""
    radius, horizon, eps = params
    target, best = -1, np.inf
    for j in range(alive.shape[1]):
        if not (alive[b, i] and alive[b, j] and i != j):
            continue
        m_i, m_j = margin[b, i], margin[b, j]
        if not (m_i > m_j or (m_i == m_j and i > j)):  # of a pair, the less constrained UAV copies
            continue
        if not m_j < best:  # a conflict with j would not replace the target: no need to look
            continue
        r = (pos[b, j, 0] - pos[b, i, 0], pos[b, j, 1] - pos[b, i, 1], pos[b, j, 2] - pos[b, i, 2])
        hit = False
        for v in range(vels.shape[0]):
            w = (vels[v, b, i, 0] - vels[v, b, j, 0], vels[v, b, i, 1] - vels[v, b, j, 1],
                 vels[v, b, i, 2] - vels[v, b, j, 2])
            hit = hit or _conflict(r, w, radius, horizon, eps)
        if hit:  # the first smallest margin (a copied margin is below m_i: not NaN)
            target, best = j, m_j
    return target


@numba.njit(cache=True)
def _friendly_conflicts(pos, vels, alive, margin, params, out):
    """:func:`~baselines.expert_rules.friendly_conflicts` into ``out`` (B,N) int (see :func:`_target`); returns how
    many UAVs have a target (the guard's copies run only then)."""
    n_env, n = alive.shape
    count = 0
    for b in range(n_env):
        for i in range(n):
            out[b, i] = _target(pos, vels, alive, margin, b, i, params)
            count += out[b, i] >= 0
    return count


@numba.njit(cache=True)
def _enters(r, vel, obs_vel, d_g, eps):
    """Whether the UAV velocity ``vel`` puts w = vel - obs_vel inside the cone on ``d_g`` of the line of sight
    ``r`` (3-vectors) [m], [m/s]: closing and a miss distance below d_g."""
    w = (vel[0] - obs_vel[0], vel[1] - obs_vel[1], vel[2] - obs_vel[2])
    c = (r[1] * w[2] - r[2] * w[1], r[2] * w[0] - r[0] * w[2], r[0] * w[1] - r[1] * w[0])   # r x w
    return _dot3(r, w) > 0.0 and np.sqrt(_dot3(c, c)) / np.maximum(np.sqrt(_dot3(w, w)), eps) < d_g


@numba.njit(cache=True)
def _reenters(r, vel, obs_vel, params, out):
    """:func:`~baselines.expert_rules.reenters` into ``out`` (B,N,K) bool: r (B,N,K,3), vel (B,N,3), obs_vel
    (B,K,3); params = (d_g, eps)."""
    d_g, eps = params
    n_env, n, k_n = out.shape
    for b in range(n_env):
        for i in range(n):
            for k in range(k_n):
                out[b, i, k] = _enters(r[b, i, k], vel[b, i], obs_vel[b, k], d_g, eps)


class GuardInputs(NamedTuple):
    """Inputs of :func:`guard_cells`."""

    target: np.ndarray    #: (B,N) int the UAV each would copy (:func:`_friendly_conflicts`), -1 for none
    vel_src: np.ndarray   #: (R,3) velocity of each UAV with a target flying the target's command, in C order [m/s]
    r: np.ndarray         #: (B,N,K,3) lines of sight [m]
    obs_vel: np.ndarray   #: (B,K,3) obstacle velocities [m/s]
    detected: np.ndarray  #: (B,N,K), or (B,1,K) when shared, bool, Eq. (2)
    valid: np.ndarray     #: (B,N,K) bool: a copied command must not enter a detected, valid obstacle's cone
    u: np.ndarray         #: (B,N,2) setpoints (u_psi, u_gamma) before the copies [rad]


class GuardOutputs(NamedTuple):
    """What :func:`guard_cells` writes (B,N)."""

    guard: np.ndarray  #: int64 the UAV each copies, -1 for none (may be ``GuardInputs.target`` itself)
    u: np.ndarray      #: (B,N,2) setpoints (u_psi, u_gamma) after the copies [rad] (not ``GuardInputs.u``)


def guard_cells(inp: GuardInputs, params: tuple, out: GuardOutputs) -> None:
    """The friendly guard's copies (spec 9.1) for every env and UAV into ``out``: a UAV copies its target unless
    flying the target's command would enter a detected, valid obstacle's cone on d_g (:func:`_enters`).
    ``params`` = (d_g, eps)."""
    _guard_cells(tuple(inp), params, tuple(out))


@numba.njit(cache=True)
def _guard_cells(inp_t, params, out_t):
    inp, out = GuardInputs(*inp_t), GuardOutputs(*out_t)
    d_g, eps = params
    n_env, n, k_n = inp.valid.shape
    shared = inp.detected.shape[1] == 1
    r_idx = 0  # vel_src's row of the next UAV with a target
    for b in range(n_env):
        for i in range(n):
            g = inp.target[b, i]
            if g >= 0:
                vel = inp.vel_src[r_idx]
                r_idx += 1
                for k in range(k_n):
                    if (inp.detected[b, 0 if shared else i, k] and inp.valid[b, i, k]
                            and _enters(inp.r[b, i, k], vel, inp.obs_vel[b, k], d_g, eps)):
                        g = -1
                        break
            out.guard[b, i] = g
            src = g if g >= 0 else i
            out.u[b, i, 0], out.u[b, i, 1] = inp.u[b, src, 0], inp.u[b, src, 1]


# ---------------------------------------------------------------------------------------------------------
# The ordered split (Remark 3.3): baselines.expert_rules.ordered_turns' solve, env by env.


@numba.njit(cache=True)
def _block_sum(a, lo, n):
    """NumPy's pairwise sum of a[lo:lo + n], n <= 128: in order below 8 terms, else 8 running sums."""
    if n < 8:
        s = 0.0
        for j in range(n):
            s += a[lo + j]
        return s
    r0, r1, r2, r3, r4, r5, r6, r7 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3], a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    j = 8
    while j < n - n % 8:
        r0, r1, r2, r3 = r0 + a[lo + j], r1 + a[lo + j + 1], r2 + a[lo + j + 2], r3 + a[lo + j + 3]
        r4, r5, r6, r7 = r4 + a[lo + j + 4], r5 + a[lo + j + 5], r6 + a[lo + j + 6], r7 + a[lo + j + 7]
        j += 8
    s = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while j < n:
        s += a[lo + j]
        j += 1
    return s


@numba.njit(cache=True)
def _pairwise_sum(a, lo, n):
    """Sum of a[lo:lo + n] in the order of NumPy's pairwise summation (its ``add.reduce`` over a row): blocks of
    at most 128 (:func:`_block_sum`), above that the two halves (cut at a multiple of 8) summed apart and added.
    NumPy recurses; this walks the same tree with a stack (numba's cache cannot hold a recursive function)."""
    if n <= 128:
        return _block_sum(a, lo, n)
    seg = np.empty((64, 2), np.int64)   # (start, length) of the open nodes, root first
    left = np.empty(64)                 # a node's left half's sum, once done
    done_left = np.zeros(64, np.bool_)
    seg[0, 0], seg[0, 1], depth, value = lo, n, 0, 0.0
    while True:
        m = seg[depth, 1]
        if m > 128:                     # open the left half
            half = m // 2 - (m // 2) % 8
            seg[depth + 1, 0], seg[depth + 1, 1], done_left[depth + 1] = seg[depth, 0], half, False
            depth += 1
            continue
        value = _block_sum(a, seg[depth, 0], m)
        depth -= 1
        while depth >= 0 and done_left[depth]:   # a right half: close its parent
            value = left[depth] + value
            depth -= 1
        if depth < 0:
            return value
        left[depth], done_left[depth] = value, True    # a left half: open the right one
        half = seg[depth, 1] // 2 - (seg[depth, 1] // 2) % 8
        seg[depth + 1, 0], seg[depth + 1, 1] = seg[depth, 0] + half, seg[depth, 1] - half
        done_left[depth + 1] = False
        depth += 1


@numba.njit(cache=True)
def _sorts_before(a, b):
    """NumPy's sort order of two floats: ``a`` strictly before ``b`` (NaN last)."""
    return a < b or (b != b and a == a)


@numba.njit(cache=True)
def _ordered_env(inp, b, buf, flip):
    """:func:`_ordered_turns` for env ``b`` into ``flip[b]`` (zeros on entry, written only where a UAV flips);
    ``buf`` = (trig (N,), y (N,), key (N,), rank (N,), changed (N+1,N)) scratch arrays."""
    pos, psi, part, turn, can, s_own, s_alt = inp
    trig, y, key, rank, changed = buf
    n = psi.shape[1]
    # the participants' mean heading (the sums as NumPy's row sums), and each one's offset left of it
    for i in range(n):
        trig[i] = np.sin(psi[b, i]) if part[b, i] else 0.0
    s_sin = 0.0 + _pairwise_sum(trig, 0, n)
    for i in range(n):
        trig[i] = np.cos(psi[b, i]) if part[b, i] else 0.0
    ref = np.arctan2(s_sin, 0.0 + _pairwise_sum(trig, 0, n))
    c_ref, s_ref = np.cos(ref), np.sin(ref)
    for i in range(n):
        y[i] = c_ref * pos[b, i, 1] - s_ref * pos[b, i, 0] if part[b, i] else -np.inf
        key[i] = -y[i]
    cross = False  # a UAV turning right while a UAV on its right turns left
    for i in range(n):
        for j in range(n):
            cross |= part[b, i] and part[b, j] and y[i] > y[j] and turn[b, i] < 0 and turn[b, j] > 0
    if not cross:  # no valid candidate: nothing changes
        return
    for i in range(n):  # rank 0: leftmost (a stable sort of -y)
        rank[i] = 0
        for j in range(n):
            if _sorts_before(key[j], key[i]) or (j < i and not _sorts_before(key[i], key[j])):
                rank[i] += 1
    best, best_n, best_score = -1, n + 2, 0.0
    for c in range(n + 1):  # candidate c: the c leftmost turn left, the others right
        ok, n_changed, s_min = True, 0, np.inf
        for i in range(n):
            ch = part[b, i] and (1 if rank[i] < c else -1) != turn[b, i]
            changed[c, i] = ch
            ok &= not (ch and not can[b, i])
            n_changed += ch
            if part[b, i]:
                s_min = _min2(s_min, s_alt[b, i] if ch else s_own[b, i])
        if not ok:
            n_changed = n + 1
        score = _clip(s_min, -1e300, 1e300)
        # np.argmax of the scores of the fewest changes (-inf elsewhere): first maximum, a NaN first of all
        if n_changed < best_n or (n_changed == best_n and best_score == best_score
                                  and (score != score or score > best_score)):
            best, best_n, best_score = c, n_changed, score
    if best_n <= n:  # a valid candidate
        for i in range(n):
            flip[b, i] = changed[best, i]


@numba.njit(cache=True)
def _ordered_turns(inp, flip):
    """:func:`~baselines.expert_rules.ordered_turns` into ``flip`` (B,N) bool, zeros on entry: ``inp`` = (pos
    (B,N,3), psi, part, turn, can, s_own, s_alt (B,N)). Only the envs with a participant allowed to flip are
    solved: in the others every candidate would change a UAV that may not."""
    pos, psi, part, turn, can, s_own, s_alt = inp
    n_env, n = psi.shape
    buf = (np.empty(n), np.empty(n), np.empty(n), np.empty(n, np.int64), np.empty((n + 1, n), np.bool_))
    for b in range(n_env):
        solve = False
        for i in range(n):
            solve |= part[b, i] and can[b, i]
        if solve:
            _ordered_env(inp, b, buf, flip)
