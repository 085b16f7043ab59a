"""Monte Carlo: the estimators against hand-computed values and edge cases, a tiny run's report,
resume after a crash (and a torn write) equal to an uninterrupted run, Ctrl-C, bad arguments."""

import importlib.util
import json
import math
import os
import re
import warnings

import numpy as np
import pytest

from training import montecarlo as mc
from training.batch_runs import code_version
from training.cli import main

# a cheap encounter model: small formations, few head-on obstacles starting near d_RG (short episodes)
SETS = {"n_uavs": (1, 3), "n_obstacles": (1, 2), "approach_weights": (1, 0, 0, 0, 0), "start_range": (1.0, 1.1)}
RUN = {"encounters": 8, "batch": 3, "seed": 3, "preset": "encounters_v1", "sets": SETS, "progress": False}


def binom_cdf(k: int, n: int, p: float) -> float:
    return sum(math.comb(n, i) * p**i * (1 - p) ** (n - i) for i in range(k + 1))


# -- statistics ------------------------------------------------------------------------------------
def test_betainc_closed_forms():
    for x in (0.0, 0.1, 0.37, 0.9, 1.0):
        assert mc.betainc(1, 1, x) == pytest.approx(x, abs=1e-12)
        assert mc.betainc(3, 1, x) == pytest.approx(x**3, abs=1e-12)
        assert mc.betainc(1, 4, x) == pytest.approx(1 - (1 - x) ** 4, abs=1e-12)
    assert mc.betainc(7.5, 7.5, 0.5) == pytest.approx(0.5, abs=1e-12)


def test_clopper_pearson_hand_values():
    # k = 0, k = n and k = 1 have closed forms: 1 - (a/2)^(1/n), (a/2)^(1/n), 1 - (1 - a/2)^(1/n)
    assert mc.clopper_pearson(0, 10) == pytest.approx((0.0, 0.30849710781876083), abs=1e-9)
    assert mc.clopper_pearson(10, 10) == pytest.approx((0.6915028921812392, 1.0), abs=1e-9)
    assert mc.clopper_pearson(1, 10)[0] == pytest.approx(0.002528578544461757, abs=1e-9)
    # tabulated: 5 / 10 -> (0.1871, 0.8129), 1 / 10 -> upper 0.4450
    assert mc.clopper_pearson(5, 10) == pytest.approx((0.187086, 0.812914), abs=1e-6)
    assert mc.clopper_pearson(1, 10)[1] == pytest.approx(0.445016, abs=1e-6)
    assert mc.clopper_pearson(0, 0) is None
    with pytest.raises(ValueError, match="k must be in"):
        mc.clopper_pearson(11, 10)


@pytest.mark.parametrize("k,n", [(1, 7), (3, 20), (37, 1000), (999, 1000), (2, 100000)])
def test_clopper_pearson_bounds_are_the_binomial_tails(k, n):
    """By definition P(X >= k | lo) = P(X <= k | hi) = 2.5 %, checked with binomial sums (not the beta)."""
    lo, hi = mc.clopper_pearson(k, n)
    assert lo < k / n < hi
    if n <= 1000:
        assert 1 - binom_cdf(k - 1, n, lo) == pytest.approx(0.025, abs=1e-8)
        assert binom_cdf(k, n, hi) == pytest.approx(0.025, abs=1e-8)
    else:  # 2 / 100,000: the Poisson limit, chi-square quantiles / 2n: (0.2422, 7.2247) / n
        assert (lo * n, hi * n) == pytest.approx((0.2422, 7.2247), abs=2e-3)


def test_paired_risk_ratio_hand_value():
    # a = 10 both lost, b = 5 only the policy, c = 20 only goal, 65 neither: RR = 15 / 30,
    # se(log RR) = sqrt(25 / (15 x 30)) -> 0.5 x exp(-+1.96 se) = (0.31502, 0.79360)
    pol = np.array([1] * 10 + [1] * 5 + [0] * 20 + [0] * 65, bool)
    goal = np.array([1] * 10 + [0] * 5 + [1] * 20 + [0] * 65, bool)
    rr = mc.paired_risk_ratio(pol, goal)
    assert (rr["both"], rr["policy_only"], rr["goal_only"], rr["n"]) == (10, 5, 20, 100)
    assert rr["estimate"] == 0.5
    assert rr["ci"] == pytest.approx((0.31502126893421123, 0.7935972096290735), rel=1e-12)
    assert rr["note"] is None


