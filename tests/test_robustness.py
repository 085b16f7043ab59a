"""API robustness (issue 11, section 4): bad input gives a ValueError naming the field, accepted
input gives finite observations and rewards.

The regression tests reproduce each reported fault; the property-based tests (hypothesis) feed
thousands of bad and boundary inputs to the public constructors, resets and steps and allow only
the documented exceptions: ValueError, RuntimeError for a step before reset (AssertionError from
PettingZoo's order enforcement in the AEC env).
"""

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

import uav_formation_env as ufe
from uav_formation_env.batch_env import BatchedEnv
from uav_formation_env.config import (
    DynamicsConfig,
    EncounterConfig,
    EnvConfig,
    EpisodeConfig,
    FormationConfig,
    ObsConfig,
    RewardConfig,
    ScenarioConfig,
    SensorConfig,
)
from uav_formation_env.core import FormationSim
from uav_formation_env.single_env import SingleUAVEnv


def fast(n):
    """``n`` examples, no per-example deadline (2 shared cores), a fixed example sequence (derandomized, no
    example database written into the tree)."""
    return settings(max_examples=n, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much,
                                           HealthCheck.data_too_large])


def _zeros(env):
    return {a: np.zeros(2) for a in env.agents}


def _finite_outputs(obs, rewards, info=None):
    assert np.isfinite(np.asarray(obs, dtype=float)).all()
    assert np.isfinite(np.asarray(rewards, dtype=float)).all()
    if info is not None:
        assert all(np.isfinite(v).all() for v in info["reward_terms"].values())


# ------------------------------------------------------------------ the reported faults

def test_paper_name_with_another_encounters_config_is_refused():
    other = ufe.make_scenario("unit_vertical")
    with pytest.raises(ValueError, match="'paper_iv_b'.*'unit_vertical'"):
        ufe.parallel_env(scenario="paper_iv_b", config=other)
    with pytest.raises(ValueError, match="'paper_iv_b'.*'unit_vertical'"):
        BatchedEnv("paper_iv_b", 1, other, labels=False)
    with pytest.raises(ValueError, match="'paper_iv_b'.*'unit_vertical'"):
        ufe.env(scenario="paper_iv_b", config=other)
    # the same encounter with other parameters, a random or an explicit scenario: the config applies
    env = ufe.parallel_env("paper_iv_b", config=ufe.make_scenario("paper_iv_b", t_end=100.0), labels=False)
    env.reset(seed=0)
    assert env.scenario.name == "paper_iv_b" and env.scenario.t_end == 100.0
    assert BatchedEnv("random", 1, other, labels=False).config is other
    sc = ufe.make_scenario("paper_iv_b").scenario
    assert BatchedEnv(sc, 1, other, labels=False).config.scenario is sc


def _aec_run(bad_at=None, bad=(np.nan, 0.0), cycles=3):
    """Observations and rewards of an AEC paper_iv_b run under fixed actions; ``bad_at``: the agent
    index that first gives ``bad`` (refused) in every cycle."""
    env = ufe.env("paper_iv_b", labels=False)
    env.reset(seed=3)
    out = []
    for c in range(cycles):
        for i, agent in enumerate(list(env.agents)):
            assert env.agent_selection == agent
            if i == bad_at:
                with pytest.raises(ValueError, match=f"action of {agent}"):
                    env.step(np.array(bad))
                assert env.agent_selection == agent  # still this agent's turn
            env.step(np.array([0.3 * (i - 1), 0.1 * c], np.float32))
        out.append((env.last()[0].copy(), dict(env.rewards)))
    return out


@pytest.mark.parametrize("bad_at", [0, 2])  # the first agent, and the last (whose action steps the env)
def test_rejected_aec_action_leaves_the_env_as_it_was(bad_at):
    clean = _aec_run()
    for bad in [(np.nan, 0.0), (0.0, np.inf), (1.0, 2.0, 3.0), "left"]:
        got = _aec_run(bad_at, bad)
        for (o1, r1), (o2, r2) in zip(got, clean):
            np.testing.assert_array_equal(o1, o2)
            assert r1 == r2


