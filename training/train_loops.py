"""The training loops of ``uav-formation train`` (:mod:`training.train`, the command, sets the run up):
BC and DAgger (the teachers and trainers of :mod:`training.imitation`) and PPO / BC-initialised PPO
(:mod:`training.ppo`), each writing its progress, checkpoints and model into a run folder
(:class:`training.run_folder.Run`) and resuming from the folder's committed checkpoint.

Torch, SB3 and the env are imported when a run starts, so this module is cheap to import.
"""

from __future__ import annotations

import os
import time

import numpy as np

from .run_folder import Run, fsync


def env_configs(env: dict, enc: dict):
    """(EnvConfig, EncounterConfig) of a run's env and encounter overrides (random_config's defaults)."""
    from uav_formation_env.batch_env import random_config
    from uav_formation_env.config import EncounterConfig

    try:
        encounter = EncounterConfig(**enc)
    except TypeError as exc:
        raise ValueError(f"bad encounter override: {exc}") from exc
    return random_config(**env), encounter



# ---------------------------------------------------------------------------------------------
# BC and DAgger

def _bc_model(env_config, params: dict, algo: str, obs: np.ndarray):
    """An SB3 PPO object whose ActorCriticPolicy BC trains (the one save format, see learned.py),
    with an observation normaliser fitted to the teacher's observations ``obs`` (M, D)."""
    from stable_baselines3 import PPO

    from .learned import META_ATTR, model_metadata, normalizer_kwargs, own_rate_entries
    from .vec_env import make_vec_env

    env = make_vec_env("random", n_envs=1, seed=params["seed"], config=env_config)
    drop = own_rate_entries(env.core.layout) if params["drop_own_rates"] else ()
    normalizer = normalizer_kwargs(obs, drop=drop) if params["normalize"] else {}
    kwargs = {"net_arch": list(params["net_arch"]), **normalizer}
    model = PPO("MlpPolicy", env, seed=params["seed"], device="cpu", policy_kwargs=kwargs)
    setattr(model, META_ATTR, model_metadata(algo, env_config))
    return model


def _trainer(model, p: dict):
    from .imitation import BCTrainer

    return BCTrainer(model.policy, p["learning_rate"], p["batch_size"], seed=p["seed"], loss=p["loss"])


def _logger(run: Run):
    from stable_baselines3.common.logger import configure

    return configure(str(run.path("tb")), ["tensorboard"])


def _save_checkpoint_imitation(run: Run, model, trainer, state: dict, new_data=None) -> None:
    """The new data part (``data/``, outside the snapshots: never rewritten), then one commit of
    checkpoint.zip and trainer.pt (optimizer, shuffling state) with ``state``."""
    import torch

    if new_data is not None:  # one file per collection; a part past the committed count is written again
        run.path("data").mkdir(exist_ok=True)
        part = run.path(f"data/part_{state['data_parts']:03d}.npz")
        with open(part.with_suffix(".tmp"), "wb") as f:
            np.savez(f, obs=new_data[0], labels=new_data[1])
        fsync(part.with_suffix(".tmp"))
        os.replace(part.with_suffix(".tmp"), part)
        fsync(run.path("data"))
        state["data_parts"] += 1
    run.commit(state, {"checkpoint.zip": model.save, "trainer.pt": lambda f: torch.save(trainer.state_dict(), f)})


def _restore_imitation(run: Run, p: dict, state: dict):
    """(model, trainer, dataset) of the committed checkpoint ``state``."""
    import torch

    from .learned import load_model

    folder = run.snapshot(state)
    model = load_model(folder / "checkpoint.zip")
    trainer = _trainer(model, p)
    trainer.load_state_dict(torch.load(folder / "trainer.pt", weights_only=False))
    parts = [np.load(run.path(f"data/part_{k:03d}.npz")) for k in range(state["data_parts"])]
    dataset = (np.concatenate([d["obs"] for d in parts]), np.concatenate([d["labels"] for d in parts]))
    return model, trainer, dataset


