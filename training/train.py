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

import csv
import dataclasses
import hashlib
import json
import math
import os
import shlex
import shutil
import sys
import time
from pathlib import Path

import numpy as np

ALGOS = ("ppo", "bc", "dagger", "bc-ppo")

_COMMON = {"net_arch": [64, 64], "threads": 1}
_IMITATION = {**_COMMON, "teacher": "expert", "epochs": 20, "learning_rate": 1e-3, "batch_size": 1024,
              "loss": "mse", "normalize": True, "record_every": 4, "label_clip": 1.0,
              "drop_own_rates": False, "eval_episodes": 64}


def _ppo_defaults(bc_init: bool) -> dict:
    from .ppo import BC_PPO_DEFAULTS, PPO_DEFAULTS

    # every eval_every PPO rollouts: the deterministic policy on eval_episodes held-out random
    # encounters; keep_best makes model.zip the best of those (SB3 EvalCallback's best_model.zip)
    out = {**_COMMON, **(BC_PPO_DEFAULTS if bc_init else PPO_DEFAULTS), "checkpoint_every": 4,
           "eval_every": 8, "eval_episodes": 64, "keep_best": True}
    if bc_init:  # the network (net_arch, normaliser) is the --init model's
        del out["net_arch"]
    return out


def defaults(algo: str) -> dict:
    """Every parameter of ``algo`` with its default (``--set KEY=VALUE`` overrides any of them)."""
    # imitation defaults: the measured DAgger run (8.6 min on 2 busy cores, 19 % on encounters_v0[:200]
    # with cone_features=true, the expert 30 %): 8 iterations x 220k samples, 4 epochs, [128, 128]
    if algo == "bc":
        return {**_IMITATION, "net_arch": [128, 128], "epochs": 10, "timesteps": 300_000, "n_envs": 128, "seed": 0}
    if algo == "dagger":
        return {**_IMITATION, "net_arch": [128, 128], "epochs": 4, "timesteps": 1_760_000, "n_envs": 128,
                "seed": 0, "dagger_iters": 8, "beta0": 1.0, "beta_decay": 0.5}
    if algo in ("ppo", "bc-ppo"):
        out = {**_ppo_defaults(algo == "bc-ppo"), "timesteps": 2_000_000, "n_envs": 16, "seed": 0}
        if algo == "bc-ppo":
            out["init"] = None
        return out
    raise ValueError(f"unknown algorithm {algo!r}; expected one of {list(ALGOS)}")


#: progress.csv columns per algorithm (``compare`` reads these names).
COLUMNS = {
    "bc": ["iteration", "epoch", "timesteps", "wall_time_s", "loss", "success_rate"],
    "dagger": ["iteration", "timesteps", "wall_time_s", "beta", "new_samples", "loss", "new_data_loss",
               "success_rate", "rollout_success_rate", "rollout_episodes"],
    "ppo": ["iteration", "timesteps", "wall_time_s", "phase", "ep_rew_mean", "ep_len_mean", "success_rate",
            "episodes", "loss", "policy_loss", "value_loss", "entropy_loss", "approx_kl", "clip_fraction",
            "explained_variance", "std", "eval_success_rate"],
}
COLUMNS["bc-ppo"] = COLUMNS["ppo"]
#: Parameters added after runs were saved, with the value those runs used (filled in on --resume).
_LEGACY = {"label_clip": 1.0, "drop_own_rates": False, "eval_every": 0, "eval_episodes": 0, "keep_best": False}
#: The integers state.json holds for each algorithm (a resume refuses a state without them).
_STATE_KEYS = {"bc": ("epoch", "data_parts"), "dagger": ("iteration", "data_parts"), "ppo": ("timesteps", "rollouts"),
               "bc-ppo": ("timesteps", "rollouts")}
#: Parameters a --resume may raise (the budget); every other one must match the saved run.
_EXTENDABLE = ("timesteps", "dagger_iters", "epochs")


