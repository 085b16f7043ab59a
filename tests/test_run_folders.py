"""Run folders and command-line faults: no fault may lose or corrupt work.

Each test reproduces one fault of issue 11 section 4 (the lock, the atomic checkpoint with injected
crashes, validation before writing, torn progress rows, a missing or damaged state, ``--out`` checks,
Ctrl-C, damaged files) on tiny runs.
"""

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch

pytest.importorskip("stable_baselines3")

from training import evaluate as ev  # noqa: E402
from training import train as tr  # noqa: E402
from training.cli import main  # noqa: E402
from training.learned import load_model  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--n-envs", "2", "--set", "n_steps=32", "--set", "batch_size=96", "--set", "n_epochs=1",
        "--set", "checkpoint_every=1"]
R = (1 + 2) * 32  # rows (formations of 1 and 2 UAVs) x n_steps: the timesteps of one rollout
SHIPPED_BC = ROOT / "training" / "models" / "bc_dagger" / "model.zip"  # observes with cone_features=true


def ppo(out, timesteps, *extra):
    return main(["train", "ppo", "--out", str(out), "--timesteps", str(timesteps), *TINY, *extra])


def rows(folder):
    with open(folder / "progress.csv", newline="") as f:
        return list(csv.DictReader(f))


def timesteps(folder):
    return [int(r["timesteps"]) for r in rows(folder)]


def sessions(folder):
    return len(json.loads((folder / "config.json").read_text())["sessions"])


@pytest.fixture(scope="module")
def done(tmp_path_factory):
    """A finished PPO run of one rollout (copy it before changing it)."""
    out = tmp_path_factory.mktemp("runs") / "one"
    assert ppo(out, R) == 0
    return out


@pytest.fixture
def run(done, tmp_path):
    return Path(shutil.copytree(done, tmp_path / "run"))


# -- the lock ----------------------------------------------------------------------------------------
def test_a_second_session_on_a_locked_folder_is_refused_until_the_first_dies(run, capsys):
    holder = subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(f"""
            import time
            from pathlib import Path
            from training.run_folder import Run
            Run(Path({str(run)!r}), "ppo").lock()
            print("locked", flush=True)
            time.sleep(120)
            """)], stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)}, cwd=ROOT)
    try:
        assert holder.stdout.readline().strip() == "locked"
        before = (run / "progress.csv").read_text(), (run / "config.json").read_text()
        assert ppo(run, 2 * R, "--resume") == 2
        err = capsys.readouterr().err
        assert f"--out {run} is in use by another train session (pid {holder.pid})" in err
        assert len(err.strip().splitlines()) == 1
        assert ((run / "progress.csv").read_text(), (run / "config.json").read_text()) == before  # untouched
    finally:
        holder.kill()  # a killed holder releases its flock
        holder.wait()
    assert ppo(run, 2 * R, "--resume") == 0
    assert timesteps(run) == [R, 2 * R]


# -- one atomic checkpoint ----------------------------------------------------------------------------
CRASH = textwrap.dedent("""
    import os, sys
    from pathlib import Path
    from training.cli import main

    when, name, nth = sys.argv[1], sys.argv[2], int(sys.argv[3])
    real, seen = os.replace, [0]

    def replace(src, dst, *a, **k):  # os._exit just before or after the nth replace onto `name`
        hit = False
        if Path(dst).name == name:
            seen[0] += 1
            hit = seen[0] == nth
        if hit and when == "before":
            os._exit(17)
        real(src, dst, *a, **k)
        if hit:
            os._exit(17)

    os.replace = replace
    sys.exit(main(sys.argv[4:]))
    """)


@pytest.mark.parametrize("when, committed", [("before", 1), pytest.param("after", 2, marks=pytest.mark.slow)])
def test_a_crash_at_the_checkpoint_loses_and_repeats_no_progress(tmp_path, when, committed):
    """Killed just before / after the second checkpoint's state.json replace, then resumed: every rollout's
    row once, timesteps never going backwards, the model at the budget."""
    out = tmp_path / "crash"
    argv = ["train", "ppo", "--out", str(out), "--timesteps", str(2 * R), *TINY]
    p = subprocess.run([sys.executable, "-c", CRASH, when, "state.json", "2", *argv], capture_output=True,
                       text=True, env={**os.environ, "PYTHONPATH": str(ROOT)}, cwd=ROOT)
    assert p.returncode == 17, p.stderr[-2000:]
    state = json.loads((out / "state.json").read_text())
    assert state["timesteps"] == committed * R and not state["finished"]
    assert ppo(out, 3 * R, "--resume") == 0
    assert timesteps(out) == [R, 2 * R, 3 * R]
    assert [r["iteration"] for r in rows(out)] == ["1", "2", "3"]
    assert load_model(out / "model.zip").num_timesteps == 3 * R
    state = json.loads((out / "state.json").read_text())
    assert state["timesteps"] == 3 * R and state["rollouts"] == 3
    assert [p.name for p in (out / "checkpoints").iterdir()] == [state["checkpoint"].split("/")[-1]]