def _evaluate(model, params, env_config, encounter) -> float | None:
    from .imitation import success_rate
    from .learned import LearnedPolicy

    if params["eval_episodes"] == 0:
        return None
    # fixed evaluation encounters, disjoint from the training seeds (seed + b, seed + 100_003 i + b)
    policy = LearnedPolicy(model.policy, action_mode=env_config.action_mode, residual_gate=env_config.residual_gate)
    return success_rate(policy, params["eval_episodes"], seed=10_000_019 + params["seed"],
                        config=env_config, encounter=encounter)


def train_bc(run: Run, config: dict, state: dict | None) -> None:
    """Behaviour cloning: collect ``timesteps`` teacher samples, then ``epochs`` epochs."""
    from tqdm import tqdm

    from .imitation import as_tensors, collect, make_teacher

    p = config["params"]
    env_config, encounter = env_configs(config["env_overrides"], config["encounter_overrides"])
    logger = _logger(run)
    if state is not None:
        model, trainer, dataset = _restore_imitation(run, p, state)
    else:
        teacher = make_teacher(p["teacher"])
        with tqdm(total=p["timesteps"], unit="sample", desc=f"bc: {p['teacher']} data") as bar:
            t0 = time.perf_counter()
            ro = collect(teacher, p["timesteps"], n_envs=p["n_envs"], seed=p["seed"], config=env_config,
                         encounter=encounter, record_every=p["record_every"], label_clip=p["label_clip"],
                         progress=lambda k: bar.update(min(k, bar.total - bar.n)))
        dataset = (ro.obs, ro.labels)
        model = _bc_model(env_config, p, "bc", ro.obs)
        trainer = _trainer(model, p)
        state = {"epoch": 0, "wall_time_s": time.perf_counter() - t0, "data_parts": 0, "samples": len(ro.obs),
                 "teacher_success_rate": ro.success_rate, "teacher_episodes": len(ro.episodes), "finished": False}
        _save_checkpoint_imitation(run, model, trainer, state, new_data=dataset)
    obs, labels = as_tensors(*dataset)
    t0, wall0 = time.perf_counter(), state["wall_time_s"]
    with tqdm(total=p["epochs"], initial=state["epoch"], unit="epoch", desc="bc: train") as bar:
        for epoch in range(state["epoch"], p["epochs"]):
            loss = trainer.epoch(obs, labels)
            last = epoch + 1 == p["epochs"]
            sr = _evaluate(model, p, env_config, encounter) if last else None
            wall = wall0 + time.perf_counter() - t0
            run.write_row({"iteration": epoch + 1, "epoch": epoch + 1, "timesteps": len(obs), "wall_time_s": wall,
                           "loss": loss, "success_rate": sr})
            logger.record("bc/loss", loss)
            if sr is not None:
                logger.record("eval/success_rate", sr)
            logger.dump(epoch + 1)
            state.update(epoch=epoch + 1, wall_time_s=wall, success_rate=sr)
            _save_checkpoint_imitation(run, model, trainer, state)
            bar.set_postfix(loss=f"{loss:.4g}")
            bar.update(1)
    _finish(run, model, state)


