"""Drawing and labelling a batch of encounters at once (issue 14): the same encounters and labels, bit for
bit, as the per-encounter path of 6ec61bf (kept below as the reference), for several presets and overrides;
and the exact pruned reachability kernel against the full one."""

import math

import numpy as np
import pytest

from training.batch_runs import base_config, draw_batch, generator, label_entries
from uav_formation_env.cones import analyze_cones, relative_geometry
from uav_formation_env.config import APPROACHES, DynamicsConfig, ScenarioConfig
from uav_formation_env.dynamics import velocity
from uav_formation_env.formation import FIXED_SIZE, slot_offsets
from uav_formation_env.geometry import is_threat
from uav_formation_env.reachability import LABELS, best_and_hold, best_separation, hold_index, label
from uav_formation_env.scenarios import _clear_of, encounter_labels, label_encounters, sample_encounter
from uav_formation_env.state import initial_state

FIELDS = ("uav_pos", "uav_psi", "uav_gamma", "obs_pos", "obs_vel", "goal", "slots")


# -- the reference: the per-encounter draw and labels of 6ec61bf, verbatim but for the names ---------------------
def _ref_obstacle_velocity(rng, approach, enc, v):
    deg = np.radians
    if approach == "static":
        return np.zeros(3), 0.0
    if approach == "overtaking":
        chi, ratio = rng.uniform(-deg(20), deg(20)), rng.uniform(0.2, 0.6)
    elif approach == "from_behind":
        chi = rng.choice([-1.0, 1.0]) * rng.uniform(deg(10), deg(50))
        ratio = rng.uniform(1.2, max(enc.max_speed_ratio, 1.2))
    else:
        chi = (np.pi + rng.uniform(-deg(20), deg(20)) if approach == "head_on"
               else rng.choice([-1.0, 1.0]) * rng.uniform(deg(45), deg(135)))
        fast = rng.random() < enc.fast_fraction
        ratio = rng.uniform(1.0, enc.max_speed_ratio) if fast else rng.uniform(0.3, 1.0)
    return ratio * v * np.array([np.cos(chi), np.sin(chi), 0.0]), ratio


def ref_sample_encounter(rng, enc, config, name="random", max_tries=200):
    v, d_rg = config.dynamics.speed, config.sensor.d_rg
    n = int(rng.integers(enc.n_uavs[0], enc.n_uavs[1] + 1))
    if n == 1:
        shape, spacing = "single", 0.0
        slots = slot_offsets("single", 1, 1.0)
    else:
        shapes = [s for s in enc.shapes if FIXED_SIZE.get(s, n) == n] or ["v"]
        shape, spacing = str(rng.choice(shapes)), float(rng.uniform(*enc.spacing))
        slots = slot_offsets(shape, n, spacing)
    k = int(rng.integers(enc.n_obstacles[0], enc.n_obstacles[1] + 1))
    three_d = bool(rng.random() < enc.p_3d)
    weights = np.asarray(enc.approach_weights, float) / np.sum(enc.approach_weights)
    v_u = np.array([v, 0.0, 0.0])
    obs_pos, obs_vel, approaches, ratios, times = [], [], [], [], []
    for _ in range(k):
        for _ in range(max_tries):
            approach = str(rng.choice(APPROACHES, p=weights))
            vel, ratio = _ref_obstacle_velocity(rng, approach, enc, v)
            w = v_u - vel
            wn = np.linalg.norm(w)
            t_c = rng.uniform(*enc.start_range) * d_rg / max(wn, 1e-9)
            if wn < 1.0 or t_c > enc.max_encounter_time:
                continue
            across = np.array([-w[1], w[0], 0.0]) / max(np.hypot(w[0], w[1]), 1e-9)
            offset = across * rng.uniform(*enc.cpa_offset)
            if three_d:
                offset[2] = rng.uniform(*enc.altitude_offset)
            target = slots[int(rng.integers(n))]
            pos = target + v_u * t_c + offset - vel * t_c
            if np.linalg.norm(pos[None] - slots, axis=-1).min() > 1.05 * d_rg:
                break
        else:
            raise RuntimeError("could not place obstacle")
        obs_pos.append(pos)
        obs_vel.append(vel)
        approaches.append(approach)
        ratios.append(round(float(ratio), 4))
        times.append(float(t_c))
    t_last = max(times, default=60.0)
    goal = np.array([v * (t_last + enc.goal_margin), 0.0, 0.0])
    t_end = float(np.ceil((goal[0] / v) * enc.time_limit[0] + enc.time_limit[1]))
    info = {"shape": shape, "spacing": round(spacing, 2), "three_d": three_d,
            "approach": approaches, "speed_ratio": ratios}
    return ScenarioConfig(name=name, uav_pos=slots.copy(), uav_psi=np.zeros(n), uav_gamma=np.zeros(n),
                          obs_pos=np.array(obs_pos, float).reshape(k, 3),
                          obs_vel=np.array(obs_vel, float).reshape(k, 3), goal=goal, slots=slots,
                          t_end=t_end, info=info)


