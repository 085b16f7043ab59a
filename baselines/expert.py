"""The paper's controller as a batched scripted policy (spec.md section 5).

Collision-cone avoidance (Eq. 7-21) with the exact heading solver, the Lyapunov guidance law
(Eq. 23), the margin S for the choice of plane and direction (Eq. 26, Remarks 3.1-3.2), command
sharing and splitting (Remark 3.3, Eq. 37-43), friendly-collision prevention (Remark 3.4,
Eq. 44), goal tracking and formation keeping (spec 5.12).

The controller reads the world state, not one UAV's observation (Assumption 2: lossless
communication), and is stateful (avoidance latches, completion timers, groups, split flags): it
keeps batched arrays of its own. Everything is vectorised over (B envs, N UAVs, K obstacles);
the only Python loops are over the K cone-merge passes of :func:`escape_union`.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import NamedTuple

import numpy as np

from uav_formation_env.cones import ConeAnalysis, Geometry, analyze_cones, relative_geometry, take_along
from uav_formation_env.config import EnvConfig, check_bool, is_real
from uav_formation_env.dynamics import velocity
from uav_formation_env.geometry import EPS, is_opening, is_threat, norm
from uav_formation_env.guidance import NominalGains, eq23_setpoints, nominal_guidance
from uav_formation_env.reachability import best_separation, manoeuvres
from uav_formation_env.state import WorldState

#: Plane codes of the latched decision (-1: not avoiding).
IDLE, H, V, BOTH = -1, 0, 1, 2
#: Side codes on a plane's side axis: the left / up escape (sigma_L >= 0) and right / down.
LEFT_UP, RIGHT_DOWN = 0, 1
HEADING_SOLVERS = ("exact", "rotate_sigma")
VERTICAL_PLANES = ("xz", "relvel")
#: Values of the resolution flags (docs/expert.md); the last of each is the spec's section 5.
COMPLETIONS = ("goal_clear", "paper")
ESCAPES = ("joint", "most_demanding")
LEADERS = ("kept", "every_step")


@dataclass(frozen=True)
class ExpertConfig(NominalGains):
    """Parameters of the paper's controller (spec.md section 2 defaults; the Eq. 23 gains k_psi, k_gamma and
    the freeze radius are :class:`~uav_formation_env.guidance.NominalGains`').

    Twelve fields resolve what the paper leaves open and spec 5 got wrong (spec 9.1-9.2, docs/expert.md);
    :meth:`paper` sets all twelve back to spec section 5 (eleven of them differ from the default):

    * ``completion``: "goal_clear", an obstacle completes (Def. 3.3 plus t_m) only once the nominal
      heading would not put w back into its cone on d_g, or once it is beyond d_RG; until then the
      UAV holds its heading (no turn-back cycles). "paper": after t_m of opening (5.3).
    * ``escape``: "joint", the heading nearest the current one on the side that clears the cones of
      every detected obstacle at once (:func:`~uav_formation_env.cones.joint_heading_change`, exact
      solver only); "most_demanding": the obstacle needing the largest change (5.6).
    * ``side_latch``: the side is chosen at the event that starts a UAV's avoidance episode and
      kept until it ends; a later event re-chooses it only when the kept side's S_dec is <= 0 and
      the other side's is > 0. False: it is re-chosen at every decision event (5.9).
    * ``leader``: "every_step", S_min re-evaluated every step (5.10, kept as the default: with the
      other resolutions on it was far better on the validation set); "kept", a group leader stays
      until its avoidance ends or it leaves the group.
    * ``leader_hysteresis`` (with "every_step"): the incumbent group (and main-group) leader stays
      unless another member's margin S is lower by more than this [m]; two members with nearly equal
      S no longer trade the leadership, and the command their group copies, every step. 0: spec 5.10.
    * ``empty_v_guard``: plane V is chosen only when some obstacle is on track in V (an escape
      exists there); otherwise H is flown and the decision flagged unavoidable. False: S_V = +inf
      with nothing on track picks V, whose sigma is 0 (5.9).
    * ``friendly_guard``: at any time, of two UAVs closing to a miss distance below ``guard_radius``
      within ``guard_horizon`` s, the one with the larger obstacle margin copies the other's command
      (:func:`friendly_conflicts`), unless that command would put it into a detected obstacle's cone.
      False: only Eq. 44, which acts after a completion (5.11; spec 9.1 asks for a guard during it).
      ``guard_commanded``: the look-ahead also uses the velocities of the UAVs' own commands, not only
      the current ones: a copier whose own command still turns into the other keeps copying (with the
      current velocities alone, the copy ends the predicted conflict, the UAV turns back the next
      decision and the guard toggles every decision while the pair closes).
    * ``eq44_leader_free``: Eq. 44 never makes the formation leader copy a follower. Under 5.11 a
      leader within d_FS of a follower that completed first copies it while the follower tracks its
      slot on the leader: both fly straight on, the leader never returns to its goal (time-outs).
    * ``side_relatch``: during an episode, a latched side whose S_dec became -inf (no clear heading on
      it: its spec 5.6 fallback change can turn the other way, and the heading alternates between the
      two every decision) is re-chosen at once when the other side's S_dec is > 0. False: only at events.
    * ``reachable_escape``: once, during an avoidance episode, no plane's best S_dec exceeds
      ``escape_margin`` (the cone law's escape is running out: a faster obstacle sweeps its cone over
      the UAV, spec 9), the UAV flies the manoeuvre of the avoidability label's family
      (:func:`~uav_formation_env.reachability.manoeuvres`: turn or climb at the rate limit to a fixed
      target, then hold) with the largest predicted minimum distance to its detected obstacles over
      ``escape_horizon`` s (:func:`best_manoeuvre`), and keeps it until the episode ends; a decision
      event with the margin still short re-plans it. False: the cone law only (5.6-5.9).
    * ``ordered_split``: the groups of a split (Remark 3.3) choose their turns independently, and a UAV
      on the left turning right while one on its right turns left closes the two. At any step where a
      UAV of the env (re)chooses its side, if the turns of the UAVs avoiding in H cross, the fewest of
      them (latched or not) take their other side (only a side with S_dec > ``split_margin`` and the
      other turn direction) so that the turns are ordered like the UAVs' lateral positions
      (:func:`ordered_turns`). False: spec 5.9-5.10.
    """

    guidance_margin: float = 1.05    #: d_g = m d_C, the radius the cones are built on (spec A15)
    t_m: float = 5.0                 #: completion time margin of Def. 3.3 [s]
    heading_solver: str = "exact"    #: "exact" (spec 5.6) or "rotate_sigma" (paper-literal ablation)
    shared_detection: bool = True    #: a detection by one UAV is a detection by all (spec A17)
    tie_tol_s: float = 1.0           #: |S_L - S_R| below this is the symmetric case [m]
    tie_tol_phi: float = 1e-6        #: |phi_s| below this is the symmetric case [rad]
    vertical_plane: str = "xz"       #: "xz" (paper) or "relvel" (general headings)
    friendly_requires_closing: bool = False  #: Eq. (44) only while the pair is closing
    completion: str = "goal_clear"   #: "goal_clear" or "paper" (spec 5.3), see the class docstring
    escape: str = "joint"            #: "joint" or "most_demanding" (spec 5.6)
    side_latch: bool = True          #: side kept for the whole avoidance episode (False: spec 5.9)
    leader: str = "every_step"       #: "every_step" (spec 5.10) or "kept" (worse on validation, docs/expert.md)
    empty_v_guard: bool = True       #: no V decision without an obstacle on track in V (False: spec 5.9)
    friendly_guard: bool = True      #: UAV-UAV conflicts are resolved at any time, not only by Eq. 44 (spec 9.1)
    eq44_leader_free: bool = True    #: Eq. (44) never makes the formation leader copy (False: spec 5.11)
    guard_radius: float = 1500.0     #: friendly guard: a pair whose miss distance falls below this is in conflict [m]
    guard_horizon: float = 90.0      #: friendly guard: ... within this time to closest approach [s]
    guard_commanded: bool = True     #: friendly guard: also look ahead with the commanded velocities (False: current)
    leader_hysteresis: float = 500.0 #: S_min leader kept unless another member's S is lower by this [m] (0: spec 5.10)
    side_relatch: bool = True        #: a latched side whose escape became empty is re-chosen at once (False: at events)
    reachable_escape: bool = True    #: no cone escape: fly the label family's best manoeuvre (False: spec 5.6-5.9)
    escape_horizon: float = 300.0    #: reachable escape: look-ahead of the predicted minimum distance [s]
    escape_margin: float = 1000.0    #: reachable escape: flown once no plane's best S_dec exceeds this [m]
    ordered_split: bool = True       #: a split's turns are ordered like the UAVs' lateral positions (False: 5.10)
    split_margin: float = 1000.0     #: ordered split: a UAV takes its other turn only if its S_dec exceeds this [m]

    @classmethod
    def paper(cls, **overrides) -> ExpertConfig:
        """Every resolution flag at spec section 5's behaviour (the expert before issue 12)."""
        return cls(**{"completion": "paper", "escape": "most_demanding", "side_latch": False,
                      "leader": "every_step", "empty_v_guard": False, "friendly_guard": False,
                      "eq44_leader_free": False, "reachable_escape": False, "side_relatch": False,
                      "guard_commanded": False, "leader_hysteresis": 0.0, "ordered_split": False,
                      **overrides})

    def __post_init__(self):
        super().__post_init__()  # k_psi, k_gamma, freeze_radius (NominalGains: the Eq. 23 gains and freeze radius)
        for name in ("t_m", "guard_radius", "guard_horizon", "escape_horizon"):
            v = getattr(self, name)
            if not (is_real(v) and v > 0):
                raise ValueError(f"ExpertConfig.{name} must be a finite number > 0, got {v!r}")
        for name in ("tie_tol_s", "tie_tol_phi", "escape_margin", "leader_hysteresis", "split_margin"):
            v = getattr(self, name)
            if not (is_real(v) and v >= 0):
                raise ValueError(f"ExpertConfig.{name} must be a finite number >= 0, got {v!r}")
        if not (is_real(self.guidance_margin) and self.guidance_margin >= 1.0):
            raise ValueError(f"ExpertConfig.guidance_margin must be a number >= 1, got {self.guidance_margin!r}")
        check_bool(self, "shared_detection", "friendly_requires_closing", "side_latch", "empty_v_guard",
                   "friendly_guard", "eq44_leader_free", "reachable_escape", "side_relatch", "guard_commanded",
                   "ordered_split")
        for name, allowed in (("completion", COMPLETIONS), ("escape", ESCAPES), ("leader", LEADERS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"ExpertConfig.{name} must be one of {allowed}, got {getattr(self, name)!r}")
        if self.heading_solver not in HEADING_SOLVERS:
            raise ValueError(f"ExpertConfig.heading_solver must be one of {HEADING_SOLVERS}, "
                             f"got {self.heading_solver!r}")
        if self.vertical_plane not in VERTICAL_PLANES:
            raise ValueError(f"ExpertConfig.vertical_plane must be one of {VERTICAL_PLANES}, "
                             f"got {self.vertical_plane!r}")


@dataclass
class ExpertMemory:
    """What the controller keeps between steps, batched over B envs, N UAVs, K obstacles (2P: planes H, V).

    ``act`` replaces the arrays every step and :meth:`reset` copies them, so :attr:`CollisionConeExpert.info`
    keeps the arrays it was given. A field's ``env_axis`` metadata is the axis of its env index (default 0).
    """

    avoiding: np.ndarray                               #: (B,N,K) bool, obstacle latched (spec 5.3)
    timer: np.ndarray                                  #: (B,N,K) time the obstacle has been opening (Def. 3.3) [s]
    episode: np.ndarray                                #: (B,N) bool, the UAV avoids some obstacle
    plane: np.ndarray                                  #: (B,N) latched plane code, IDLE / H / V / BOTH (spec 5.9)
    side: np.ndarray = field(metadata={"env_axis": 1})  #: (2P,B,N) latched side per plane, LEFT_UP / RIGHT_DOWN
    turn: np.ndarray = field(metadata={"env_axis": 1})  #: (2P,B,N) its turn direction, +1 left / up, -1
    group: np.ndarray                                  #: (B,N) group key, 0: none (spec 5.10)
    main: np.ndarray                                   #: (B,) the main group's key
    split: np.ndarray                                  #: (B,N) bool, split flag (Remark 3.3)
    is_lead: np.ndarray                                #: (B,N) bool, the UAV led its group
    main_lead: np.ndarray                              #: (B,) the main group's leader, -1: none
    first: np.ndarray                                  #: (B,) the first UAV to complete (Eq. 44), -1: none
    d_first: np.ndarray                                #: (B,N) distance to it at the last step [m]
    t_seen: np.ndarray                                 #: (B,) step of the last act
    esc: np.ndarray                                    #: (B,N) bool, flying the reachable escape
    esc_u: np.ndarray                                  #: (B,N,2) its Eq. (4) setpoints [rad]

    @classmethod
    def new(cls, b: int, n: int, k: int, t: np.ndarray) -> ExpertMemory:
        """Empty memory for (B, N, K) at steps ``t`` (B,): the first act advances the timers by dt."""
        return cls(avoiding=np.zeros((b, n, k), bool), timer=np.zeros((b, n, k)), episode=np.zeros((b, n), bool),
                   plane=np.full((b, n), IDLE), side=np.zeros((2, b, n), np.int64), turn=np.zeros((2, b, n), np.int64),
                   group=np.zeros((b, n), np.int64), main=np.zeros(b, np.int64), split=np.zeros((b, n), bool),
                   is_lead=np.zeros((b, n), bool), main_lead=np.full(b, -1), first=np.full(b, -1),
                   d_first=np.full((b, n), np.inf), t_seen=t - 1, esc=np.zeros((b, n), bool),
                   esc_u=np.zeros((b, n, 2)))

    def reset(self, rows, t: np.ndarray) -> ExpertMemory:
        """A copy with the envs ``rows`` (indices or (B,) bool) empty, as :meth:`new` at steps ``t`` (B,)."""
        fresh, rows, arrays = ExpertMemory.new(*self.avoiding.shape, t), np.asarray(rows), {}
        for f in fields(self):
            at = (slice(None),) * f.metadata.get("env_axis", 0) + (rows,)
            arrays[f.name] = getattr(self, f.name).copy()
            arrays[f.name][at] = getattr(fresh, f.name)[at]
        return ExpertMemory(**arrays)


class Command(NamedTuple):
    """Eq. (4) setpoints being built up by the steps of :meth:`CollisionConeExpert.act`."""

    psi: np.ndarray  #: (B,N) heading setpoint u_psi [rad]
    gam: np.ndarray  #: (B,N) flight-path angle setpoint u_gamma [rad]


class Detection(NamedTuple):
    """Spec 5.2-5.3 and the 5.12 nominal angles (:meth:`CollisionConeExpert._detect`)."""

    geo: Geometry  #: Eq. (8, 9) relative geometry
    alive: np.ndarray      #: (B,N) bool
    valid: np.ndarray      #: (B,N,K) bool, obstacle slot in use and UAV alive
    lead0: np.ndarray      #: (B,) formation leader, the first alive UAV
    detected: np.ndarray   #: (B,N,K) or (B,1,K) bool, Eq. (2) (shared: any UAV's detection)
    new: np.ndarray        #: (B,N,K) bool, threat newly latched (Eq. 19-21)
    avoiding: np.ndarray   #: (B,N,K) bool, latched after this step's completions
    timer: np.ndarray      #: (B,N,K) opening timers [s]
    done: np.ndarray       #: (B,N,K) bool, completed this step (Def. 3.3 plus t_m)
    episode: np.ndarray    #: (B,N) bool, avoiding some obstacle
    event: np.ndarray      #: (B,N) bool, some obstacle newly latched
    psi_nom: np.ndarray    #: (B,N) nominal heading (spec 5.12) [rad]
    gam_nom: np.ndarray    #: (B,N) nominal flight-path angle [rad]


class Decision(NamedTuple):
    """Spec 5.9 plane and side decisions with the latch and the ordered split (:meth:`_decide`)."""

    plane: np.ndarray        #: (B,N) plane code, IDLE when not avoiding
    side: np.ndarray         #: (2P,B,N) side per plane
    turn: np.ndarray         #: (2P,B,N) turn direction per plane, +1 / -1
    flip: np.ndarray         #: (B,N) bool, turn reversed by the ordered split
    unavoidable: np.ndarray  #: (B,N) bool, event whose plane is BOTH
    s_best: np.ndarray       #: (2P,B,N) best S_dec per plane [m]
    v_ok: np.ndarray         #: (B,N) bool, plane V has an escape


class Escape(NamedTuple):
    """The reachable escape (spec 9, :meth:`_escape`)."""

    on: np.ndarray  #: (B,N) bool, the UAV flies its manoeuvre
    u: np.ndarray   #: (B,N,2) the manoeuvre's Eq. (4) setpoints [rad]


class Groups(NamedTuple):
    """Spec 5.10 groups (Remark 3.3, Eq. 37-43) (:meth:`_group`)."""

    group: np.ndarray      #: (B,N) group key, 0: none
    main: np.ndarray       #: (B,) the main group's key, 0: none
    split: np.ndarray      #: (B,N) bool, split flag


class Leaders(NamedTuple):
    """Spec 5.10 leaders (Eq. 38) (:meth:`_leaders`)."""

    s_sel: np.ndarray      #: (B,N) S_dec of each UAV's decision, clipped finite [m]
    lead: np.ndarray       #: (B,N) each UAV's group leader
    main_lead: np.ndarray  #: (B,) the main group's leader
    in_main: np.ndarray    #: (B,N) bool, avoiding in the main group


class Friendly(NamedTuple):
    """Spec 5.11 friendly-collision prevention, Eq. (44) (:meth:`_eq44`)."""

    u: Command             #: setpoints after the copies
    active: np.ndarray     #: (B,N) bool, the UAV copies the first to complete
    first: np.ndarray      #: (B,) the first UAV to complete, -1: none
    d_first: np.ndarray    #: (B,N) distance to it [m]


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
        turn_new = turn_direction(take_along(delta, side_new, 1), side_new)
        plane = np.where(episode, np.where(event, plane_new, m.plane), IDLE)
        if c.side_latch:  # later events keep the latched side unless its margin failed and the other's did not
            s_kept = take_along(s_dec, m.side, 1)                                      # (2P,B,N)
            s_other = take_along(s_dec, 1 - m.side, 1)
            failed = (s_kept <= 0) & (s_other > 0)
            decide = event[None] & (~m.episode[None] | failed)                         # per plane
        else:
            decide = np.broadcast_to(event[None], side_new.shape)
        if c.side_relatch:  # an emptied side (its 5.6 fallback can turn the other way) is left at once
            emptied = np.isneginf(take_along(s_dec, m.side, 1)) & (take_along(s_dec, 1 - m.side, 1) > 0)
            decide = decide | ((episode & m.episode)[None] & emptied)
        side = np.where(decide, side_new, m.side)
        turn = np.where(decide, turn_new, m.turn)
        flip = np.zeros(episode.shape, bool)
        if c.ordered_split and episode.shape[1] > 1:  # no split whose groups turn into each other (Remark 3.3)
            part = episode & (plane == H)
            alt = 1 - side[H]
            turn_alt = turn_direction(take_along(delta[H], alt, 0), alt)
            s_alt = take_along(s_dec[H], alt, 0)
            can = part & decide[H].any(1, keepdims=True) & (turn_alt != turn[H]) & (s_alt > c.split_margin)
            flip = ordered_turns(state.uav_pos, state.uav_psi, part, turn[H], can,
                                 take_along(s_dec[H], side[H], 0), s_alt)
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
        dissolution of groups without avoiding members; leaders are left to :meth:`_leaders`."""
        m, episode, plane, turn = self.memory, det.episode, dec.plane, dec.turn
        env = np.arange(episode.shape[0])
        key = np.where(plane == H, 1 + (turn[H] > 0),
                       np.where(plane == V, 3 + (turn[V] > 0), 5 + 2 * (turn[H] > 0) + (turn[V] > 0)))
        key = np.where(episode, key, 0)
        env_event = det.event.any(1)
        same_new = (key[:, :, None] == key[:, None, :]) & episode[:, None, :]
        counts = np.where(episode, same_new.sum(-1), -1)
        main_idx = np.where(episode[env, det.lead0], det.lead0, np.argmax(counts, axis=1))
        main_new = key[env, main_idx]
        group = np.where(env_event[:, None] & episode, key, m.group)
        main = np.where(env_event, main_new, m.main)
        split = m.split | (env_event[:, None] & episode & (key != main_new[:, None]))
        same = (group[:, :, None] == group[:, None, :]) & (group > 0)[:, :, None]
        group = np.where((same & episode[:, None, :]).any(-1), group, 0)
        main = np.where(((group == main[:, None]) & episode).any(-1), main, 0)
        split &= episode.any(1, keepdims=True)
        return Groups(group, main, split)

    def _leaders(self, det: Detection, cone: ConeAnalysis, dec: Decision, grp: Groups) -> Leaders:
        """Spec 5.10 leaders: S_min of the members still avoiding (Eq. 38), every step, with the leader
        hysteresis, or kept (``leader="kept"``)."""
        c, m, episode, group, main = self.config, self.memory, det.episode, grp.group, grp.main
        env = np.arange(episode.shape[0])
        rows = env[:, None]
        s_own = np.stack([take_along(cone.s_dec[P], dec.side[P], 0) for P in (H, V)])  # (2P,B,N)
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
        psi_hat = np.where(avoid_h, state.uav_psi + take_along(cone.delta[H], dec.side[H], 0), det.psi_nom)
        gam_hat = np.where(avoid_v, np.clip(state.uav_gamma + take_along(cone.delta[V], dec.side[V], 0), -g_max, g_max),
                           det.gam_nom)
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
            "turn_dir": np.where(det.episode, take_along(dec.turn, plane_idx, 0), 0),
            "episode": det.episode, "detected": np.broadcast_to(det.detected, det.avoiding.shape),
            "avoiding": det.avoiding, "decide": det.new, "done": det.done,
            "unavoidable": dec.unavoidable, "S_paper_h": cone.s_paper[H], "S_paper_v": cone.s_paper[V],
            "S_dec": np.moveaxis(cone.s_dec, (0, 1), (2, 3)), "delta": np.moveaxis(cone.delta, (0, 1), (2, 3)),
            "phi_s_h": cone.phi_s[H], "n_intervals": take_along(cone.n_int, plane_idx, 0),
            "group": grp.group, "lead": np.where(grp.group > 0, lead.lead, -1), "main": grp.main,
            "split": grp.split, "friendly_active": eq44.active, "first_done": eq44.first,
            "friendly_guard": guard, "reachable_escape": esc.on, "split_flip": dec.flip,
        }


def turn_direction(delta, side) -> np.ndarray:
    """Turn direction (+1 left / up, -1 right / down) of steering changes ``delta`` [rad] on ``side``
    (the side's own direction when the change is 0)."""
    return np.where(delta > 0, 1, np.where(delta < 0, -1, np.where(side == LEFT_UP, 1, -1)))


def best_manoeuvre(state: WorldState, rows, obstacles, dynamics, horizon: float) -> np.ndarray:
    """Setpoints of the avoidability label's best manoeuvre for the UAVs of ``rows`` (spec 9).

    Each selected UAV flies every manoeuvre of :func:`~uav_formation_env.reachability.manoeuvres`
    (:func:`~uav_formation_env.reachability.best_separation`, forward simulation at 0.5 s) against
    its own obstacles; the one with the largest minimum distance wins.

    Args:
        state: the world state; rows: (B,N) bool, the UAVs to plan for.
        obstacles: (B,N,K) or (B,1,K) bool, the obstacles each UAV must keep clear of (its detected ones).
        dynamics: DynamicsConfig; horizon: look-ahead [s].

    Returns:
        (R,2) Eq. (4) setpoints (heading, flight-path angle) [rad] of the R selected UAVs, in
        ``np.nonzero(rows)`` order.
    """
    bi, ni = np.nonzero(rows)
    mask = np.broadcast_to(obstacles, rows.shape + obstacles.shape[-1:])[bi, ni]          # (R,K)
    one = lambda a: a[bi, ni][:, None]                                                    # (R,1,...)
    best = best_separation(one(state.uav_pos), one(state.uav_psi), one(state.uav_gamma), one(state.uav_speed),
                           state.obs_pos[bi], state.obs_vel[bi], mask, dynamics, horizon)[:, 0]   # (R,M)
    man = manoeuvres(dynamics.gamma_max)[np.argmax(best, axis=-1)]
    psi = state.uav_psi[bi, ni] + man[:, 0]
    return np.stack([np.arctan2(np.sin(psi), np.cos(psi)), man[:, 1]], axis=-1)


def ordered_turns(pos, psi, part, turn, can, s_own, s_alt) -> np.ndarray:
    """Which UAVs take their other turn so that no split turns two members into each other.

    In the frame of the participants' mean heading, a split crosses when a UAV turns right while a
    UAV on its right turns left: the two groups' turns close them. Where the chosen turns cross, the
    ordered assignments (every UAV left of a lateral threshold turns left, the others right) are the
    candidates; those that change only UAVs allowed to (``can``) are valid, and the one changing the
    fewest wins (ties: the larger smallest margin S). No valid candidate: nothing changes.

    Args:
        pos: (B,N,3) positions [m]; psi: (B,N) headings [rad].
        part: (B,N) bool, the UAVs whose turn counts (avoiding in the horizontal plane).
        turn: (B,N) int, the chosen turn directions (+1 left, -1 right).
        can: (B,N) bool, the UAVs that may take their other turn (a side of theirs turns the other way
            with enough margin, and some UAV of their env chooses its side now).
        s_own, s_alt: (B,N) margins S_dec of the chosen and the other turn [m].

    Returns:
        (B,N) bool: the UAVs to flip.
    """
    b, n = turn.shape
    ref = np.arctan2(np.where(part, np.sin(psi), 0.0).sum(1), np.where(part, np.cos(psi), 0.0).sum(1))[:, None]
    y = np.where(part, np.cos(ref) * pos[..., 1] - np.sin(ref) * pos[..., 0], -np.inf)     # left of the mean track
    pair = part[:, :, None] & part[:, None, :] & (y[:, :, None] > y[:, None, :])            # i left of j
    cross = (pair & (turn[:, :, None] < 0) & (turn[:, None, :] > 0)).any((1, 2))
    rank = np.argsort(np.argsort(-y, axis=1, kind="stable"), axis=1)                        # 0: leftmost
    cand = np.where(rank[:, None, :] < np.arange(n + 1)[None, :, None], 1, -1)              # (B,C,N)
    changed = part[:, None] & (cand != turn[:, None])
    valid = cross[:, None] & ~(changed & ~can[:, None]).any(-1)
    n_changed = np.where(valid, changed.sum(-1), n + 1)
    s_min = np.where(part[:, None], np.where(changed, s_alt[:, None], s_own[:, None]), np.inf).min(-1)
    score = np.where(n_changed == n_changed.min(-1, keepdims=True), np.clip(s_min, -1e300, 1e300), -np.inf)
    best = np.argmax(score, axis=-1)
    return valid[np.arange(b), best][:, None] & changed[np.arange(b), best]


def friendly_conflicts(pos, vel, alive, margin, radius: float, horizon: float, vel_cmd=None) -> np.ndarray:
    """The UAV each UAV copies to resolve a friendly conflict (spec 9.1), or -1.

    A pair (i, j) is in conflict when it is closing and, at the current velocities (or, with
    ``vel_cmd``, also at the commanded ones), its closest approach is nearer than ``radius`` within
    ``horizon`` s. Copying the other's command (as Eq. 44 does) makes the two velocities equal, so
    the distance stops shrinking. Of each pair, the UAV with the larger obstacle margin (S_dec of its
    decision, 1e300 when not avoiding; ties: the higher index) copies; with several conflicts it
    copies the one with the smallest margin.

    Args:
        pos, vel: (B,N,3) positions [m] and velocities [m/s]; alive: (B,N) bool.
        margin: (B,N) each UAV's obstacle margin [m], finite (1e300 when it is not avoiding).
        radius: conflict miss distance [m]; horizon: conflict look-ahead [s].
        vel_cmd: optional (B,N,3) velocities of the UAVs' own commands [m/s] (before any copy).

    Returns:
        (B,N) int: the index of the UAV to copy, -1 for none.
    """
    n = pos.shape[1]
    r = pos[:, None] - pos[:, :, None]                                  # (B,i,j,3): p_j - p_i
    conflict = np.zeros(r.shape[:3], bool)
    for v in (vel,) if vel_cmd is None else (vel, vel_cmd):
        w = v[:, :, None] - v[:, None]                                  # v_i - v_j
        rw = np.sum(r * w, axis=-1)
        t_cpa = rw / np.maximum(np.sum(w * w, axis=-1), EPS)
        conflict |= (rw > 0.0) & (t_cpa < horizon) & (norm(r - w * t_cpa[..., None]) < radius)
    conflict &= alive[:, :, None] & alive[:, None] & ~np.eye(n, dtype=bool)
    m_i, m_j = margin[:, :, None], margin[:, None, :]
    idx = np.arange(n)
    copies = conflict & ((m_i > m_j) | ((m_i == m_j) & (idx[:, None] > idx[None])))
    target = np.argmin(np.where(copies, m_j, np.inf), axis=-1)
    return np.where(copies.any(-1), target, -1)


def reenters(state: WorldState, geo, psi_nom, gam_nom, d_g: float) -> np.ndarray:
    """Whether flying the nominal angles would put w inside each obstacle's cone on ``d_g``.

    Args:
        state: the world state; geo: its :func:`~uav_formation_env.cones.relative_geometry`.
        psi_nom, gam_nom: (B,N) nominal heading and flight-path angle [rad].
        d_g: guidance radius [m].

    Returns:
        (B,N,K) bool: closing and a miss distance below d_g with the nominal velocity.
    """
    w = velocity(state.uav_speed, psi_nom, gam_nom)[:, :, None, :] - state.obs_vel[:, None]
    closing = np.sum(geo.r * w, axis=-1) > 0.0
    miss = norm(np.cross(geo.r, w)) / np.maximum(norm(w), EPS)
    return closing & (miss < d_g)