def train_dagger(run: Run, config: dict, state: dict | None) -> None:
    """DAgger: iteration 0 = BC on teacher data; then mixture rollouts, relabel, aggregate, retrain."""
    from tqdm import tqdm

    from . import imitation

    p = config["params"]
    env_config, encounter = env_configs(config["env_overrides"], config["encounter_overrides"])
    held = {}

    def make_trainer(obs):
        held["model"] = _bc_model(env_config, p, "dagger", obs)
        return _trainer(held["model"], p)

    dagger = imitation.DAgger(imitation.make_teacher(p["teacher"]), make_trainer, samples=p["samples_per_iter"],
                              epochs=p["epochs"], n_envs=p["n_envs"], seed=p["seed"], beta0=p["beta0"],
                              decay=p["beta_decay"], record_every=p["record_every"], label_clip=p["label_clip"],
                              config=env_config,
                              encounter=encounter)
    logger = _logger(run)
    if state is not None:
        held["model"], dagger.trainer, dagger.dataset = _restore_imitation(run, p, state)
    else:
        state = {"iteration": 0, "wall_time_s": 0.0, "data_parts": 0, "samples": 0, "finished": False}
    per_iter = p["samples_per_iter"]
    t0, wall0 = time.perf_counter(), state["wall_time_s"]
    with tqdm(total=per_iter * p["dagger_iters"], initial=per_iter * state["iteration"], unit="sample",
              desc="dagger") as bar:
        for it in range(state["iteration"], p["dagger_iters"]):
            bar.set_description(f"dagger iteration {it}")
            info = dagger.iteration(it, progress=lambda k: bar.update(min(k, bar.total - bar.n)))
            model = held["model"]
            sr = _evaluate(model, p, env_config, encounter)
            wall = wall0 + time.perf_counter() - t0
            row = {**info, "timesteps": info["samples"], "wall_time_s": wall, "success_rate": sr}
            run.write_row(row)
            for key in ("loss", "new_data_loss", "beta", "rollout_success_rate"):
                if row[key] is not None:
                    logger.record(f"dagger/{key}", row[key])
            if sr is not None:
                logger.record("eval/success_rate", sr)
            logger.dump(it)
            state.update(iteration=it + 1, wall_time_s=wall, samples=info["samples"], success_rate=sr)
            new = info["new_samples"]
            _save_checkpoint_imitation(run, model, dagger.trainer, state,
                                       new_data=(dagger.dataset[0][-new:], dagger.dataset[1][-new:]))
            bar.set_postfix(loss=f"{info['loss']:.4g}", success="-" if sr is None else f"{sr:.2f}")
    _finish(run, held["model"], state)


def _finish(run: Run, model, state: dict) -> None:
    run.save_model(model, "model.zip")
    state["finished"] = True
    run.write_json("state.json", state)
    print(f"wrote {run.path('model.zip')} (progress.csv, config.json, tb/ beside it)")


# ---------------------------------------------------------------------------------------------
# PPO and BC-initialised PPO