def _ref_detection_time(scenario, speed, d_rg):
    if scenario.n_obstacles == 0:
        return np.inf
    vel = velocity(np.full(scenario.n_uavs, speed), scenario.uav_psi, scenario.uav_gamma)
    r0 = scenario.obs_pos[None] - scenario.uav_pos[:, None]
    w = vel[:, None] - scenario.obs_vel[None]
    a = np.sum(w * w, -1)
    b = np.sum(r0 * w, -1)
    c = np.sum(r0 * r0, -1) - d_rg * d_rg
    disc = b * b - a * c
    ok = (a > 1e-12) & (disc >= 0)
    t = np.where(ok, (b - np.sqrt(np.maximum(disc, 0))) / np.where(a > 1e-12, a, 1.0), np.inf)
    t = np.where(c <= 0, 0.0, np.where(t >= 0, t, np.inf))
    return float(t.min())


def ref_encounter_labels(scenario, config, guidance_margin=1.05, label_names=LABELS):
    dyn, sen = config.dynamics, config.sensor
    t_det = _ref_detection_time(scenario, dyn.speed, sen.d_rg)
    out = {"t_detect": None, "threat": False, "S_paper_h": None, "S_paper_v": None, "S_dec": None,
           "best_min_distance": None, "label": "feasible", "counterfactual_loss": False}
    if not np.isfinite(t_det):
        return out
    n, k = scenario.n_uavs, scenario.n_obstacles
    vel = velocity(np.full(n, dyn.speed), scenario.uav_psi, scenario.uav_gamma)
    state = initial_state(
        (scenario.uav_pos + vel * t_det)[None], scenario.uav_psi[None], scenario.uav_gamma[None],
        np.full((1, n), dyn.speed), (scenario.obs_pos + scenario.obs_vel * t_det)[None],
        scenario.obs_vel[None], np.ones((1, k), bool), scenario.goal[None], scenario.slots[None])
    geo = relative_geometry(state)
    detected = (geo.dist <= sen.d_rg + 1.0).any(1, keepdims=True)
    threat = detected & is_threat(geo.cphi, geo.dist, geo.phi, sen.d_c) & (geo.wn > 1e-9)
    cone = analyze_cones(state, geo, threat, sen.d_c, guidance_margin * sen.d_c, dyn)
    horizon = max(scenario.t_end - t_det, 1.0)
    best = best_separation(state.uav_pos, state.uav_psi, state.uav_gamma, state.uav_speed,
                           state.obs_pos, state.obs_vel, state.obs_mask, dyn, min(horizon, 600.0), dt=1.0)[0]
    labels = label(best.max(-1), sen.d_c)
    hold = np.minimum(best[:, hold_index()], np.linalg.norm(
        scenario.obs_pos[None] - scenario.uav_pos[:, None], axis=-1).min(-1))
    out.update(t_detect=round(t_det, 3), threat=bool(threat.any()),
               best_min_distance=[round(float(x), 1) for x in best.max(-1)],
               label=label_names[int(labels.max())], counterfactual_loss=bool((hold <= sen.d_c).any()))
    if threat.any():
        s_p = cone.s_paper[:, 0][:, threat[0]]
        if np.isfinite(s_p[0]).any():
            out["S_paper_h"] = round(float(np.nanmin(s_p[0])), 1)
        if np.isfinite(s_p[1]).any():
            out["S_paper_v"] = round(float(np.nanmin(s_p[1])), 1)
        s_dec = cone.s_dec[:, :, 0].max(axis=(0, 1))[threat[0].any(-1)]
        out["S_dec"] = float(np.clip(s_dec.min(), -1e9, 1e9).round(1))
    return out


