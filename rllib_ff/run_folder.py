"""A run folder on disk: its layout, atomic writes, the checkpoint swap and its repair, the
folder's lock and the run state inside each checkpoint.

Layout of ``<out>``: ``checkpoint/`` (:data:`CHECKPOINT_DIR`, RLlib's algorithm checkpoint with
:data:`RUN_STATE` inside, the run's progress record), ``eval.csv`` (:data:`EVAL_CSV`) and
``run.lock`` (:data:`LOCK_FILE`). Files are written atomically (temp file / directory + rename), so
a crash, a kill or a full disk leaves the previous checkpoint intact.

While a run (:func:`rllib_ff.experiment.run`) writes into ``out_dir`` it holds an exclusive lock
on it (:func:`lock_out_dir`: ``fcntl.flock`` on ``<out>/run.lock``, which records the holder's
pid and host): a second run on the same folder fails at once with :class:`OutDirLocked` naming
the folder and the holder, instead of both writing into it. The lock is re-entrant within a
process (``scripts/train.py`` takes it before checking the folder, then calls ``run``) and ends
with the process, however it ends.

On start and resume the run repairs what a crash between the two renames of
:func:`save_checkpoint` leaves (:func:`recover_checkpoint`): ``.checkpoint.old`` without
``checkpoint`` is the last complete checkpoint and is renamed back; beside a ``checkpoint`` it is
stale and removed; either with a log line.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
import socket
import tempfile
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

from mpev2.fileio import atomic_file, current_umask

CHECKPOINT_DIR = "checkpoint"
#: The run folder's lock file (:func:`lock_out_dir`); it stays, unlocked, after the run.
LOCK_FILE = "run.lock"
EVAL_CSV = "eval.csv"
#: The run's progress record inside each checkpoint (:func:`read_run_state`).
RUN_STATE = "run_state.json"


def check_writable_dir(path: str | os.PathLike) -> Path:
    """``path`` as a Path if it is, or can be created as, a writable directory; else ``ValueError``.

    Checked before any training starts, so that a bad output location fails in a second.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"output directory {path} exists and is not a directory")
    existing = next(p for p in (path, *path.parents) if p.exists())
    if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
        raise ValueError(f"output directory {path} cannot be written ({existing} is not a writable directory)")
    return path


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` via a temp file + rename, with normal permissions."""
    with atomic_file(path) as tmp:
        tmp.write_text(text)


def save_checkpoint(algo: Any, path: Path, *, run_state: Mapping[str, Any] | None = None) -> Path:
    """``algo.save_to_path`` into a temp dir, then swap it in: a crash never leaves half a checkpoint.

    ``run_state`` is written into the checkpoint as :data:`RUN_STATE` (JSON) before the swap.
    """
    path = Path(path).resolve()  # RLlib's save_to_path takes URIs: a relative path has no scheme
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}."))
    try:
        algo.save_to_path(str(tmp))
        if run_state is not None:
            (tmp / RUN_STATE).write_text(json.dumps(run_state, indent=1) + "\n")
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    swap_in_dir(tmp, path)
    return path


def swap_in_dir(tmp: Path, path: Path) -> None:
    """Put the complete directory ``tmp`` (made beside ``path``) in place of ``path`` by renames:
    a crash leaves either the old or the new directory at ``path`` (or, between the two renames,
    the old one at ``.<name>.old``, which :func:`recover_checkpoint` repairs), never half of one."""
    os.chmod(tmp, 0o777 & ~current_umask())  # mkdtemp creates 0700
    old = None
    if path.exists():
        old = old_checkpoint_path(path)
        shutil.rmtree(old, ignore_errors=True)
        os.replace(path, old)
    os.replace(tmp, path)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def old_checkpoint_path(path: Path) -> Path:
    """Where :func:`swap_in_dir` keeps the previous ``path`` between its two renames."""
    return path.with_name(f".{path.name}.old")


def recover_checkpoint(out_dir: str | os.PathLike, *, log: Callable[[str], None]) -> None:
    """Repair ``<out_dir>/checkpoint`` after a crash between :func:`swap_in_dir`'s two renames.

    ``.checkpoint.old`` alone: the last complete checkpoint, renamed back to ``checkpoint``; beside
    a ``checkpoint``: stale (the new one was already in place), removed. Each says so via ``log``.
    Call it with the folder locked (:func:`lock_out_dir`).
    """
    path = Path(out_dir) / CHECKPOINT_DIR
    old = old_checkpoint_path(path)
    if not old.is_dir():
        return
    if path.exists():
        shutil.rmtree(old)
        log(f"removed {old}: a stale copy of the previous checkpoint left by a crash while {path} was saved")
    else:
        os.replace(old, path)
        log(f"restored {path} from {old}: a crash while saving the checkpoint had left only the previous one")


class OutDirLocked(ValueError):
    """Another run holds the run folder's lock (:func:`lock_out_dir`)."""


#: Locks this process holds: resolved folder -> [lock file descriptor, nesting depth].
_HELD_LOCKS: dict[Path, list[int]] = {}


@contextlib.contextmanager
def lock_out_dir(out_dir: str | os.PathLike) -> Iterator[Path]:
    """Hold an exclusive lock on the run folder ``out_dir`` (created if missing) for the block.

    ``fcntl.flock`` on ``<out_dir>/run.lock`` (:data:`LOCK_FILE`), non-blocking: a folder locked
    by another process raises :class:`OutDirLocked` at once, naming the folder and the holder's
    pid and host as the lock file records them. Re-entrant within one process. The kernel drops
    the lock when the process ends, so a killed run never leaves a stale one.
    """
    folder = Path(out_dir).resolve()
    held = _HELD_LOCKS.get(folder)
    if held is not None:
        held[1] += 1
        try:
            yield folder
        finally:
            held[1] -= 1
        return
    folder.mkdir(parents=True, exist_ok=True)
    lock = folder / LOCK_FILE
    fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(fd, 200, 0).decode(errors="replace").strip() or "unknown (starting)"
        os.close(fd)
        raise OutDirLocked(
            f"{folder} is in use by another run (holder: {holder}; lock {lock}): wait for it to end or "
            "choose another output folder"
        ) from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"pid {os.getpid()} on {socket.gethostname()}\n".encode(), 0)
    _HELD_LOCKS[folder] = [fd, 1]
    try:
        yield folder
    finally:
        _HELD_LOCKS.pop(folder)
        os.close(fd)  # releases the flock


def read_run_state(out_dir: str | os.PathLike) -> dict[str, Any] | None:
    """The :data:`RUN_STATE` of ``<out_dir>/checkpoint``, or None if there is no checkpoint.

    ``ValueError`` naming the file when the checkpoint exists but its run state is missing or unreadable.
    """
    ckpt = Path(out_dir) / CHECKPOINT_DIR
    if not ckpt.is_dir():
        return None
    path = ckpt / RUN_STATE
    try:
        state = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: the checkpoint's run state is missing or unreadable ({e})") from e
    if not isinstance(state, dict) or not {"rows", "env_steps", "next_test", "finished"} <= set(state):
        raise ValueError(f"{path}: not a run state (keys rows, env_steps, next_test, finished expected)")
    return state


def is_finished(out_dir: str | os.PathLike) -> bool:
    """Whether ``out_dir`` holds a run that reached its budget (its checkpoint says ``finished``)."""
    state = read_run_state(out_dir)
    return bool(state and state["finished"])
