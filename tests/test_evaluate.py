"""Evaluation and comparison: aggregation statistics, metrics on a crafted encounter, determinism
across workers, expert agreement, the ``evaluate`` and ``compare`` command lines, bad input."""

import json
import math
import re

import numpy as np
import pytest

from baselines.policy import ExpertPolicy
from training import evaluate as ev
from training import metrics, runner
from training.cli import main
from training.compare import SUMMARY_METRICS, compare
from training.policies import available_baselines, needs_obs, resolve_policy
from training.report_plots import learning_curves
from uav_formation_env.config import ScenarioConfig
from uav_formation_env.scenarios import make_scenario
from uav_formation_env.suites import base_config, load_suite


def entry(success=False, loss=False, lost_obs=0, lost_fr=0, min_obs=3000.0, min_uav=None, ferr=None, ttg=None,
          eff=None, effort=0.1, index=0, label="feasible", approach="head_on", band="faster"):
    return {"index": index, "success": success, "separation_loss": loss, "separation_loss_obstacle": lost_obs,
            "separation_loss_friendly": lost_fr, "min_separation_obstacle_m": min_obs,
            "min_separation_uav_m": min_uav, "formation_error_mean_m": ferr, "time_to_goal_s": ttg,
            "path_efficiency": eff, "control_effort": effort, "envelope_label": label, "approach": approach,
            "speed_band": band}


CRAFTED = [
    entry(success=True, min_obs=3100.0, min_uav=1800.0, ferr=100.0, ttg=100.0, eff=1.1, effort=0.1, index=0),
    entry(loss=True, lost_obs=2, min_obs=2800.0, min_uav=1700.0, ferr=300.0, effort=0.3, index=1, band="slower"),
    entry(success=True, min_obs=3000.0, ttg=200.0, eff=1.3, effort=0.2, index=2, label="marginal"),
    entry(loss=True, lost_fr=1, min_obs=2950.0, min_uav=400.0, ferr=500.0, effort=0.4, index=3, approach="crossing"),
]


# -- statistics ------------------------------------------------------------------------------------
def test_wilson_interval_hand_values():
    assert metrics.wilson_interval(3, 10) == pytest.approx((0.10779, 0.60322), abs=1e-5)
    assert metrics.wilson_interval(0, 5) == pytest.approx((0.0, 0.434482), abs=1e-5)
    lo, hi = metrics.wilson_interval(5, 5)
    assert hi == 1.0 and lo == pytest.approx(1 - 0.434482, abs=1e-5)   # symmetric to 0 of 5
    assert metrics.wilson_interval(0, 0) is None


def test_aggregate_rates_and_means_ignore_none():
    agg = metrics.aggregate(CRAFTED)
    assert agg["success_rate"]["value"] == 0.5 and agg["success_rate"]["n"] == 4
    assert agg["success_rate"]["ci95"] == pytest.approx(metrics.wilson_interval(2, 4), abs=1e-4)
    assert agg["separation_loss_rate"]["value"] == 0.5
    assert agg["separation_loss_obstacle_rate"]["value"] == 0.25
    assert agg["separation_loss_friendly_rate"]["value"] == 0.25
    assert agg["min_separation_m"]["value"] == pytest.approx((3100 + 2800 + 3000 + 2950) / 4)
    assert agg["min_separation_uav_m"]["value"] == pytest.approx((1800 + 1700 + 400) / 3)
    assert agg["min_separation_uav_m"]["n"] == 3
    assert agg["time_to_goal_s"]["value"] == 150.0 and agg["time_to_goal_s"]["n"] == 2   # None of failures left out
    assert agg["path_efficiency"]["value"] == pytest.approx(1.2)
    assert agg["formation_error_m"]["value"] == pytest.approx(300.0)
    assert agg["control_effort"]["value"] == pytest.approx(0.25)
    for name in metrics.MEAN_METRICS:
        lo, hi = agg[name]["ci95"]
        assert lo <= agg[name]["value"] <= hi
    # bootstrap interval of two values lies within their range
    assert 100.0 <= agg["time_to_goal_s"]["ci95"][0] <= agg["time_to_goal_s"]["ci95"][1] <= 200.0
    assert metrics.aggregate(CRAFTED[:1])["time_to_goal_s"]["ci95"] == [100.0, 100.0]
    assert metrics.aggregate(CRAFTED[1:2])["time_to_goal_s"] == {"value": None, "ci95": None, "n": 0}


