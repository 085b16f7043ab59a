"""The expert's compiled bookkeeping (baselines/expert_kernels.py, issue 14) against the NumPy code it replaced.

``NumpyBookkeeping`` is :class:`CollisionConeExpert` with spec 5.9-5.11's steps as they were in NumPy at c33345a
(the detect, decide .. remember methods, copied; turn directions and groups in NumPy too). Both fly the same states in
lockstep, each with its own memory, under the default config and each resolution flag's other branch: the
setpoints, every info array and every memory field must be equal bit for bit at every decision.
"""

import dataclasses
from typing import NamedTuple

import numpy as np
import pytest
from test_expert import _numpy_groups

from baselines.expert import BOTH, IDLE, LEFT_UP, RIGHT_DOWN, CollisionConeExpert, ExpertConfig, H, V
from baselines.expert_kernels import _argmin_masked, _clip, _max2, _min2, _norm3, turn_direction
from baselines.expert_memory import Command, Decision, Detection, Escape, ExpertMemory
from baselines.expert_rules import best_manoeuvre, friendly_conflicts, ordered_turns, reenters
from uav_formation_env.batch_env import BatchedEnv, random_config
from uav_formation_env.cones import ConeAnalysis, relative_geometry
from uav_formation_env.config import EncounterConfig
from uav_formation_env.dynamics import velocity
from uav_formation_env.geometry import EPS, is_opening, is_threat, norm
from uav_formation_env.guidance import eq23_setpoints, nominal_guidance
from uav_formation_env.state import WorldState


def pick(a, idx, axis: int) -> np.ndarray:
    """``a`` taken along its two-entry ``axis`` at ``idx`` (0 or 1), the axis dropped."""
    return np.where(idx == 0, a.take(0, axis), a.take(1, axis))


def _numpy_turn_direction(delta, side) -> np.ndarray:
    return np.where(delta > 0, 1, np.where(delta < 0, -1, np.where(side == LEFT_UP, 1, -1)))




class Groups(NamedTuple):
    group: np.ndarray
    main: np.ndarray
    split: np.ndarray


class Leaders(NamedTuple):
    s_sel: np.ndarray
    lead: np.ndarray
    main_lead: np.ndarray
    in_main: np.ndarray


class Friendly(NamedTuple):
    u: Command
    active: np.ndarray
    first: np.ndarray
    d_first: np.ndarray


class NumpyBookkeeping(CollisionConeExpert):
    """The expert with its detect .. remember steps in NumPy, as at c33345a (the geometry and cone analysis
    shared)."""

    def act(self, state):
        det = self._detect(state)
        cone, kept = self._cones(state, det)
        dec = self._decide(state, det, cone)
        esc = self._escape(state, det, dec)
        grp = self._group(det, dec)
        lead = self._leaders(det, cone, dec, grp)
        u = self._share(det, grp, lead, esc, self._steer(state, det, cone, dec, esc))
        eq44 = self._eq44(state, det, u)
        u, guard = self._guard(state, det, lead, eq44.u)
        self.info = {**self._log(det, cone, dec, esc, grp, lead, eq44, guard), **self._log_margins(*kept)}
        self._remember(state, det, dec, esc, grp, lead, eq44)
        return np.stack([u.psi, u.gam], axis=-1)

    def _detect(self, state: WorldState) -> Detection:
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

    def _decide(self, state: WorldState, det: Detection, cone: ConeAnalysis) -> Decision:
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
        turn_new = _numpy_turn_direction(pick(delta, side_new, 1), side_new)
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
            turn_alt = _numpy_turn_direction(pick(delta[H], alt, 0), alt)
            s_alt = pick(s_dec[H], alt, 0)
            can = part & decide[H].any(1, keepdims=True) & (turn_alt != turn[H]) & (s_alt > c.split_margin)
            flip = ordered_turns(state.uav_pos, state.uav_psi, part, turn[H], can,
                                 pick(s_dec[H], side[H], 0), s_alt)
            side[H] = np.where(flip, alt, side[H])
            turn[H] = np.where(flip, turn_alt, turn[H])
        return Decision(plane, side, turn, flip, event & (plane_new == BOTH), s_best, v_ok)

    def _escape(self, state: WorldState, det: Detection, dec: Decision) -> Escape:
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
        m = self.memory
        return Groups(*_numpy_groups(det.episode, det.event, dec.plane, dec.turn, det.lead0, m.group, m.main, m.split))

    def _leaders(self, det: Detection, cone: ConeAnalysis, dec: Decision, grp: Groups) -> Leaders:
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
        g_max = self.env_config.dynamics.gamma_max
        avoid_h = (dec.plane == H) | (dec.plane == BOTH)
        avoid_v = (dec.plane == V) | (dec.plane == BOTH)
        delta = pick(cone.delta, dec.side, 1)                                     # (2P,B,N)
        psi_hat = np.where(avoid_h, state.uav_psi + delta[H], det.psi_nom)
        gam_hat = np.where(avoid_v, np.clip(state.uav_gamma + delta[V], -g_max, g_max), det.gam_nom)
        u_psi, u_gam = np.moveaxis(eq23_setpoints(state, psi_hat, gam_hat, self.config, self.env_config), -1, 0)
        return Command(np.where(esc.on, esc.u[..., 0], u_psi), np.where(esc.on, esc.u[..., 1], u_gam))

    def _share(self, det: Detection, grp: Groups, lead: Leaders, esc: Escape, u: Command) -> Command:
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


