"""Training: BC, DAgger, PPO, bc-ppo through ``uav-formation train``; learned policies; resume."""

import csv
import json
import math

import numpy as np
import pytest
import torch

pytest.importorskip("stable_baselines3")

from baselines.policy import ExpertPolicy  # noqa: E402
from training import imitation  # noqa: E402
from training.cli import main  # noqa: E402
from training.imitation import BCTrainer, as_tensors, beta_schedule, collect  # noqa: E402
from training.learned import LearnedPolicy, load_model, load_policy  # noqa: E402
from uav_formation_env.batch_env import BatchedEnv, random_config  # noqa: E402

TINY_PPO = ["--n-envs", "2", "--set", "n_steps=32", "--set", "batch_size=96", "--set", "n_epochs=2"]
ROLLOUT = (1 + 2) * 32  # rows (formations of 1 and 2 UAVs) x n_steps


def rows(folder):
    with open(folder / "progress.csv", newline="") as f:
        return list(csv.DictReader(f))


def params(folder, which="model.zip"):
    return {k: v.clone() for k, v in load_model(folder / which).policy.state_dict().items()}


def same(a, b):
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def train(*argv):
    assert main(["train", *map(str, argv)]) == 0


@pytest.fixture(scope="module")
def bc_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "bc"
    train("bc", "--out", out, "--timesteps", 2000, "--n-envs", 4, "--seed", 3, "--set", "net_arch=[32,32]",
          "--set", "epochs=3", "--set", "eval_episodes=2")
    return out


# -- behaviour cloning -----------------------------------------------------------------------------
def test_bc_run_writes_its_folder(bc_run):
    cfg = json.loads((bc_run / "config.json").read_text())
    assert cfg["algo"] == "bc" and cfg["params"]["epochs"] == 3 and cfg["params"]["seed"] == 3
    assert cfg["params"]["net_arch"] == [32, 32] and cfg["params"]["learning_rate"] == 1e-3
    assert cfg["sessions"][0]["command"].startswith("uav-formation train bc --out")
    assert "--set epochs=3" in cfg["sessions"][0]["command"]
    assert cfg["env_config"]["decision_interval"] == 10
    state = json.loads((bc_run / "state.json").read_text())
    snap = state["checkpoint"]  # the one committed snapshot; older ones are removed
    assert [p.name for p in (bc_run / "checkpoints").iterdir()] == [snap.split("/")[-1]]
    for name in ("model.zip", f"{snap}/checkpoint.zip", f"{snap}/trainer.pt", "data/part_000.npz"):
        assert (bc_run / name).is_file(), name
    assert sorted(state["sha256"]) == ["checkpoint.zip", "trainer.pt"]
    assert (bc_run / "model.zip").stat().st_size < 1_000_000
    assert list((bc_run / "tb").glob("events.out.tfevents.*"))
    r = rows(bc_run)
    assert [int(x["epoch"]) for x in r] == [1, 2, 3]
    assert all(int(x["timesteps"]) >= 2000 and float(x["wall_time_s"]) > 0 for x in r)
    assert r[0]["success_rate"] == "" and 0.0 <= float(r[-1]["success_rate"]) <= 1.0  # evaluated at the end
    assert state["finished"] and state["epoch"] == 3
    assert same(params(bc_run), params(bc_run, f"{snap}/checkpoint.zip"))


@pytest.mark.parametrize("loss, factor", [("mse", 0.3), ("l1", 0.9)])
def test_bc_loss_decreases_on_expert_data(loss, factor):
    from stable_baselines3 import PPO

    from training.learned import normalizer_kwargs
    from training.vec_env import make_vec_env

    ro = collect(ExpertPolicy(), 4000, n_envs=4, seed=11)
    assert ro.obs.shape == (len(ro.labels), 84) and np.abs(ro.labels).max() <= 1.0
    model = PPO("MlpPolicy", make_vec_env("random", 1, seed=0), seed=0, device="cpu",
                policy_kwargs=normalizer_kwargs(ro.obs))
    trainer = BCTrainer(model.policy, learning_rate=1e-3, batch_size=256, seed=0, loss=loss)
    obs, lab = as_tensors(ro.obs, ro.labels)
    before = trainer.loss(obs, lab)
    losses = [trainer.epoch(obs, lab) for _ in range(12)]  # the expert's labels are mostly ~0: L1 needs ~10 epochs
    after = trainer.loss(obs, lab)
    assert losses[-1] < losses[0] and after < factor * before, (before, losses, after)
    zero = np.mean(ro.labels ** 2) if loss == "mse" else np.mean(np.abs(ro.labels))
    assert after < zero  # better than always flying straight


