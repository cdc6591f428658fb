"""Output paths that cannot lie: checked before any work, written atomically, held exclusively.

* :func:`check_dir` / :func:`check_file` — an ``--out`` that cannot be written fails at once with
  a one-line :class:`OutputError` (a ConfigError: exit code 2), not after the run.
* :func:`exclusive` — an advisory lock (``fcntl.flock``) on a hidden sibling
  ``.NAME.lock`` holding the writer's PID, host and start time. A second writer gets
  "in use by PID …"; the kernel drops the lock of a killed process, so a stale lock file is
  taken over (and said so) by the next writer.
* :func:`staged_dir` — a directory built in a hidden sibling and swapped in by ``rename``, so a
  kill leaves the previous complete directory or the new complete one, never a mix.
* :func:`atomic_write_bytes` / :func:`replace_file` — one file, written beside its target under a
  name unique to the process and renamed over it.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import pathlib
import shutil
import socket
import sys
import time
from typing import Iterator, Sequence

from vacjax.setup.config import ConfigError


class OutputError(ConfigError):
    """An output path that cannot be used (printed as one line by the CLI, exit code 2)."""


class LockError(OutputError):
    """Another live process is writing the same output."""


def _writable_ancestor(path: pathlib.Path) -> pathlib.Path:
    p = path.absolute()
    while not p.exists():
        p = p.parent
    return p


def _check_parent(path: pathlib.Path, key: str) -> None:
    # an existing directory is itself the place written to; a file (new or old) its parent
    anc = _writable_ancestor(path if path.is_dir() else path.parent)
    if not anc.is_dir():
        raise OutputError(f"{key} {str(path)!r}: {str(anc)!r} is a file, not a directory; "
                          f"expected a path under a directory")
    if not os.access(anc, os.W_OK | os.X_OK):
        raise OutputError(f"{key} {str(path)!r}: {str(anc)!r} is not writable by this user; "
                          f"expected a writable location")


def check_dir(path: str | os.PathLike, key: str = "--out") -> pathlib.Path:
    """An output directory: absent (created later) or an existing writable directory."""
    p = pathlib.Path(path)
    if str(path) == "":
        raise OutputError(f"{key} '': expected a directory path")
    if p.exists() and not p.is_dir():
        raise OutputError(f"{key} {str(p)!r}: exists and is a file; expected a directory "
                          f"(choose another {key})")
    _check_parent(p, key)
    if p.is_dir() and not os.access(p, os.W_OK | os.X_OK):
        raise OutputError(f"{key} {str(p)!r}: directory is not writable by this user")
    return p


def check_file(path: str | os.PathLike, suffixes: Sequence[str], key: str = "--out") -> pathlib.Path:
    """An output file with one of ``suffixes`` (e.g. ``(".png", ".pdf")``), not a directory."""
    p = pathlib.Path(path)
    if p.is_dir():
        raise OutputError(f"{key} {str(p)!r}: is a directory; expected a file name ending in "
                          f"{' | '.join(suffixes)}")
    if p.suffix.lower() not in suffixes:
        raise OutputError(f"{key} {str(p)!r}: expected a file name ending in "
                          f"{' | '.join(suffixes)}")
    _check_parent(p, key)
    if p.exists() and not os.access(p, os.W_OK):
        raise OutputError(f"{key} {str(p)!r}: exists and is not writable by this user")
    return p


def lock_path(path: pathlib.Path) -> pathlib.Path:
    return path.parent / f".{path.name}.lock"


@contextlib.contextmanager
def exclusive(path: str | os.PathLike, what: str = "output", log=None) -> Iterator[None]:
    """Hold the exclusive writer's lock of ``path`` (a store or an output directory) for the
    duration of the block; raises :class:`LockError` at once if a live process holds it.
    ``log``: where the take-over of a stale lock is reported (default: stderr)."""
    log = sys.stderr if log is None else log
    path = pathlib.Path(path).absolute()
    lp = lock_path(path)
    while True:
        try:
            lp.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(lp, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise OutputError(f"--out {str(path)!r}: cannot create the lock file {str(lp)!r} "
                              f"({e.strerror}); expected a writable location") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            os.close(fd)
            if e.errno not in (errno.EAGAIN, errno.EACCES):
                raise
            holder = _read_holder(lp)
            raise LockError(f"--out {str(path)!r}: {what} in use by PID {holder.get('pid', '?')} "
                            f"on {holder.get('host', '?')} since {holder.get('since', '?')}; "
                            f"wait for it to finish or choose another --out") from None
        # The holder before us may have unlinked the file between our open and our lock: then
        # we hold a lock on a dead inode. Start again on the current file.
        try:
            same = os.fstat(fd).st_ino == os.stat(lp).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    stale = _read_holder(lp)
    if stale.get("pid"):
        print(f"vacjax: taking over the stale lock of {str(path)!r} left by PID {stale['pid']} "
              f"(no longer running)", file=log)
    me = {"pid": os.getpid(), "host": socket.gethostname(),
          "since": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    os.ftruncate(fd, 0)
    os.pwrite(fd, json.dumps(me).encode(), 0)
    try:
        yield
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(lp)
        os.close(fd)


def _read_holder(lp: pathlib.Path) -> dict:
    try:
        return json.loads(lp.read_text() or "{}")
    except (OSError, ValueError):
        return {}


def _tmp_sibling(path: pathlib.Path, tag: str) -> pathlib.Path:
    return path.parent / f".{path.name}.{tag}-{os.getpid()}"


def remove_leftovers(path: pathlib.Path) -> None:
    """Remove what killed writers of ``path`` left beside it (call with the lock held). If a kill
    came between the two renames of :func:`staged_dir`, the previous directory is put back."""
    path = pathlib.Path(path).absolute()
    old = sorted(path.parent.glob(f".{path.name}.old-*"))
    if old and not path.exists():
        os.rename(old.pop(), path)
    for p in old + sorted(path.parent.glob(f".{path.name}.tmp-*")):
        shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)


@contextlib.contextmanager
def staged_dir(path: str | os.PathLike) -> Iterator[pathlib.Path]:
    """Yield an empty hidden sibling directory; on success it replaces ``path`` (the previous
    contents of ``path`` go), on error it is removed. Hold :func:`exclusive` around it."""
    path = pathlib.Path(path).absolute()
    remove_leftovers(path)
    tmp = _tmp_sibling(path, "tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp.mkdir()
    except OSError as e:
        raise OutputError(f"--out {str(path)!r}: cannot create {str(tmp)!r} ({e.strerror}); "
                          f"expected a writable location") from None
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    _fsync_dir(tmp)
    if path.exists():
        old = _tmp_sibling(path, "old")
        os.rename(path, old)
        os.rename(tmp, path)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.rename(tmp, path)
    _fsync_dir(path.parent)


def _fsync_dir(path: pathlib.Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def replace_file(tmp: pathlib.Path, path: pathlib.Path, fsync: bool = True) -> None:
    os.replace(tmp, path)
    if fsync:
        _fsync_dir(path.parent)


def tmp_file(path: str | os.PathLike) -> pathlib.Path:
    """A temporary name beside ``path``, unique to this process (keeps its suffix, so writers
    that choose a format by suffix still work)."""
    path = pathlib.Path(path)
    return path.parent / f".{path.stem}.tmp-{os.getpid()}{path.suffix}"


def atomic_write_bytes(path: str | os.PathLike, data: bytes, fsync: bool = True) -> None:
    """Write ``data`` to a temporary name beside ``path`` and rename it over ``path``: readers
    see the old bytes or the new ones. ``fsync=False`` skips flushing to the disk (for files
    whose loss a later check detects anyway, such as checksummed completion markers)."""
    path = pathlib.Path(path)
    tmp = tmp_file(path)
    with open(tmp, "wb") as f:
        f.write(data)
        if fsync:
            f.flush()
            os.fsync(f.fileno())
    replace_file(tmp, path, fsync=fsync)
