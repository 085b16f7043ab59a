"""A training run folder: its files, the lock of the session using it, and the one commit point.

``uav-formation train`` (training/train.py) writes ``config.json``, ``progress.csv`` (columns
:data:`COLUMNS`), ``model.zip`` and the checkpoints through :class:`Run`; training/train.py's
docstring describes the folder.
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import shutil
import sys
from pathlib import Path

import numpy as np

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
#: The lock file held by the train session working in a run folder (``fcntl.flock``, released when it ends or dies).
LOCK_FILE = "train.lock"
#: Folder of the checkpoint snapshots, one sub-folder per commit (``state.json`` names the committed one).
SNAPSHOTS = "checkpoints"
#: Folder of the weights of every checkpoint, ``<timesteps>.zip`` (PPO's ``keep_weights``).
WEIGHTS = "weights"
#: Files and folders of which any one makes a folder a run (a new run refuses such a folder).
_RUN_FILES = ("config.json", "state.json", "progress.csv", "model.zip", "checkpoint.zip", SNAPSHOTS, WEIGHTS)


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
        fsync(tmp)
        os.replace(tmp, self.path(name))
        fsync(self.out)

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
            fsync(folder / file)
        for file in keep:
            if old is not None and (old / file).is_file():
                _link_or_copy(old / file, folder / file)  # unchanged: the same bytes
        fsync(folder)
        fsync(self.path(SNAPSHOTS))
        if self.path("progress.csv").exists():  # the rows up to this checkpoint are on disk before it commits
            fsync(self.path("progress.csv"))
        state.update(generation=generation, checkpoint=name,
                     sha256={f.name: _sha256(f) for f in sorted(folder.iterdir())})
        self.write_json("state.json", state)
        for stale in self.path(SNAPSHOTS).iterdir():
            if stale != folder:
                shutil.rmtree(stale)
        for legacy in ("checkpoint.zip", "trainer.pt"):  # a run saved before snapshots, now superseded
            self.path(legacy).unlink(missing_ok=True)

    def keep_weights(self, state: dict) -> Path:
        """Link the committed snapshot's ``checkpoint.zip`` as ``weights/<timesteps>.zip`` (zero-padded to 10
        digits, so they sort by steps) and return that path; a resume that commits the same step again
        replaces it."""
        folder = self.path(WEIGHTS)
        folder.mkdir(exist_ok=True)
        dst = folder / f"{int(state['timesteps']):010d}.zip"
        tmp = dst.with_suffix(".tmp")
        tmp.unlink(missing_ok=True)
        _link_or_copy(self.snapshot(state) / "checkpoint.zip", tmp)
        os.replace(tmp, dst)
        return dst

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


def _link_or_copy(src: Path, dst: Path) -> None:
    """``dst`` as a hard link to ``src`` (the same bytes, no copy), or a flushed copy on a filesystem without
    hard links."""
    try:
        os.link(src, dst)
    except OSError:
        shutil.copyfile(src, dst)
        fsync(dst)


def fsync(path: Path) -> None:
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
