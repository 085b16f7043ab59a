"""Configuration validation and scenario construction (spec section 2 defaults, section 7)."""

import dataclasses
import math

import numpy as np
import pytest

from uav_formation_env import (
    DynamicsConfig,
    EnvConfig,
    FormationConfig,
    FormationSim,
    SensorConfig,
    initial_state,
    make_scenario,
    scenario_names,
)

# ---------------------------------------------------------------- defaults (spec section 2)

def test_defaults_match_spec():
    d, s, f = DynamicsConfig(), SensorConfig(), FormationConfig()
    assert d.speed == 56.0
    assert d.r_lim == pytest.approx(math.radians(10.0))
    assert d.q_lim == pytest.approx(math.radians(5.0))
    assert d.gamma_max == pytest.approx(math.radians(30.0))
    assert (d.tau_psi, d.tau_gamma, d.dt) == (0.5, 0.5, 0.05)
    assert (s.d_c, s.d_rg) == (2900.0, 6000.0)
    assert (f.d_fs, f.lookahead) == (1500.0, 3000.0)


# ---------------------------------------------------------------- invalid values name the field

@pytest.mark.parametrize("kwargs, field", [
    ({"speed": -56.0}, "speed"),
    ({"speed": 0.0}, "speed"),
    ({"speed": float("nan")}, "speed"),
    ({"r_lim": -0.1}, "r_lim"),
    ({"q_lim": 0.0}, "q_lim"),
    ({"tau_psi": -1.0}, "tau_psi"),
    ({"dt": 0.0}, "dt"),
    ({"dt": -0.05}, "dt"),
    ({"gamma_max": math.pi / 2}, "gamma_max"),
])
def test_dynamics_invalid(kwargs, field):
    with pytest.raises(ValueError, match=f"DynamicsConfig.{field}"):
        DynamicsConfig(**kwargs)


@pytest.mark.parametrize("kwargs, field", [
    ({"d_c": -2900.0}, "d_c"),
    ({"d_rg": -1.0}, "d_rg"),
    ({"d_rg": 2900.0}, "d_rg"),          # d_RG <= d_C
    ({"d_rg": 2000.0}, "d_rg"),
    ({"d_c": 7000.0}, "d_rg"),           # default d_RG = 6000 < d_C
])
def test_sensor_invalid(kwargs, field):
    with pytest.raises(ValueError, match=f"SensorConfig.{field}"):
        SensorConfig(**kwargs)


def test_formation_invalid_radius():
    with pytest.raises(ValueError, match="FormationConfig.d_fs"):
        FormationConfig(d_fs=-1500.0)
    with pytest.raises(ValueError, match="FormationConfig.lookahead"):
        FormationConfig(lookahead=0.0)


@pytest.mark.parametrize("d_fs", [2900.0, 3000.0])
def test_d_fs_not_below_d_c(d_fs):
    with pytest.raises(ValueError, match="d_fs"):
        make_scenario("paper_iv_b", d_fs=d_fs)
    cfg = make_scenario("paper_iv_b")
    with pytest.raises(ValueError, match="FormationConfig.d_fs"):
        EnvConfig(scenario=cfg.scenario, formation=FormationConfig(d_fs=d_fs))


def test_d_fs_checked_against_overridden_d_c():
    assert make_scenario("paper_iv_b", d_fs=2500.0).formation.d_fs == 2500.0
    with pytest.raises(ValueError, match="d_fs"):
        make_scenario("paper_iv_b", d_c=1400.0)


@pytest.mark.parametrize("delay", [0.07, 1.51, 0.025])
def test_delay_not_multiple_of_dt(delay):
    with pytest.raises(ValueError, match="delay_s"):
        make_scenario("paper_iv_b", delay_s=delay)


def test_delay_negative_and_valid():
    with pytest.raises(ValueError, match="delay_s"):
        make_scenario("paper_iv_b", delay_s=-0.05)
    assert make_scenario("paper_iv_b", delay_s=3.0).delay_steps == 60
    assert make_scenario("paper_delay_1_5").delay_steps == 30
    assert make_scenario("paper_delay_3_0").delay_steps == 60
    # a delay that fits the default dt but not a changed one
    with pytest.raises(ValueError, match="delay_s"):
        make_scenario("paper_delay_1_5", dt=0.4)


def test_unknown_scenario_name():
    with pytest.raises(ValueError, match="no_such_scenario"):
        make_scenario("no_such_scenario")


def test_unknown_override_field():
    with pytest.raises(ValueError, match="wing_span"):
        make_scenario("paper_iv_b", wing_span=12.0)
    with pytest.raises(ValueError, match="wing_span"):
        make_scenario("paper_iv_b").replace(d_rg=7000.0, wing_span=12.0)


def test_nan_in_scenario_array():
    obs_vel = np.array([[-56.0, 0.0, 0.0], [0.0, np.nan, 0.0]])
    with pytest.raises(ValueError, match="ScenarioConfig.obs_vel"):
        make_scenario("paper_iv_b", obs_vel=obs_vel)
    sc = make_scenario("paper_iv_b").scenario
    pos = sc.uav_pos.copy()
    pos[1, 0] = np.inf
    with pytest.raises(ValueError, match="ScenarioConfig.uav_pos"):
        dataclasses.replace(sc, uav_pos=pos)


def test_bad_scenario_shape():
    sc = make_scenario("paper_iv_b").scenario
    with pytest.raises(ValueError, match="ScenarioConfig.uav_psi"):
        dataclasses.replace(sc, uav_psi=np.zeros(2))