def test_paired_risk_ratio_edge_cases():
    n = 50
    none, every = np.zeros(n, bool), np.ones(n, bool)
    some = np.arange(n) < 10
    undefined = mc.paired_risk_ratio(some, none)           # the counterfactual never lost
    assert undefined["estimate"] is None and undefined["ci"] is None and "undefined" in undefined["note"]
    zero = mc.paired_risk_ratio(none, some)                # the policy never lost
    assert zero["estimate"] == 0.0 and zero["ci"][0] == 0.0 and 0.0 < zero["ci"][1] < 1.0
    same = mc.paired_risk_ratio(every, every)              # all losses, identical outcomes
    assert same["estimate"] == 1.0 and same["ci"][0] < 1.0 < same["ci"][1] and math.isfinite(same["ci"][1])
    with pytest.raises(ValueError, match="one length"):
        mc.paired_risk_ratio(some, some[:-1])


# -- runs ------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("mc_full")
    return out, mc.run_montecarlo("goal", out=out, **RUN)


def _rows(out):
    return sorted((out / mc.ROWS_FILE).read_text().splitlines())


def test_tiny_run_writes_the_report(full_run):
    out, rep = full_run
    for name in ("report.md", "report.json", "loss_by_stratum.png", "min_separation.png", "state.json",
                 "timing.json"):
        assert (out / name).stat().st_size > 0, name
    rows = [json.loads(line) for line in _rows(out)]
    assert len(rows) == 2 * RUN["encounters"]
    assert sorted({r["index"] for r in rows}) == list(range(RUN["encounters"]))
    o = rep["overall"]
    assert o["n"] == RUN["encounters"] and o["loss"]["n"] == RUN["encounters"]
    # goal against goal: the paired outcomes are identical, so the ratio is 1 (when goal loses at all)
    assert o["loss"]["k"] == o["goal_loss"]["k"]
    assert o["risk_ratio"]["policy_only"] == o["risk_ratio"]["goal_only"] == 0
    assert sum(b["n"] for b in rep["strata"]["formation_size"].values()) == RUN["encounters"]
    assert set(rep["strata"]["formation_size"]) <= {"1", "2", "3"}
    assert sum(v["n"] for v in rep["labels"]["per_label"].values()) == RUN["encounters"]
    for table in rep["labels"]["confusion"].values():
        assert sum(c["loss"] + c["no_loss"] for c in table.values()) == RUN["encounters"]
    md = (out / "report.md").read_text()
    for heading in ("## Overall", "## By label", "## By formation size", "## Avoidability label",
                    "## Friendly separation", "loss_by_stratum.png"):
        assert heading in md
    assert json.loads((out / "report.json").read_text()) == json.loads(json.dumps(rep))


def test_refilled_rows_give_the_same_rows(full_run, tmp_path):
    """--rows 1: each worker flies its share of a batch through one refilled env row; same rows file."""
    full_out, _ = full_run
    mc.run_montecarlo("goal", out=tmp_path / "mc", rows_in_flight=1, **{**RUN, "plots": False})
    assert _rows(tmp_path / "mc") == _rows(full_out)


def test_two_workers_with_queued_runs_and_batches_drawn_ahead_give_the_same_rows(full_run, tmp_path):
    """With a worker pool a batch's policy and goal chunks are queued together and the next batch is drawn while
    one flies: the same rows file as one worker's run (3 batches); timing.json's wall is the batches' wall."""
    full_out, _ = full_run
    mc.run_montecarlo("goal", out=tmp_path / "mc", workers=2, **{**RUN, "plots": False})
    assert _rows(tmp_path / "mc") == _rows(full_out)
    t = json.loads((tmp_path / "mc" / "timing.json").read_text())
    assert t["workers"] == 2 and t["encounters_flown"] == RUN["encounters"]
    assert t["total_s"] == pytest.approx(t["draw_wait_s"] + t["policy_s"] + t["goal_s"], abs=2e-3)
    assert 0.0 <= t["draw_wait_s"] <= t["draw_s"] + t["labels_s"] + 0.05


