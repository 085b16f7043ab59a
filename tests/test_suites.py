"""The frozen evaluation suites: present, stratified, labelled, and still what the generator makes."""

import dataclasses

import numpy as np
import pytest

from uav_formation_env import suites as S
from uav_formation_env.batch_env import BatchedEnv
from uav_formation_env.config import EncounterConfig
from uav_formation_env.reachability import LABELS, V0_LABELS
from uav_formation_env.scenarios import encounter_labels, make_scenario, sample_encounter


@pytest.mark.parametrize("name,size", [("paper_v0", 10), ("encounters_v0", 1000), ("dense_v0", 200),
                                       ("vertical_v0", 200), ("encounters_v1", 1000), ("dense_v1", 200),
                                       ("vertical_v1", 200)])
def test_suites_load_with_labels(name, size):
    entries = S.load_suite(name)
    assert len(entries) == size
    v0 = name.endswith("_v0")
    for sc, over in entries:
        assert sc.info["label"] in (V0_LABELS if v0 else LABELS)
        # v0 files run under the v0 episode rules, v1 entries carry theirs
        assert over["arrival_rule"] == ("own_goal" if v0 else "formation")
        assert S.base_config(over).episode.arrival_rule == over["arrival_rule"]
        assert {"S_paper_h", "S_paper_v", "S_dec", "counterfactual_loss", "best_min_distance"} <= set(sc.info)
        S.base_config(over)  # every entry's overrides form a valid config


@pytest.mark.parametrize("name,names", [("encounters_v0", V0_LABELS), ("encounters_v1", LABELS)])
def test_encounters_suites_are_stratified(name, names):
    entries = [sc for sc, _ in S.load_suite(name)]
    strata = [S.stratum(sc, 56.0) for sc in entries]
    bands = [b for _, b in strata]
    assert bands.count("faster") >= 0.3 * len(entries)          # where the paper's method fails
    assert sum(1 for s in strata if s == ("crossing", "faster")) >= 100
    labels = [sc.info["label"] for sc in entries]
    assert labels.count(names[2]) >= 20 and labels.count("marginal") >= 20
    assert {a for a, _ in strata} == {"head_on", "crossing", "overtaking", "from_behind", "static"}


@pytest.mark.parametrize("name", ["vertical_v0", "vertical_v1"])
def test_vertical_suites_need_the_vertical_plane(name):
    for sc, over in S.load_suite(name)[:10]:
        assert S._vertical_needed(sc, S.base_config(over))


def test_paper_v0_matches_the_scenarios():
    for sc, over in S.load_suite("paper_v0"):
        ref = make_scenario(sc.name).scenario
        np.testing.assert_array_equal(sc.obs_pos, ref.obs_pos)
        np.testing.assert_array_equal(sc.uav_pos, ref.uav_pos)
        assert make_scenario(sc.name, **over).delay_s == make_scenario(sc.name).delay_s


@pytest.mark.parametrize("name", ["encounters_v0", "dense_v0", "encounters_v1", "dense_v1"])
def test_published_suite_equals_its_generator(name):
    """A suite never changes: regenerating the head of its pool gives the published entries."""
    gen = S._GENERATORS[name]
    config = S.base_config(gen["overrides"])
    rng = np.random.default_rng(gen["seed"])
    count, enc = gen["variants"][0]
    published = {sc.name: sc for sc, _ in S.load_suite(name)}
    enc = EncounterConfig(**enc)
    checked = 0
    for i in range(30):
        sc = sample_encounter(rng, enc, config, name=f"{name}_{i:05d}")
        if sc.name in published:
            sc = dataclasses.replace(sc, info={**sc.info, **encounter_labels(sc, config, label_names=gen["labels"])})
            assert_same_entry(sc.to_dict(), published[sc.name].to_dict(), sc.name)
            checked += 1
    assert checked >= 3


#: Tolerances of :func:`assert_same_entry`. The suites were written on one CPU; NumPy takes other SIMD
#: paths for sin / cos / arctan2 on others (with or without AVX-512), which moves the last bits of a
#: float (seen: 5559.7866552 vs 5559.7866554 m). Values the generator rounds (S to 0.1 m, t_detect to
#: 1 ms, ratios to 1e-4) can then land on the other side of a rounding step: one step is allowed.
REL_TOL = 1e-9
ROUNDED = {"S_paper_h": 0.1, "S_paper_v": 0.1, "S_dec": 0.1, "best_min_distance": 0.1, "t_detect": 1e-3,
           "speed_ratio": 1e-4, "spacing": 1e-2}


def assert_same_entry(got, want, where, step=0.0):
    """Equal structure, equal strings and booleans (labels), numbers within REL_TOL (+ one rounding step)."""
    if isinstance(want, dict):
        assert isinstance(got, dict) and got.keys() == want.keys(), where
        for k in want:
            assert_same_entry(got[k], want[k], f"{where}.{k}", ROUNDED.get(k, step))
    elif isinstance(want, list):
        assert isinstance(got, list) and len(got) == len(want), where
        for i, (g, w) in enumerate(zip(got, want)):
            assert_same_entry(g, w, f"{where}[{i}]", step)
    elif isinstance(want, (bool, str)) or want is None:
        assert got == want, f"{where}: {got!r} != {want!r}"
    else:
        assert abs(got - want) <= REL_TOL * max(1.0, abs(want)) + step * (1 + 1e-9), f"{where}: {got!r} != {want!r}"


def test_entry_comparison_tolerates_last_bits_only():
    entry = {"uav_pos": [[5559.7866552, -583.59, 0.0]], "info": {"label": "feasible", "S_dec": 12.3}}
    assert_same_entry({"uav_pos": [[5559.7866554, -583.59, 0.0]], "info": {"label": "feasible", "S_dec": 12.4}},
                      entry, "e")
    for bad in ({"uav_pos": [[5559.80, -583.59, 0.0]], "info": {"label": "feasible", "S_dec": 12.3}},
                {"uav_pos": [[5559.7866552, -583.59, 0.0]], "info": {"label": "marginal", "S_dec": 12.3}},
                {"uav_pos": [[5559.7866552, -583.59, 0.0]], "info": {"label": "feasible", "S_dec": 12.5}}):
        with pytest.raises(AssertionError):
            assert_same_entry(bad, entry, "e")


def test_suite_entries_run_in_the_env():
    entries = S.load_suite("dense_v0")[:2]
    env = BatchedEnv("random", 1, S.base_config(entries[0][1]), labels=False)
    env.reset()
    for sc, _ in entries:
        env.reset(rows=[0], options={"scenario": sc})
        assert env.active.sum() == sc.n_uavs
        env.step(np.zeros((1, env.n_max, 2)))


def test_bad_suite_name_and_corrupt_file(tmp_path, monkeypatch):
    with pytest.raises(ValueError, match="unknown suite"):
        S.load_suite("nope_v0")
    (tmp_path / "dense_v0.json").write_text("{not json")
    monkeypatch.setattr(S, "SUITE_DIR", tmp_path)
    with pytest.raises(ValueError, match="not a valid suite"):
        S.load_suite("dense_v0")