def test_same_seed_same_model_other_seed_other_model(tmp_path, bc_run):
    args = ["--timesteps", 2000, "--n-envs", 4, "--set", "epochs=3", "--set", "eval_episodes=0",
            "--set", "net_arch=[32,32]"]
    train("bc", "--out", tmp_path / "a", "--seed", 3, *args)
    train("bc", "--out", tmp_path / "b", "--seed", 4, *args)
    assert same(params(tmp_path / "a"), params(bc_run))
    assert not same(params(tmp_path / "b"), params(bc_run))


def test_bc_resume_equals_an_uninterrupted_run(tmp_path, bc_run):
    out = tmp_path / "r"
    base = ["--out", out, "--timesteps", 2000, "--n-envs", 4, "--seed", 3, "--set", "eval_episodes=2",
            "--set", "net_arch=[32,32]"]
    train("bc", *base, "--set", "epochs=1")
    assert not same(params(out), params(bc_run))
    train("bc", *base, "--set", "epochs=3", "--resume")
    assert same(params(out), params(bc_run))  # weights, optimizer and shuffling state all restored
    assert [x["epoch"] for x in rows(out)] == ["1", "2", "3"]
    assert len(json.loads((out / "config.json").read_text())["sessions"]) == 2


# -- DAgger ------------------------------------------------------------------------------------------
def test_beta_schedule():
    assert [beta_schedule(i, 1.0, 0.5) for i in range(4)] == [1.0, 0.5, 0.25, 0.125]
    assert beta_schedule(0, 0.3, 0.1) == 1.0 and math.isclose(beta_schedule(2, 0.8, 0.5), 0.2)
    with pytest.raises(ValueError, match="beta0"):
        beta_schedule(1, 1.5, 0.5)


def test_dagger_labels_are_the_teachers_actions_on_the_visited_states(bc_run):
    """Replay the recorded trajectory with a fresh teacher: every stored label is its action there."""
    learner = load_policy(bc_run)
    b = 3
    ro = collect(ExpertPolicy(), 3000, n_envs=b, seed=39, learner=learner, beta=0.5, trace=True)
    used = np.array(ro.learner_used)
    assert used.any() and (~used).any()        # both policies flew
    assert ro.episodes                          # an episode ended: the reset path is replayed too
    env = BatchedEnv("random", b, labels=False)
    obs = env.reset(seeds=[39 + i for i in range(b)])
    teacher = ExpertPolicy()
    teacher.reset(env, np.arange(b))
    at, differs = 0, False
    for t, executed in enumerate(ro.executed):
        label = teacher.act(env, obs)
        mine = learner.act(env, obs)
        active = env.active
        k = int(active.sum())
        np.testing.assert_array_equal(ro.obs[at:at + k], obs[active])
        np.testing.assert_array_equal(ro.labels[at:at + k], label[active].astype(np.float32))
        expect = np.where(used[t][:, None, None], mine, label)
        np.testing.assert_array_equal(executed[active], expect[active])
        differs |= bool(np.any(executed[active] != label[active]))
        at += k
        _, _, _, _, info = env.step(executed, observe=False)
        ended = [i for i, m in enumerate(info["episode_metrics"]) if m is not None]
        if ended:
            env.reset(rows=ended, observe=False)
            teacher.reset(env, np.asarray(ended))
        obs = env.observe()
    assert at == len(ro.obs) and differs  # labels are not simply the executed actions