def test_two_uavs_sharing_a_slot_are_refused():
    slots = ufe.make_scenario("paper_iv_b").scenario.slots.copy()
    slots[2] = slots[1]
    with pytest.raises(ValueError, match=r"ScenarioConfig.slots.*UAVs 1 and 2"):
        ufe.make_scenario("paper_iv_b", slots=slots)
    slots[2, 0] += 2e-3  # distinct, just: accepted, finite rewards
    cfg = ufe.make_scenario("paper_iv_b", slots=slots)
    env = ufe.parallel_env("paper_iv_b", config=cfg, labels=False)
    env.reset(seed=0)
    _, rew, *_ = env.step(_zeros(env))
    assert all(math.isfinite(r) for r in rew.values())


@pytest.mark.parametrize("overrides, field", [
    ({"speed": 1e300}, "DynamicsConfig.speed"),
    ({"speed": 0.01}, "DynamicsConfig.speed"),
    ({"position_scale": 1e-300}, "ObsConfig.position_scale"),
    ({"velocity_scale": 1e300}, "ObsConfig.velocity_scale"),
    ({"d_rg": 1e300}, "SensorConfig.d_rg"),
    ({"dt": 1e-300}, "DynamicsConfig.dt"),
    ({"tau_psi": 1e300}, "DynamicsConfig.tau_psi"),
    ({"r_lim": 1e300}, "DynamicsConfig.r_lim"),
    ({"t_end": 1e300}, "ScenarioConfig.t_end"),
    ({"collision": 1e308}, "RewardConfig.collision"),
    ({"warn_factor": 1e300}, "RewardConfig.warn_factor"),
    ({"goal_radius": 1e-300}, "EpisodeConfig.goal_radius"),
    ({"lookahead": 1e300}, "FormationConfig.lookahead"),
    ({"delay_s": 1e6}, "EnvConfig.delay_s"),
    ({"decision_interval": 10 ** 400}, "EnvConfig.decision_interval"),
    ({"uav_pos": np.full((3, 3), 1e160)}, "ScenarioConfig.uav_pos"),
    ({"obs_pos": np.full((2, 3), -1e160)}, "ScenarioConfig.obs_pos"),
    ({"obs_vel": np.full((2, 3), 1e300)}, "ScenarioConfig.obs_vel"),
    ({"goal": np.array([1e300, 0.0, 0.0])}, "ScenarioConfig.goal"),
    ({"uav_psi": np.full(3, 1e20)}, "ScenarioConfig.uav_psi"),
    ({"speed": 10 ** 400}, "DynamicsConfig.speed"),
])
def test_huge_or_tiny_values_are_refused_with_their_range(overrides, field):
    with pytest.raises(ValueError, match=rf"{field} must be .*(\[|\(|within|at most)"):
        ufe.make_scenario("paper_iv_b", **overrides)


def test_the_range_corners_give_finite_observations_and_rewards():
    sc = ufe.make_scenario("paper_iv_b").scenario
    far = dataclasses.replace(sc, uav_pos=sc.uav_pos + [9.99e6, -9.99e6, 0.0], goal=np.array([-1e7, 1e7, 0.0]),
                              obs_pos=np.array([[1e7, 1e7, 1e7], [-1e7, -1e7, -1e7]]),
                              obs_vel=np.array([[1e3, 0.0, 0.0], [0.0, -1e3 / math.sqrt(2), 1e3 / math.sqrt(2)]]))
    for over in ({"speed": 1e3, "position_scale": 1e-3, "velocity_scale": 1e-3, "d_rg": 1e7, "d_c": 9e6},
                 {"speed": 0.1, "position_scale": 1e3, "velocity_scale": 1e3, "d_c": 2e-3, "d_rg": 3e-3,
                  "d_fs": 1.5e-3, "friendly_radius": 1e-3, "goal_radius": 1e-3, "warn_factor": 100.0},
                 {"dt": 1e-4, "tau_psi": 1e3, "tau_gamma": 1e-300, "r_lim": 10.0, "q_lim": 1e-300,
                  "collision": 1e6, "arrival": -1e6, "progress": 1e6, "cone_features": True}):
        cfg = dataclasses.replace(ufe.make_scenario("paper_iv_b", **over), scenario=far)
        env = BatchedEnv(far, 2, cfg, labels=False)
        obs = env.reset(seeds=[0, 1])
        assert np.isfinite(obs).all()
        for a in (np.ones((2, 3, 2)), -np.ones((2, 3, 2)), np.full((2, 3, 2), 1e300)):
            obs, rew, _, _, info = env.step(a)
            _finite_outputs(obs, rew, info)


