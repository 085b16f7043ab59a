"""The cone analysis' cheaper cells (issue 14): the joint heading's candidates taken per obstacle give the
candidate loop's answer bit for bit, and the lean analysis the expert runs writes the full analysis' values on
every cell the expert reads."""

import dataclasses
import pickle

import numba
import numpy as np
import pytest
from test_cones import _random_state

from baselines.expert import CollisionConeExpert, ExpertConfig
from baselines.expert_memory import ExpertMemory
from uav_formation_env import cone_kernels as ck
from uav_formation_env.batch_env import BatchedEnv, random_config
from uav_formation_env.cones import analyze_cones, relative_geometry
from uav_formation_env.config import DynamicsConfig, EncounterConfig, PerturbationConfig


@numba.njit
def _joint_reference(r_h, vo_h, beta, v_h, psi, block, push):
    """The joint heading as the candidate loop of 6ec61bf wrote it: flip, side, obstacle; every candidate
    solved, the current heading tested first but the loop run anyway; with the later fix that only the
    cones of ``block`` give candidates (tests/test_padding.py)."""
    left, right = np.inf, -np.inf
    if ck._clear(psi + 0.0, r_h, vo_h, beta, v_h, block):
        left, right = 0.0, 0.0
    for flip in (0.0, np.pi):
        for side in (-1.0, 1.0):
            for k in range(block.size):
                if not block[k]:
                    continue
                tangent = np.arctan2(r_h[k, 1], r_h[k, 0]) + side * beta[k]
                d, _ = ck.heading_change_xy(np.cos(tangent), np.sin(tangent), vo_h[k, 0], vo_h[k, 1], v_h, psi + flip)
                d = np.arctan2(np.sin(d + flip), np.cos(d + flip))
                cand = np.minimum(np.maximum(d + np.sign(d) * push, -np.pi), np.pi)
                if (cand < left and cand >= 0.0 or cand > right and cand <= 0.0) and ck._clear(
                        psi + cand, r_h, vo_h, beta, v_h, block):
                    if cand >= 0.0:
                        left = np.minimum(left, cand)
                    if cand <= 0.0:
                        right = np.maximum(right, cand)
    found_l, found_r = np.isfinite(left), np.isfinite(right)
    return left if found_l else 0.0, right if found_r else 0.0, found_l, found_r


@numba.njit
def _joint_reference_rows(r_h, vo_h, beta, v_h, psi, block, push, out):
    for j in range(psi.size):
        out[0][j], out[1][j], out[2][j], out[3][j] = _joint_reference(r_h[j], vo_h[j], beta[j], v_h[j], psi[j],
                                                                      block[j], push)


def test_joint_heading_per_obstacle_equals_the_candidate_loop():
    """3,000 UAVs of 2-6 cones to clear (some at the UAV's heading, some obstacles faster than the UAV, empty
    slots of zero line of sight among the candidates): the same left / right changes and flags, bits and signs
    of zero included, on rows whose heading is clear, rows solved on both sides and rows with a side unsolved."""
    rng = np.random.default_rng(5)
    m, k = 3000, 6
    ang, dist = rng.uniform(-1.2, 1.2, (m, k)), rng.uniform(3100.0, 9000.0, (m, k))
    r_h = np.stack([dist * np.cos(ang), dist * np.sin(ang)], -1)
    r_h[rng.random((m, k)) < 0.1] = 0.0
    speed, heading = rng.uniform(0.0, 90.0, (m, k)), rng.uniform(-np.pi, np.pi, (m, k))
    vo_h = np.stack([speed * np.cos(heading), speed * np.sin(heading)], -1)
    beta = ck.cone_half_angle(np.sqrt(np.einsum("...i,...i->...", r_h, r_h)), 3045.0)
    v_h, psi = np.full(m, 56.0), rng.uniform(-0.6, 0.6, m)
    psi[:300] = 0.0
    block = rng.random((m, k)) < 0.5
    block[:, :2] = True
    got = (np.empty(m), np.empty(m), np.empty(m, bool), np.empty(m, bool))
    want = tuple(np.empty_like(x) for x in got)
    for j in range(m):
        got[0][j], got[1][j], got[2][j], got[3][j] = ck.joint_cell(r_h[j], vo_h[j], beta[j], v_h[j], psi[j],
                                                                   block[j], 1e-4)
    _joint_reference_rows(r_h, vo_h, beta, v_h, psi, block, 1e-4, want)
    for g, w in zip(got, want):
        assert g.tobytes() == w.tobytes()
    clear = (got[0] == 0.0) & (got[1] == 0.0) & got[2] & got[3]
    assert 100 < clear.sum() < m - 1000                                    # every kind of row is there
    assert (got[2] & got[3] & ~clear).sum() > 500 and (~got[2] | ~got[3]).sum() > 0