def test_bootstrap_is_seeded_and_matches_the_normal_interval():
    x = np.random.default_rng(7).normal(10.0, 2.0, 400)
    a, b = metrics.bootstrap_mean_ci(x), metrics.bootstrap_mean_ci(x)
    assert a == b
    half = 1.96 * x.std(ddof=1) / math.sqrt(x.size)
    assert a[0] == pytest.approx(x.mean() - half, abs=0.15 * half)
    assert a[1] == pytest.approx(x.mean() + half, abs=0.15 * half)


def test_strata_normalisation_and_success_given_expert():
    expert = [dict(r, success=True, time_to_goal_s=100.0, separation_loss=False, separation_loss_obstacle=0,
                   separation_loss_friendly=0) for r in CRAFTED]
    expert[3]["success"] = False
    s = metrics.summarise(CRAFTED, expert)
    assert set(s["by_speed_band"]) == {"faster", "slower"}
    assert s["by_speed_band"]["faster"]["success_rate"]["n"] == 3
    assert s["by_speed_band"]["faster"]["success_rate"]["value"] == pytest.approx(2 / 3, abs=1e-4)
    assert s["by_label"]["marginal"]["success_rate"]["value"] == 1.0
    assert set(s["by_approach"]) == {"head_on", "crossing"}
    norm = s["normalised"]
    assert norm["overall"]["success_rate"] == pytest.approx(0.5 / 0.75, abs=1e-4)
    assert norm["overall"]["time_to_goal_s"] == pytest.approx(1.5)
    assert norm["overall"]["separation_loss_friendly_rate"] is None        # the expert's is 0: no ratio
    assert norm["expert_overall"]["success_rate"] == 0.75
    assert norm["success_given_expert_success"]["value"] == pytest.approx(2 / 3, abs=1e-4)
    assert norm["success_given_expert_success"]["n"] == 3
    with pytest.raises(ValueError, match="same entries"):
        metrics.normalise(CRAFTED, expert[::-1])


def test_agreement_pooled_over_decisions():
    rows = [dict(r, agree_decisions=n, agree_mae_heading=m, agree_mae_flight_path=0.0, agree_rms_heading=m,
                 agree_rms_flight_path=0.0, agree_avoid_decisions=k, agree_same_side=f,
                 agree_plane_decisions=k, agree_same_plane=f)
            for r, n, m, k, f in zip(CRAFTED[:2], (10, 30), (0.2, 0.6), (4, 0), (0.5, None))]
    ag = metrics.agreement_summary(rows)
    assert ag["decisions"] == 40 and ag["avoid_decisions"] == 4
    assert ag["mae_heading"]["value"] == pytest.approx((10 * 0.2 + 30 * 0.6) / 40)
    assert ag["rms_heading"]["value"] == pytest.approx(math.sqrt((10 * 0.04 + 30 * 0.36) / 40), abs=1e-4)
    assert ag["same_side"]["value"] == 0.5 and ag["same_side"]["n"] == 4
    assert metrics.agreement_summary(CRAFTED) is None


# -- metrics of a crafted encounter ----------------------------------------------------------------
def straight_ahead(distance=6000.0):
    return ScenarioConfig(name="straight", uav_pos=np.zeros((1, 3)), uav_psi=np.zeros(1), uav_gamma=np.zeros(1),
                          obs_pos=np.zeros((0, 3)), obs_vel=np.zeros((0, 3)), goal=np.array([distance, 0.0, 0.0]),
                          slots=np.zeros((1, 3)), t_end=300.0)


def test_crafted_encounter_metrics():
    config = base_config()
    row = runner.run_entries(ExpertPolicy(), [straight_ahead()], config)[0]
    v, r_goal = config.dynamics.speed, config.episode.goal_radius
    decision = config.decision_interval * config.dynamics.dt
    assert row["success"] is True and row["separation_loss"] is False
    assert abs(row["time_to_goal_s"] - (6000.0 - r_goal) / v) <= decision
    assert row["path_efficiency"] == pytest.approx(1.0, abs=0.01)
    assert row["min_separation_obstacle_m"] is None and row["formation_error_mean_m"] is None
    assert row["control_effort"] == pytest.approx(0.0, abs=1e-6)
    assert (row["approach"], row["speed_band"]) == ("none", "none")


