"""``uav-formation train {ppo,bc,dagger,bc-ppo}``: train a policy into a run folder, resumably.

A run folder ``--out runs/NAME`` holds:

* ``config.json``: the algorithm, every parameter (defaults resolved), the env and encounter
  overrides, the full EnvConfig, the command line of every session, library versions;
* ``model.zip``: the final model (SB3 ``PPO.save`` format for every algorithm, see
  :mod:`training.learned`; load it with ``training.learned.load_policy``). For ``ppo`` /
  ``bc-ppo`` with ``keep_best`` (the default) it is the policy of the best held-out success
  (``eval_every`` / ``eval_episodes``, column ``eval_success_rate``; also ``best_model.zip``),
  the last weights are ``final_model.zip``;
* ``state.json`` + ``checkpoints/NNNNNN/``: where the run stands and the latest checkpoint (every
  BC epoch, every DAgger iteration, every ``checkpoint_every`` PPO rollouts), so ``--resume``
  continues an interrupted run. The snapshot folder holds ``checkpoint.zip``, ``trainer.pt`` (the
  BC optimizer and shuffling state) and ``best_model.zip``; ``state.json`` names it with the
  files' SHA-256 and is replaced last, the one commit point (:class:`Run`). ``data/part_NNN.npz``:
  the imitation data of each collection, aggregated on resume (large, not needed to use the model);
* ``progress.csv``: one row per BC epoch / DAgger iteration / PPO rollout (columns
  :data:`COLUMNS`: ``iteration``, ``timesteps``, ``wall_time_s``, ``loss``, ``ep_rew_mean``,
  ``success_rate``, ...); ``tb/``: TensorBoard logs; ``train.lock``: the lock a session holds.

One session at a time: a second ``train`` on a folder in use exits with an error. A resume keeps
the rows of its checkpoint (a torn last line or rows written after the checkpoint are dropped,
and said); it refuses a folder with a checkpoint but no ``state.json``, or whose checkpoint files
are not the ones committed. Every check runs before the folder is written; a new run that fails
before its first checkpoint removes what it wrote.

``--timesteps`` is the sample budget: recorded teacher samples (UAV-decisions; every
``record_every``-th decision is recorded) for ``bc``, recorded samples over all iterations for
``dagger`` (split equally), row-decisions for ``ppo`` / ``bc-ppo``. On
``--resume`` the saved parameters apply; only the budget (``--timesteps``, ``--dagger-iters``,
``--set epochs=``) may be raised, to extend a finished run.

Torch, SB3 and the env are imported when a run starts, so this module is cheap to import.
"""

from __future__ import annotations

import dataclasses
import os
import shlex
import sys
import time
from pathlib import Path

import numpy as np

from .params import ALGOS, defaults, params_for
from .run_folder import COLUMNS, SNAPSHOTS, Run, fsync  # noqa: F401 (COLUMNS: the progress.csv format, re-exported)

#: Parameters added after runs were saved, with the value those runs used (filled in on --resume).
_LEGACY = {"label_clip": 1.0, "drop_own_rates": False, "eval_every": 0, "eval_episodes": 0, "keep_best": False}
#: The integers state.json holds for each algorithm (a resume refuses a state without them).
_STATE_KEYS = {"bc": ("epoch", "data_parts"), "dagger": ("iteration", "data_parts"), "ppo": ("timesteps", "rollouts"),
               "bc-ppo": ("timesteps", "rollouts")}
#: Parameters a --resume may raise (the budget); every other one must match the saved run.
_EXTENDABLE = ("timesteps", "dagger_iters", "epochs")


#: Parameters the run derives from the others and saves beside them (not settable).
_DERIVED = ("samples_per_iter",)


def _check_params(algo: str, p: dict) -> None:
    """Raise ValueError naming the first parameter outside its range (:mod:`training.params`)."""
    params_for(algo, **{k: v for k, v in p.items() if k not in _DERIVED})


def _split_set(algo: str, pairs: list[str], params: dict):
    """``--set KEY=VALUE`` pairs into (training params, env overrides, encounter overrides)."""
    from uav_formation_env.config import EncounterConfig

    from .cli_args import parse_set

    enc_fields = {f.name for f in dataclasses.fields(EncounterConfig)}
    env, enc = {}, {}
    for key, v in parse_set(pairs):
        if key in params:
            params[key] = v
        elif key in enc_fields:
            enc[key] = tuple(v) if isinstance(v, list) else v
        else:
            env[key] = v
    return env, enc