def _read_cells(cone, state, block):
    """Per output the (bool) cells of the UAVs analysed that the expert reads of a lean analysis; None: all of them."""
    real = np.broadcast_to(state.obs_mask[None, :, None, :], cone.closing.shape)
    angles = cone.closing & real
    angles[0] = real[0]                                         # the heading plane's phi_s of real slots is logged
    beta = cone.use.copy()
    if block is not None:
        beta[0] |= ((block & state.obs_mask[:, None, :]).sum(-1) >= 2)[..., None] & real[0]
    return {"phi_s": angles, "aphi": angles, "beta": beta, "ontrack": cone.use}


def _uav_cells(alive, a):
    """(B,N) ``alive`` broadcast to an output of the cone analysis: (P,B,N,K), (P,s,B,N) or (P,B,N)."""
    lead = a.ndim - 2 - (a.shape[-1] != alive.shape[1])
    cells = alive.reshape((1,) * lead + alive.shape + (1,) * (a.ndim - lead - 2))
    return np.broadcast_to(cells, a.shape)


#: a UAV not analysed: its geometry's outputs (NaN, False); the others as with no obstacle slot
NO_GEOMETRY = ("phi_s", "aphi", "d_p", "w_pn", "beta", "s_paper", "closing", "ontrack")


@pytest.mark.parametrize("solver, plane, joint", [("exact", "xz", True), ("exact", "relvel", False),
                                                  ("rotate_sigma", "xz", False)])
def test_lean_analysis_equals_the_full_one_where_the_expert_reads(solver, plane, joint):
    """On random states (empty slots, UAVs not alive, avoided and blocked cones) the lean analysis writes the full
    one's bits on the cells of the alive UAVs the expert reads, NaN / False on the cells it skips, every other
    output of an alive UAV in full, and any other UAV as a UAV with no obstacle slot (the full analysis of the
    state without obstacles; its distances and angles NaN)."""
    rng = np.random.default_rng(3)
    b, n, k = 60, 4, 5
    state = _random_state(rng, b, n, k)
    state.alive[rng.random((b, n)) < 0.25] = False
    geo = relative_geometry(state)
    # as the expert's detection gives them: nothing avoided or blocked by a UAV not alive
    avoiding = (rng.random((b, n, k)) < 0.6) & state.alive[..., None]
    block = (rng.random((b, n, k)) < 0.6) & state.alive[..., None] if joint else None
    args = (state, geo, avoiding, 2900.0, 3045.0, DynamicsConfig(), solver, plane, block)
    full, lean = analyze_cones(*args), analyze_cones(*args, full=False)
    empty = dataclasses.replace(state, obs_mask=np.zeros_like(state.obs_mask))
    none = analyze_cones(empty, relative_geometry(empty), *args[2:])
    read = _read_cells(full, state, block)
    skipped = 0
    for name, a, w, e in zip(ck.ConeOutputs._fields, lean, full, none):
        alive = _uav_cells(state.alive, a)
        cells = read.get(name, np.ones(a.shape, bool)) & alive
        assert np.array_equal(a[cells], w[cells], equal_nan=True), name
        assert (np.signbit(a[cells]) == np.signbit(w[cells])).all(), name
        if name in read:
            skipped += (~cells & alive).sum()
            assert (np.isnan(a[~cells & alive]) if a.dtype.kind == "f" else ~a[~cells & alive]).all(), name
        dead = a[~alive]
        if name in NO_GEOMETRY:
            assert (np.isnan(dead) if a.dtype.kind == "f" else ~dead).all(), name
        else:
            assert np.array_equal(dead, e[~alive]) and (np.signbit(dead) == np.signbit(e[~alive])).all(), name
    assert skipped > 0.25 * 4 * full.beta.size * state.alive.mean()  # a good part of those cells is skipped
    # the expert's decisions: no margins, the angles only where a cone is used; the rest as with margins
    bare = analyze_cones(*args, full=False, margins=False)
    for name, a, w in zip(ck.ConeOutputs._fields, bare, lean):
        cells = lean.use if name in ("phi_s", "aphi") else np.zeros(a.shape, bool) if name == "s_paper" else None
        if cells is None:
            assert np.array_equal(a, w, equal_nan=True) and (np.signbit(a) == np.signbit(w)).all(), name
        else:
            assert np.array_equal(a[cells], w[cells]) and np.isnan(a[~cells]).all(), name
    assert np.isfinite(lean.s_paper).any() and lean.use.any()
    assert (~state.alive).sum() > 30 and np.isinf(lean.s_dec[:, :, ~state.alive]).all()
    if joint:
        assert (read["beta"] & ~full.use).any()                 # a joint heading's unused cones are kept


