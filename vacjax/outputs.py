"""Output paths that cannot lie: checked before any work, kept inside their directory, written
atomically, held exclusively. Every command writes through these checks.

* :func:`check_dir` / :func:`check_file` — an ``--out`` that cannot be written (a file where a
  directory is expected, a directory where a file is, the wrong suffix, an unwritable or
  over-long path) fails at once with a one-line :class:`OutputError` (a ConfigError: exit code
  2), not after the run.
* :func:`safe_name` / :func:`child` — a file name made from a label or an axis stays one plain
  component inside its directory: absolute paths, ``..``, separators and hidden names are
  refused.
* :func:`exclusive` — an advisory lock (:mod:`filelock`) on a hidden sibling ``.NAME.lock`` of
  the *resolved* path (a store and a symbolic link to it share one lock), holding the writer's
  PID, host and start time. A second writer gets "in use by PID …"; the kernel drops the lock of
  a killed process, so a stale lock file is taken over (and said so) by the next writer. A lock
  file that is a symbolic link is refused, never opened: its target stays untouched.
* :func:`staged_dir` — a directory built in a hidden sibling and swapped in by ``rename``, so a
  kill leaves the previous complete directory or the new complete one, never a mix.
* :func:`atomic_write_bytes` / :func:`replace_file` — one file, written beside its target under a
  name unique to the process and renamed over it.
"""

from __future__ import annotations

import contextlib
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


# The longest name this module puts beside an output (``.NAME.tmp-PID.SUFFIX``, ``.NAME.lock``):
# an output's own name must leave room for it within the file system's limit on one name.
SIBLING_EXTRA = 32


def _name_max(where: pathlib.Path) -> int:
    try:
        return os.pathconf(where, "PC_NAME_MAX")
    except (OSError, ValueError):
        return 255


def _writable_ancestor(path: pathlib.Path) -> pathlib.Path:
    p = path.absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _check_length(path: pathlib.Path, key: str) -> None:
    limit = _name_max(_writable_ancestor(path)) - SIBLING_EXTRA
    for part in path.absolute().parts:
        if len(part.encode()) > limit:
            raise OutputError(f"{key} {_short(path)}: the name {_short(part)} is "
                              f"{len(part.encode())} bytes long; expected at most {limit} "
                              f"(the file system's limit, less room for temporary names)")


def _short(text) -> str:
    text = str(text)
    return repr(text) if len(text) <= 60 else repr(text[:40] + "…" + text[-12:])


def _check_parent(path: pathlib.Path, key: str) -> None:
    # an existing directory is itself the place written to; a file (new or old) its parent
    _check_length(path, key)
    anc = _writable_ancestor(path if path.is_dir() else path.parent)
    if not anc.is_dir():
        raise OutputError(f"{key} {_short(path)}: {_short(anc)} is a file, not a directory; "
                          f"expected a path under a directory")
    if not os.access(anc, os.W_OK | os.X_OK):
        raise OutputError(f"{key} {_short(path)}: {_short(anc)} is not writable by this user; "
                          f"expected a writable location")


def check_dir(path: str | os.PathLike, key: str = "--out") -> pathlib.Path:
    """An output directory: absent (created later) or an existing writable directory."""
    if str(path).strip() == "" or "\0" in str(path):
        raise OutputError(f"{key} {str(path)!r}: expected a directory path")
    p = pathlib.Path(path)
    if p.exists() and not p.is_dir():
        raise OutputError(f"{key} {_short(p)}: exists and is a file; expected a directory "
                          f"(choose another {key})")
    _check_parent(p, key)
    if p.is_dir() and not os.access(p, os.W_OK | os.X_OK):
        raise OutputError(f"{key} {_short(p)}: directory is not writable by this user")
    return p


def check_file(path: str | os.PathLike, suffixes: Sequence[str], key: str = "--out") -> pathlib.Path:
    """An output file with one of ``suffixes`` (e.g. ``(".png", ".pdf")``), not a directory."""
    if str(path).strip() == "" or "\0" in str(path):
        raise OutputError(f"{key} {str(path)!r}: expected a file name ending in "
                          f"{' | '.join(suffixes)}")
    p = pathlib.Path(path)
    if p.is_dir() or str(path).endswith(os.sep):
        raise OutputError(f"{key} {_short(p)}: is a directory; expected a file name ending in "
                          f"{' | '.join(suffixes)}")
    if p.suffix.lower() not in suffixes:
        raise OutputError(f"{key} {_short(p)}: expected a file name ending in "
                          f"{' | '.join(suffixes)}")
    _check_parent(p, key)
    if p.exists() and not os.access(p, os.W_OK):
        raise OutputError(f"{key} {_short(p)}: exists and is not writable by this user")
    return p


# Set False only to show what the checks of derived names guard against (the property-based
# tests switch it off once to find a name that escapes its directory).
SANITISE_NAMES = True


