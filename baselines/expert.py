"""The paper's controller as a batched scripted policy (spec.md section 5).

Collision-cone avoidance (Eq. 7-21) with the exact heading solver, the Lyapunov guidance law
(Eq. 23), the margin S for the choice of plane and direction (Eq. 26, Remarks 3.1-3.2), command
sharing and splitting (Remark 3.3, Eq. 37-43), friendly-collision prevention (Remark 3.4,
Eq. 44), goal tracking and formation keeping (spec 5.12).

The controller reads the world state, not one UAV's observation (Assumption 2: lossless
communication), and is stateful (avoidance latches, completion timers, groups, split flags): it
keeps batched arrays of its own. Everything is batched over (B envs, N UAVs, K obstacles) with no
Python loop over them: NumPy here, and compiled loops in the cone analysis
(:func:`~uav_formation_env.cones.analyze_cones`), ``friendly_conflicts``, ``reenters`` and the decision's
bookkeeping (:mod:`baselines.expert_kernels`: spec 5.9 in one pass, 5.10-5.11 in another).

The controller's parameters are in :mod:`baselines.expert_config`, its memory and step records in
:mod:`baselines.expert_memory`, its stateless rules in :mod:`baselines.expert_rules`, its compiled passes in
:mod:`baselines.expert_kernels`; this module
re-exports their public names.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import numpy as np

from uav_formation_env.cones import ConeAnalysis, analyze_cones, detection_geometry
from uav_formation_env.config import EnvConfig
from uav_formation_env.dynamics import velocity
from uav_formation_env.geometry import EPS
from uav_formation_env.guidance import eq23_setpoints, nominal_flight, nominal_guidance
from uav_formation_env.state import WorldState

from .expert_config import COMPLETIONS, ESCAPES, HEADING_SOLVERS, LEADERS, VERTICAL_PLANES, ExpertConfig
from .expert_kernels import (
    EVERY_STEP,
    HYSTERESIS,
    KEPT,
    CommandInputs,
    CommandOutputs,
    CommandParams,
    DecideInputs,
    DecideOutputs,
    DecideParams,
    DetectInputs,
    DetectOutputs,
    DetectParams,
    GuardInputs,
    GuardOutputs,
    _friendly_conflicts,
    command_cells,
    decide_cells,
    detect_cells,
    guard_cells,
)
from .expert_memory import (
    BOTH,
    IDLE,
    LEFT_UP,
    RIGHT_DOWN,
    Command,
    Decision,
    Detection,
    Escape,
    ExpertLog,
    ExpertMemory,
    H,
    V,
)
from .expert_rules import best_manoeuvre, friendly_conflicts, ordered_turns, reenters, turn_direction

__all__ = ["BOTH", "COMPLETIONS", "ESCAPES", "H", "HEADING_SOLVERS", "IDLE", "LEADERS", "LEFT_UP", "RIGHT_DOWN",
           "V", "VERTICAL_PLANES", "CollisionConeExpert", "ExpertConfig", "ExpertMemory", "best_manoeuvre",
           "friendly_conflicts", "nominal_guidance", "ordered_turns", "reenters", "turn_direction"]


#: :attr:`CollisionConeExpert.info`'s keys, in order, and those computed on their first read (no decision reads them)
LOG_KEYS = ("plane", "side_h", "side_v", "turn_dir", "episode", "detected", "avoiding", "decide", "done", "unavoidable",
            "S_paper_h", "S_paper_v", "S_dec", "delta", "phi_s_h", "n_intervals", "group", "lead", "main", "split",
            "friendly_active", "first_done", "friendly_guard", "reachable_escape", "split_flip")
LOG_MARGINS = ("S_paper_h", "S_paper_v", "phi_s_h")


class _AnalysedState(NamedTuple):
    """The state arrays the cone analysis reads, copied for :attr:`CollisionConeExpert.info`'s margins."""

    batch_size: int
    n_uavs: int
    n_obstacles: int
    uav_psi: np.ndarray
    uav_gamma: np.ndarray
    uav_speed: np.ndarray
    obs_mask: np.ndarray
    alive: np.ndarray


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
        self.info: ExpertLog | dict[str, np.ndarray] = {}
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
        cone, log_inputs = self._cones(state, det)
        dec, esc, first, hat = self._decide(state, det, cone)
        cmd = self._command(state, det, cone, dec, esc, first, hat)
        u, guard = self._guard(state, det, cmd)
        # a partial of a static method, not a closure over self: the log pickles and holds no reference cycle
        self.info = ExpertLog(self._log(det, cone, dec, esc, cmd, first, guard), LOG_MARGINS,
                              functools.partial(CollisionConeExpert._log_margins, *log_inputs), LOG_KEYS)
        self._remember(state, det, dec, esc, cmd, first)
        return u

    # ----------------------------------------------------------------------------------------
    def _detect(self, state: WorldState) -> Detection:
        """Spec 5.2-5.3: relative geometry (Eq. 8, 9), detection (Eq. 2, shared per spec A17), threats
        (Eq. 19-21), the latch and the completion (Def. 3.3 plus t_m; "goal_clear" also asks the 5.12
        nominal heading not to turn back in).

        The nominal angles with their velocity and the state's (:func:`~uav_formation_env.guidance.nominal_flight`),
        the geometry with its threat and opening tests (:func:`~uav_formation_env.cones.detection_geometry`, lean:
        ``geo.phi`` and the threat test only where read), then
        the latch, the timers and the completions with their re-entry test
        (:func:`~baselines.expert_kernels.detect_cells`): three compiled passes."""
        c, e, m = self.config, self.env_config, self.memory
        b, n, k = state.batch_size, state.n_uavs, state.n_obstacles
        psi_nom, gam_nom, vel_nom, vel = nominal_flight(state, e, c.freeze_radius)
        geo, threat, opening = detection_geometry(state, e.sensor.d_c, vel, lean=True)   # read on valid cells
        goal_clear = c.completion == "goal_clear"
        cells = np.empty((4, b, n, k), bool)      # one block for the (B,N,K) flags: valid, new, avoiding, done
        out = DetectOutputs(cells[0], np.empty((b, 1 if c.shared_detection else n, k), bool), cells[1], cells[2],
                            np.empty((b, n, k)), cells[3], np.empty((b, n), bool), np.empty((b, n), bool),
                            np.empty(b, np.int64))
        elapsed = (state.t - m.t_seen) * e.dynamics.dt                  # decision interval, delay
        detect_cells(DetectInputs(geo.dist, threat, opening, geo.r, vel_nom,
                                  np.asarray(state.obs_vel, dtype=float), state.obs_mask, state.alive, m.avoiding,
                                  m.timer, elapsed),
                     DetectParams(float(e.sensor.d_rg), c.t_m - 1e-9, c.shared_detection, goal_clear,
                                  float(self._d_g), EPS), out)
        return Detection(geo, state.alive, out.valid, out.lead0, out.detected, out.new, out.avoiding, out.timer,
                         out.done, out.episode, out.event, psi_nom, gam_nom)

    def _cones(self, state: WorldState, det: Detection) -> tuple[ConeAnalysis, tuple]:
        """Spec 5.4-5.8: planes, cones, escape rotations, steering changes and margins S_dec (a lean analysis: only
        the cells the decisions read; S_paper NaN). Also the inputs of the analysis, kept for :attr:`info`'s
        S_paper and angles (:meth:`_log_margins`): the state's arrays it reads are copied (a reset writes into the
        env's), the geometry and masks are this decision's own."""
        c, e = self.config, self.env_config
        joint = c.escape == "joint" and c.heading_solver == "exact"
        # the joint heading of the UAVs whose steering change is read: in an episode or at an event
        block = det.detected & det.valid & (det.episode | det.event)[..., None] if joint else None
        args = (det.geo, det.avoiding, e.sensor.d_c, self._d_g, e.dynamics, c.heading_solver, c.vertical_plane, block)
        cone = analyze_cones(state, *args, full=False, margins=False)
        kept = _AnalysedState(state.batch_size, state.n_uavs, state.n_obstacles, state.uav_psi.copy(),
                              state.uav_gamma.copy(), state.uav_speed.copy(), state.obs_mask.copy(), state.alive.copy())
        return cone, (kept, *args)

    @staticmethod
    def _log_margins(state, *args) -> dict[str, np.ndarray]:
        """:attr:`info`'s S_paper per plane and heading-plane phi_s: the lean analysis with its margins (Eq. 26 on the
        alive UAVs' real closing cells, the angles on their real slots; NaN elsewhere), on the kept inputs."""
        cone = analyze_cones(state, *args, full=False, margins=True)
        return {"S_paper_h": cone.s_paper[H], "S_paper_v": cone.s_paper[V], "phi_s_h": cone.phi_s[H]}

    def _decide(self, state: WorldState, det: Detection,
                cone: ConeAnalysis) -> tuple[Decision, Escape, np.ndarray, Command]:
        """Spec 5.9 decisions at events: plane (Remark 3.1) and side (Remark 3.2), with the side latch, the re-latch
        of an emptied side and the ordered split (:func:`ordered_turns`); the reachable escape (spec 9): once the
        cone law's margin runs short, the label family's best manoeuvre (:func:`best_manoeuvre`), kept for the
        episode and re-planned at events still short; Eq. (44)'s first UAV to complete (B,); and the desired angles
        of spec 5.6 / 5.7 (B,N): in a plane avoided the override of the current angle on the side chosen (after the
        ordered split), else the nominal one.

        One compiled pass (:func:`~baselines.expert_kernels.decide_cells`); the ordered split's solve and the
        manoeuvre run in NumPy for the few UAVs that need them."""
        c, m, (b, n) = self.config, self.memory, det.episode.shape
        # one new block a dtype, cut into the outputs (fresh each decision: info and the memory keep them)
        fl, it, tf = np.empty((7, b, n)), np.empty((6, b, n), np.int64), np.empty((6, b, n), bool)
        out = DecideOutputs(it[0], it[1:3], it[3:5], tf[0], fl[0:2], tf[1], tf[2], tf[3], fl[2], fl[3], it[5], tf[4],
                            tf[5], np.empty(b, np.int64), fl[4], fl[5], fl[6])
        n_can, n_plan = decide_cells(DecideInputs(cone.s_dec, cone.delta, cone.use, cone.aphi, det.episode, det.event,
                                                  det.alive, m.plane, m.side, m.turn, m.episode, m.esc, m.first,
                                                  det.psi_nom, det.gam_nom, state.uav_psi, state.uav_gamma),
                                     DecideParams(c.empty_v_guard, float(c.tie_tol_s), float(c.tie_tol_phi),
                                                  c.side_latch, c.side_relatch, c.ordered_split and n > 1,
                                                  float(c.split_margin), c.reachable_escape, float(c.escape_margin),
                                                  float(self.env_config.dynamics.gamma_max)), out)
        side, turn, flip, psi_hat = out.side, out.turn, np.zeros((b, n), bool), out.psi_hat
        if n_can:  # no split whose groups turn into each other (Remark 3.3)
            flip = ordered_turns(state.uav_pos, state.uav_psi, out.part, turn[H], out.can, out.s_own, out.s_alt)
            side[H] = np.where(flip, 1 - side[H], side[H])
            turn[H] = np.where(flip, out.turn_alt, turn[H])
            psi_hat = np.where(flip, out.psi_alt, psi_hat)
        esc_u = m.esc_u
        if n_plan:
            esc_u = esc_u.copy()
            esc_u[out.plan] = best_manoeuvre(state, out.plan, det.detected & det.valid, self.env_config.dynamics,
                                             c.escape_horizon)
        return (Decision(out.plane, side, turn, flip, out.unavoidable, out.s_best, out.v_ok), Escape(out.esc, esc_u),
                out.first, Command(psi_hat, out.gam_hat))

    def _command(self, state: WorldState, det: Detection, cone: ConeAnalysis, dec: Decision, esc: Escape,
                 first: np.ndarray, hat: Command) -> CommandOutputs:
        """Spec 5.10 groups at events by (plane, turn) key with splitting (Remark 3.3, Eq. 39-43) and dissolution;
        leaders, S_min of the members still avoiding (Eq. 38), every step, with the leader hysteresis or kept;
        each UAV's command (spec 5.6 / 5.7: the avoidance override of the nominal angles in the latched plane,
        then Eq. 23; a UAV on its reachable escape flies the manoeuvre's setpoints); the sharing (members copy
        their group leader, idle members the main group's leader, not a UAV on its reachable escape); and Eq. (44)
        (spec 5.11, Remark 3.4: after the first completion, UAVs within d_FS of the first to complete copy it).

        One compiled pass (:func:`~baselines.expert_kernels.command_cells`), the distances to the first UAV to
        complete included, after one NumPy call: the Eq. (23) setpoints (:func:`eq23_setpoints`, where Eq. 23 is
        written) of the desired angles ``hat`` from :meth:`_decide`."""
        c, e, m, (b, n) = self.config, self.env_config, self.memory, det.episode.shape
        leader = KEPT if c.leader == "kept" else (HYSTERESIS if c.leader_hysteresis > 0 else EVERY_STEP)
        params = CommandParams(leader, float(c.leader_hysteresis), float(e.formation.d_fs),
                               c.friendly_requires_closing, c.eq44_leader_free)
        # one new block a dtype, cut into the outputs (fresh each decision: info and the memory keep them)
        fl, it, tf = np.empty((3, b, n)), np.empty((5, b, n), np.int64), np.empty((4, b, n), bool)
        envs = np.empty((3, b), np.int64)
        out = CommandOutputs(it[0], envs[0], tf[0], fl[0], it[1], envs[1], tf[1], fl[1], np.empty((b, n, 2)), tf[2],
                             tf[3], envs[2], it[2], it[3], it[4], fl[2])
        command_cells(CommandInputs(cone.s_dec, cone.n_int, dec.plane, dec.side, dec.turn, det.episode, det.event,
                                    det.alive, det.lead0, eq23_setpoints(state, hat.psi, hat.gam, c, e),
                                    esc.on, esc.u, first, state.uav_pos, m.group, m.main, m.split, m.is_lead,
                                    m.main_lead, m.first, m.d_first), params, out)
        return out

    def _guard(self, state: WorldState, det: Detection, cmd: CommandOutputs) -> tuple[np.ndarray, np.ndarray]:
        """The friendly guard (spec 9.1, :func:`friendly_conflicts`): the more constrained UAV of a
        conflicting pair keeps its command, the other copies it unless that enters a detected obstacle's
        cone (:func:`~baselines.expert_kernels.guard_cells`, run only when some UAV has a conflict). Returns the
        setpoints (B,N,2) [rad] and (B,N) the UAV each copies, -1 for none."""
        c, (b, n) = self.config, det.episode.shape
        guard = np.full((b, n), -1)
        if not (c.friendly_guard and n > 1):
            return cmd.u, guard
        vel_cmd = velocity(state.uav_speed, cmd.u[..., 0], cmd.u[..., 1]) if c.guard_commanded else None
        vels = det.geo.vel[None] if vel_cmd is None else np.stack((det.geo.vel, vel_cmd))
        if not _friendly_conflicts(state.uav_pos, vels, det.alive, cmd.margin,
                                   (float(c.guard_radius), float(c.guard_horizon), EPS), guard):
            return cmd.u, guard         # no conflict: every UAV keeps its command
        bi, ni = np.nonzero(guard >= 0)   # the trigonometry of the copying UAVs only
        si = guard[bi, ni]
        vel_src = velocity(state.uav_speed[bi, ni], cmd.u[bi, si, 0], cmd.u[bi, si, 1])
        out = GuardOutputs(guard, np.empty((b, n, 2)))
        guard_cells(GuardInputs(guard, vel_src, det.geo.r, np.asarray(state.obs_vel, dtype=float), det.detected,
                                det.valid, cmd.u), (float(self._d_g), EPS), out)
        return out.u, out.guard

    def _remember(self, state: WorldState, det: Detection, dec: Decision, esc: Escape, cmd: CommandOutputs,
                  first: np.ndarray) -> None:
        """The memory for the next step (replaced, never written into: :attr:`info` shares its arrays)."""
        self.memory = ExpertMemory(
            avoiding=det.avoiding, timer=det.timer, episode=det.episode, plane=dec.plane, side=dec.side,
            turn=dec.turn, group=cmd.group, main=cmd.main, split=cmd.split, is_lead=cmd.is_lead,
            main_lead=cmd.m_main_lead, first=first, d_first=cmd.d_first, t_seen=state.t.copy(), esc=esc.on, esc_u=esc.u)

    @staticmethod
    def _log(det: Detection, cone: ConeAnalysis, dec: Decision, esc: Escape, cmd: CommandOutputs, first: np.ndarray,
             guard: np.ndarray) -> dict[str, np.ndarray]:
        """:attr:`info`: the step's decisions and events (spec 5.14's log), but for the keys of ``LOG_MARGINS``."""
        return {
            "plane": dec.plane, "side_h": dec.side[H], "side_v": dec.side[V], "turn_dir": cmd.turn_dir,
            "episode": det.episode, "detected": np.broadcast_to(det.detected, det.avoiding.shape),
            "avoiding": det.avoiding, "decide": det.new, "done": det.done,
            "unavoidable": dec.unavoidable,
            "S_dec": cone.s_dec.transpose(2, 3, 0, 1), "delta": cone.delta.transpose(2, 3, 0, 1),   # (B,N,P,s)
            "n_intervals": cmd.n_intervals,
            "group": cmd.group, "lead": cmd.lead_log, "main": cmd.main,
            "split": cmd.split, "friendly_active": cmd.friendly, "first_done": first,
            "friendly_guard": guard, "reachable_escape": esc.on, "split_flip": dec.flip,
        }