def test_stratum_of_entries_without_generator_labels():
    sc = make_scenario("paper_iv_b").scenario                   # obstacles at 1 x and 1.2 x the UAV speed
    assert "approach" not in sc.info
    approach, band = runner.entry_stratum(sc, 56.0)
    assert approach == "unlabelled" and band in ("equal", "faster")


# -- determinism ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def eval_runs(tmp_path_factory):
    """The same 4 entries evaluated three times: by the CLI, again with 1 worker, with 2 workers."""
    root = tmp_path_factory.mktemp("eval")
    argv = ["evaluate", "--policy", "expert", "--suite", "encounters_v0", "--limit", "4", "--out"]
    assert main(argv + [str(root / "cli")]) == 0
    ev.evaluate("expert", "encounters_v0", workers=1, limit=4, out=root / "again")
    ev.evaluate("expert", "encounters_v0", workers=2, limit=4, out=root / "two")
    return root


def test_same_results_whatever_the_workers(eval_runs):
    runs = {name: {f: (eval_runs / name / f).read_text() for f in ("results.json", "results.csv")}
            for name in ("cli", "again", "two")}
    assert runs["cli"] == runs["again"] == runs["two"]
    data = json.loads(runs["cli"]["results.json"])
    assert data["n_entries"] == 4 and data["overall"]["success_rate"]["n"] == 4
    assert data["normalised"]["overall"]["success_rate"] in (1.0, None)


# -- expert agreement -------------------------------------------------------------------------------
class ScaledExpert(ExpertPolicy):
    """A 'learned' policy: the expert's actions times a factor; records its own mean |expert action|."""

    learned = True

    def __init__(self, factor):
        super().__init__()
        self.factor, self.abs_sum, self.count = factor, np.zeros(2), 0

    def act(self, env, obs):
        e = super().act(env, obs)
        on = env.active
        self.abs_sum += np.abs(e[on]).sum(0)
        self.count += on.sum()
        return self.factor * e


def test_expert_agreement_of_a_clone_and_a_scaled_expert():
    # the three shortest encounters (fewest decisions) with an obstacle
    scenarios = sorted((sc for sc, _ in load_suite("encounters_v0")), key=lambda sc: sc.t_end)[:3]
    config = base_config()
    clone = metrics.agreement_summary(runner.run_entries(ScaledExpert(1.0), scenarios, config))
    assert clone["mae_heading"]["value"] == 0.0 and clone["rms_flight_path"]["value"] == 0.0
    assert clone["avoid_decisions"] > 0 and clone["same_side"]["value"] == 1.0
    assert 0 <= clone["plane_decisions"] <= clone["avoid_decisions"]
    half = ScaledExpert(0.5)
    ag = metrics.agreement_summary(runner.run_entries(half, scenarios, config))
    assert ag["decisions"] == half.count
    assert ag["mae_heading"]["value"] == pytest.approx(0.5 * half.abs_sum[0] / half.count, abs=1e-4)
    assert ag["mae_flight_path"]["value"] == pytest.approx(0.5 * half.abs_sum[1] / half.count, abs=1e-4)
    assert ag["same_side"]["value"] == 1.0                     # halving keeps every sign
    assert metrics.agreement_summary(runner.run_entries(ExpertPolicy(), [straight_ahead(3000.0)], config)) is None


def test_scripted_policies_skip_observations():
    class Reader:
        name = "reader"

        def reset(self, env, rows):
            pass

        def act(self, env, obs):
            assert obs.shape == (env.n_envs, env.n_max, env.layout.size)
            return np.zeros((env.n_envs, env.n_max, 2))

    assert needs_obs(Reader()) and not needs_obs(ExpertPolicy())
    row = runner.run_entries(Reader(), [straight_ahead(3000.0)], base_config())[0]
    assert row["success"] is True


# -- command lines ------------------------------------------------------------------------------
def test_evaluate_cli_writes_its_files(eval_runs):
    out = eval_runs / "cli"
    lines = (out / "results.csv").read_text().strip().splitlines()
    assert len(lines) == 5 and lines[0].startswith("index,scenario,success")
    data = json.loads((out / "results.json").read_text())
    assert {"overall", "by_label", "by_approach", "by_speed_band", "normalised"} <= set(data)
    assert set(data["overall"]) == set(metrics.METRICS) | {"end_reasons"}
    assert "| success rate |" in (out / "results.md").read_text()