def test_a_run_extends_with_more_encounters(full_run, tmp_path):
    """--resume with more encounters flies only the new batches: rows and report are the longer run's."""
    full_out, _ = full_run
    out, flown = tmp_path / "grown", []
    mc.run_montecarlo("goal", out=out, plots=False, **{**RUN, "encounters": 6})
    mc.run_montecarlo("goal", out=out, resume=True, on_batch=flown.append, plots=False, **RUN)
    assert flown == [2]
    assert _rows(out) == _rows(full_out)
    assert (out / "report.md").read_text() == (full_out / "report.md").read_text()
    with pytest.raises(ValueError, match="other settings.*encounters"):     # fewer than flown: refused
        mc.run_montecarlo("goal", out=out, resume=True, plots=False, **{**RUN, "encounters": 6})
    part = tmp_path / "part"                                                 # a short last batch: not extendable
    mc.run_montecarlo("goal", out=part, plots=False, **{**RUN, "encounters": 5})
    with pytest.raises(ValueError, match="other settings.*encounters"):
        mc.run_montecarlo("goal", out=part, resume=True, plots=False, **RUN)


def test_resume_after_a_crash_gives_the_uninterrupted_report(full_run, tmp_path):
    """A resume flies only the missing batches and writes the uninterrupted run's rows and report; state.json records
    the code of each run (a resume by other code warns that the report mixes the two)."""
    full_out, _ = full_run
    out = tmp_path / "mc"

    def crash(i):
        if i == 1:
            raise RuntimeError("injected crash after batch 1")

    with pytest.raises(RuntimeError, match="injected"):
        mc.run_montecarlo("goal", out=out, on_batch=crash, plots=False, **RUN)
    assert len(_rows(out)) == 2 * 2 * RUN["batch"]         # two batches on disk (the third is short: 2)
    with open(out / mc.ROWS_FILE, "a") as f:               # a third batch torn by the crash
        part = next(line for line in _rows(full_out) if json.loads(line)["batch"] == 2)
        f.write(part + "\n" + '{"index": 9, "batch": 2, "ro')
    with pytest.raises(ValueError, match="already holds"):
        mc.run_montecarlo("goal", out=out, **RUN)
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / mc.STATE_FILE).write_text("{not json")
    with pytest.raises(ValueError, match="broken/state.json is not a montecarlo state file"):
        mc.run_montecarlo("goal", out=tmp_path / "broken", resume=True, **RUN)
    with pytest.raises(ValueError, match="other settings.*seed"):
        mc.run_montecarlo("goal", out=out, resume=True, **{**RUN, "seed": 4})
    state = json.loads((out / mc.STATE_FILE).read_text())
    assert state["code"] == [code_version()]
    (out / mc.STATE_FILE).write_text(json.dumps({**state, "code": ["0.0.1+0123456789ab"]}))   # other code flew so far
    flown = []
    with pytest.warns(UserWarning, match=r"flown by 0\.0\.1\+0123456789ab, this run is .*will mix"):
        mc.run_montecarlo("goal", out=out, resume=True, on_batch=flown.append, plots=False, **RUN)
    assert flown == [2]                                    # only the missing batch is flown again
    assert json.loads((out / mc.STATE_FILE).read_text())["code"] == ["0.0.1+0123456789ab", code_version()]
    with warnings.catch_warnings():
        warnings.simplefilter("error")                      # the same code again: no warning, nothing flown
        mc.run_montecarlo("goal", out=out, resume=True, on_batch=flown.append, plots=False, **RUN)
    assert flown == [2] and json.loads((out / mc.STATE_FILE).read_text())["code"][-1] == code_version()
    assert _rows(out) == _rows(full_out)
    assert (out / "report.md").read_text() == (full_out / "report.md").read_text()
    assert (out / "report.json").read_text() == (full_out / "report.json").read_text()