def test_keep_weights_keeps_every_checkpoint_by_steps_and_survives_a_resume(tmp_path):
    """``--set keep_weights=true``: weights/<steps>.zip for each checkpoint (checkpoint_every=1: each rollout),
    each loading as the model of that step; the snapshot folder still holds only the latest; a resume adds the
    next ones; without the flag there is no weights folder."""
    out = tmp_path / "keep"
    assert ppo(out, 2 * R, "--set", "keep_weights=true") == 0
    assert ppo(out, 3 * R, "--set", "keep_weights=true", "--resume") == 0
    kept = sorted((out / "weights").iterdir())
    assert [f.name for f in kept] == [f"{k * R:010d}.zip" for k in (1, 2, 3)]
    assert [load_model(f).num_timesteps for f in kept] == [R, 2 * R, 3 * R]
    assert len(list((out / "checkpoints").iterdir())) == 1
    assert ppo(tmp_path / "plain", R) == 0 and not (tmp_path / "plain" / "weights").exists()


IMITATION = {  # commits: bc after its data (epoch 0) and each epoch; dagger after each iteration (+ its data part)
    "bc": (["--timesteps", "1000", "--n-envs", "4", "--set", "epochs=3", "--set", "eval_episodes=0",
            "--set", "net_arch=[16,16]"], "epoch", 1, ["1", "2", "3"]),
    "dagger": (["--timesteps", "1500", "--n-envs", "3", "--dagger-iters", "3", "--set", "epochs=1",
                "--set", "eval_episodes=0", "--set", "net_arch=[16,16]"], "iteration", 2, ["0", "1", "2"]),
}


@pytest.mark.slow
@pytest.mark.parametrize("algo", list(IMITATION))
def test_an_imitation_run_killed_before_a_commit_resumes_to_the_uninterrupted_weights(tmp_path, algo):
    args, key, committed, done_rows = IMITATION[algo]
    assert main(["train", algo, "--out", str(tmp_path / "full"), *args]) == 0
    cut = tmp_path / "cut"  # killed just before the third commit (dagger: its data part is on disk already)
    p = subprocess.run([sys.executable, "-c", CRASH, "before", "state.json", "3", "train", algo, "--out", str(cut),
                        *args], capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)}, cwd=ROOT)
    assert p.returncode == 17, p.stderr[-2000:]
    assert json.loads((cut / "state.json").read_text())[key] == committed
    assert main(["train", algo, "--out", str(cut), *args, "--resume"]) == 0
    assert [r[key] for r in rows(cut)] == done_rows
    full, resumed = (load_model(f / "model.zip").policy.state_dict() for f in (tmp_path / "full", cut))
    assert all(torch.equal(full[k], resumed[k]) for k in full)


def test_a_run_saved_before_snapshots_resumes_and_moves_to_them(run):
    state = json.loads((run / "state.json").read_text())
    shutil.move(run / state["checkpoint"] / "checkpoint.zip", run / "checkpoint.zip")
    shutil.rmtree(run / "checkpoints")
    (run / "state.json").write_text(json.dumps({k: v for k, v in state.items()
                                                if k not in ("generation", "checkpoint", "sha256")}))
    assert ppo(run, 2 * R, "--resume") == 0
    assert timesteps(run) == [R, 2 * R] and load_model(run / "model.zip").num_timesteps == 2 * R
    state = json.loads((run / "state.json").read_text())
    assert not (run / "checkpoint.zip").exists() and (run / state["checkpoint"] / "checkpoint.zip").is_file()