def test_evaluate_cli_prints_the_table_and_paths(tmp_path, capsys):
    out = tmp_path / "eval"
    assert main(["evaluate", "--policy", "expert", "--suite", "encounters_v0", "--limit", "1", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "success rate" in printed and "speed=slower" in printed and str(out / "results.json") in printed


def test_compare_cli_writes_the_report(tmp_path):
    other = next((p for p in ("goal", "search", "apf", "orca") if p in available_baselines()), None)
    names = ["expert"] + ([other] if other else [])
    out = tmp_path / "cmp"
    assert main(["compare", "--suite", "encounters_v0", "--limit", "4", "--out", str(out),
                 "--policies", ",".join(names)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert list(summary) == names
    keys = {k for m in SUMMARY_METRICS for k in (m, m + "_ci95")}
    assert all(set(v) == keys for v in summary.values())
    report = (out / "report.md").read_text()
    for image in ("metrics_overall.png", "encounter.gif", f"trajectories_{other or 'expert'}.png"):
        assert f"]({image})" in report and (out / image).stat().st_size > 1000
    assert "## End reasons" in report and all(f"### {n}" in report for n in names)
    assert "## Safety and success" in report and "| loss on label=feasible |" in report
    assert all(f"| {n} | " in report.split("## Safety and success")[1].split("## All entries")[0] for n in names)
    assert "| all | 4 |" in report and "timeouts / failures" in report and "| label=" in report
    for ref in re.findall(r"\]\(([^)]+)\)", report):      # every file the report links exists
        assert (out / ref).is_file(), ref
    assert (out / "encounter.gif").stat().st_size < 2_000_000


def test_evaluate_reuse_takes_the_stored_rows_of_the_same_entries(tmp_path, monkeypatch):
    first = ev.evaluate("goal", "encounters_v1", limit=2, out=tmp_path / "goal")
    assert not first["reused"] and (tmp_path / "goal" / "rows.json").is_file()

    def no_flights(*a, **k):
        raise AssertionError("reuse flew the entries again")

    with monkeypatch.context() as m:
        m.setattr(ev, "run_suite_entries", no_flights)
        again = ev.evaluate("goal", "encounters_v1", limit=2, out=tmp_path / "goal", reuse=True)
        with pytest.raises(AssertionError, match="flew the entries again"):    # other entries: flown
            ev.evaluate("goal", "encounters_v1", limit=3, out=tmp_path / "goal", reuse=True)
        with pytest.raises(AssertionError, match="flew the entries again"):    # another policy's folder
            ev.evaluate("apf", "encounters_v1", limit=2, out=tmp_path / "goal", reuse=True)
    assert again["reused"] and again["rows"] == first["rows"] and again["overall"] == first["overall"]
    (tmp_path / "goal" / "rows.json").write_text("{torn")                      # a damaged file is re-flown
    assert not ev.evaluate("goal", "encounters_v1", limit=2, out=tmp_path / "goal", reuse=True)["reused"]


def test_compare_with_a_policy_object_draws_the_pair(tmp_path):
    class Straight:
        name = "straight"
        needs_obs = False

        def reset(self, env, rows):
            pass

        def act(self, env, obs):
            return np.zeros((env.n_envs, env.n_max, 2))

    res = compare("encounters_v0", out=tmp_path, limit=1, policies=["expert", Straight()], log=lambda s: None)
    assert list(res["summary"]) == ["expert", "straight"]
    assert res["summary"]["straight"]["control_effort"] == 0.0
    assert (tmp_path / "trajectories_straight.png").is_file() and (tmp_path / "straight" / "results.csv").is_file()


def test_learning_curves_from_progress_csv(tmp_path):
    run = tmp_path / "progress.csv"
    run.write_text("timesteps,wall_time_s,ep_rew_mean,success_rate,loss\n100,1.0,-5.0,0.0,0.9\n"
                   "200,2.0,-3.0,,0.5\n300,3.0,-1.0,0.5,0.2\n")
    path = learning_curves({"ppo": run}, tmp_path / "curves.png")
    assert path.stat().st_size > 1000
    (tmp_path / "empty.csv").write_text("timesteps\n")
    with pytest.raises(ValueError, match="no rows"):
        learning_curves({"x": tmp_path / "empty.csv"}, tmp_path / "x.png")


# -- bad input --------------------------------------------------------------------------------------
def test_unknown_suite_and_policy(tmp_path, capsys):
    assert main(["evaluate", "--policy", "expert", "--suite", "nope", "--out", str(tmp_path)]) == 2
    assert "unknown suite 'nope'" in capsys.readouterr().err
    assert main(["evaluate", "--policy", "nope", "--suite", "paper_v0", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "unknown policy 'nope'" in err and "expert" in err and "path" in err
    assert main(["compare", "--suite", "nope", "--out", str(tmp_path)]) == 2
    assert main(["compare", "--suite", "paper_v0", "--policies", "expert,nope", "--out", str(tmp_path)]) == 2
    with pytest.raises(ValueError, match="workers must be an integer >= 1"):
        ev.evaluate("expert", "paper_v0", workers=0)
    with pytest.raises(ValueError, match="limit must be None or an integer >= 1"):
        ev.evaluate("expert", "paper_v0", limit=0)
    with pytest.raises(ValueError, match="path of an existing model zip"):
        resolve_policy(str(tmp_path / "missing" / "model.zip"))


def test_corrupt_model_file_is_a_value_error(tmp_path):
    pytest.importorskip("stable_baselines3")
    bad = tmp_path / "model.zip"
    bad.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a model"):
        resolve_policy(str(bad))


def test_learned_model_path_is_evaluated_with_the_expert_shadow(tmp_path, capsys):
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import PPO

    from training import make_vec_env
    from training.learned import META_ATTR, LearnedPolicy, model_metadata
    from uav_formation_env.batch_env import random_config

    model = PPO("MlpPolicy", make_vec_env("random", n_envs=1, seed=0), seed=0, device="cpu", n_steps=64)
    setattr(model, META_ATTR, model_metadata("ppo", random_config()))
    run = tmp_path / "tiny_run"
    run.mkdir()
    model.save(run / "model.zip")
    policy = resolve_policy(str(run / "model.zip"))
    assert isinstance(policy, LearnedPolicy) and policy.name == "tiny_run" and needs_obs(policy)
    out = tmp_path / "eval"
    assert main(["evaluate", "--policy", str(run / "model.zip"), "--suite", "encounters_v0", "--limit", "1",
                 "--out", str(out)]) == 0
    data = json.loads((out / "results.json").read_text())
    assert data["policy"] == "tiny_run"
    ag = data["expert_agreement"]
    assert ag["decisions"] > 0 and 0.0 <= ag["mae_heading"]["value"] <= 2.0
    assert (out / "expert_reference.json").is_file()                      # the expert run, cached
    assert "agree_mae_heading" in (out / "results.csv").read_text().splitlines()[0]
    assert "expert agreement" in capsys.readouterr().out


def test_refilled_rows_equal_one_row_per_entry():
    """run_entries with fewer rows than entries resets each ended row to the next entry (policy state and
    the expert shadow too): every row, agreement columns included, equals the one-row-per-entry run."""
    suite = load_suite("encounters_v1")
    entries = [suite[i] for i in (18, 30, 56, 80)]   # one UAV, one obstacle each: short to fly
    scenarios, config = [sc for sc, _ in entries], base_config(entries[0][1])
    pad = (2, 2)
    whole = runner.run_entries(ScaledExpert(0.8), scenarios, config, *pad)
    assert len({r["episode_length_s"] for r in whole}) > 1   # rows end at different times: refills mid-run
    assert "agree_decisions" in whole[0]
    refilled = runner.run_entries(ScaledExpert(0.8), scenarios, config, *pad, batch=2)
    assert json.dumps(refilled, sort_keys=True) == json.dumps(whole, sort_keys=True)
    with pytest.raises(ValueError, match="batch must be an integer >= 1"):
        runner.run_entries(ExpertPolicy(), scenarios, config, batch=0)
    with pytest.raises(ValueError, match="record=True needs one row per scenario"):
        runner.run_entries(ExpertPolicy(), scenarios, config, record=True, batch=2)