def test_ctrl_c_keeps_finished_batches(tmp_path, monkeypatch, capsys):
    real, calls = mc.draw_batch, []

    def draw(*args):
        calls.append(args[1])
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args)

    monkeypatch.setattr(mc, "draw_batch", draw)
    out = tmp_path / "mc"
    code = main(["montecarlo", "--policy", "goal", "--encounters", "4", "--batch", "2", "--out", str(out),
                 "--set", "n_uavs=[1,2]", "--set", "n_obstacles=[1,1]", "--set", "approach_weights=[1,0,0,0,0]"])
    err = capsys.readouterr().err.strip().splitlines()   # the progress bar, then one line
    assert code == 130
    assert err[-1].startswith("interrupted: ") and "--resume" in err[-1]
    assert sum("interrupted" in line for line in err) == 1
    assert len(_rows(out)) == 2 * 2


@pytest.mark.parametrize("args,match", [
    (["--encounters", "0"], "--encounters must be an integer in"),
    (["--workers", "0"], "--workers must be an integer >= 1"),
    (["--batch", "0"], "--batch must be an integer >= 1"),
    (["--rows", "0"], "--rows must be an integer >= 1"),
    (["--seed", "-1"], r"--seed must be an integer in \[0"),
    (["--preset", "nope"], "--preset must be one of"),
    (["--set", "speed=3"], "--set speed: not an EncounterConfig field"),
    (["--set", "n_uavs=[0,9]"], "EncounterConfig.n_uavs"),
    (["--set", "n_uavs"], "--set expects KEY=VALUE"),
    (["--policy", "nope"], "unknown policy 'nope'"),
    (["--backend", "ray"], "ray extra"),
    (["--resume"], "nothing to resume"),
])
def test_bad_arguments_give_one_line_errors(tmp_path, capsys, args, match):
    if args == ["--backend", "ray"] and importlib.util.find_spec("ray") is not None:
        pytest.skip("ray is installed here")
    base = {"--policy": "goal", "--encounters": "4", "--out": str(tmp_path / "mc")}
    for flag, value in zip(args[::2], args[1::2] + ([None] if len(args) % 2 else [])):
        base[flag] = value
    argv = ["montecarlo"] + [x for k, v in base.items() for x in ((k,) if v is None else (k, v))]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("uav-formation: error: ")
    assert re.search(match, err[0]), err[0]
    assert not (tmp_path / "mc" / mc.ROWS_FILE).exists() or "--resume" in args


def _pair(i, p_loss=False, g_loss=False, p_success=False, label="feasible", s_paper=100.0, s_dec=50.0, n_uavs=3,
          friendly=0, g_friendly=0, end="timeout", length=300.0, t_detect=100.0, splits=0, min_uav=2000.0,
          fr_obs=None):
    common = {"index": i, "batch": 0, "envelope_label": label, "S_paper_h": s_paper, "S_dec": s_dec,
              "n_uavs": n_uavs, "n_obstacles": 2, "approach": "head_on", "speed_band": "faster",
              "t_detect": t_detect, "min_separation_obstacle_m": 3000.0}
    pol = {**common, "role": "policy", "separation_loss": p_loss, "success": p_success, "end_reason": end,
           "separation_loss_obstacle": int(p_loss and not friendly), "separation_loss_friendly": friendly,
           "episode_length_s": length, "splits": splits, "min_separation_uav_m": min_uav,
           "friendly_loss_obstacle_m": fr_obs}
    goal = {**common, "role": "goal", "separation_loss": g_loss, "success": False, "end_reason": "obstacle_loss",
            "separation_loss_obstacle": int(g_loss), "separation_loss_friendly": g_friendly,
            "episode_length_s": 200.0, "splits": 0, "min_separation_uav_m": 2000.0}
    return [pol, goal]


