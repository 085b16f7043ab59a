"""What the expert keeps between decisions (:class:`ExpertMemory`) and the records its steps pass on.

The records are NamedTuples of batched arrays passed on by the steps of :meth:`CollisionConeExpert.act`
(detect, decide and escape, the guard's commands); the groups, leaders, sharing and Eq. (44) are
:class:`~baselines.expert_kernels.CommandOutputs`.
"""

from __future__ import annotations

from collections.abc import Mapping, MutableMapping
from dataclasses import dataclass, field, fields
from typing import NamedTuple

import numpy as np

from uav_formation_env.cones import Geometry

#: Plane codes of the latched decision (-1: not avoiding).
IDLE, H, V, BOTH = -1, 0, 1, 2
#: Side codes on a plane's side axis: the left / up escape (sigma_L >= 0) and right / down.
LEFT_UP, RIGHT_DOWN = 0, 1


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
    """A heading and a flight-path angle array (B,N): the desired angles the Eq. (23) setpoints fly (spec 5.6 /
    5.7, :meth:`CollisionConeExpert._decide`), or setpoints."""

    psi: np.ndarray  #: heading [rad]
    gam: np.ndarray  #: flight-path angle [rad]


class Detection(NamedTuple):
    """Spec 5.2-5.3 and the 5.12 nominal angles (:meth:`CollisionConeExpert._detect`)."""

    geo: Geometry  #: Eq. (8, 9) relative geometry (the lean pass: NaN for the UAVs not alive)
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
    """The reachable escape (spec 9, :meth:`_decide`)."""

    on: np.ndarray  #: (B,N) bool, the UAV flies its manoeuvre
    u: np.ndarray   #: (B,N,2) the manoeuvre's Eq. (4) setpoints [rad]


class ExpertLog(MutableMapping):
    """:attr:`CollisionConeExpert.info`, a mapping of the step's arrays (spec 5.14's log), as the dict it replaced.

    The keys of ``lazy`` (the log-only margins and angles: S_paper per plane and the heading plane's phi_s, which
    no decision reads) are computed by ``compute()`` on the first read of any of them, from the inputs of that
    step kept by the expert; the others are given. Iteration follows ``order`` (keys set later come after). A key
    set or deleted before the lazy keys are computed stays as set or deleted; ``info | other`` and ``copy()`` give
    dicts (computing the lazy keys); it pickles and deep-copies.
    """

    def __init__(self, given: dict, lazy: tuple, compute, order: tuple):
        self._given, self._lazy, self._compute, self._order = given, tuple(lazy), compute, list(order)

    def __getitem__(self, key):
        if key not in self._given and key in self._lazy and self._compute is not None:
            for k, value in self._compute().items():
                if k in self._order and k not in self._given:   # not set or deleted since
                    self._given[k] = value
            self._compute = None   # the kept inputs are dropped once the values are there
        return self._given[key]

    def __setitem__(self, key, value) -> None:
        if key not in self._order:
            self._order.append(key)
        self._given[key] = value

    def __delitem__(self, key) -> None:
        if key not in self._order:
            raise KeyError(key)
        self._order.remove(key)
        self._given.pop(key, None)

    def __contains__(self, key) -> bool:
        return key in self._order    # without computing a lazy key

    def __iter__(self):
        return iter(tuple(self._order))

    def __len__(self) -> int:
        return len(self._order)

    def copy(self) -> dict:
        return dict(self)

    def __or__(self, other):
        return dict(self) | dict(other) if isinstance(other, Mapping) else NotImplemented

    def __ror__(self, other):
        return dict(other) | dict(self) if isinstance(other, Mapping) else NotImplemented

    def __ior__(self, other):
        self.update(other)
        return self