ENC = EncounterConfig(n_uavs=(2, 5), n_obstacles=(1, 3), max_encounter_time=100.0, goal_margin=20.0)


class _FullConesExpert(CollisionConeExpert):
    """The expert on the full cone analysis (as before the lean one)."""

    def _cones(self, state, det):
        c, e = self.config, self.env_config
        joint = c.escape == "joint" and c.heading_solver == "exact"
        block = det.detected & det.valid & (det.episode | det.event)[..., None] if joint else None
        cone = analyze_cones(state, det.geo, det.avoiding, e.sensor.d_c, self._d_g, e.dynamics, c.heading_solver,
                             c.vertical_plane, block)
        return cone, ()   # the log below holds the full analysis' margins: nothing kept

    def _log(self, det, cone, *rest):
        """The full analysis' margins and angles in the log, given at once."""
        log = super()._log(det, cone, *rest)
        return {**log, "S_paper_h": cone.s_paper[0], "S_paper_v": cone.s_paper[1], "phi_s_h": cone.phi_s[0]}


@pytest.mark.parametrize("expert_config", [ExpertConfig(), ExpertConfig.paper()], ids=["default", "paper"])
def test_expert_on_the_lean_analysis_acts_as_on_the_full_one(expert_config):
    """120 decisions of 24 random encounters (ended rows refilled, padded UAV slots): setpoints, every info array
    (the angles and margins S_paper on the alive UAVs' real slots, NaN elsewhere) and every memory field equal at
    every decision, with cones avoided and joint headings solved on the way."""
    cfg = random_config()
    env = BatchedEnv("random", 24, cfg, encounter=ENC, labels=False)
    got, want = CollisionConeExpert(cfg, expert_config), _FullConesExpert(cfg, expert_config)
    env.reset(seeds=list(range(40, 64)))
    got.reset(env.world_state)
    want.reset(env.world_state)
    multi = avoided = dead = 0
    for step in range(120):
        ws = env.world_state
        u = got.act(ws)
        assert np.array_equal(u, want.act(ws)), step
        seen = ws.alive[..., None] & ws.obs_mask[:, None, :]   # the log's angles and margins: alive UAVs, real slots
        for key in want.info:
            g, w = got.info[key], want.info[key]
            if key in ("S_paper_h", "S_paper_v", "phi_s_h"):
                g, w = g[seen], w[seen]
                assert np.isnan(got.info[key][~seen]).all(), (key, step)
            assert np.array_equal(g, w, equal_nan=True), (key, step)
        dead += (~ws.alive).sum()
        for f in dataclasses.fields(ExpertMemory):
            assert np.array_equal(getattr(got.memory, f.name), getattr(want.memory, f.name), equal_nan=True)
        det = got.memory.avoiding & ws.obs_mask[:, None, :]
        multi, avoided = multi + (det.sum(-1) >= 2).sum(), avoided + det.any(-1).sum()
        _, _, _, _, info = env.step(np.clip(env.commands_from_setpoints(u, ws), -1.0, 1.0))
        if len(info["ended"]):
            env.reset(rows=info["ended"])
            got.reset(env.world_state, rows=info["ended"])
            want.reset(env.world_state, rows=info["ended"])
    assert avoided > 100 and multi > 0 and dead > 100, (avoided, multi, dead)


def _special(rng, shape):
    """Random values of many magnitudes with zeros of both signs, infinities and NaN mixed in."""
    x = rng.normal(0.0, 1.0, shape) * 10.0 ** rng.integers(-6, 7, shape)
    pick = rng.random(shape)
    x[pick < 0.05] = 0.0
    x[(pick >= 0.05) & (pick < 0.1)] = -0.0
    x[(pick >= 0.1) & (pick < 0.11)] = np.inf
    x[(pick >= 0.11) & (pick < 0.12)] = np.nan
    return x