def _check_params(algo: str, p: dict) -> None:
    """Raise ValueError naming the first parameter outside its range."""
    def need(ok, key, allowed):
        if not ok:
            raise ValueError(f"{key} must be {allowed}, got {p[key]!r}")

    def integer(key, lo):
        v = p[key]
        need(isinstance(v, int) and not isinstance(v, bool) and v >= lo, key, f"an integer >= {lo}")

    def number(key, lo, hi, lo_open=False):
        v = p[key]
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) \
            and (v > lo if lo_open else v >= lo) and v <= hi
        need(ok, key, f"a number in {'(' if lo_open else '['}{lo}, {hi}]")

    for key in ("timesteps", "n_envs", "threads"):
        integer(key, 1)
    integer("seed", 0)
    if "net_arch" in p:
        need(isinstance(p["net_arch"], list) and len(p["net_arch"]) >= 1
             and all(isinstance(w, int) and not isinstance(w, bool) and w >= 1 for w in p["net_arch"]),
             "net_arch", "a list of layer widths >= 1, e.g. [64, 64]")
    number("learning_rate", 0.0, 1.0, lo_open=True)
    integer("batch_size", 2 if algo in ("ppo", "bc-ppo") else 1)  # SB3's PPO normalises advantages per batch
    if algo in ("bc", "dagger"):
        integer("epochs", 1)
        integer("eval_episodes", 0)
        need(isinstance(p["teacher"], str), "teacher", "a policy name, e.g. expert")
        need(p["loss"] in ("mse", "l1"), "loss", "one of 'mse', 'l1'")
        integer("record_every", 1)
        number("label_clip", 1.0, 1e3)
        need(isinstance(p["normalize"], bool), "normalize", "true or false")
        need(isinstance(p["drop_own_rates"], bool), "drop_own_rates", "true or false")
        need(p["normalize"] or not p["drop_own_rates"], "drop_own_rates", "false when normalize is false")
    if algo == "dagger":
        integer("dagger_iters", 1)
        number("beta0", 0.0, 1.0)
        number("beta_decay", 0.0, 1.0)
    if algo in ("ppo", "bc-ppo"):
        integer("n_steps", 2)
        integer("n_epochs", 1)
        integer("checkpoint_every", 1)
        integer("eval_every", 0)
        integer("eval_episodes", 0)
        # a best is committed with the checkpoint of its rollout, so a resume never keeps a discarded one
        need(p["eval_every"] % p["checkpoint_every"] == 0, "eval_every",
             f"0 or a multiple of checkpoint_every = {p['checkpoint_every']}")
        need(isinstance(p["keep_best"], bool), "keep_best", "true or false")
        number("gamma", 0.0, 1.0)
        number("gae_lambda", 0.0, 1.0)
        number("clip_range", 0.0, 10.0, lo_open=True)
        number("ent_coef", 0.0, 10.0)
        number("vf_coef", 0.0, 100.0)
        number("max_grad_norm", 0.0, 1e6, lo_open=True)
        number("log_std_init", -20.0, 5.0)
        if p["target_kl"] is not None:
            number("target_kl", 0.0, 10.0, lo_open=True)
    if algo == "bc-ppo":
        integer("vf_warmup_rollouts", 0)
        need(isinstance(p["init"], str), "init", "the path of a BC or DAgger model (--init runs/NAME/model.zip)")


def _split_set(algo: str, pairs: list[str], params: dict):
    """``--set KEY=VALUE`` pairs into (training params, env overrides, encounter overrides)."""
    from uav_formation_env.config import EncounterConfig

    from .cli import parse_set  # cli imports this module at start-up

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


#: The lock file held by the train session working in a run folder (``fcntl.flock``, released when it ends or dies).
LOCK_FILE = "train.lock"
#: Folder of the checkpoint snapshots, one sub-folder per commit (``state.json`` names the committed one).
SNAPSHOTS = "checkpoints"
#: Files and folders of which any one makes a folder a run (a new run refuses such a folder).
_RUN_FILES = ("config.json", "state.json", "progress.csv", "model.zip", "checkpoint.zip", SNAPSHOTS)