def test_record_every_keeps_the_staggered_decisions_of_the_same_rollout():
    full = collect(ExpertPolicy(), 600, n_envs=3, seed=2, trace=True)
    sub = collect(ExpertPolicy(), 200, n_envs=3, seed=2, record_every=3)
    env = BatchedEnv("random", 3, labels=False)  # which rows were active at each decision of the full run
    env.reset(seeds=[2, 3, 4])
    keep = []
    for t, executed in enumerate(full.executed):
        active = env.active
        keep.append(((t + np.arange(3)) % 3 == 0)[:, None].repeat(env.n_max, 1)[active])
        _, _, _, _, info = env.step(executed, observe=False)
        ended = [i for i, m in enumerate(info["episode_metrics"]) if m is not None]
        if ended:
            env.reset(rows=ended, observe=False)
    keep = np.concatenate(keep)
    assert len(sub.obs) >= 200 and keep.sum() >= len(sub.obs)
    np.testing.assert_array_equal(sub.obs, full.obs[keep][:len(sub.obs)])
    np.testing.assert_array_equal(sub.labels, full.labels[keep][:len(sub.obs)])


def test_label_clip_keeps_how_far_the_teacher_is_from_its_target():
    clipped = collect(ExpertPolicy(), 3000, n_envs=3, seed=2, trace=True)
    wide = collect(ExpertPolicy(), 3000, n_envs=3, seed=2, label_clip=4.0, trace=True)
    for a, b in zip(clipped.executed, wide.executed):  # the same flight: the env executes the clipped command
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(clipped.obs, wide.obs)
    np.testing.assert_array_equal(clipped.labels, np.clip(wide.labels, -1.0, 1.0))
    assert np.abs(wide.labels).max() == 4.0 and np.abs(clipped.labels).max() == 1.0
    assert ((np.abs(wide.labels) > 1.0) & (np.abs(wide.labels) < 4.0)).any()  # turns near their target
    with pytest.raises(ValueError, match="label_clip"):
        collect(ExpertPolicy(), 10, label_clip=0.5)


def test_collect_rejects_bad_input():
    with pytest.raises(ValueError, match="beta"):
        collect(ExpertPolicy(), 10, beta=1.5)
    with pytest.raises(ValueError, match="learner"):
        collect(ExpertPolicy(), 10, beta=0.5)
    with pytest.raises(ValueError, match="n_samples"):
        collect(ExpertPolicy(), 0)
    with pytest.raises(ValueError, match="record_every"):
        collect(ExpertPolicy(), 10, record_every=0)
    with pytest.raises(ValueError, match="unknown teacher 'nobody'"):
        imitation.make_teacher("nobody")


DAGGER = ["--timesteps", 3000, "--n-envs", 3, "--seed", 1, "--dagger-iters", 3, "--set", "epochs=2",
          "--set", "eval_episodes=2"]


def test_dagger_run_and_interrupted_resume(tmp_path, monkeypatch):
    train("dagger", "--out", tmp_path / "full", *DAGGER)
    r = rows(tmp_path / "full")
    assert [x["iteration"] for x in r] == ["0", "1", "2"]
    assert [float(x["beta"]) for x in r] == [1.0, 0.5, 0.25]
    assert r[0]["new_data_loss"] == "" and float(r[1]["new_data_loss"]) > 0
    assert [int(x["timesteps"]) for x in r] == sorted(int(x["timesteps"]) for x in r)
    assert int(r[-1]["timesteps"]) >= 3000 and all(x["success_rate"] != "" for x in r)
    assert load_policy(tmp_path / "full").name == "full"

    real = imitation.DAgger.iteration

    def crash_at_2(self, i, *a, **k):
        if i == 2:
            raise KeyboardInterrupt
        return real(self, i, *a, **k)

    monkeypatch.setattr(imitation.DAgger, "iteration", crash_at_2)
    assert main(["train", "dagger", "--out", str(tmp_path / "cut"), *map(str, DAGGER)]) == 130
    assert not (tmp_path / "cut" / "model.zip").exists()
    assert json.loads((tmp_path / "cut" / "state.json").read_text())["iteration"] == 2
    monkeypatch.setattr(imitation.DAgger, "iteration", real)
    train("dagger", "--out", tmp_path / "cut", *DAGGER, "--resume")
    assert same(params(tmp_path / "cut"), params(tmp_path / "full"))
    assert [x["iteration"] for x in rows(tmp_path / "cut")] == ["0", "1", "2"]


