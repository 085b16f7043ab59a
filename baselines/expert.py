"""The paper's controller as a batched scripted policy (spec.md section 5).

Collision-cone avoidance (Eq. 7-21) with the exact heading solver, the Lyapunov guidance law
(Eq. 23), the margin S for the choice of plane and direction (Eq. 26, Remarks 3.1-3.2), command
sharing and splitting (Remark 3.3, Eq. 37-43), friendly-collision prevention (Remark 3.4,
Eq. 44), goal tracking and formation keeping (spec 5.12).

The controller reads the world state, not one UAV's observation (Assumption 2: lossless
communication), and is stateful (avoidance latches, completion timers, groups, split flags): it
keeps batched arrays of its own. Everything is batched over (B envs, N UAVs, K obstacles) with no
Python loop over them: NumPy here, and compiled loops in the cone analysis
(:func:`~uav_formation_env.cones.analyze_cones`), ``friendly_conflicts`` and ``reenters``.

The controller's parameters are in :mod:`baselines.expert_config`, its memory and step records in
:mod:`baselines.expert_memory`, its stateless rules in :mod:`baselines.expert_rules`; this module
re-exports their public names.
"""

from __future__ import annotations

import numpy as np

from uav_formation_env.cones import ConeAnalysis, analyze_cones, relative_geometry
from uav_formation_env.config import EnvConfig
from uav_formation_env.dynamics import velocity
from uav_formation_env.geometry import EPS, is_opening, is_threat, norm
from uav_formation_env.guidance import eq23_setpoints, nominal_guidance
from uav_formation_env.state import WorldState

from .expert_config import COMPLETIONS, ESCAPES, HEADING_SOLVERS, LEADERS, VERTICAL_PLANES, ExpertConfig
from .expert_memory import (
    BOTH,
    IDLE,
    LEFT_UP,
    RIGHT_DOWN,
    Command,
    Decision,
    Detection,
    Escape,
    ExpertMemory,
    Friendly,
    Groups,
    H,
    Leaders,
    V,
)
from .expert_rules import best_manoeuvre, friendly_conflicts, groups, ordered_turns, reenters, turn_direction

__all__ = ["BOTH", "COMPLETIONS", "ESCAPES", "H", "HEADING_SOLVERS", "IDLE", "LEADERS", "LEFT_UP", "RIGHT_DOWN",
           "V", "VERTICAL_PLANES", "CollisionConeExpert", "ExpertConfig", "ExpertMemory", "best_manoeuvre",
           "friendly_conflicts", "nominal_guidance", "ordered_turns", "reenters", "turn_direction"]


def pick(a, idx, axis: int) -> np.ndarray:
    """``a`` taken along its two-entry ``axis`` (a side or a plane axis) at ``idx`` (0 or 1), the axis dropped.

    The expert's gathers, as :func:`~uav_formation_env.cones.take_along` but one ``np.where`` (about a
    quarter of ``take_along_axis``'s fixed cost); the expert's side and plane codes are 0 or 1 only.
    """
    return np.where(idx == 0, a.take(0, axis), a.take(1, axis))


