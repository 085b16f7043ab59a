"""The expert's parameters: :class:`ExpertConfig` and the values of its resolution flags (docs/expert.md)."""

from __future__ import annotations

from dataclasses import dataclass

from uav_formation_env.config import check_bool, is_real
from uav_formation_env.guidance import NominalGains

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