def test_make_scenario_names_a_bad_name():
    for name in (["paper_iv_b"], {"name": 1}, None, 3, "nope"):
        with pytest.raises(ValueError, match="unknown scenario"):
            ufe.make_scenario(name)


def test_formation_sim_takes_an_env_config():
    with pytest.raises(ValueError, match="EnvConfig.*make_scenario"):
        FormationSim("paper_iv_b")
    with pytest.raises(ValueError, match="EnvConfig"):
        FormationSim(None)


@pytest.mark.parametrize("make", [
    lambda: BatchedEnv("paper_iv_b", 1, labels=False),
    lambda: ufe.parallel_env("paper_iv_b", labels=False),
    lambda: ufe.env("paper_iv_b", labels=False),
    lambda: SingleUAVEnv(labels=False),
])
def test_reset_options_must_be_a_dict(make):
    env = make()
    for options in ("paper_iv_b", ["scenario"], 3, ("scenario", "random")):
        with pytest.raises(ValueError, match="options must be a dict"):
            env.reset(options=options)
    env.reset(options={"unknown key": 1})  # other keys are ignored, as Gymnasium envs do


def test_batched_reset_rows_and_seeds_are_checked():
    env = BatchedEnv("paper_iv_b", 2, labels=False)
    env.reset(seeds=[0, 1])
    for rows, seeds in ((["a"], None), ([2], None), ([-1], None), ([[0]], None), ([0.5], None), ([], None),
                        ([0], 5), ([0, 1], [0])):
        with pytest.raises(ValueError, match="rows|seeds"):
            env.reset(rows=rows, seeds=seeds)
    env.reset(rows=np.array([1]), seeds=(3,))
    env.reset(rows=1)


# ------------------------------------------------------------------ property-based: constructors

#: Values that are not a valid anything: not finite, huge, tiny, of the wrong type.
JUNK = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 5e-324, 1e-300, 1e-5, 1e160, 1e300, -1e300, float("nan"), float("inf"),
                     np.float64(np.nan), np.float32(1e30), np.int64(7), np.bool_(True), 10 ** 400, -(10 ** 400)]),
    st.integers(-10 ** 6, 10 ** 6), st.booleans(), st.none(), st.text(max_size=3), st.just(1 + 2j),
    st.lists(st.floats(), max_size=3), st.dictionaries(st.text(max_size=2), st.integers(), max_size=2),
)

#: In-range and boundary values (so that many examples are accepted and stepped).
EDGE = st.one_of(
    st.sampled_from([1e-4, 1e-3, 2e-3, 0.05, 0.1, 0.5, 1.0, 1.5, 10.0, 56.0, 100.0, 500.0, 1e3, 1500.0, 2900.0,
                     6000.0, 1e4, 1e6, 1e7, 0.0, -1.0, -1e6]),
    st.floats(min_value=1e-4, max_value=1e7, allow_nan=False),
)

SUB_CONFIGS = {cls: [f.name for f in dataclasses.fields(cls)]
               for cls in (DynamicsConfig, SensorConfig, FormationConfig, ObsConfig, RewardConfig, EpisodeConfig,
                           EncounterConfig)}
FLOAT_FIELDS = sorted({n for cls, names in SUB_CONFIGS.items() if cls is not EncounterConfig for n in names
                       if n not in ("k_obstacles", "n_others", "cone_features", "margin_features", "terminate_on_loss")}
                      | {"t_end", "delay_s"})


def _valid_range(cfg):
    """Every float of an accepted sub-config is a finite Python number."""
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if isinstance(v, float):
            assert math.isfinite(v) and not isinstance(v, np.floating)