def _command(args) -> str:
    """The command line of this session, rebuilt from the parsed arguments."""
    parts = ["uav-formation", "train", args.algo, "--out", args.out]
    for flag in ("timesteps", "seed", "n_envs", "teacher", "init", "dagger_iters"):
        v = getattr(args, flag)
        if v is not None:
            parts += ["--" + flag.replace("_", "-"), str(v)]
    if args.resume:
        parts.append("--resume")
    for pair in args.set or []:
        parts += ["--set", pair]
    return shlex.join(parts)


def _given(args) -> dict:
    """Parameters given by flags (None: not given)."""
    flags = {k: getattr(args, k) for k in ("timesteps", "seed", "n_envs", "teacher", "init", "dagger_iters")}
    return {k: v for k, v in flags.items() if v is not None}


def _setup(args, run: Run) -> tuple[dict, dict | None] | None:
    """Check the arguments against the run folder and build this session's config, writing nothing.

    Returns:
        (config, state): state is the committed checkpoint's (None: start from scratch). None: a
        resume with nothing to do (finished at its budget).

    Raises:
        ValueError: every check that can fail before training (parameters, the rollout size, the
            --init model and its observations, the saved run, its checkpoint's files).
    """
    out = run.out
    given = _given(args)
    for key in given:
        if key not in defaults(args.algo):
            raise ValueError(f"--{key.replace('_', '-')} does not apply to train {args.algo}")
    if args.resume:
        if not run.path("config.json").exists():
            raise ValueError(f"--resume: {out} holds no run to resume (no config.json)")
        config = run.read_json("config.json")
        if config["algo"] != args.algo:
            raise ValueError(f"--resume: {out} is a {config['algo']!r} run, not {args.algo!r}")
        params = {**{k: v for k, v in _LEGACY.items() if k in defaults(args.algo)}, **config["params"]}
        asked = dict(params)
        asked.update(given)
        env, enc = _split_set(args.algo, args.set or [], asked)
        saved = {**config["env_overrides"], **_tuples(config["encounter_overrides"])}
        for key, v in {**env, **enc}.items():
            if saved.get(key) != v:
                raise ValueError(f"--resume: --set {key}={v!r} differs from the run's "
                                 f"{saved.get(key, '(not set)')!r}")
        for key, v in asked.items():
            if v != params[key]:
                if key not in _EXTENDABLE:
                    raise ValueError(f"--resume: {key} = {v!r} differs from the run's {params[key]!r} "
                                     f"(only {', '.join(_EXTENDABLE)} may change on resume)")
                if v < params[key]:
                    raise ValueError(f"--resume: {key} can only grow ({params[key]} -> {v})")
        if args.algo == "dagger" and asked["dagger_iters"] != params["dagger_iters"]:
            asked["timesteps"] = params["samples_per_iter"] * asked["dagger_iters"]  # same samples per iteration
        _check_params(args.algo, asked)
        state = None
        if run.path("state.json").exists():
            state = run.read_json("state.json")
            need = _STATE_KEYS[args.algo]
            if not all(isinstance(state.get(k), int) for k in need) or not isinstance(state.get("sha256", {}), dict):
                raise ValueError(f"{run.path('state.json')} is damaged (it needs the integers {', '.join(need)} "
                                 f"and the checkpoint's sha256)")
            run.verify(state)
            if state.get("finished") and not _extends(args.algo, state, asked):
                return None
        elif run.has_checkpoint():  # starting over would silently discard it
            raise ValueError(f"--resume: {out} holds a checkpoint but no state.json, which says what the "
                             f"checkpoint holds; restore state.json, or delete {run.path(SNAPSHOTS)} (and "
                             f"checkpoint.zip) to train that run again from the start")
        if args.algo in ("ppo", "bc-ppo"):
            _check_ppo_setup(asked, *_env_configs(config["env_overrides"], config["encounter_overrides"]),
                             init=state is None)
        config["params"] = asked
        config["sessions"].append({"command": _command(args), "argv": sys.argv, "started": time.time()})
        return config, state
    if run.holds_run():
        raise ValueError(f"--out {out} already holds a run; pass --resume to continue it or choose another --out")
    params = defaults(args.algo)
    params.update(given)
    env, enc = _split_set(args.algo, args.set or [], params)
    _check_params(args.algo, params)
    if args.algo in ("bc", "dagger"):  # an unknown teacher fails before the run folder exists
        from .imitation import make_teacher

        make_teacher(params["teacher"])
    if args.algo == "dagger":
        params["samples_per_iter"] = max(params["timesteps"] // params["dagger_iters"], 1)
    env_config, encounter = _env_configs(env, enc)
    if args.algo in ("bc", "dagger") and (params["loss"] == "ce") != bool(env_config.action_bins):
        raise ValueError(f"loss = {params['loss']!r} does not fit action_bins = {env_config.action_bins}: a "
                         f"discrete policy (action_bins > 0) is trained with --set loss=ce, a continuous one "
                         f"(action_bins = 0) with loss=mse or l1")
    if args.algo in ("ppo", "bc-ppo"):
        _check_ppo_setup(params, env_config, encounter, init=True)
    config = {"algo": args.algo, "params": params, "env_overrides": env, "encounter_overrides": enc,
              "env_config": dataclasses.asdict(env_config), "encounter_config": dataclasses.asdict(encounter),
              "sessions": [{"command": _command(args), "argv": sys.argv, "started": time.time()}],
              "versions": _versions()}
    return config, None


def _check_ppo_setup(p: dict, env_config, encounter, init: bool) -> None:
    """Raise ValueError for a minibatch larger than the rollout, or (``init``: the run starts from it) an
    --init model that does not load or observes otherwise than this run."""
    from .vec_env import formation_sizes

    rows = sum(formation_sizes(p["n_envs"], encounter))  # make_vec_env's rows: the real UAVs of the B envs
    if p["batch_size"] > p["n_steps"] * rows:
        raise ValueError(f"batch_size = {p['batch_size']} exceeds the rollout size n_steps x rows = "
                         f"{p['n_steps']} x {rows} = {p['n_steps'] * rows}")
    if init and p.get("init") is not None:
        from .learned import META_ATTR, load_model, metadata_action_bins, metadata_action_mode

        meta = getattr(load_model(p["init"]), META_ATTR)
        if meta["obs"] != dataclasses.asdict(env_config.obs):
            raise ValueError(f"--init {p['init']} was trained on observations {meta['obs']}, this run observes "
                             f"{dataclasses.asdict(env_config.obs)}: pass the same --set obs options")
        mode = metadata_action_mode(meta)
        if mode != env_config.action_mode:
            raise ValueError(f"--init {p['init']} acts in action_mode={mode!r}, this run in "
                             f"{env_config.action_mode!r}: pass --set action_mode={mode}")
        bins = metadata_action_bins(meta)
        if bins != env_config.action_bins:
            raise ValueError(f"--init {p['init']} acts with action_bins={bins}, this run with "
                             f"{env_config.action_bins}: pass --set action_bins={bins}")


def _tuples(d: dict) -> dict:
    return {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}


def _env_configs(env: dict, enc: dict):
    from uav_formation_env.batch_env import random_config
    from uav_formation_env.config import EncounterConfig

    try:
        encounter = EncounterConfig(**enc)
    except TypeError as exc:
        raise ValueError(f"bad encounter override: {exc}") from exc
    return random_config(**env), encounter


def _versions() -> dict:
    import stable_baselines3
    import torch

    return {"numpy": np.__version__, "torch": torch.__version__, "stable_baselines3": stable_baselines3.__version__,
            "python": sys.version.split()[0]}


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
    return success_rate(LearnedPolicy(model.policy, action_mode=env_config.action_mode), params["eval_episodes"],
                        seed=10_000_019 + params["seed"],
                        config=env_config, encounter=encounter)


def train_bc(run: Run, config: dict, state: dict | None) -> None:
    """Behaviour cloning: collect ``timesteps`` teacher samples, then ``epochs`` epochs."""
    from tqdm import tqdm

    from .imitation import as_tensors, collect, make_teacher

    p = config["params"]
    env_config, encounter = _env_configs(config["env_overrides"], config["encounter_overrides"])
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
    env_config, encounter = _env_configs(config["env_overrides"], config["encounter_overrides"])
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
    from .ppo import RolloutLog, freeze_actor, init_from, make_ppo
    from .vec_env import make_vec_env

    p = config["params"]
    algo = config["algo"]
    env_config, encounter = _env_configs(config["env_overrides"], config["encounter_overrides"])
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


_RUNNERS = {"bc": train_bc, "dagger": train_dagger, "ppo": train_ppo, "bc-ppo": train_ppo}


def cmd_train(args) -> int:
    """The ``train`` subcommand: every check first, then the session, holding the folder's lock."""
    from .cli_args import check_out_dir

    if args.algo == "bc-ppo" and args.init is None and not args.resume:
        raise ValueError("train bc-ppo needs --init PATH: a model written by train bc or train dagger")
    if args.init is not None and args.algo != "bc-ppo":
        raise ValueError("--init applies to train bc-ppo only")
    if args.init is not None:
        init = Path(args.init) / "model.zip" if Path(args.init).is_dir() else Path(args.init)
        if not init.is_file():
            raise ValueError(f"--init {args.init}: no model file at {init}")
    run = Run(check_out_dir(args.out), args.algo)
    before, created = None, False  # the folder's entries when this session locked it; whether it made the folder
    try:
        if run.out.is_dir():
            run.lock()  # before reading the run: another session may be writing it
            before = run.entries()
        plan = _setup(args, run)
        if plan is None:
            print(f"{run.out} is already finished at its budget; raise --timesteps / --dagger-iters / "
                  f"--set epochs= to extend it")
            return 0
        config, state = plan
        if before is None:
            created = not run.out.exists()
            run.out.mkdir(parents=True, exist_ok=True)
            run.lock()
            before = run.entries()
            if run.holds_run():  # a session that started meanwhile
                raise ValueError(f"--out {run.out} already holds a run; pass --resume to continue it or choose "
                                 f"another --out")
        if args.resume:  # first: a damaged progress.csv fails before the session is recorded
            run.truncate_progress(state)
        run.write_json("config.json", config)
        import torch

        torch.set_num_threads(config["params"]["threads"])
        _RUNNERS[args.algo](run, config, state)
    except Exception as exc:
        if run.locked and not args.resume and not run.path("state.json").exists():
            # a new run that failed before its first checkpoint leaves the folder as it found it
            run.unlock()
            run.remove_new(before, created)
        if isinstance(exc, FileNotFoundError):
            raise ValueError(str(exc)) from exc
        raise
    except KeyboardInterrupt:
        print(f"\ninterrupted: continue with the same command and --resume (checkpoint in {args.out})",
              file=sys.stderr)
        return 130
    finally:
        run.unlock()
    return 0


def _extends(algo: str, state: dict, p: dict) -> bool:
    """A finished run's ``state`` is below the (raised) budget of the parameters ``p``."""
    if algo == "bc":
        return state["epoch"] < p["epochs"]
    if algo == "dagger":
        return state["iteration"] < p["dagger_iters"]
    return state["timesteps"] < p["timesteps"]


def register(subparsers) -> None:
    """Add ``train`` to the ``uav-formation`` subcommands."""
    t = subparsers.add_parser("train", help="train a policy (ppo, bc, dagger, bc-ppo) into a run folder",
                              description=__doc__.splitlines()[0])
    t.add_argument("algo", choices=ALGOS, help="ppo, bc (behaviour cloning), dagger, bc-ppo (PPO from a BC model)")
    t.add_argument("--out", required=True, help="run folder, e.g. runs/NAME")
    t.add_argument("--timesteps", type=int, help="sample budget (bc: teacher samples; dagger: samples over all "
                                                 "iterations; ppo: row-decisions)")
    t.add_argument("--seed", type=int, help="seed of the envs, the network initialisation and the minibatches")
    t.add_argument("--n-envs", type=int, dest="n_envs", help="parallel envs B (ppo rows: B x 6 UAV slots)")
    t.add_argument("--teacher", help="bc / dagger teacher: expert, or a name of baselines.make_policy (e.g. search)")
    t.add_argument("--init", help="bc-ppo: the BC or DAgger model to start from (runs/NAME/model.zip)")
    t.add_argument("--dagger-iters", type=int, dest="dagger_iters",
                   help="dagger iterations, iteration 0 = BC on teacher data")
    t.add_argument("--resume", action="store_true", help="continue the interrupted run in --out")
    t.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a training parameter (e.g. epochs=30, learning_rate=1e-4, net_arch=[128,128]) "
                        "or an env / encounter config field (e.g. cone_features=true) (repeatable)")
    t.set_defaults(func=cmd_train)