def ref_draw_batch(seed, batch, size, gen, start):
    rng = np.random.default_rng([seed, batch])
    config = base_config(gen["overrides"])
    shares = np.array([s for s, _ in gen["variants"]])
    entries = []
    for j in range(size):
        enc = gen["variants"][int(rng.choice(len(shares), p=shares))][1]
        sc = ref_sample_encounter(rng, enc, config, name=f"mc_{start + j:07d}")
        labels = ref_encounter_labels(sc, config, label_names=gen["labels"])
        entries.append((ScenarioConfig(**{**{f: getattr(sc, f) for f in (*FIELDS, "name", "t_end")},
                                          "info": {**sc.info, **labels}}), gen["overrides"]))
    return entries


# -- helpers -------------------------------------------------------------------------------------------------------
def same_value(a, b) -> bool:
    """Equal, bit for bit for floats (NaN equals NaN, -0.0 is not 0.0), recursively through lists and dicts."""
    if isinstance(a, float) and isinstance(b, float):
        return math.copysign(1.0, a) == math.copysign(1.0, b) and (a == b or (math.isnan(a) and math.isnan(b)))
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(same_value(x, y) for x, y in zip(a, b))
    if isinstance(a, dict) and isinstance(b, dict):
        return list(a) == list(b) and all(same_value(a[key], b[key]) for key in a)
    return type(a) is type(b) and a == b


def assert_same_scenario(got: ScenarioConfig, want: ScenarioConfig) -> None:
    assert got.name == want.name and same_value(got.t_end, want.t_end), got.name
    for f in FIELDS:
        a, b = getattr(got, f), getattr(want, f)
        assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes(), (got.name, f)
    assert same_value(got.info, want.info), (got.name, got.info, want.info)


# -- the draw and the labels ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("preset, sets, size", [
    ("encounters_v1", None, 200),                                              # two variants, K up to 8
    ("vertical", None, 60),                                                    # overrides (r_lim, gamma_max), no 3D
    ("encounters_v0", {"n_obstacles": [0, 3], "n_uavs": [1, 4], "p_3d": 0.5}, 120),   # v0 names, K = 0 cases
])
def test_draw_batch_equals_the_per_encounter_path(preset, sets, size):
    gen = generator(preset, sets)
    got, t_labels = draw_batch(11, 4, size, gen, 4 * size)
    want = ref_draw_batch(11, 4, size, gen, 4 * size)
    assert len(got) == len(want) == size and t_labels > 0
    for (sc, ov), (ref, ref_ov) in zip(got, want):
        assert ov == ref_ov
        assert_same_scenario(sc, ref)
    # the padding was exercised: mixed formation and obstacle counts, threatened and clear encounters
    scs = [sc for sc, _ in got]
    assert len({sc.n_uavs for sc in scs}) >= 3 and len({sc.n_obstacles for sc in scs}) >= 2
    if sets:   # encounters without obstacles or without a threat
        assert min(sc.n_obstacles for sc in scs) == 0 and {sc.info["threat"] for sc in scs} == {True, False}
    else:      # and labels other than feasible
        assert len({sc.info["label"] for sc in scs}) >= 2


def test_sample_encounter_consumes_the_generator_as_before():
    gen = generator("dense", {"approach_weights": [1, 1, 1, 1, 1], "p_3d": 0.5})
    config = base_config(gen["overrides"])
    enc = gen["variants"][0][1]
    rng, ref = np.random.default_rng(5), np.random.default_rng(5)
    for i in range(40):
        assert_same_scenario(sample_encounter(rng, enc, config, name=f"e{i}"),
                             ref_sample_encounter(ref, enc, config, name=f"e{i}"))
        assert rng.bit_generator.state == ref.bit_generator.state


def test_label_encounters_equal_the_labels_one_at_a_time():
    gen = generator("dense_v1", None)
    config = base_config(gen["overrides"])
    rng = np.random.default_rng(2)
    scs = [ref_sample_encounter(rng, gen["variants"][0][1], config) for _ in range(30)]
    batched = label_encounters(scs, config, label_names=gen["labels"])
    for sc, lab in zip(scs, batched):
        want = ref_encounter_labels(sc, config, label_names=gen["labels"])
        assert same_value(lab, want) and same_value(encounter_labels(sc, config, label_names=gen["labels"]), want)
    assert label_encounters([], config) == []