def safe_name(name: str, key: str) -> str:
    """``name`` (a law label, an axis value …) as one file-name component: refused — naming
    ``key`` — if it is empty, absolute, ``.`` or ``..``, holds a separator or a control
    character, starts with ``.`` (the hidden names of locks and temporary files) or is too long
    for a file name."""
    if not SANITISE_NAMES:
        return str(name)
    text = str(name)
    bad = (not text or text in (".", "..") or text.startswith((".", "~")) or "/" in text
           or "\\" in text or os.sep in text or (os.altsep and os.altsep in text)
           or not text.isprintable() or text != text.strip())
    if bad:
        raise OutputError(f"{key} = {text!r}: names a file; expected a plain name (letters, "
                          f"digits, '-', '_', '.', not starting with '.' or '~'), no path")
    if len(text.encode()) > 255 - SIBLING_EXTRA - 16:
        raise OutputError(f"{key} = {_short(text)}: {len(text.encode())} bytes long; expected "
                          f"a name of at most {255 - SIBLING_EXTRA - 16}")
    return text


def child(parent: str | os.PathLike, name: str, key: str, suffix: str = "") -> pathlib.Path:
    """``parent/NAME+suffix`` for a name made from a label or an axis (:func:`safe_name`),
    checked to stay inside ``parent`` once links are resolved."""
    parent = pathlib.Path(parent)
    path = parent / f"{safe_name(name, key)}{suffix}"
    if SANITISE_NAMES:
        inside(parent, path, key)
    return path


def inside(parent: str | os.PathLike, path: str | os.PathLike, key: str) -> pathlib.Path:
    """``path`` if it lies inside ``parent`` once both are resolved; else :class:`OutputError`."""
    top = pathlib.Path(os.path.realpath(parent))
    real = pathlib.Path(os.path.realpath(path))
    if real != top and top not in real.parents:
        raise OutputError(f"{key}: {_short(path)} lies outside {_short(parent)}; expected a "
                          f"path inside the output directory")
    return pathlib.Path(path)


def resolved(path: str | os.PathLike) -> pathlib.Path:
    """The path with every symbolic link resolved (of the path itself where it exists, else of
    its directory), so two spellings of one output are one output."""
    return pathlib.Path(os.path.realpath(pathlib.Path(path).absolute()))


def lock_path(path: pathlib.Path) -> pathlib.Path:
    path = resolved(path)
    return path.parent / f".{path.name}.lock"


def check_lock_file(path: str | os.PathLike) -> None:
    """Refuse an output whose lock file is a symbolic link or not a plain file. It is never
    opened: opening a planted link (to truncate it, as lock files are) would overwrite whatever
    it points at."""
    shown = pathlib.Path(path).absolute()
    lp = lock_path(shown)
    if lp.is_symlink() or (lp.exists() and not lp.is_file()):
        raise OutputError(f"--out {_short(shown)}: the lock file {_short(lp)} is a symbolic "
                          f"link or not a plain file; refusing to write through it (remove it "
                          f"if no vacjax process is running there)")


@contextlib.contextmanager
def exclusive(path: str | os.PathLike, what: str = "output", log=None) -> Iterator[None]:
    """Hold the exclusive writer's lock of ``path`` (a store or an output directory) for the
    duration of the block; raises :class:`LockError` at once if a live process holds it.
    The lock is on the resolved path: a store reached through a symbolic link is locked as the
    store itself. ``log``: where the take-over of a stale lock is reported (default: stderr)."""
    import filelock

    log = sys.stderr if log is None else log
    shown = pathlib.Path(path).absolute()
    lp = lock_path(shown)
    try:
        lp.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"--out {_short(shown)}: cannot create {_short(lp.parent)} "
                          f"({e.strerror}); expected a writable location") from None
    check_lock_file(shown)
    stale = _read_holder(lp)
    lock = filelock.FileLock(str(lp), timeout=0)
    try:
        lock.acquire(timeout=0)
    except filelock.Timeout:
        holder = _read_holder(lp)
        raise LockError(f"--out {_short(shown)}: {what} in use by PID {holder.get('pid', '?')} "
                        f"on {holder.get('host', '?')} since {holder.get('since', '?')}; "
                        f"wait for it to finish or choose another --out") from None
    except OSError as e:
        raise OutputError(f"--out {_short(shown)}: cannot create the lock file {_short(lp)} "
                          f"({e.strerror}); expected a writable location") from None
    try:
        if stale.get("pid"):
            print(f"vacjax: taking over the stale lock of {str(shown)!r} left by PID "
                  f"{stale['pid']} (no longer running)", file=log)
        me = {"pid": os.getpid(), "host": socket.gethostname(),
              "since": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        _write_holder(lp, json.dumps(me).encode())
        yield
    finally:
        # Removed while still held (the next writer then creates a fresh one; filelock skips
        # an inode unlinked under it). Emptied first: a file left behind reads as no holder.
        with contextlib.suppress(OSError):
            _write_holder(lp, b"")
            os.unlink(lp)
        lock.release()


def _write_holder(lp: pathlib.Path, data: bytes) -> None:
    fd = os.open(lp, os.O_WRONLY | getattr(os, "O_NOFOLLOW", 0))
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, data, 0)
    finally:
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
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_file(path)
    # O_NOFOLLOW: a link planted at the temporary name is not written through
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, "O_NOFOLLOW", 0), 0o666)
    with open(fd, "wb") as f:
        f.write(data)
        if fsync:
            f.flush()
            os.fsync(f.fileno())
    replace_file(tmp, path, fsync=fsync)