# -- PPO and bc-ppo ----------------------------------------------------------------------------------
def test_ppo_run_and_resume_to_a_larger_budget(tmp_path):
    out = tmp_path / "ppo"
    train("ppo", "--out", out, "--timesteps", 2 * ROLLOUT, *TINY_PPO, "--set", "checkpoint_every=1")
    r = rows(out)
    assert [int(x["timesteps"]) for x in r] == [ROLLOUT, 2 * ROLLOUT]
    assert all(x["phase"] == "ppo" and x["loss"] != "" and x["approx_kl"] != "" for x in r)
    assert load_model(out / "model.zip").num_timesteps == 2 * ROLLOUT
    assert list((out / "tb").glob("events.out.tfevents.*"))
    train("ppo", "--out", out, "--timesteps", 3 * ROLLOUT, *TINY_PPO, "--set", "checkpoint_every=1", "--resume")
    assert [int(x["timesteps"]) for x in rows(out)] == [ROLLOUT, 2 * ROLLOUT, 3 * ROLLOUT]
    assert [x["iteration"] for x in rows(out)] == ["1", "2", "3"]
    assert load_model(out / "model.zip").num_timesteps == 3 * ROLLOUT  # continued, not restarted
    assert json.loads((out / "state.json").read_text())["timesteps"] == 3 * ROLLOUT


def test_ppo_keeps_the_policy_of_the_best_held_out_success(tmp_path):
    out = tmp_path / "best"
    train("ppo", "--out", out, "--timesteps", 3 * ROLLOUT, *TINY_PPO, "--set", "checkpoint_every=1",
          "--set", "eval_every=1", "--set", "eval_episodes=2")
    scores = [float(x["eval_success_rate"]) for x in rows(out)]
    assert len(scores) == 3 and all(s in (0.0, 0.5, 1.0) for s in scores)
    state = json.loads((out / "state.json").read_text())
    first_best = scores.index(max(scores)) + 1                    # ties keep the earlier policy
    assert (state["best_rollout"], state["best_eval"]) == (first_best, max(scores))
    assert state["best_timesteps"] == first_best * ROLLOUT
    assert same(params(out), params(out, "best_model.zip"))
    assert load_model(out / "final_model.zip").num_timesteps == 3 * ROLLOUT
    assert same(params(out), params(out, "final_model.zip")) == (first_best == 3)


def test_ppo_last_weights_compete_and_eval_every_follows_the_checkpoints(tmp_path):
    out = tmp_path / "last"
    train("ppo", "--out", out, "--timesteps", 3 * ROLLOUT, *TINY_PPO, "--set", "checkpoint_every=1",
          "--set", "eval_every=2", "--set", "eval_episodes=2")
    assert [x["eval_success_rate"] != "" for x in rows(out)] == [False, True, False]
    state = json.loads((out / "state.json").read_text())
    assert "final_eval" in state and state["best_rollout"] in (2, 3)
    assert same(params(out), params(out, "best_model.zip"))
    assert main(["train", "ppo", "--out", str(tmp_path / "bad"), "--set", "eval_every=6"]) == 2  # checkpoint_every 4


def test_resume_of_a_run_saved_before_the_newer_parameters(tmp_path):
    out = tmp_path / "old"
    train("ppo", "--out", out, "--timesteps", ROLLOUT, *TINY_PPO, "--set", "checkpoint_every=1")
    cfg = json.loads((out / "config.json").read_text())
    for key in ("eval_every", "eval_episodes", "keep_best"):
        del cfg["params"][key]
    (out / "config.json").write_text(json.dumps(cfg))
    train("ppo", "--out", out, "--timesteps", 2 * ROLLOUT, "--resume")
    assert json.loads((out / "config.json").read_text())["params"]["eval_every"] == 0  # as that run had it
    assert load_model(out / "model.zip").num_timesteps == 2 * ROLLOUT and not (out / "best_model.zip").exists()