def test_label_and_friendly_tables_on_crafted_rows():
    rows = (_pair(0, p_success=True, g_loss=True, end="arrived")
            + _pair(1, p_loss=True, g_loss=True, s_paper=-5.0, s_dec=-1.0, label="marginal", end="obstacle_loss")
            + _pair(2, p_loss=True, friendly=2, end="friendly_loss", length=130.0, splits=1, min_uav=400.0,
                    fr_obs=9000.0)
            + _pair(3, p_loss=True, friendly=1, g_friendly=1, end="friendly_loss", length=50.0, min_uav=450.0,
                    fr_obs=4000.0)
            + _pair(4, s_paper=None, s_dec=None, n_uavs=1, min_uav=None))
    rep = mc.summarise(rows, {}, mc.base_config())
    lab = rep["labels"]["per_label"]
    assert lab["feasible"] == {"n": 4, "solved": 1, "solved_by_either": 1, "lost": 2, "goal_lost": 1}
    assert lab["marginal"] == {"n": 1, "solved": 0, "solved_by_either": 0, "lost": 1, "goal_lost": 1}
    conf = rep["labels"]["confusion"]
    assert {k: (c["loss"], c["no_loss"]) for k, c in conf["S_paper_h"].items()} == {
        "> 0": (2, 1), "<= 0": (1, 0), "undefined": (0, 1)}
    assert conf["S_dec"]["<= 0"]["loss_rate"]["rate"] == 1.0
    fr = rep["friendly"]
    assert fr["formation_encounters"] == 4 and fr["lost"]["k"] == 2 and fr["goal_lost"]["k"] == 1
    assert (fr["end_reason_friendly"], fr["with_split"], fr["goal_also_lost"]) == (2, 1, 1)
    assert fr["loss_time_after_detection_s"] == {"n": 2, "before_detection": 1, "within_60_s": 1, "later": 0,
                                                 "median_s": -10.0}
    assert fr["policy_within_d_fs"]["k"] == 2 and fr["goal_within_d_fs"]["k"] == 0
    assert fr["by_stratum"]["formation_size"] == {3: 2}
    assert fr["where"] == {"d_rg_m": 6000.0, "open_sky": 1, "near_obstacle": 1, "unknown": 0}
    o = rep["overall"]
    assert (o["loss"]["k"], o["goal_loss"]["k"], o["success"]["k"], o["timeout"]["k"]) == (3, 2, 1, 1)
    assert o["risk_ratio"]["estimate"] == 1.5
    md = mc.markdown_report({**rep, "settings": {
        "policy": "p", "counterfactual": "goal", "encounters": 5, "preset": None, "set": {}, "seed": 0, "batch": 5}})
    assert "## Friendly separation" in md and "Within d_FS = 1500 m" in md and "(so 1 come from the avoidance" in md
    assert "1 in open sky (none within d_RG = 6000 m" in md and "1 beside an obstacle" in md and "unknown" not in md
    # a loss with no obstacle at all (None) is in open sky; a row written before the column existed is unknown
    extra = [r for i in (5, 6) for r in _pair(i, p_loss=True, friendly=1, end="friendly_loss")]
    del extra[2]["friendly_loss_obstacle_m"]
    wh = mc.summarise(rows + extra, {}, mc.base_config())["friendly"]["where"]
    assert (wh["open_sky"], wh["near_obstacle"], wh["unknown"]) == (2, 1, 1)


@pytest.mark.parametrize("args", [["--encounters", "abc"], ["--backend", "dask"], ["--workers", "1.5"]])
def test_argparse_errors_are_one_line(capsys, args):
    with pytest.raises(SystemExit) as exc:
        main(["montecarlo", "--policy", "goal", "--encounters", "4"] + args)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("uav-formation montecarlo: error: argument "), err


def test_the_cli_uses_the_available_cpus_and_refilled_rows_by_default(monkeypatch, tmp_path):
    """A bare ``montecarlo`` (the issue's command) runs one worker per CPU it may use, 250 rows each; the flags win."""
    from training import sweep
    from training.cli_args import available_cpus

    seen = []
    monkeypatch.setattr(mc, "run_montecarlo", lambda *a, **k: seen.append(k) or None)
    monkeypatch.setattr(sweep, "run_sweep", lambda *a, **k: seen.append(k) or None)
    assert main(["montecarlo", "--policy", "goal", "--encounters", "4", "--out", str(tmp_path / "a")]) == 130
    assert main(["montecarlo", "--policy", "goal", "--encounters", "4", "--workers", "1", "--rows", "7",
                 "--out", str(tmp_path / "b")]) == 130
    assert main(["sweep", "--policy", "goal", "--param", "comm_loss", "--values", "0", "--encounters", "2",
                 "--out", str(tmp_path / "c")]) == 130
    cpus = available_cpus()
    assert cpus == (len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count())
    assert [(k["workers"], k.get("rows_in_flight")) for k in seen] == [(cpus, mc.DEFAULT_ROWS), (1, 7), (cpus, None)]