def _state_args():
    b, n, k = 2, 3, 1
    return {"uav_pos": np.zeros((b, n, 3)), "uav_psi": np.zeros((b, n)),
            "uav_gamma": np.zeros((b, n)), "uav_speed": np.full((b, n), 56.0),
            "obs_pos": np.ones((b, k, 3)), "obs_vel": np.zeros((b, k, 3)),
            "obs_mask": np.ones((b, k), bool), "goal": np.zeros((b, 3)),
            "slots": np.zeros((b, n, 3))}


@pytest.mark.parametrize("field", ["uav_pos", "uav_psi", "uav_gamma", "obs_pos", "obs_vel",
                                   "goal", "slots"])
def test_nan_in_world_state(field):
    args = _state_args()
    initial_state(**args)                      # valid as given
    bad = args[field].copy()
    bad.reshape(-1)[-1] = np.nan
    args[field] = bad
    with pytest.raises(ValueError, match=f"WorldState.{field}"):
        initial_state(**args)


def test_world_state_bad_shape_and_speed():
    args = _state_args()
    args["goal"] = np.zeros((2, 2))
    with pytest.raises(ValueError, match="WorldState.goal"):
        initial_state(**args)
    args = _state_args()
    args["uav_speed"] = np.zeros((2, 3))
    with pytest.raises(ValueError, match="WorldState.uav_speed"):
        initial_state(**args)


# ---------------------------------------------------------------- make_scenario

def test_make_scenario_overrides():
    cfg = make_scenario("paper_iv_b", d_rg=5550.0)
    assert cfg.sensor.d_rg == 5550.0
    assert cfg.sensor.d_c == 2900.0            # the rest untouched
    cfg = make_scenario("paper_iv_b", r_lim=math.radians(5.0), delay_s=1.5, lookahead=2000.0,
                        t_end=100.0)
    assert cfg.dynamics.r_lim == pytest.approx(math.radians(5.0))
    assert cfg.delay_s == 1.5 and cfg.delay_steps == 30
    assert cfg.formation.lookahead == 2000.0
    assert cfg.scenario.t_end == 100.0 and cfg.n_steps == 2000
    base = make_scenario("paper_iv_b")
    assert base.sensor.d_rg == 6000.0 and base.delay_s == 0.0   # no shared mutable state


def test_make_scenario_all_names_build_and_reset():
    names = scenario_names()
    assert len(names) == 10 and names[0] == "paper_iv_b"
    for name in names:
        cfg = make_scenario(name)
        assert cfg.scenario.name == name
        state = FormationSim(cfg).reset(2)
        assert state.uav_pos.shape == (2, cfg.scenario.n_uavs, 3)


def test_paper_scenario_contents():
    cfg = make_scenario("paper_iv_b")
    sc = cfg.scenario
    np.testing.assert_allclose(sc.uav_pos, [[0, 0, 0], [-1558.85, 900, 0], [-1558.85, -900, 0]],
                               atol=0.01)
    np.testing.assert_allclose(sc.obs_pos, [[14000, 1200, 0], [8000, -9000, 0]])
    np.testing.assert_allclose(sc.obs_vel, [[-56, 0, 0], [0, 56, 0]])
    np.testing.assert_allclose(sc.goal, [30000, 0, 0])
    assert cfg.n_steps == 10000
    iv_d = make_scenario("paper_iv_d").scenario
    np.testing.assert_allclose(iv_d.uav_pos[1], [-3117.69, 1800, 0], atol=0.01)
    lb = make_scenario("paper_left_back").scenario
    assert np.linalg.norm(lb.obs_vel[0]) == pytest.approx(84.0, abs=0.01)
    vert = make_scenario("unit_vertical")
    assert vert.scenario.n_uavs == 1
    assert vert.dynamics.r_lim == pytest.approx(math.radians(0.5))
    assert vert.dynamics.gamma_max == pytest.approx(math.radians(40.0))


def test_scenario_arrays_are_read_only():
    sc = make_scenario("paper_iv_b").scenario
    with pytest.raises(ValueError):
        sc.obs_pos[0, 0] = 1.0


def test_scenario_dict_round_trip_with_and_without_obstacles():
    import json

    from uav_formation_env.config import ScenarioConfig

    sc = make_scenario("paper_iv_d").scenario
    empty = dataclasses.replace(sc, obs_pos=np.zeros((0, 3)), obs_vel=np.zeros((0, 3)))
    for s in (sc, empty):
        back = ScenarioConfig.from_dict(json.loads(json.dumps(s.to_dict())))
        assert back.n_obstacles == s.n_obstacles
        np.testing.assert_array_equal(back.uav_pos, s.uav_pos)
        np.testing.assert_array_equal(back.obs_pos.reshape(-1, 3), s.obs_pos)


def test_numpy_scalars_are_stored_as_python_floats():
    """np.float64(6000.3) and 6000.3 give the same config and the same float32 observations (a
    NumPy scalar would make NumPy 2 compute the observation in float64)."""
    from uav_formation_env.batch_env import BatchedEnv

    c = make_scenario("paper_iv_b", d_rg=np.float64(6000.3), speed=np.float32(56.0))
    assert type(c.sensor.d_rg) is float and type(c.dynamics.speed) is float
    ref = make_scenario("paper_iv_b", d_rg=6000.3, speed=56.0)
    assert c.sensor == ref.sensor and c.dynamics == ref.dynamics
    obs = [BatchedEnv("random", 2, config=cfg, labels=False).reset(seeds=[0, 1])
           for cfg in (c, make_scenario("paper_iv_b", d_rg=6000.3))]
    np.testing.assert_array_equal(obs[0], obs[1])
