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

This module is the command: the checks, the run folder's config and the resume; the training
loops are :mod:`training.train_loops`. Torch, SB3 and the env are imported when a run starts, so
this module is cheap to import.
"""

from __future__ import annotations

import dataclasses
import shlex
import sys
import time
from pathlib import Path

import numpy as np

from .params import ALGOS, defaults, params_for
from .run_folder import COLUMNS, SNAPSHOTS, Run  # noqa: F401 (COLUMNS: the progress.csv format, re-exported)
from .train_loops import RUNNERS, env_configs

#: Parameters added after runs were saved, with the value those runs used (filled in on --resume).
_LEGACY = {"label_clip": 1.0, "drop_own_rates": False, "eval_every": 0, "eval_episodes": 0, "keep_best": False,
           "keep_weights": False}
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
            _check_ppo_setup(asked, *env_configs(config["env_overrides"], config["encounter_overrides"]),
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
    env_config, encounter = env_configs(env, enc)
    if args.algo in ("bc", "dagger") and env_config.action_mode == "residual":
        raise ValueError(f"action_mode = 'residual' does not fit train {args.algo}: a teacher's labels are whole "
                         f"commands, not corrections to the expert's; clone in action_mode rate or setpoint")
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

    if env_config.action_mode == "residual" and env_config.action_bins:
        # a categorical head's zero logits tie every level (its mode is level 0, a = -1): no zero correction
        raise ValueError(f"action_mode = 'residual' needs continuous actions (action_bins = 0), got action_bins = "
                         f"{env_config.action_bins}")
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


def _versions() -> dict:
    import stable_baselines3
    import torch

    return {"numpy": np.__version__, "torch": torch.__version__, "stable_baselines3": stable_baselines3.__version__,
            "python": sys.version.split()[0]}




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
        RUNNERS[args.algo](run, config, state)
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