@fast(600)
@given(cls=st.sampled_from(list(SUB_CONFIGS)), data=st.data())
def test_sub_config_constructors_raise_only_value_error(cls, data):
    names = SUB_CONFIGS[cls]
    kwargs = data.draw(st.dictionaries(st.sampled_from(names), EDGE, max_size=3))
    for name in data.draw(st.lists(st.sampled_from(names), max_size=2)):
        kwargs[name] = data.draw(JUNK)  # none, one or two fields of junk
    try:
        cfg = cls(**kwargs)
    except ValueError as e:
        assert f"{cls.__name__}." in str(e)  # names the field
        event("refused")
        return
    event("accepted")
    _valid_range(cfg)


def _arrays(n, k):
    """ScenarioConfig arrays of the right shapes within the documented ranges, up to their bounds."""
    def arr(shape, lim):
        inside = st.one_of(st.floats(-lim, lim), st.sampled_from([0.0, lim, -lim, 1.0]))
        size = math.prod(shape)
        return st.lists(inside, min_size=size, max_size=size).map(lambda x: np.array(x, float).reshape(shape))

    return st.fixed_dictionaries({
        "uav_pos": arr((n, 3), 1e7), "uav_psi": arr((n,), 1e3), "uav_gamma": arr((n,), 0.5),
        "obs_pos": arr((k, 3), 1e7), "obs_vel": arr((k, 3), 1e3 / math.sqrt(3)), "goal": arr((3,), 1e7),
        "slots": arr((n, 3), 1e7), "t_end": st.sampled_from([1.0, 5.0, 1e6]),
    })


#: Values just beyond the documented ranges, or not finite (multiplied into an array).
BEYOND = st.sampled_from([1.0000001e7, -2e7, 1e160, np.nan, np.inf, -np.inf])


SCENARIO_JUNK = st.one_of(JUNK, st.just(np.zeros((2, 2))), st.just(np.zeros((0, 3))), st.just([[1, 2, 3], [4, 5]]),
                          st.just(np.array(["a", "b", "c"])), st.just(np.ones(3, complex)), st.just(object()))


@fast(200)
@given(data=st.data(), n=st.integers(1, 3), k=st.integers(0, 2))
def test_scenario_config_raises_only_value_error_and_accepted_ones_step_finite(data, n, k, paper_env):
    kwargs = data.draw(_arrays(n, k))
    for name in data.draw(st.lists(st.sampled_from(sorted(kwargs) + ["name"]), max_size=2, unique=True)):
        if name != "name" and data.draw(st.booleans()):  # an entry beyond the range (a slot: a duplicate)
            a = np.array(kwargs[name], float).reshape(-1)
            if a.size:
                a[data.draw(st.integers(0, a.size - 1))] = data.draw(BEYOND)
                kwargs[name] = a.reshape(np.shape(kwargs[name]))
            if name == "slots" and n > 1:
                kwargs[name] = np.repeat(kwargs[name][:1], n, axis=0)
        else:
            kwargs[name] = data.draw(SCENARIO_JUNK)  # or junk outright
    kwargs.setdefault("name", "drawn")
    try:
        sc = ScenarioConfig(**kwargs)
    except ValueError as e:
        assert "ScenarioConfig." in str(e)
        return
    try:
        obs = paper_env.reset(options={"scenario": sc})
    except ValueError as e:  # the config's own checks: uav_gamma vs gamma_max, sizes of this env
        assert "ScenarioConfig" in str(e) or "at most" in str(e)
        return
    event("accepted and stepped")
    assert np.isfinite(obs).all()
    for _ in range(2):
        obs, rew, term, trunc, info = paper_env.step(np.full((1, 3, 2), data.draw(EDGE)))
        _finite_outputs(obs, rew, info)


@pytest.fixture(scope="module")
def paper_env():
    """One cheap 3-UAV, 2-obstacle BatchedEnv, reset per example."""
    return BatchedEnv("paper_iv_b", 1, ufe.make_scenario("paper_iv_b", t_end=5.0), labels=False)