ENC = EncounterConfig(n_uavs=(2, 5), n_obstacles=(1, 3), max_encounter_time=100.0, goal_margin=20.0)
#: the default and each resolution flag's other branch (paper(): every flag at spec section 5)
CONFIGS = {
    "default": ExpertConfig(),
    "paper": ExpertConfig.paper(),
    "kept_leader": ExpertConfig(leader="kept"),
    "no_hysteresis_closing_unshared": ExpertConfig(leader_hysteresis=0.0, friendly_requires_closing=True,
                                                   shared_detection=False),
    "no_latch_most_demanding": ExpertConfig(side_latch=False, escape="most_demanding", empty_v_guard=False,
                                            eq44_leader_free=False, guard_commanded=False),
}


def _equal(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and a.dtype == b.dtype and np.array_equal(a, b, equal_nan=a.dtype.kind == "f")


def _close(a, b, rtol=1e-12) -> bool:
    """Same shape and dtype, within ``rtol`` (relative), infinities equal."""
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and a.dtype == b.dtype and np.allclose(a, b, rtol=rtol, atol=0.0)


def _fly(expert_config, b=32, decisions=300, seed=0):
    """Fly B random encounters under the compiled expert and check the NumPy one at every decision; returns how
    often each branch fired (the test asks the flights to exercise them)."""
    cfg = random_config()
    env = BatchedEnv("random", b, cfg, encounter=ENC, labels=False)
    got, want = CollisionConeExpert(cfg, expert_config), NumpyBookkeeping(cfg, expert_config)
    env.reset(seeds=list(range(seed, seed + b)))
    got.reset(env.world_state)
    want.reset(env.world_state)
    seen = dict.fromkeys(("episode", "group", "split", "friendly_active", "friendly_guard", "reachable_escape",
                          "unavoidable", "split_flip", "decide", "done"), 0)
    for k in range(decisions):
        ws = env.world_state
        u_got, u_want = got.act(ws), want.act(ws)
        assert _equal(u_got, u_want), f"setpoints differ at decision {k}"
        assert got.info.keys() == want.info.keys()
        for key in got.info:
            assert _equal(got.info[key], want.info[key]), f"info[{key!r}] differs at decision {k}"
        for f in dataclasses.fields(ExpertMemory):
            a, b = getattr(got.memory, f.name), getattr(want.memory, f.name)
            if f.name == "d_first":  # the kernel's sum of squares against einsum's: equal on one CPU, not on all
                assert _close(a, b), f"memory.d_first differs at decision {k}"
            else:
                assert _equal(a, b), f"memory.{f.name} differs at decision {k}"
        for key in seen:
            seen[key] += int((np.asarray(got.info[key]) > (-1 if key == "friendly_guard" else 0)).sum())
        _, _, _, _, info = env.step(np.clip(env.commands_from_setpoints(u_got, ws), -1.0, 1.0))
        if len(info["ended"]):
            env.reset(rows=info["ended"])
            got.reset(env.world_state, rows=info["ended"])
            want.reset(env.world_state, rows=info["ended"])
    return seen


@pytest.mark.parametrize("name", CONFIGS)
def test_compiled_bookkeeping_decides_as_the_numpy_steps(name):
    """Setpoints, info and memory bit-identical to the NumPy steps over 300 decisions of 32 random encounters
    (2-5 UAVs, 1-3 obstacles, ended rows refilled), with latches, completions, groups, splits and Eq. (44)
    happening, and (where the config has them) the guard, the reachable escape and the ordered split's flips."""
    seen = _fly(CONFIGS[name])
    assert min(seen[k] for k in ("decide", "done", "episode", "group", "split", "friendly_active")) > 0, seen
    c = CONFIGS[name]
    assert (seen["friendly_guard"] > 0) == c.friendly_guard and (seen["reachable_escape"] > 0) == c.reachable_escape
    assert (seen["split_flip"] > 0) == c.ordered_split, seen
    if name in ("default", "paper"):
        assert seen["unavoidable"] > 0, seen


def test_scalar_rules_follow_numpy_on_nan_inf_and_signed_zero():
    """max / min / clip / argmin / turn direction of the kernels give NumPy's results, NaN and infinities
    included (np.maximum and np.minimum propagate NaN, np.argmin returns the first NaN)."""
    vals = np.array([np.nan, -np.inf, -1.0, -0.0, 0.0, 1.0, np.inf])
    for a in vals:
        for b in vals:
            assert _equal(_max2(a, b), np.maximum(a, b)) and _equal(_min2(a, b), np.minimum(a, b))
        assert _equal(_clip(a, -1e300, 1e300), np.clip(a, -1e300, 1e300))
    rng = np.random.default_rng(2)
    for _ in range(300):
        x = rng.choice(vals, 6)
        mask = rng.random(6) < 0.6
        assert _argmin_masked(x, mask) == np.argmin(np.where(mask, x, np.inf))
    delta, side = np.repeat(vals, 2), np.tile([LEFT_UP, RIGHT_DOWN], vals.size)
    with np.errstate(invalid="ignore"):  # the ufunc's NaN comparisons
        assert _equal(turn_direction(delta, side), _numpy_turn_direction(delta, side))


def test_norm3_is_the_euclidean_norm():
    """The command pass's distance to the first UAV to complete: |v| within 1e-12 (relative) of ``norm`` on
    vectors from 1e-150 m to 1e150 m, zeros and single nonzero components included, and 0 for 0."""
    rng = np.random.default_rng(5)
    v = rng.normal(size=(4000, 3)) * 10.0 ** rng.integers(-150, 150, size=(4000, 1))
    v[:300] *= rng.random((300, 3)) < 0.5                       # zero components
    got = np.array([_norm3(*x) for x in v])
    assert np.allclose(got, norm(v), rtol=1e-12, atol=0.0)
    assert _norm3(0.0, 0.0, 0.0) == 0.0 and _norm3(-3.0, 0.0, 4.0) == 5.0


def test_a_decisions_arrays_are_not_written_by_the_next():
    """``act``'s setpoints, every ``info`` array and every memory field of a decision keep their values through
    the next decisions (callers keep them; ``info`` shares arrays with the memory), on random encounters where
    the friendly guard copies commands and the reachable escape flies."""
    cfg = random_config()
    env = BatchedEnv("random", 16, cfg, encounter=ENC, labels=False)
    expert = CollisionConeExpert(cfg)
    env.reset(seeds=list(range(40, 56)))
    expert.reset(env.world_state)
    kept, guarded, escaping = [], 0, 0
    for k in range(120):
        ws = env.world_state
        u = expert.act(ws)
        now = {"u": u, **{f"info.{key}": a for key, a in expert.info.items()},
               **{f"memory.{f.name}": getattr(expert.memory, f.name) for f in dataclasses.fields(ExpertMemory)}}
        kept = kept[-2:] + [(k, now, {name: np.array(a, copy=True) for name, a in now.items()})]
        for j, arrays, copies in kept:
            for name, a in arrays.items():
                assert _equal(a, copies[name]), f"{name} of decision {j} changed by decision {k}"
        guarded += int((expert.info["friendly_guard"] >= 0).sum())
        escaping += int(expert.info["reachable_escape"].sum())
        env.step(np.clip(env.commands_from_setpoints(u, ws), -1.0, 1.0))
    assert guarded > 0 and escaping > 0, (guarded, escaping)