def test_pair_vectors_equal_the_broadcast_differences():
    """line_of_sight and relative_velocity (gufuncs) give NumPy's broadcast differences bit for bit, leading axes
    broadcast, signs of zero included."""
    from uav_formation_env.geometry import line_of_sight, relative_velocity
    rng = np.random.default_rng(8)
    for lead_u, lead_o in (((30,), (30,)), ((4, 1), (1, 5)), ((), ()), ((2,), ())):
        u, o = _special(rng, lead_u + (6, 3)), _special(rng, lead_o + (4, 3))
        with np.errstate(invalid="ignore"):  # inf - inf
            want_r, want_w = o[..., None, :, :] - u[..., :, None, :], u[..., :, None, :] - o[..., None, :, :]
            for got, want in ((line_of_sight(u, o), want_r), (relative_velocity(u, o), want_w)):
                assert got.shape == want.shape and got.tobytes() == want.tobytes()


def test_detection_angle_equals_the_numpy_expression():
    """cos(phi) of the compiled ufunc equals the NumPy expression it replaced (``np.sum(r * w, -1)`` over
    ``where``-guarded norms, clipped), bit for bit, in 3-D and 2-D, with zero, huge and non-finite vectors; the
    norms a caller passes give the same result; other vector sizes are named in an error."""
    from uav_formation_env.geometry import EPS, detection_angle, norm
    rng = np.random.default_rng(9)
    for c in (3, 2):
        r, w = _special(rng, (4000, c)), _special(rng, (4000, c))
        r[:200] = 0.0
        w[200:400] = -0.0
        with np.errstate(invalid="ignore", over="ignore"):
            dn, wn = norm(r), norm(w)
            ok = (dn > EPS) & (wn > EPS)
            want = np.clip(np.where(ok, np.sum(r * w, axis=-1) / np.where(ok, dn * wn, 1.0), 0.0), -1.0, 1.0)
            for got in (detection_angle(r, w), detection_angle(r, w, dn, wn)):
                assert got[0].tobytes() == want.tobytes()
                assert np.array_equal(got[1], np.arccos(want), equal_nan=True)
        assert (want == 0).sum() > 400 and np.isnan(want).any() and (np.abs(want) == 1).any()  # the special cases
    with pytest.raises(ValueError, match=r"detection_angle: r and w must have shape \(\.\.\., 3\) or \(\.\.\., 2\), "
                                         r"got \(5, 4\) and \(5, 4\)"):
        detection_angle(np.ones((5, 4)), np.ones((5, 4)))


def test_xz_components_read_in_place_equal_the_projected_coordinates():
    """analyze_cones hands the kernel the 3-D vectors with the XZ plane's components (0, 2); fed the packed
    in-plane coordinates of project_planes instead (the relvel path's layout), it writes the same bits."""
    from uav_formation_env.geometry import project_planes
    rng = np.random.default_rng(4)
    b, n, k = 30, 3, 4
    state = _random_state(rng, b, n, k)
    geo = relative_geometry(state)
    avoiding, block = rng.random((b, n, k)) < 0.6, rng.random((b, n, k)) < 0.6
    got = analyze_cones(state, geo, avoiding, 2900.0, 3045.0, DynamicsConfig(), block=block)
    vu = np.broadcast_to(geo.vel[:, :, None, :], geo.w.shape)
    packed = [np.moveaxis(project_planes(v, geo.w), 0, -2).reshape(b, n, k, 4) for v in (geo.r, geo.w, vu)]
    want = ck.ConeOutputs(*(np.empty_like(x) for x in got))
    ck.cone_analysis(ck.ConeInputs(*packed, np.array([[0, 1], [2, 3]]), state.uav_psi, state.uav_gamma,
                                   state.uav_speed, state.obs_mask, avoiding, block, state.alive),
                     ck.ConeParams(2900.0, 3045.0, DynamicsConfig().r_lim, DynamicsConfig().q_lim,
                                   DynamicsConfig().gamma_max, True, True, 1e-4, True, False, True), want)
    for name, a, w in zip(ck.ConeOutputs._fields, got, want):
        assert a.tobytes() == w.tobytes(), name
    assert got.use.any() and (got.delta[0] != 0).any()