@fast(200)
@given(name=st.sampled_from(ufe.scenario_names()), seed=st.integers(0, 2 ** 32),
       overrides=st.dictionaries(st.sampled_from(FLOAT_FIELDS), EDGE, min_size=1, max_size=4),
       extra=st.dictionaries(st.sampled_from(["decision_interval", "cone_features", "margin_features", "k_obstacles",
                                              "n_others", "terminate_on_loss", "delay_s"]),
                             st.sampled_from([0, 1, 2, 10, 65, True, False, 0.05, 0.5, -0.05]), max_size=2),
       actions=st.sampled_from([0.0, 1.0, -1.0, 1e300, -1e300, 0.37]))
def test_make_scenario_overrides_raise_only_value_error_and_accepted_ones_step_finite(name, seed, overrides, extra,
                                                                                       actions):
    overrides = {**overrides, **extra}
    if overrides.get("t_end", 0) > 5.0:
        overrides["t_end"] = 5.0  # keep the episodes short (a long one is no different per step)
    try:
        cfg = ufe.make_scenario(name, **overrides)
    except ValueError as e:
        assert "Config." in str(e) or "unknown config field" in str(e)
        return
    try:
        env = BatchedEnv(name, 1, cfg, labels=False)
    except ValueError as e:  # documented: an expert_agreement weight needs the expert
        assert cfg.reward.expert_agreement != 0 and "reference_policy" in str(e)
        return
    obs = env.reset(seeds=[seed])
    event("accepted and stepped")
    assert np.isfinite(obs).all()
    for _ in range(3):
        if not env.active.any():
            break
        obs, rew, _, _, info = env.step(np.full((1, env.n_max, 2), actions))
        _finite_outputs(obs, rew, info)


@fast(150)
@given(changes=st.dictionaries(st.sampled_from(FLOAT_FIELDS + ["scenario", "dynamics", "obs", "nope", "slots"]),
                               st.one_of(JUNK, EDGE), min_size=1, max_size=3))
def test_env_config_replace_raises_only_value_error(changes):
    base = ufe.make_scenario("paper_iv_b")
    try:
        cfg = base.replace(**changes)
    except ValueError as e:
        assert "Config" in str(e) or "config field" in str(e)
        return
    assert isinstance(cfg, EnvConfig)
    for sub in (cfg.dynamics, cfg.sensor, cfg.formation, cfg.obs, cfg.reward, cfg.episode):
        _valid_range(sub)


ARG = st.one_of(JUNK, st.sampled_from(["paper_iv_b", "unit_vertical", "random", "nope", ""]),
                st.just(ufe.make_scenario("unit_vertical")), st.just(ufe.make_scenario("paper_iv_b").scenario),
                st.just(EncounterConfig()), st.just(DynamicsConfig()))


@fast(150)
@given(scenario=ARG, config=st.one_of(st.none(), ARG), encounter=st.one_of(st.none(), ARG),
       which=st.sampled_from(["batched", "parallel", "aec", "sim"]))
def test_env_constructors_raise_only_value_error(scenario, config, encounter, which):
    try:
        if which == "batched":
            BatchedEnv(scenario, 1, config, encounter, labels=False)
        elif which == "parallel":
            ufe.parallel_env(scenario, config=config, encounter=encounter, labels=False)
        elif which == "aec":
            ufe.env(scenario, config=config, encounter=encounter, labels=False)
        else:
            FormationSim(config)
    except ValueError:
        pass


# ------------------------------------------------------------------ property-based: reset and step

OPTIONS = st.one_of(st.none(), JUNK, st.fixed_dictionaries({"scenario": ARG}),
                    st.dictionaries(st.text(max_size=3), JUNK, max_size=2))
SEED = st.one_of(st.none(), st.integers(0, 2 ** 63), JUNK)


@fast(150)
@given(seed=SEED, options=OPTIONS)
def test_reset_raises_only_value_error(seed, options, parallel, aec, single):
    for env in (parallel, aec, single):
        try:
            env.reset(seed=seed, options=options)
        except ValueError:
            pass