class CollisionConeExpert:
    """Batched collision-cone expert. Call :meth:`reset` with the initial state, then :meth:`act`.

    ``act`` returns the Eq. (4) setpoints (B, N, 2) and leaves its decisions in :attr:`info`:
    plane and sides, S_paper (Eq. 26) and S_dec per plane, groups and leaders, split flags,
    friendly-collision activations and the per-(UAV, obstacle) events. Its memory between steps is
    :attr:`memory` (:class:`ExpertMemory`).
    """

    def __init__(self, config: EnvConfig, expert_config: ExpertConfig | None = None):
        self.env_config = config
        self.config = expert_config or ExpertConfig()
        self.info: dict[str, np.ndarray] = {}
        self.memory: ExpertMemory | None = None

    @property
    def _d_g(self) -> float:
        """d_g = m d_C, the radius the cones are built on (spec A15) [m]."""
        return self.config.guidance_margin * self.env_config.sensor.d_c

    # ----------------------------------------------------------------------------------------
    def reset(self, state: WorldState, rows=None) -> None:
        """Clear the controller's memory, for every env or only for the env indices ``rows``."""
        shape = (state.batch_size, state.n_uavs, state.n_obstacles)
        if rows is None or self.memory is None or self.memory.avoiding.shape != shape:
            self.memory = ExpertMemory.new(*shape, state.t)
        else:
            self.memory = self.memory.reset(rows, state.t)

    # ----------------------------------------------------------------------------------------
    def act(self, state: WorldState) -> np.ndarray:
        """Setpoints ``u = (u_psi, u_gamma)`` (B, N, 2) [rad] from the (possibly delayed) state, in spec 5.14's
        order of steps."""
        shape = (state.batch_size, state.n_uavs, state.n_obstacles)
        if self.memory is None or self.memory.avoiding.shape != shape:
            raise RuntimeError("CollisionConeExpert.act: call reset(state) first with a state of "
                               f"this shape; got (B, N, K) = {shape}")
        det = self._detect(state)
        cone = self._cones(state, det)
        dec = self._decide(state, det, cone)
        esc = self._escape(state, det, dec)
        grp = self._group(det, dec)
        lead = self._leaders(det, cone, dec, grp)
        u = self._share(det, grp, lead, esc, self._steer(state, det, cone, dec, esc))
        eq44 = self._eq44(state, det, u)
        u, guard = self._guard(state, det, lead, eq44.u)
        self.info = self._log(det, cone, dec, esc, grp, lead, eq44, guard)
        self._remember(state, det, dec, esc, grp, lead, eq44)
        return np.stack([u.psi, u.gam], axis=-1)

    # ----------------------------------------------------------------------------------------
    def _detect(self, state: WorldState) -> Detection:
        """Spec 5.2-5.3: relative geometry (Eq. 8, 9), detection (Eq. 2, shared per spec A17), threats
        (Eq. 19-21), the latch and the completion (Def. 3.3 plus t_m; "goal_clear" also asks the 5.12
        nominal heading not to turn back in)."""
        c, e, m = self.config, self.env_config, self.memory
        d_c, d_rg = e.sensor.d_c, e.sensor.d_rg
        geo = relative_geometry(state)
        alive = state.alive
        valid = state.obs_mask[:, None, :] & alive[:, :, None]
        detected = (geo.dist < d_rg) & valid                           # Eq. (2)
        if c.shared_detection:
            detected = detected.any(1, keepdims=True)
        threat = detected & valid & (geo.wn > EPS) & is_threat(geo.cphi, geo.dist, geo.phi, d_c)
        new = threat & ~m.avoiding
        avoiding = (m.avoiding & valid) | new                          # a masked slot drops out
        opening = is_opening(geo.cphi)
        elapsed = (state.t - m.t_seen)[:, None, None] * e.dynamics.dt  # decision interval, delay
        timer = np.where(avoiding & opening, m.timer + elapsed, 0.0)
        done = avoiding & opening & (timer >= c.t_m - 1e-9)
        psi_nom, gam_nom = nominal_guidance(state, e, c.freeze_radius)
        if c.completion == "goal_clear":  # no completion while the nominal heading would turn back in
            done &= ~reenters(state, geo, psi_nom, gam_nom, self._d_g) | (geo.dist >= d_rg)
        avoiding &= ~done
        timer = np.where(done, 0.0, timer)
        return Detection(geo, alive, valid, np.argmax(alive, axis=1), detected, new, avoiding, timer, done,
                         avoiding.any(-1), new.any(-1), psi_nom, gam_nom)

    def _cones(self, state: WorldState, det: Detection) -> ConeAnalysis:
        """Spec 5.4-5.8: planes, cones, escape rotations, steering changes and margins S_paper, S_dec."""
        c, e = self.config, self.env_config
        joint = c.escape == "joint" and c.heading_solver == "exact"
        return analyze_cones(state, det.geo, det.avoiding, e.sensor.d_c, self._d_g, e.dynamics, c.heading_solver,
                             c.vertical_plane, det.detected & det.valid if joint else None)

    def _decide(self, state: WorldState, det: Detection, cone: ConeAnalysis) -> Decision:
        """Spec 5.9 decisions at events: plane (Remark 3.1) and side (Remark 3.2), with the side latch,
        the re-latch of an emptied side and the ordered split (:func:`ordered_turns`)."""
        c, m = self.config, self.memory
        s_dec, delta, episode, event = cone.s_dec, cone.delta, det.episode, det.event
        s_best = s_dec.max(1)                                          # (2P,B,N)
        v_ok = s_best[V] > 0
        if c.empty_v_guard:  # S_V = +inf means nothing is on track in V: its escape is sigma = 0
            v_ok &= np.isfinite(s_best[V])
        plane_new = np.where(s_best[H] > 0, H, np.where(v_ok, V, BOTH))
        s_a, s_b = s_dec[:, LEFT_UP], s_dec[:, RIGHT_DOWN]
        with np.errstate(invalid="ignore"):
            tie = (np.abs(s_a - s_b) <= c.tie_tol_s) | (s_a == s_b)
        tie |= cone.use.any(-1) & (np.where(cone.use, cone.aphi, -np.inf).max(-1, initial=-np.inf) <= c.tie_tol_phi)
        d_a, d_b = delta[:, LEFT_UP], delta[:, RIGHT_DOWN]
        tie_side = np.stack([np.where((d_a[H] <= 0) & (d_b[H] > 0), LEFT_UP, RIGHT_DOWN),
                             np.where((d_b[V] >= 0) & (d_a[V] < 0), RIGHT_DOWN, LEFT_UP)])
        side_new = np.where(tie, tie_side, np.where(s_a >= s_b, LEFT_UP, RIGHT_DOWN))
        turn_new = turn_direction(pick(delta, side_new, 1), side_new)
        plane = np.where(episode, np.where(event, plane_new, m.plane), IDLE)
        s_kept, s_other = pick(s_dec, m.side, 1), pick(s_dec, 1 - m.side, 1)          # (2P,B,N)
        if c.side_latch:  # later events keep the latched side unless its margin failed and the other's did not
            failed = (s_kept <= 0) & (s_other > 0)
            decide = event[None] & (~m.episode[None] | failed)                         # per plane
        else:
            decide = np.broadcast_to(event[None], side_new.shape)
        if c.side_relatch:  # an emptied side (its 5.6 fallback can turn the other way) is left at once
            emptied = np.isneginf(s_kept) & (s_other > 0)
            decide = decide | ((episode & m.episode)[None] & emptied)
        side = np.where(decide, side_new, m.side)
        turn = np.where(decide, turn_new, m.turn)
        flip = np.zeros(episode.shape, bool)
        if c.ordered_split and episode.shape[1] > 1:  # no split whose groups turn into each other (Remark 3.3)
            part = episode & (plane == H)
            alt = 1 - side[H]
            turn_alt = turn_direction(pick(delta[H], alt, 0), alt)
            s_alt = pick(s_dec[H], alt, 0)
            can = part & decide[H].any(1, keepdims=True) & (turn_alt != turn[H]) & (s_alt > c.split_margin)
            flip = ordered_turns(state.uav_pos, state.uav_psi, part, turn[H], can,
                                 pick(s_dec[H], side[H], 0), s_alt)
            side[H] = np.where(flip, alt, side[H])
            turn[H] = np.where(flip, turn_alt, turn[H])
        return Decision(plane, side, turn, flip, event & (plane_new == BOTH), s_best, v_ok)

    def _escape(self, state: WorldState, det: Detection, dec: Decision) -> Escape:
        """The reachable escape (spec 9): once the cone law's margin runs short, the label family's best
        manoeuvre (:func:`best_manoeuvre`), kept for the episode and re-planned at events still short."""
        c, m = self.config, self.memory
        esc, esc_u = m.esc & det.episode, m.esc_u
        if c.reachable_escape:
            short = ~((dec.s_best[H] > c.escape_margin) | (dec.v_ok & (dec.s_best[V] > c.escape_margin)))
            plan = det.episode & short & (~esc | det.event)
            if plan.any():
                esc_u = esc_u.copy()
                esc_u[plan] = best_manoeuvre(state, plan, det.detected & det.valid, self.env_config.dynamics,
                                             c.escape_horizon)
            esc |= plan
        return Escape(esc, esc_u)

    def _group(self, det: Detection, dec: Decision) -> Groups:
        """Spec 5.10 grouping at events by (plane, turn) key, splitting (Remark 3.3, Eq. 39-43) and the
        dissolution of groups without avoiding members (:func:`groups`, a compiled loop over envs and UAVs);
        leaders are left to :meth:`_leaders`."""
        m = self.memory
        return Groups(*groups(det.episode, det.event, dec.plane, dec.turn, det.lead0, m.group, m.main, m.split))

    def _leaders(self, det: Detection, cone: ConeAnalysis, dec: Decision, grp: Groups) -> Leaders:
        """Spec 5.10 leaders: S_min of the members still avoiding (Eq. 38), every step, with the leader
        hysteresis, or kept (``leader="kept"``)."""
        c, m, episode, group, main = self.config, self.memory, det.episode, grp.group, grp.main
        env = np.arange(episode.shape[0])
        rows = env[:, None]
        s_own = pick(cone.s_dec, dec.side, 1)                                     # (2P,B,N)
        s_sel = np.where(dec.plane == V, s_own[V], np.where(dec.plane == BOTH, s_own.min(0), s_own[H]))
        s_sel = np.clip(s_sel, -1e300, 1e300)
        same = (group[:, :, None] == group[:, None, :]) & (group > 0)[:, :, None]
        members = same & episode[:, None, :]                                      # (B,i,j)
        lead = np.argmin(np.where(members, s_sel[:, None, :], np.inf), axis=-1)
        in_main = (group == main[:, None]) & episode & (main > 0)[:, None]
        main_lead = np.argmin(np.where(in_main, s_sel, np.inf), axis=-1)
        if c.leader == "kept":  # an incumbent leader still avoiding in the group stays leader
            incumbent = members & m.is_lead[:, None, :]
            lead = np.where(incumbent.any(-1), np.argmax(incumbent, axis=-1), lead)
            keep_main = (m.main_lead >= 0) & in_main[env, np.maximum(m.main_lead, 0)]
            main_lead = np.where(keep_main, m.main_lead, main_lead)
        elif c.leader_hysteresis > 0:  # the incumbent stays unless another member's margin is lower by the hysteresis
            incumbent = members & m.is_lead[:, None, :]
            inc = np.argmax(incumbent, axis=-1)
            lead = np.where(incumbent.any(-1) & (s_sel[rows, inc] <= s_sel[rows, lead] + c.leader_hysteresis),
                            inc, lead)
            old = np.maximum(m.main_lead, 0)
            keep_main = ((m.main_lead >= 0) & in_main[env, old]
                         & (s_sel[env, old] <= s_sel[env, main_lead] + c.leader_hysteresis))
            main_lead = np.where(keep_main, m.main_lead, main_lead)
        return Leaders(s_sel, lead, main_lead, in_main)

    def _steer(self, state: WorldState, det: Detection, cone: ConeAnalysis, dec: Decision, esc: Escape) -> Command:
        """Spec 5.6 / 5.7: the avoidance override of the nominal angles in the latched plane, then Eq. (23);
        a UAV on its reachable escape flies the manoeuvre's setpoints."""
        g_max = self.env_config.dynamics.gamma_max
        avoid_h = (dec.plane == H) | (dec.plane == BOTH)
        avoid_v = (dec.plane == V) | (dec.plane == BOTH)
        delta = pick(cone.delta, dec.side, 1)                                     # (2P,B,N)
        psi_hat = np.where(avoid_h, state.uav_psi + delta[H], det.psi_nom)
        gam_hat = np.where(avoid_v, np.clip(state.uav_gamma + delta[V], -g_max, g_max), det.gam_nom)
        u_psi, u_gam = np.moveaxis(eq23_setpoints(state, psi_hat, gam_hat, self.config, self.env_config), -1, 0)
        return Command(np.where(esc.on, esc.u[..., 0], u_psi), np.where(esc.on, esc.u[..., 1], u_gam))

    def _share(self, det: Detection, grp: Groups, lead: Leaders, esc: Escape, u: Command) -> Command:
        """Spec 5.10 sharing: members copy their group leader, idle members the main group's leader (not
        a UAV on its reachable escape)."""
        in_group = grp.group > 0
        g_plane = (grp.group - 1) // 2
        idle = det.alive & ~det.episode & ~in_group & ~grp.split & (grp.main > 0)[:, None]
        m_plane = ((grp.main - 1) // 2)[:, None]
        src = np.where(idle, lead.main_lead[:, None], lead.lead)
        copy_h = (in_group & (g_plane != V)) | (idle & (m_plane != V))
        copy_v = (in_group & (g_plane != H)) | (idle & (m_plane != H))
        copy_h &= ~esc.on
        copy_v &= ~esc.on
        rows = np.arange(src.shape[0])[:, None]
        return Command(np.where(copy_h, u.psi[rows, src], u.psi), np.where(copy_v, u.gam[rows, src], u.gam))

    def _eq44(self, state: WorldState, det: Detection, u: Command) -> Friendly:
        """Spec 5.11 friendly-collision prevention (Remark 3.4, Eq. 44): after the first completion, UAVs
        within d_FS of the first to complete copy its command."""
        c, m, episode, alive = self.config, self.memory, det.episode, det.alive
        b, n = episode.shape
        env = np.arange(b)
        first = np.where(episode.any(1) & ~m.episode.any(1), -1, m.first)
        ended = m.episode & ~episode & alive
        first = np.where((first < 0) & ended.any(1), np.argmax(ended, axis=1), first)
        f_idx = np.maximum(first, 0)
        d_first = norm(state.uav_pos - state.uav_pos[env, f_idx][:, None])
        friendly = (alive & (first >= 0)[:, None] & (np.arange(n) != first[:, None]) & ~episode
                    & (d_first <= self.env_config.formation.d_fs))
        if c.friendly_requires_closing:
            friendly &= (d_first < m.d_first) & (first == m.first)[:, None]
        if c.eq44_leader_free:  # the formation leader copying a follower that tracks a slot on it: both lock
            friendly &= np.arange(n) != det.lead0[:, None]
        u = Command(np.where(friendly, u.psi[env, f_idx][:, None], u.psi),
                    np.where(friendly, u.gam[env, f_idx][:, None], u.gam))
        return Friendly(u, friendly, first, d_first)

    def _guard(self, state: WorldState, det: Detection, lead: Leaders, u: Command) -> tuple[Command, np.ndarray]:
        """The friendly guard (spec 9.1, :func:`friendly_conflicts`): the more constrained UAV of a
        conflicting pair keeps its command, the other copies it unless that enters a detected obstacle's
        cone. Returns the setpoints and (B,N) the UAV each copies, -1 for none."""
        c, (b, n) = self.config, det.episode.shape
        guard = np.full((b, n), -1)
        if not (c.friendly_guard and n > 1):
            return u, guard
        rows = np.arange(b)[:, None]
        vel_cmd = velocity(state.uav_speed, u.psi, u.gam) if c.guard_commanded else None
        guard = friendly_conflicts(state.uav_pos, det.geo.vel, det.alive, np.where(det.episode, lead.s_sel, 1e300),
                                   c.guard_radius, c.guard_horizon, vel_cmd)
        src = np.maximum(guard, 0)
        blocked = (reenters(state, det.geo, u.psi[rows, src], u.gam[rows, src], self._d_g)
                   & det.detected & det.valid).any(-1)
        guard = np.where(blocked, -1, guard)
        src = np.maximum(guard, 0)
        copy = guard >= 0
        return Command(np.where(copy, u.psi[rows, src], u.psi), np.where(copy, u.gam[rows, src], u.gam)), guard

    def _remember(self, state: WorldState, det: Detection, dec: Decision, esc: Escape, grp: Groups, lead: Leaders,
                  eq44: Friendly) -> None:
        """The memory for the next step (replaced, never written into: :attr:`info` shares its arrays)."""
        n = det.episode.shape[1]
        in_group = grp.group > 0
        is_lead = ((lead.lead[:, :, None] == np.arange(n)) & in_group[:, :, None] & det.episode[:, :, None]).any(1)
        self.memory = ExpertMemory(
            avoiding=det.avoiding, timer=det.timer, episode=det.episode, plane=dec.plane, side=dec.side,
            turn=dec.turn, group=grp.group, main=grp.main, split=grp.split, is_lead=is_lead,
            main_lead=np.where((grp.main > 0) & lead.in_main.any(-1), lead.main_lead, -1), first=eq44.first,
            d_first=eq44.d_first, t_seen=state.t.copy(), esc=esc.on, esc_u=esc.u)

    @staticmethod
    def _log(det: Detection, cone: ConeAnalysis, dec: Decision, esc: Escape, grp: Groups, lead: Leaders,
             eq44: Friendly, guard: np.ndarray) -> dict[str, np.ndarray]:
        """:attr:`info`: the step's decisions and events (spec 5.14's log)."""
        plane_idx = np.where(dec.plane == V, V, H)
        return {
            "plane": dec.plane, "side_h": dec.side[H], "side_v": dec.side[V],
            "turn_dir": np.where(det.episode, pick(dec.turn, plane_idx, 0), 0),
            "episode": det.episode, "detected": np.broadcast_to(det.detected, det.avoiding.shape),
            "avoiding": det.avoiding, "decide": det.new, "done": det.done,
            "unavoidable": dec.unavoidable, "S_paper_h": cone.s_paper[H], "S_paper_v": cone.s_paper[V],
            "S_dec": np.moveaxis(cone.s_dec, (0, 1), (2, 3)), "delta": np.moveaxis(cone.delta, (0, 1), (2, 3)),
            "phi_s_h": cone.phi_s[H], "n_intervals": pick(cone.n_int, plane_idx, 0),
            "group": grp.group, "lead": np.where(grp.group > 0, lead.lead, -1), "main": grp.main,
            "split": grp.split, "friendly_active": eq44.active, "first_done": eq44.first,
            "friendly_guard": guard, "reachable_escape": esc.on, "split_flip": dec.flip,
        }
