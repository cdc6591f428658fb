"""Provenance (versions, git commit, device) and the persistent compilation cache, shared by every
command."""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import os
import pathlib
import platform
import subprocess

PACKAGES = ("vacjax", "jax", "jaxlib", "mujoco", "mujoco-mjx", "numpy", "optax", "xarray", "zarr")


def versions() -> dict[str, str]:
    """Installed versions of the packages that compute or store results (a fresh dict)."""
    return dict(_versions())


@functools.cache  # installed versions cannot change within a process; ~50 ms to look up
def _versions() -> dict[str, str]:
    out = {}
    for name in PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "not installed"
    out["python"] = platform.python_version()
    return out


def device() -> str:
    import jax

    d = jax.devices()[0]
    kind = getattr(d, "device_kind", d.platform)
    return f"{d.platform}:{kind} x{jax.device_count()}"


@functools.lru_cache(maxsize=None)
def host_cpu() -> str:
    """The host processor as XLA:CPU sees it: machine, model name and a digest of its feature
    flags. XLA:CPU compiles for the host's instruction set, so the same program can round
    differently on another processor (the paper's metrics differ in their last bits between two
    x86-64 hosts)."""
    model, flags = "", ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                key = key.strip()
                if key == "model name" and not model:
                    model = value.strip()
                elif key in ("flags", "Features") and not flags:
                    flags = " ".join(sorted(value.split()))
                if model and flags:
                    break
    except OSError:
        pass
    digest = hashlib.sha256(flags.encode()).hexdigest()[:12] if flags else "?"
    return f"{platform.machine()} {model or platform.processor() or '?'} (features {digest})"


def git_commit() -> dict[str, object] | None:
    """``{"commit": sha, "dirty": bool}`` of the checkout the package runs from, or None when it
    is not a git checkout (an installed wheel) or git is unavailable. ``dirty``: tracked files
    differ from the commit, so the commit alone does not reproduce the results."""
    root = pathlib.Path(__file__).resolve().parent.parent
    if not (root / ".git").exists():  # a directory, or a file in a worktree
        return None
    try:
        sha = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=5, check=True).stdout.strip()
        status = subprocess.run(["git", "-C", str(root), "status", "--porcelain",
                                 "--untracked-files=no"], capture_output=True, text=True,
                                timeout=5, check=True).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    return {"commit": sha, "dirty": bool(status.strip())}


def provenance() -> dict[str, object]:
    """Versions, git commit (None outside a checkout), device, host and XLA flags of this run."""
    from vacjax import xla_flags

    return {"versions": versions(), "git": git_commit(), "device": device(),
            "host": platform.node(), "cpu": host_cpu(),
            "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "xla_cpu_fusion_emitters_off": xla_flags.status,
            "xla_cpu_defaults": dict(xla_flags.statuses)}


def default_cache_dir() -> pathlib.Path:
    base = os.environ.get("XDG_CACHE_HOME", str(pathlib.Path.home() / ".cache"))
    return pathlib.Path(os.environ.get("VACJAX_CACHE_DIR", pathlib.Path(base) / "vacjax" / "jax"))


def enable_compilation_cache(path: str | os.PathLike | None = None) -> pathlib.Path:
    """Turn on JAX's persistent compilation cache (every compile is stored, however quick), so
    repeated CLI runs and CI reuse compiled rollouts."""
    import jax

    cache = pathlib.Path(path) if path else default_cache_dir()
    cache.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(cache))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return cache


def quiet_mujoco_warnings() -> None:
    """mujoco.mjx prints 'Failed to import warp' when the optional GPU backend is absent."""
    import logging

    logging.getLogger("absl").setLevel(logging.ERROR)


@functools.cache
def source_digest() -> str:
    """SHA-256 (16 hex digits) of the package's Python sources: changes whenever the code that
    computes results does, installed or checked out, committed or not."""
    import hashlib

    root = pathlib.Path(__file__).resolve().parent
    h = hashlib.sha256()
    for p in sorted(root.rglob("*.py")):
        h.update(str(p.relative_to(root)).encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


@functools.cache
def commit() -> str:
    """The git commit of the checkout the package is imported from ("+dirty" if it has
    uncommitted changes), or "" outside a git checkout."""
    import subprocess

    root = pathlib.Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True,
                              text=True, timeout=5)
        if head.returncode != 0:
            return ""
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--", "."],
                               capture_output=True, text=True, timeout=5)
        return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return ""


def files_digest(patterns) -> dict[str, object]:
    """{"digest": SHA-256 (16 hex digits), "files": count} over the package files matching
    ``patterns`` (globs relative to the package, e.g. ``"sim/*.py"``): each file's relative path
    and bytes, in sorted order. A result that records it can be checked against the sources
    that would make it today (a changed file changes the digest; a comment elsewhere does not)."""
    root = pathlib.Path(__file__).resolve().parent
    files = sorted({p for pat in patterns for p in root.glob(pat) if p.is_file()})
    h = hashlib.sha256()
    for p in files:
        h.update(str(p.relative_to(root).as_posix()).encode() + b"\0")
        h.update(p.read_bytes())
    return {"digest": h.hexdigest()[:16], "files": len(files)}