ACTION = st.one_of(
    st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=0, max_size=3),
    st.tuples(st.floats(-1e300, 1e300), st.floats(-1e300, 1e300)),
    st.just([1e300, -1e300]), st.just([np.nan, 0.0]), st.just([[0.0, 0.0]]), st.just(np.zeros((2, 1))),
    JUNK, st.just("ab"), st.just([0.0, "x"]), st.just({"a": 1}),
)


@pytest.fixture(scope="module")
def parallel():
    return ufe.parallel_env("paper_iv_b", config=ufe.make_scenario("paper_iv_b", t_end=3.0), labels=False)


@pytest.fixture(scope="module")
def aec():
    return ufe.env("paper_iv_b", config=ufe.make_scenario("paper_iv_b", t_end=3.0), labels=False)


@pytest.fixture(scope="module")
def single():
    return SingleUAVEnv(labels=False)


@fast(150)
@given(actions=st.lists(ACTION, min_size=1, max_size=4), keys=st.sampled_from(["all", "missing", "extra"]),
       seed=st.integers(0, 1000))
def test_parallel_step_raises_only_value_error_and_stays_finite(actions, keys, seed, parallel):
    parallel.reset(seed=seed)
    for act in actions:
        if not parallel.agents:
            with pytest.raises(RuntimeError):
                parallel.step({})
            return
        acts = {a: act for a in parallel.agents}
        if keys == "missing":
            acts.pop(parallel.agents[0])
        elif keys == "extra":
            acts["uav_9"] = [0.0, 0.0]
        try:
            obs, rew, *_ = parallel.step(acts)
        except ValueError:
            continue
        _finite_outputs(list(obs.values()), list(rew.values()))
    for bad in ([np.zeros(2)], "uav_0", None) if parallel.agents else ():
        with pytest.raises(ValueError):
            parallel.step(bad)


@fast(150)
@given(actions=st.lists(ACTION, min_size=1, max_size=6), seed=st.integers(0, 1000))
def test_aec_step_raises_only_value_error_and_stays_finite(actions, seed, aec):
    aec.reset(seed=seed)
    for act in actions:
        if not aec.agents:
            return
        agent = aec.agent_selection
        if aec.terminations[agent] or aec.truncations[agent]:
            aec.step(None)
            continue
        try:
            aec.step(act)
        except ValueError:
            assert aec.agent_selection == agent  # a refused action changes nothing
            aec.step(np.zeros(2))
        obs, rew, *_ = aec.last()
        _finite_outputs(obs, rew)


@fast(150)
@given(actions=st.lists(ACTION, min_size=1, max_size=4), seed=st.integers(0, 1000))
def test_single_and_batched_step_raise_only_value_error_and_stay_finite(actions, seed, single, paper_env):
    single.reset(seed=seed)
    paper_env.reset(seeds=[seed])
    for act in actions:
        try:
            obs, rew, term, trunc, _ = single.step(act)
        except ValueError:
            pass
        else:
            _finite_outputs(obs, rew)
            if term or trunc:
                single.reset()
        if not paper_env.active.any():
            paper_env.reset()
        try:  # the action for every UAV where it broadcasts, else as it is
            act = np.broadcast_to(np.asarray(act, dtype=float), (1, 3, 2))
        except (TypeError, ValueError, OverflowError):
            pass
        try:
            obs, rew, *_, info = paper_env.step(act)
        except ValueError:
            continue
        _finite_outputs(obs, rew, info)


def test_step_before_reset_is_a_runtime_error():
    with pytest.raises(RuntimeError, match="reset"):
        BatchedEnv("paper_iv_b", 1, labels=False).step(np.zeros((1, 3, 2)))
    with pytest.raises(RuntimeError, match="reset"):
        ufe.parallel_env("paper_iv_b", labels=False).step({})
    with pytest.raises(RuntimeError, match="reset"):
        SingleUAVEnv(labels=False).step(np.zeros(2))
    with pytest.raises(AssertionError, match="reset"):  # PettingZoo's order enforcement
        ufe.env("paper_iv_b", labels=False).step(np.zeros(2))