# -- the pruned reachability kernel --------------------------------------------------------------------------------
@pytest.mark.parametrize("dt, dyn", [(1.0, DynamicsConfig()),                       # the labels' step, a swing
                                     (0.5, DynamicsConfig(tau_psi=2.0, tau_gamma=3.0)),  # settling, no swing
                                     (0.7, DynamicsConfig(r_lim=0.02, gamma_max=0.6))])  # vertical's limits
def test_best_and_hold_equals_best_separation_env_by_env(dt, dyn):
    rng = np.random.default_rng(1)
    b, n, k = 24, 3, 3
    pos = rng.uniform(-600, 600, (b, n, 3)) * [1, 1, 0.1]
    psi, gam, spd = rng.uniform(-0.4, 0.4, (b, n)), rng.uniform(-0.1, 0.1, (b, n)), rng.uniform(40, 60, (b, n))
    obs = rng.uniform(1500, 5000, (b, k, 3)) * rng.choice([-1, 1], (b, k, 3)) * [1, 1, 0.05]
    vel = -obs / np.linalg.norm(obs, axis=-1, keepdims=True) * rng.uniform(0, 90, (b, k, 1))
    obs_mask, uav_mask = rng.random((b, k)) < 0.7, rng.random((b, n)) < 0.85
    obs_mask[0] = False                                                        # an env without obstacles
    horizon = rng.uniform(0, 200, b)
    horizon[1] = 0.0
    best, hold = best_and_hold(pos, psi, gam, spd, obs, vel, obs_mask, dyn, horizon, dt=dt, uav_mask=uav_mask)
    for j in range(b):
        one = slice(j, j + 1)
        ref = best_separation(pos[one], psi[one], gam[one], spd[one], obs[one], vel[one], obs_mask[one], dyn,
                              horizon[j], dt=dt, uav_mask=uav_mask[one])[0]
        np.testing.assert_array_equal(best[j], ref.max(-1))
        np.testing.assert_array_equal(hold[j], ref[:, hold_index()])
    assert np.isinf(best[0]).all() and np.isinf(best[~uav_mask]).all()


def test_best_and_hold_refuses_bad_horizons():
    z = np.zeros((2, 1))
    args = (np.zeros((2, 1, 3)), z, z, z + 50.0, np.ones((2, 1, 3)) * 900.0, np.zeros((2, 1, 3)),
            np.ones((2, 1), bool), DynamicsConfig())
    with pytest.raises(ValueError, match=r"best_and_hold: horizon must be \(B,\) = \(2,\)"):
        best_and_hold(*args, np.ones(3))
    with pytest.raises(ValueError, match="best_and_hold: horizon"):
        best_and_hold(*args, np.array([1.0, -1.0]))
    with pytest.raises(ValueError, match="best_and_hold: dt"):
        best_and_hold(*args, np.ones(2), dt=0.0)
    with pytest.raises(ValueError, match="best_and_hold: uav_psi must have shape"):
        best_and_hold(*args[:1], np.zeros(2), *args[2:], np.ones(2))


def test_labels_left_to_the_workers_are_the_same():
    gen = generator("encounters_v1", {"n_uavs": [1, 3], "n_obstacles": [1, 3]})
    whole, _ = draw_batch(3, 1, 40, gen, 0)
    bare, seconds = draw_batch(3, 1, 40, gen, 0, label=False)
    assert seconds == 0.0 and "label" not in bare[0][0].info
    assert label_entries(bare[:13], gen) > 0 and label_entries(bare[13:], gen) > 0   # two workers' shares
    for (sc, _), (ref, _) in zip(bare, whole):
        assert_same_scenario(sc, ref)


def test_clear_of_is_numpys_answer_at_the_threshold():
    rng = np.random.default_rng(4)
    slots = rng.uniform(-3000, 3000, (5, 3))
    radius = 6300.0
    cases = [slots[2] + radius * np.array([1.0, 0.0, 0.0]), slots[0] + radius * np.array([0.6, 0.8, 0.0])]
    for _ in range(200):  # on the sphere around a slot: Python's sums in doubt, NumPy asked
        u = rng.normal(size=3)
        cases.append(slots[rng.integers(5)] + radius * u / np.linalg.norm(u) * (1 + rng.uniform(-1e-13, 1e-13)))
    cases += list(rng.uniform(-12000, 12000, (200, 3)))
    for pos in cases:
        pos = [float(x) for x in pos]
        want = bool(np.linalg.norm(np.array(pos) - slots, axis=-1).min() > radius)
        assert _clear_of(pos, slots.tolist(), slots, radius) == want