def train_ppo(run: Run, config: dict, state: dict | None) -> None:
    """PPO (or bc-ppo) to ``timesteps`` row-decisions, checkpointing every ``checkpoint_every`` rollouts."""
    from stable_baselines3.common.logger import configure
    from tqdm import tqdm

    from .learned import META_ATTR, load_model, model_metadata
    from .ppo import RolloutLog, freeze_actor, init_from, make_ppo, zero_actor_mean
    from .vec_env import make_vec_env

    p = config["params"]
    algo = config["algo"]
    env_config, encounter = env_configs(config["env_overrides"], config["encounter_overrides"])
    resuming = state is not None
    if not resuming:
        state = {"timesteps": 0, "rollouts": 0, "wall_time_s": 0.0, "sessions": 0, "finished": False}
    # a resumed session flies new encounters: its envs (seed + b) and sampling are seeded per session
    seed = p["seed"] + 1_000_003 * (len(config["sessions"]) - 1)
    env = make_vec_env("random", n_envs=p["n_envs"], seed=seed, config=env_config, encounter=encounter)
    if resuming:
        model = load_model(run.snapshot(state) / "checkpoint.zip", env=env)
        model.set_random_seed(seed)
        model.set_logger(configure(str(run.path("tb")), ["tensorboard"]))
    elif algo == "bc-ppo":
        source = load_model(p["init"])  # its observations were checked by _setup
        meta = getattr(source, META_ATTR)
        # the clone's network: its net_arch and observation normaliser
        kwargs = {k: v for k, v in source.policy_kwargs.items() if k != "log_std_init"}
        config["init_policy"] = {"algo": meta["algo"], "net_arch": kwargs.get("net_arch"),
                                 "normalizer": "features_extractor_class" in kwargs}
        run.write_json("config.json", config)
        model = make_ppo(env, p, p["seed"], tb_folder=run.path("tb"), policy_kwargs=kwargs)
        setattr(model, META_ATTR, model_metadata(algo, env_config))
        init_from(model, source, p["log_std_init"])
    else:
        model = make_ppo(env, p, p["seed"], tb_folder=run.path("tb"))
        setattr(model, META_ATTR, model_metadata(algo, env_config))
        if env_config.action_mode == "residual":
            zero_actor_mean(model)
    rows_per_rollout = env.num_envs * p["n_steps"]
    warmup = p.get("vf_warmup_rollouts", 0) * rows_per_rollout
    total = p["timesteps"]

    evaluating = bool(p["eval_every"] and p["eval_episodes"])
    new_best = []

    def checkpoint(m, rollouts, wall):
        state.update(timesteps=int(m.num_timesteps), rollouts=rollouts, wall_time_s=wall)
        best = bool(new_best)  # the best found in this rollout, committed with its checkpoint
        run.commit(state, {"checkpoint.zip": m.save, **({"best_model.zip": m.save} if best else {})},
                   keep=() if best else ("best_model.zip",))
        if p["keep_weights"]:
            run.keep_weights(state)
        if best:
            run.publish(state, "best_model.zip")
            new_best.clear()

    def score(m, rollouts):
        """Held-out success of ``m``; a new best (ties keep the earlier) is saved at the next checkpoint."""
        value = _evaluate(m, p, env_config, encounter)
        if value > state.get("best_eval", -1.0):
            state.update(best_eval=value, best_rollout=rollouts, best_timesteps=int(m.num_timesteps))
            new_best.append(True)
        return value

    def validate(m, rollouts):
        """Every eval_every PPO rollouts (always a checkpoint rollout: PPOParams' eval_every rule)."""
        return score(m, rollouts) if evaluating and rollouts % p["eval_every"] == 0 else None

    state["finished"] = False
    with tqdm(total=total, initial=min(model.num_timesteps, total), unit="step", desc=f"{algo}") as bar:
        wall = state["wall_time_s"]
        for phase, until in (("warmup", min(warmup, total)), ("ppo", total)):
            if model.num_timesteps >= until:
                continue
            freeze_actor(model, phase == "warmup")
            log = RolloutLog(env.row_uav == 0, run.write_row, checkpoint, p["checkpoint_every"], wall_offset=wall,
                             phase=phase, progress=bar, rollouts_done=state["rollouts"],
                             validate=validate if phase == "ppo" else None)
            model.learn(until - model.num_timesteps, callback=log, reset_num_timesteps=False, tb_log_name=algo)
            wall = log.wall_time()
            checkpoint(model, log.rollouts, wall)
    freeze_actor(model, False)
    if evaluating and state["rollouts"] % p["eval_every"] and "best_eval" in state:  # the last weights compete too
        state["final_eval"] = score(model, state["rollouts"])
        checkpoint(model, state["rollouts"], wall)
    if p["keep_best"] and "best_eval" in state and (run.snapshot(state) / "best_model.zip").exists():
        run.save_model(model, "final_model.zip")
        print(f"model.zip: the best held-out success, {state['best_eval']:.3f} after {state['best_timesteps']:,} "
              f"steps (the last weights: final_model.zip)")
        run.publish(state, "best_model.zip")  # again: a session may have died between its commit and its copy
        model = load_model(run.snapshot(state) / "best_model.zip")
    _finish(run, model, state)


#: The loop of each ``--algo``.
RUNNERS = {"bc": train_bc, "dagger": train_dagger, "ppo": train_ppo, "bc-ppo": train_ppo}