def test_a_damaged_or_missing_checkpoint_file_is_named(run, capsys):
    state = json.loads((run / "state.json").read_text())
    ckpt = run / state["checkpoint"] / "checkpoint.zip"
    ckpt.write_bytes(ckpt.read_bytes()[:-10])
    assert ppo(run, 2 * R, "--resume") == 2
    assert f"{ckpt} is not the file" in capsys.readouterr().err
    ckpt.unlink()
    assert ppo(run, 2 * R, "--resume") == 2
    assert f"names {ckpt}, which is missing" in capsys.readouterr().err
    assert sessions(run) == 1


# -- validation before writing --------------------------------------------------------------------------
def test_a_train_that_fails_its_checks_writes_nothing_and_the_fixed_rerun_works(tmp_path, capsys):
    out = tmp_path / "v"
    assert ppo(out, R, "--set", "batch_size=100000") == 2
    assert "batch_size = 100000 exceeds the rollout size n_steps x rows = 32 x 3 = 96" in capsys.readouterr().err
    assert main(["train", "ppo", "--out", str(out), "--set", "batch_size=1"]) == 2  # SB3 asserts batch_size > 1
    assert "batch_size must be an integer >= 2" in capsys.readouterr().err
    truncated, junk = tmp_path / "truncated.zip", tmp_path / "junk.zip"
    truncated.write_bytes(SHIPPED_BC.read_bytes()[:5000])
    junk.write_bytes(os.urandom(3000))
    for init, extra in ((truncated, []), (junk, []), (SHIPPED_BC, [])):  # the shipped clone observes cone features
        assert main(["train", "bc-ppo", "--out", str(out), "--init", str(init), "--timesteps", str(R), *TINY,
                     *extra]) == 2
        err = capsys.readouterr().err
        assert str(init) in err and err.count("\n") == 1, err
        assert not out.exists()
    assert "was trained on observations" in err
    out.mkdir()  # an existing empty folder stays as it was
    assert ppo(out, R, "--set", "batch_size=100000") == 2
    assert list(out.iterdir()) == []
    assert ppo(out, R) == 0  # the same command with the argument fixed
    assert timesteps(out) == [R]


def test_a_failed_start_of_a_new_run_removes_what_it_wrote(tmp_path, monkeypatch):
    """Beyond the checks: whatever fails before the first checkpoint leaves no half run behind."""
    import training.ppo

    def broken(*a, **k):
        raise ValueError("bad PPO hyper-parameter: injected")

    monkeypatch.setattr(training.ppo, "make_ppo", broken)
    assert ppo(tmp_path / "new", R) == 2
    assert not (tmp_path / "new").exists()
    monkeypatch.undo()
    assert ppo(tmp_path / "new", R) == 0


def test_an_os_error_is_one_line_and_a_new_run_leaves_nothing(tmp_path, capsys, monkeypatch):
    import errno

    def full(self, name, data):
        raise OSError(errno.ENOSPC, "No space left on device", str(self.path(name)))

    monkeypatch.setattr(tr.Run, "write_json", full)
    assert ppo(tmp_path / "new", R) == 1
    assert capsys.readouterr().err == (f"uav-formation: error: [Errno 28] No space left on device: "
                                       f"'{tmp_path / 'new' / 'config.json'}'\n")
    assert not (tmp_path / "new").exists()


# -- progress.csv, state.json, sessions --------------------------------------------------------------------
@pytest.mark.parametrize("torn", ["11,42", "11,", "1,96,0.5,pp"])
def test_a_torn_last_progress_line_is_dropped_on_resume(run, capsys, torn):
    with open(run / "progress.csv", "a", newline="") as f:
        f.write(torn)
    assert ppo(run, 2 * R, "--resume") == 0
    assert f"progress.csv: dropped its torn last line {torn!r}" in capsys.readouterr().err
    assert timesteps(run) == [R, 2 * R]


def test_a_damaged_progress_row_before_the_last_is_named(run, capsys):
    with open(run / "progress.csv", "a", newline="") as f:
        f.write("2,oops\r\n3,288\r\n")
    assert ppo(run, 2 * R, "--resume") == 2
    assert f"{run / 'progress.csv'}, line 3: not a progress row" in capsys.readouterr().err
    assert sessions(run) == 1


