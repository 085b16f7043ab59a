"""The frozen evaluation suites: present, stratified, labelled, and still what the generator makes."""

import dataclasses
import json

import numpy as np
import pytest

from uav_formation_env import suites as S
from uav_formation_env.batch_env import BatchedEnv
from uav_formation_env.config import EncounterConfig
from uav_formation_env.scenarios import encounter_labels, make_scenario, sample_encounter


@pytest.mark.parametrize("name,size", [("paper_v0", 10), ("encounters_v0", 1000), ("dense_v0", 200),
                                       ("vertical_v0", 200)])
def test_suites_load_with_labels(name, size):
    entries = S.load_suite(name)
    assert len(entries) == size
    for sc, over in entries:
        assert sc.info["label"] in ("feasible", "marginal", "infeasible")
        assert {"S_paper_h", "S_paper_v", "S_dec", "counterfactual_loss", "best_min_distance"} <= set(sc.info)
        S.base_config(over)  # every entry's overrides form a valid config


def test_encounters_v0_is_stratified():
    entries = [sc for sc, _ in S.load_suite("encounters_v0")]
    strata = [S.stratum(sc, 56.0) for sc in entries]
    bands = [b for _, b in strata]
    assert bands.count("faster") >= 0.3 * len(entries)          # where the paper's method fails
    assert sum(1 for s in strata if s == ("crossing", "faster")) >= 100
    labels = [sc.info["label"] for sc in entries]
    assert labels.count("infeasible") >= 20 and labels.count("marginal") >= 20
    assert {a for a, _ in strata} == {"head_on", "crossing", "overtaking", "from_behind", "static"}


def test_vertical_v0_needs_the_vertical_plane():
    for sc, over in S.load_suite("vertical_v0")[:10]:
        assert S._vertical_needed(sc, S.base_config(over))


def test_paper_v0_matches_the_scenarios():
    for sc, over in S.load_suite("paper_v0"):
        ref = make_scenario(sc.name).scenario
        np.testing.assert_array_equal(sc.obs_pos, ref.obs_pos)
        np.testing.assert_array_equal(sc.uav_pos, ref.uav_pos)
        assert make_scenario(sc.name, **over).delay_s == make_scenario(sc.name).delay_s


@pytest.mark.parametrize("name", ["encounters_v0", "dense_v0"])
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
            sc = dataclasses.replace(sc, info={**sc.info, **encounter_labels(sc, config)})
            assert json.dumps(sc.to_dict()) == json.dumps(published[sc.name].to_dict())
            checked += 1
    assert checked >= 3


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