class Run:
    """The run folder: config, progress rows, checkpoints, state, and the lock of the session using it.

    A checkpoint is one commit: its files (``checkpoint.zip``, ``trainer.pt``, ``best_model.zip``) go
    into a fresh snapshot folder ``checkpoints/NNNNNN/`` and are flushed to disk, then ``state.json``,
    which names that folder and the files' SHA-256, replaces the old one. A crash at any moment leaves
    the previous (state, snapshot) pair whole, so a resume never pairs a state with another
    checkpoint's weights.
    """

    def __init__(self, out: Path, algo: str):
        self.out = out
        self.algo = algo
        self.columns = COLUMNS[algo]
        self._lock_fd = None
        self.made_lock_file = False

    def path(self, name: str) -> Path:
        return self.out / name

    def holds_run(self) -> bool:
        """The folder holds (part of) a run, so a new run must not start in it."""
        return any(self.path(name).exists() for name in _RUN_FILES)

    # -- lock ----------------------------------------------------------------------------------------
    def lock(self) -> None:
        """Take the folder's exclusive lock for this session (the folder must exist).

        Raises:
            ValueError: another session (of any process) holds it.
        """
        import fcntl  # POSIX only: the other commands work without it

        self.made_lock_file = not self.path(LOCK_FILE).exists()
        fd = os.open(self.path(LOCK_FILE), os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 32).decode(errors="replace").strip()
            os.close(fd)
            raise ValueError(f"--out {self.out} is in use by another train session"
                             f"{f' (pid {holder})' if holder else ''}; wait for it to end or choose another "
                             f"--out") from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._lock_fd = fd

    @property
    def locked(self) -> bool:
        """This session holds the folder's lock."""
        return self._lock_fd is not None

    def unlock(self) -> None:
        if self._lock_fd is not None:
            os.close(self._lock_fd)  # closing the last descriptor releases the flock
            self._lock_fd = None

    # -- json ----------------------------------------------------------------------------------------
    def write_json(self, name: str, data: dict) -> None:
        """Write ``name`` atomically and durably (a crash leaves the old file or the new one)."""
        tmp = self.path(name + ".tmp")
        tmp.write_text(json.dumps(data, indent=2, default=_jsonable))
        _fsync(tmp)
        os.replace(tmp, self.path(name))
        _fsync(self.out)

    def read_json(self, name: str) -> dict:
        """The JSON object in ``name``.

        Raises:
            ValueError: naming the file when it is not UTF-8 JSON holding an object (e.g. truncated).
            FileNotFoundError: no such file.
        """
        file = self.path(name)
        try:
            data = json.loads(file.read_text())
        except ValueError as exc:  # JSONDecodeError and UnicodeDecodeError
            raise ValueError(f"{file} is damaged ({type(exc).__name__}: {exc})") from exc
        if not isinstance(data, dict):
            raise ValueError(f"{file} is damaged (a JSON {type(data).__name__}, not an object)")
        return data

    # -- checkpoints ---------------------------------------------------------------------------------
    def snapshot(self, state: dict) -> Path:
        """The folder of the checkpoint files of ``state`` (the run folder itself for runs saved before
        snapshots)."""
        return self.path(state.get("checkpoint", "."))

    def has_checkpoint(self) -> bool:
        """Checkpoint files exist (whatever state.json says)."""
        snaps = self.path(SNAPSHOTS)
        return self.path("checkpoint.zip").exists() or (snaps.is_dir() and any(snaps.iterdir()))

    def verify(self, state: dict) -> None:
        """Raise ValueError naming a checkpoint file of ``state`` that is missing or not the one committed."""
        folder = self.snapshot(state)
        for name, digest in state.get("sha256", {}).items():
            file = folder / name
            if not file.is_file():
                raise ValueError(f"{self.path('state.json')} names {file}, which is missing")
            if _sha256(file) != digest:
                raise ValueError(f"{file} is not the file {self.path('state.json')} committed (its SHA-256 "
                                 f"differs): the checkpoint is damaged")

    def commit(self, state: dict, files: dict, keep: tuple = ()) -> None:
        """Commit a checkpoint: ``files`` (name -> ``write(path)``) and ``keep`` (names carried over from
        the last snapshot, when there) in a fresh snapshot folder, then ``state`` (updated in place with
        the folder and the files' SHA-256) as state.json: the one commit point."""
        generation = state.get("generation", 0) + 1
        name = f"{SNAPSHOTS}/{generation:06d}"
        folder = self.path(name)
        if folder.exists():  # an uncommitted snapshot of a session that died
            shutil.rmtree(folder)
        folder.mkdir(parents=True)
        old = self.snapshot(state) if state.get("generation") or self.path("checkpoint.zip").exists() else None
        for file, write in files.items():
            write(folder / file)
            _fsync(folder / file)
        for file in keep:
            if old is not None and (old / file).is_file():
                try:
                    os.link(old / file, folder / file)  # unchanged: the same bytes, no copy
                except OSError:  # a filesystem without hard links
                    shutil.copyfile(old / file, folder / file)
                    _fsync(folder / file)
        _fsync(folder)
        _fsync(self.path(SNAPSHOTS))
        if self.path("progress.csv").exists():  # the rows up to this checkpoint are on disk before it commits
            _fsync(self.path("progress.csv"))
        state.update(generation=generation, checkpoint=name,
                     sha256={f.name: _sha256(f) for f in sorted(folder.iterdir())})
        self.write_json("state.json", state)
        for stale in self.path(SNAPSHOTS).iterdir():
            if stale != folder:
                shutil.rmtree(stale)
        for legacy in ("checkpoint.zip", "trainer.pt"):  # a run saved before snapshots, now superseded
            self.path(legacy).unlink(missing_ok=True)

    def publish(self, state: dict, name: str) -> None:
        """Copy the committed snapshot's ``name`` into the run folder, atomically."""
        tmp = self.path(name + ".tmp")
        shutil.copyfile(self.snapshot(state) / name, tmp)
        os.replace(tmp, self.path(name))

    # -- progress rows -------------------------------------------------------------------------------
    def write_row(self, row: dict) -> None:
        file = self.path("progress.csv")
        new = not file.exists()
        with file.open("a", newline="") as f:
            w = csv.DictWriter(f, self.columns, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow({k: ("" if row.get(k) is None else _fmt(row[k])) for k in self.columns})

    def read_progress(self) -> tuple[list[dict], str | None]:
        """(rows, the torn last line or None) of progress.csv; a session that died mid-row leaves a last
        line without its line end or with too few fields.

        Raises:
            ValueError: naming the file (and line): not UTF-8 text, another header, a damaged row that is
                not the last one.
        """
        file = self.path("progress.csv")
        try:
            lines = file.read_text().splitlines(keepends=True)
        except UnicodeDecodeError as exc:
            raise ValueError(f"{file} is damaged (not UTF-8 text: {exc})") from exc
        if not lines:
            return [], None
        if len(lines) == 1 and not lines[0].endswith("\n"):
            return [], lines[0]  # died while writing the header with the first row
        # the file's own header: a run saved by an older version may have fewer columns
        header = next(csv.reader(lines[:1]))
        ints = [c for c in ("iteration", "epoch", "timesteps") if c in self.columns]
        if not set(ints) <= set(header):
            raise ValueError(f"{file}, line 1: not a {self.algo} progress header (needs {', '.join(ints)}): "
                             f"{lines[0].rstrip()!r}")
        rows = []
        for number, line in enumerate(lines[1:], start=2):
            values = next(csv.reader([line]), [])
            row = dict(zip(header, values))
            if line.endswith("\n") and len(values) == len(header) and all(_is_int(row[c]) for c in ints):
                rows.append(row)
            elif number == len(lines):
                return rows, line
            else:
                raise ValueError(f"{file}, line {number}: not a progress row ({len(values)} of {len(header)} "
                                 f"fields, integer {', '.join(ints)}): {line.rstrip()!r}")
        return rows, None

    def truncate_progress(self, state: dict | None) -> None:
        """Keep the progress rows up to the checkpoint ``state`` (none for None): a resumed session
        writes the later ones again. A torn last line is dropped too; both are said on stderr."""
        file = self.path("progress.csv")
        if not file.exists():
            return
        rows, torn = self.read_progress()
        if state is None:
            keep = []
        elif self.algo == "bc":
            keep = [r for r in rows if int(r["epoch"]) <= state["epoch"]]
        elif self.algo == "dagger":
            keep = [r for r in rows if int(r["iteration"]) < state["iteration"]]
        else:
            keep = [r for r in rows if int(r["timesteps"]) <= state["timesteps"]]
        if torn is not None:
            print(f"{file}: dropped its torn last line {torn.rstrip()!r} (a session ended while writing it)",
                  file=sys.stderr)
        if len(keep) < len(rows):
            print(f"{file}: dropped {len(rows) - len(keep)} row(s) written after the last checkpoint; "
                  f"this session writes them again", file=sys.stderr)
        tmp = self.path("progress.csv.tmp")
        with tmp.open("w", newline="") as f:
            w = csv.DictWriter(f, self.columns, extrasaction="ignore")
            w.writeheader()
            w.writerows(keep)
        os.replace(tmp, file)

    def save_model(self, model, name: str) -> None:
        """``model.save`` to ``name`` atomically (a crash mid-write leaves the old file)."""
        tmp = self.path(name[:-4] + ".tmp.zip")
        model.save(tmp)
        os.replace(tmp, self.path(name))

    def entries(self) -> set[str]:
        """The folder's entries, less the lock file if this session made it (see :meth:`remove_new`)."""
        return {e.name for e in self.out.iterdir()} - ({LOCK_FILE} if self.made_lock_file else set())

    def remove_new(self, before: set[str], created: bool) -> None:
        """Remove what this session added to the folder since ``before`` (its :meth:`entries` once locked),
        and the folder when the session ``created`` it and it is empty then."""
        for entry in self.out.iterdir():
            if entry.name in before:
                continue
            if entry.is_dir():
                shutil.rmtree(entry)
            else:
                entry.unlink()
        if created and not any(self.out.iterdir()):
            self.out.rmdir()


def _fsync(path: Path) -> None:
    """Flush a file, or a folder's entries, to disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _sha256(file: Path) -> str:
    return hashlib.sha256(file.read_bytes()).hexdigest()


def _is_int(text: str) -> bool:
    try:
        int(text)
    except ValueError:
        return False
    return True


def _fmt(v):
    return f"{v:.6g}" if isinstance(v, float) else v


def _jsonable(x):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    return str(x)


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
        from .learned import META_ATTR, load_model, metadata_action_mode

        meta = getattr(load_model(p["init"]), META_ATTR)
        if meta["obs"] != dataclasses.asdict(env_config.obs):
            raise ValueError(f"--init {p['init']} was trained on observations {meta['obs']}, this run observes "
                             f"{dataclasses.asdict(env_config.obs)}: pass the same --set obs options")
        mode = metadata_action_mode(meta)
        if mode != env_config.action_mode:
            raise ValueError(f"--init {p['init']} acts in action_mode={mode!r}, this run in "
                             f"{env_config.action_mode!r}: pass --set action_mode={mode}")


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
        _fsync(part.with_suffix(".tmp"))
        os.replace(part.with_suffix(".tmp"), part)
        _fsync(run.path("data"))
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
        """Every eval_every PPO rollouts (always a checkpoint rollout, see _check_params)."""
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
    from .cli import check_out_dir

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