def test_rows_past_the_checkpoint_are_dropped_and_said(run, capsys):
    with open(run / "progress.csv", "a", newline="") as f:  # a row of a rollout the checkpoint does not hold
        csv.DictWriter(f, tr.COLUMNS["ppo"]).writerow({"iteration": 2, "timesteps": 2 * R, "phase": "ppo"})
    assert ppo(run, 2 * R, "--resume") == 0
    assert "dropped 1 row(s) written after the last checkpoint" in capsys.readouterr().err
    assert timesteps(run) == [R, 2 * R]


def test_resume_without_state_json_beside_a_checkpoint_is_refused(run, capsys):
    (run / "state.json").unlink()
    before = (run / "progress.csv").read_text()
    assert ppo(run, 2 * R, "--resume") == 2
    err = capsys.readouterr().err
    assert f"--resume: {run} holds a checkpoint but no state.json" in err and err.count("\n") == 1
    assert (run / "progress.csv").read_text() == before and sessions(run) == 1


@pytest.mark.parametrize("name", ["state.json", "config.json"])
@pytest.mark.parametrize("damage", ["truncate", "random", "shape"])
def test_a_damaged_state_or_config_is_named(run, capsys, name, damage):
    file = run / name
    if damage == "shape" and name == "state.json":
        file.write_text(json.dumps({**json.loads(file.read_text()), "timesteps": "96"}))
    elif damage == "shape":
        file.write_text("[1, 2]")
    else:
        file.write_bytes(file.read_bytes()[:20] if damage == "truncate" else os.urandom(200))
    assert ppo(run, 2 * R, "--resume") == 2
    assert f"uav-formation: error: {file} is damaged" in capsys.readouterr().err


def test_a_no_op_resume_appends_no_session(run, capsys):
    assert ppo(run, R, "--resume") == 0
    assert "already finished at its budget" in capsys.readouterr().out
    assert sessions(run) == 1 and timesteps(run) == [R]


# -- --out ---------------------------------------------------------------------------------------------------
COMMANDS = {
    "simulate": ["simulate", "--scenario", "paper_iv_b", "--no-figures"],
    "evaluate": ["evaluate", "--policy", "expert", "--suite", "paper_v0", "--limit", "1"],
    "compare": ["compare", "--suite", "paper_v0", "--limit", "1", "--policies", "goal"],
    "train": ["train", "ppo", "--timesteps", "96", *TINY],
}


@pytest.fixture
def no_work(monkeypatch):
    """Fail the test if a command starts its work before its --out check."""
    import training.simulate

    def work(*a, **k):
        raise AssertionError("the command ran before checking --out")

    monkeypatch.setattr(training.simulate, "run_scenario", work)
    monkeypatch.setattr(ev, "run_suite_entries", work)
    monkeypatch.setattr(tr, "_setup", work)


@pytest.mark.parametrize("command", list(COMMANDS))
def test_a_bad_out_is_one_line_before_any_work(tmp_path, capsys, monkeypatch, no_work, command):
    file = tmp_path / "file"
    file.write_text("x")
    under = file / "sub" / "dir"
    for out, says in ((file, f"--out {file} is a file, not a folder"),
                      (under, f"--out {under} lies under {file}, which is a file, not a folder")):
        assert main(COMMANDS[command] + ["--out", str(out)]) == 2
        assert capsys.readouterr().err == f"uav-formation: error: {says}\n"
    import training.cli_args

    monkeypatch.setattr(training.cli_args.os, "access", lambda path, mode: Path(path) != tmp_path)
    assert main(COMMANDS[command] + ["--out", str(tmp_path / "new")]) == 2
    assert capsys.readouterr().err == (f"uav-formation: error: --out {tmp_path / 'new'}: cannot write in {tmp_path} "
                                       f"(permission denied)\n")


def test_evaluate_api_checks_out_first(tmp_path, no_work):
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match="is a file, not a folder"):
        ev.evaluate("expert", "paper_v0", limit=1, out=tmp_path / "file")


# -- Ctrl-C --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("command", ["simulate", "evaluate", "compare"])
def test_ctrl_c_is_one_line_and_exit_130(tmp_path, capsys, monkeypatch, command):
    import training.simulate

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(training.simulate, "run_scenario", interrupted)
    monkeypatch.setattr(ev, "run_suite_entries", interrupted)
    assert main(COMMANDS[command] + ["--out", str(tmp_path / "o")]) == 130
    err = capsys.readouterr().err  # simulate's progress bar may come first
    assert err.endswith("\ninterrupted\n") and "Traceback" not in err