def test_observations_on_the_lean_analysis_equal_the_full_ones():
    """The env's cone features (phi_s, beta, d_p sin|phi| of the heading plane, S_paper of both planes) read the
    lean analysis with every heading-plane cone (``heading_cones=True``): the same observations, bit for bit, as
    on the full analysis, over 40 decisions of random encounters; the analysis itself skips cells."""
    from uav_formation_env import batch_env as be
    from uav_formation_env.config import ObsConfig

    config = dataclasses.replace(random_config(), obs=ObsConfig(cone_features=True, margin_features=True))
    env = BatchedEnv("random", 16, config=config, encounter=ENC, labels=False)
    env.reset(seeds=list(range(4, 20)))
    calls = []
    real = be.analyze_cones

    def both(*args, **kw):
        lean = real(*args, **kw)
        calls.append((lean, real(*args), args[0]))
        return lean

    full_obs = []
    with pytest.MonkeyPatch.context() as m:
        m.setattr(be, "analyze_cones", both)
        for _ in range(40):
            obs = env.observe()
            with pytest.MonkeyPatch.context() as m2:
                m2.setattr(be, "analyze_cones", lambda *a, **kw: real(*a))
                full_obs.append((obs, env.observe()))
            env.step(np.zeros((16, env.n_max, 2)) + 0.3, observe=False)
    for lean_o, full_o in full_obs:
        assert lean_o.tobytes() == full_o.tobytes()
    lean, full, ws = calls[-1]
    real = ws.alive[..., None] & ws.obs_mask[:, None, :]          # the UAVs observed, real slots
    assert np.isnan(lean.beta[1][real]).any() and not np.isnan(full.beta[1][real]).any()   # cells skipped
    assert not np.isnan(lean.beta[0][real]).any() and np.isnan(lean.beta[0][~real]).all() and (~real).any()


def test_the_logged_margins_read_late_are_those_of_their_decision():
    """info's S_paper and angles are computed on their first read from the decision's own inputs: read after the
    env has stepped (with UAVs failing) and reset every row, and after a pickle round trip, they equal those read
    at once; the keys keep their order."""
    cfg = dataclasses.replace(random_config(), perturb=PerturbationConfig(failure_t=1.0))
    env = BatchedEnv("random", 12, cfg, encounter=ENC, labels=False)
    env.reset(seeds=list(range(12)))
    now, late = CollisionConeExpert(cfg), CollisionConeExpert(cfg)
    now.reset(env.world_state)
    late.reset(env.world_state)
    for step in range(30):
        ws = env.world_state
        u = now.act(ws)
        at_once = {key: now.info[key].copy() for key in ("S_paper_h", "S_paper_v", "phi_s_h")}
        late.act(ws)
        late = pickle.loads(pickle.dumps(late))     # an acted expert pickles (worker pools), its log with it
        env.step(np.clip(env.commands_from_setpoints(u, ws), -1.0, 1.0))
        env.reset(seeds=list(range(100 + 12 * step, 112 + 12 * step)))   # writes into the state's arrays
        assert list(late.info) == list(now.info) and len(late.info) == 25
        for key, value in at_once.items():
            assert np.array_equal(late.info[key], value, equal_nan=True), (key, step)
        now.reset(env.world_state)
        late.reset(env.world_state)
    assert np.isfinite(at_once["S_paper_h"]).any()


def test_the_log_is_a_dict_to_its_readers():
    """info behaves as the dict it replaced: keys set, replaced and deleted before or after the lazy keys are read
    stay so (a lazy key set first is not overwritten by the computed one), ``|`` and ``copy`` give dicts with every
    key, ``|=`` updates it in place."""
    cfg = random_config()
    env = BatchedEnv("random", 8, cfg, encounter=ENC, labels=False)
    env.reset(seeds=list(range(8)))
    expert = CollisionConeExpert(cfg)
    expert.reset(env.world_state)
    expert.act(env.world_state)
    info, mine = expert.info, np.zeros(3)
    order = list(info)
    info["S_paper_v"] = mine               # a lazy key, set before any was computed
    del info["phi_s_h"]
    info["note"] = "kept"
    assert "S_paper_h" in info and "phi_s_h" not in info and list(info)[-1] == "note"
    assert info["S_paper_h"].shape == (8, env.n_max, env.k_max)   # computes the lazy keys still wanted
    assert info["S_paper_v"] is mine and "phi_s_h" not in info and len(info) == len(order)
    with pytest.raises(KeyError):
        info["phi_s_h"]
    with pytest.raises(KeyError):
        del info["phi_s_h"]
    merged = info | {"extra": 1}
    assert type(merged) is dict and merged["extra"] == 1 and merged["S_paper_v"] is mine
    assert ({"extra": 1} | info)["note"] == "kept" and type(info.copy()) is dict and info.copy().keys() == info.keys()
    info |= {"plane": "replaced"}
    assert expert.info is info and info["plane"] == "replaced" and list(info) == [k for k in order if k != "phi_s_h"
                                                                               ] + ["note"]