def test_bc_ppo_warms_up_the_critic_with_the_cloned_actor_frozen(tmp_path, bc_run):
    out = tmp_path / "warm"
    train("bc-ppo", "--out", out, "--init", bc_run / "model.zip", "--timesteps", 2 * ROLLOUT, *TINY_PPO,
          "--set", "vf_warmup_rollouts=2", "--set", "log_std_init=-1.5")
    bc, warm = params(bc_run), params(out)
    actor = [k for k in bc if k.startswith(("mlp_extractor.policy_net", "action_net"))]
    critic = [k for k in bc if k.startswith(("mlp_extractor.value_net", "value_net"))]
    assert actor and critic
    assert all(torch.equal(bc[k], warm[k]) for k in actor)          # the clone is untouched
    assert not all(torch.equal(bc[k], warm[k]) for k in critic)     # the critic learnt
    assert torch.allclose(warm["log_std"], torch.full((2,), -1.5))
    assert torch.equal(warm["features_extractor.std"], bc["features_extractor.std"])  # the clone's normaliser
    assert not torch.all(bc["features_extractor.std"] == 1.0)
    assert [x["phase"] for x in rows(out)] == ["warmup", "warmup"]
    cfg = json.loads((out / "config.json").read_text())
    assert "net_arch" not in cfg["params"] and cfg["init_policy"] == {"algo": "bc", "net_arch": [32, 32],
                                                                       "normalizer": True}
    assert warm["mlp_extractor.policy_net.0.weight"].shape == (32, 84)
    train("bc-ppo", "--out", out, "--timesteps", 3 * ROLLOUT, "--resume")
    assert [x["phase"] for x in rows(out)] == ["warmup", "warmup", "ppo"]
    assert not all(torch.equal(bc[k], params(out)[k]) for k in actor)  # PPO now updates the actor
    assert load_model(out).uav_formation["algo"] == "bc-ppo"


def test_train_cli_errors(tmp_path, bc_run, capsys):
    assert main(["train", "bc-ppo", "--out", str(tmp_path / "x")]) == 2
    assert "--init" in capsys.readouterr().err
    assert main(["train", "bc", "--out", str(bc_run)]) == 2
    assert "already holds a run" in capsys.readouterr().err
    assert main(["train", "bc", "--out", str(bc_run), "--resume", "--set", "learning_rate=0.1"]) == 2
    assert "learning_rate" in capsys.readouterr().err
    assert main(["train", "bc", "--out", str(tmp_path / "y"), "--set", "epochs=0"]) == 2
    assert "epochs must be an integer >= 1" in capsys.readouterr().err
    assert main(["train", "bc", "--out", str(tmp_path / "z"), "--set", "no_such_field=1"]) == 2
    assert "no_such_field" in capsys.readouterr().err
    assert main(["train", "ppo", "--out", str(tmp_path / "w"), "--teacher", "expert"]) == 2
    assert "--teacher does not apply to train ppo" in capsys.readouterr().err
    assert main(["train", "bc-ppo", "--out", str(tmp_path / "v"), "--init", str(tmp_path / "none.zip")]) == 2
    assert "none.zip" in capsys.readouterr().err and not (tmp_path / "v").exists()
    assert main(["train", "bc", "--out", str(tmp_path / "t"), "--teacher", "nobody"]) == 2
    assert "unknown teacher 'nobody'" in capsys.readouterr().err and not (tmp_path / "t").exists()
    assert main(["train", "dagger", "--out", str(tmp_path / "u"), "--resume"]) == 2
    assert "no run to resume" in capsys.readouterr().err