@pytest.mark.slow
def test_ctrl_c_on_evaluate_with_workers_prints_no_traceback(tmp_path):
    """A real SIGINT to the process group (as a terminal's Ctrl-C) while the worker processes run."""
    p = subprocess.Popen([sys.executable, "-m", "training.cli", "evaluate", "--policy", "expert", "--suite",
                          "encounters_v0", "--limit", "200", "--workers", "2", "--out", str(tmp_path / "o")],
                         stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)}, cwd=ROOT,
                         start_new_session=True)
    children = Path(f"/proc/{p.pid}/task/{p.pid}/children")
    deadline = time.time() + 60
    while time.time() < deadline and len(children.read_text().split()) < 2:
        time.sleep(0.2)
    time.sleep(1.0)  # the workers are running their chunks
    os.killpg(p.pid, signal.SIGINT)
    err = p.communicate(timeout=60)[1]
    assert p.returncode == 130 and "Traceback" not in err and err.strip() == "interrupted", err



@pytest.mark.slow
def test_a_background_montecarlo_with_workers_ignores_sigint(tmp_path):
    """A run started with SIGINT ignored (a shell's background job) keeps its workers too: a SIGINT to the
    process group changes nothing and the run finishes. Before, the workers died and the parent, which
    ignores SIGINT, failed with a BrokenProcessPool traceback."""
    p = subprocess.Popen([sys.executable, "-m", "training.cli", "montecarlo", "--policy", "expert", "--encounters",
                          "40", "--batch", "20", "--workers", "2", "--out", str(tmp_path / "mc")],
                         stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)}, cwd=ROOT,
                         start_new_session=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    children = Path(f"/proc/{p.pid}/task/{p.pid}/children")
    deadline = time.time() + 60
    while time.time() < deadline and len(children.read_text().split()) < 2:
        time.sleep(0.2)
    time.sleep(1.0)  # the workers are flying
    os.killpg(p.pid, signal.SIGINT)
    err = p.communicate(timeout=300)[1]
    assert p.returncode == 0 and "Traceback" not in err, err
    assert len((tmp_path / "mc" / "rows.jsonl").read_text().splitlines()) == 80

# -- damaged files -------------------------------------------------------------------------------------------
def test_a_random_bytes_expert_cache_is_recomputed(tmp_path, monkeypatch):
    runs = []
    monkeypatch.setattr(ev, "run_suite_entries", lambda *a: runs.append(a) or [{"index": 0, "success": True}])
    cache = tmp_path / "expert_reference.json"
    for damaged in (b"\xf5" + os.urandom(500), b'{"suite": "paper_v0", "rows', b"[1, 2]"):
        cache.write_bytes(damaged)
        rows = ev.expert_reference("paper_v0", limit=1, cache=cache)
        assert rows == [{"index": 0, "success": True}] and json.loads(cache.read_text())["rows"] == rows
    assert len(runs) == 3
    assert ev.expert_reference("paper_v0", limit=1, cache=cache) == rows and len(runs) == 3  # read from the cache


@pytest.mark.parametrize("damage", [lambda b: os.urandom(300), lambda b: b[: len(b) // 2]])
def test_a_damaged_suite_file_is_named(tmp_path, monkeypatch, damage):
    from uav_formation_env import suites

    (tmp_path / "paper_v0.json").write_bytes(damage((suites.SUITE_DIR / "paper_v0.json").read_bytes()))
    monkeypatch.setattr(suites, "SUITE_DIR", tmp_path)
    with pytest.raises(ValueError, match=f"suite file {tmp_path / 'paper_v0.json'} is missing or not a valid"):
        suites.load_suite("paper_v0")


def test_an_expert_cache_of_other_expert_code_is_recomputed(tmp_path, monkeypatch):
    """The reference rows are keyed by the expert's sources too: a cache written by another expert is stale."""
    runs = []
    monkeypatch.setattr(ev, "run_suite_entries", lambda *a: runs.append(a) or [{"index": 0, "success": len(runs) > 1}])
    cache = tmp_path / "expert_reference.json"
    first = ev.expert_reference("paper_v0", limit=1, cache=cache)
    assert ev.expert_reference("paper_v0", limit=1, cache=cache) == first and len(runs) == 1
    monkeypatch.setattr(ev, "_expert_code_hash", lambda: "another expert")
    assert ev.expert_reference("paper_v0", limit=1, cache=cache) == [{"index": 0, "success": True}] and len(runs) == 2