# -- learned policies --------------------------------------------------------------------------------
def test_load_policy_errors(tmp_path, bc_run):
    with pytest.raises(FileNotFoundError, match="missing.zip"):
        load_policy(tmp_path / "missing.zip")
    junk = tmp_path / "junk.zip"
    junk.write_bytes(b"not a zip at all")
    with pytest.raises(ValueError, match="junk.zip: not a model saved by uav-formation train"):
        load_policy(junk)
    from stable_baselines3 import PPO

    from training.vec_env import make_vec_env

    plain = PPO("MlpPolicy", make_vec_env("random", 1, seed=0), device="cpu")
    plain.save(tmp_path / "plain.zip")  # no metadata: the default observation config (test_vec_env.py)
    assert load_policy(tmp_path / "plain.zip").obs_size == 84
    with pytest.raises(ValueError, match="plain.zip: not a model saved by uav-formation train"):
        load_model(tmp_path / "plain.zip")  # training resumes and initialises only from its own models
    pol = load_policy(bc_run / "model.zip")
    cone = BatchedEnv("random", 2, random_config(cone_features=True), labels=False)
    cone.reset(seeds=[0, 1])
    with pytest.raises(ValueError, match=r"expects observations of size 84, this env gives 104 \(ObsLayout"):
        pol.reset(cone, np.arange(2))
    swapped = BatchedEnv("random", 2, random_config(k_obstacles=5, n_others=4), labels=False)  # also 84 entries
    swapped.reset(seeds=[0, 1])
    with pytest.raises(ValueError, match="was trained on ObsConfig"):
        pol.reset(swapped, np.arange(2))
    ok = BatchedEnv("random", 2, pol.env_config(random_config(cone_features=True)), labels=False)
    ok.reset(seeds=[0, 1])
    pol.reset(ok, np.arange(2))  # the model's own observation config fits


def test_learned_policy_acts_like_the_sb3_mean_clipped(bc_run):
    model = load_model(bc_run)
    with torch.no_grad():
        model.policy.action_net.weight.mul_(1000.0)  # push some means outside [-1, 1]
    pol = LearnedPolicy(model.policy, name="x")
    env = BatchedEnv("random", 5, labels=False)
    obs = env.reset(seeds=list(range(5)))
    pol.reset(env, np.arange(5))
    a = pol.act(env, obs)
    assert a.shape == (5, env.n_max, 2) and np.all(np.abs(a) <= 1.0)
    assert np.any(np.abs(a[env.active]) == 1.0) and np.any(np.abs(a[env.active]) < 1.0)
    flat, _ = model.predict(obs.reshape(-1, obs.shape[-1]), deterministic=True)  # SB3: mean, clipped
    on = env.active.reshape(-1)   # only the UAVs in their episode go through the network, the others get 0
    assert on.any() and not on.all()
    np.testing.assert_allclose(a.reshape(-1, 2)[on], flat[on], atol=1e-6)
    assert (a.reshape(-1, 2)[~on] == 0).all()
    obs2, *_ = env.step(a)
    assert obs2.shape == obs.shape
    with pytest.raises(ValueError, match="obs must have shape"):
        pol.act(env, obs[..., :10])


def test_drop_own_rates_hides_the_own_rates_from_the_policy(tmp_path):
    out = tmp_path / "norate"
    train("bc", "--out", out, "--timesteps", 1000, "--n-envs", 4, "--set", "net_arch=[16,16]", "--set", "epochs=1",
          "--set", "eval_episodes=0", "--set", "drop_own_rates=true")
    pol = load_policy(out)
    env = BatchedEnv("random", 4, labels=False)
    obs = env.reset(seeds=[0, 1, 2, 3])
    pol.reset(env, np.arange(4))
    own = env.layout["own"]
    rates, gamma = obs.copy(), obs.copy()
    rates[..., own.start + 2:own.start + 4] = np.random.default_rng(0).uniform(-1, 1, rates.shape[:-1] + (2,))
    gamma[..., own.start] += 0.5
    np.testing.assert_array_equal(pol.act(env, rates), pol.act(env, obs))  # the rates are not seen
    assert not np.array_equal(pol.act(env, gamma), pol.act(env, obs))     # the flight-path angle is
    assert main(["train", "bc", "--out", str(tmp_path / "bad"), "--set", "normalize=false",
                 "--set", "drop_own_rates=true"]) == 2
