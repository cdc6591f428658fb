"""XLA:CPU's fusion emitters, off by default (``--xla_cpu_use_fusion_emitters=false``).

Why: with the emitters on (jaxlib 0.10's default) XLA:CPU compiles some long elementwise fusions
of MJX's general kinematics into kernels that run thousands of times slower than the classic
elemental emitter (docs/xla_cpu_fusion_emitters.md has the measurements and a reproducer). The
setting only exists as a flag, and XLA reads ``XLA_FLAGS`` once, when the process's first
backend starts, so :func:`apply` must run before that; ``import vacjax`` calls it.

Safety rules:

* XLA aborts the process on a flag it does not know, so the flag is added only where every
  installed XLA library that parses ``XLA_FLAGS`` (jaxlib's, and those of installed PJRT plugins
  such as ``jax_plugins/xla_cuda12``) registers it — checked by looking for the flag's name, as
  the NUL-terminated string the flag table holds, in their shared objects. A jaxlib that drops
  the flag is left untouched (nothing is added and nothing aborts).
* A setting of the user's own (``=true``, ``=false`` or a bare ``--xla_cpu_use_fusion_emitters``)
  is never touched, and other flags are kept: the flag is appended.
* If a backend already started before :func:`apply` ran, the flag cannot take effect in this
  process; :func:`apply` says so once with a :class:`RuntimeWarning` (and does not change
  ``XLA_FLAGS``, which would then describe a setting that is not in effect).

The flag belongs to XLA's CPU compiler only: GPU and TPU compilations ignore it.
"""

from __future__ import annotations

import functools
import importlib.util
import mmap
import os
import pathlib
import re
import sys
import warnings

FLAG = "xla_cpu_use_fusion_emitters"
SETTING = f"--{FLAG}=false"
_USER_SET = re.compile(rf"(^|\s)--{FLAG}(=|\s|$)")

# What :func:`apply` found, for provenance: 'applied', 'user' (the user's XLA_FLAGS sets it),
# 'unsupported' (an installed XLA does not know the flag), 'too-late' (a backend had started).
status: str | None = None
_warned = False


def _shared_objects(package: str) -> list[list[pathlib.Path]]:
    """Shared objects of ``package`` (found without importing it), one group per library that
    parses XLA_FLAGS: jaxlib is one group; every ``jax_plugins`` plugin another."""
    spec = importlib.util.find_spec(package)
    if spec is None:
        return []
    roots = [pathlib.Path(p) for p in (spec.submodule_search_locations or [])]
    if package == "jaxlib":
        return [[so for r in roots for so in sorted(r.glob("*.so"))]]
    return [sorted(d.rglob("*.so")) for r in roots for d in sorted(r.iterdir()) if d.is_dir()]


def _contains(path: pathlib.Path, needle: bytes) -> bool:
    try:
        with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as m:
            return m.find(needle) >= 0
    except (OSError, ValueError):  # unreadable or empty
        return False


@functools.lru_cache(maxsize=None)
def flag_known() -> bool:
    """True where jaxlib and every installed ``jax_plugins`` plugin that ships XLA register
    ``--xla_cpu_use_fusion_emitters`` (a plugin without shared objects is not checked)."""
    needle = FLAG.encode() + b"\0"
    groups = _shared_objects("jaxlib")
    try:
        groups += [g for g in _shared_objects("jax_plugins") if g]
    except (ImportError, ValueError, OSError):
        pass
    if not groups or not groups[0]:
        return False
    return all(any(_contains(so, needle) for so in group) for group in groups)


def backend_started() -> bool:
    """Whether this process already created an XLA backend (XLA_FLAGS is read then)."""
    xb = sys.modules.get("jax._src.xla_bridge")
    return bool(getattr(xb, "_backends", None))


def apply() -> str:
    """Append ``--xla_cpu_use_fusion_emitters=false`` to ``XLA_FLAGS`` where it is safe and the
    user did not choose; returns (and stores in :data:`status`) what happened."""
    global status, _warned
    flags = os.environ.get("XLA_FLAGS", "")
    if _USER_SET.search(flags):
        status = "user"
    elif not flag_known():
        status = "unsupported"
    elif backend_started():
        status = "too-late"
        if not _warned:
            _warned = True
            warnings.warn(
                "vacjax: a JAX backend started before `import vacjax`, so "
                f"{SETTING} (XLA:CPU's fast path for vacjax's programs) cannot take effect in "
                "this process; import vacjax first or set it in XLA_FLAGS yourself",
                RuntimeWarning, stacklevel=3,
            )
    else:
        os.environ["XLA_FLAGS"] = f"{flags} {SETTING}".strip()
        status = "applied"
    return status


# --------------------------------------------------------------------------------------------
# One XLA:CPU device per core, for the ``vacjax`` command
# --------------------------------------------------------------------------------------------

DEVICES_FLAG = "xla_force_host_platform_device_count"
_USER_DEVICES = re.compile(rf"(^|\s)--{DEVICES_FLAG}(=|\s|$)")

# What :func:`apply_cpu_devices` found: 'applied', 'user' (XLA_FLAGS or JAX_NUM_CPU_DEVICES
# chooses), 'one-core', 'too-late' (a backend had started: the count stays as it is).
devices_status: str | None = None


def host_cores() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def user_sets_device_count() -> bool:
    """Whether the environment sets the XLA:CPU device count itself (``XLA_FLAGS`` or
    ``JAX_NUM_CPU_DEVICES``): vacjax then leaves it as it is."""
    return bool(_USER_DEVICES.search(os.environ.get("XLA_FLAGS", ""))
                or os.environ.get("JAX_NUM_CPU_DEVICES"))


def apply_cpu_devices(n: int | None = None) -> str:
    """Give XLA:CPU ``n`` devices (default: one per core) by appending
    ``--xla_force_host_platform_device_count=n`` to ``XLA_FLAGS``; returns (and stores in
    :data:`devices_status`) what happened. ``vacjax --cpu-devices N`` calls it.

    Why: one XLA:CPU device runs a batched closed loop on ~1.2 cores of two (its intra-op
    threads split each small fusion), while the batch sharded over one device per core keeps
    every core busy (``gen3_planar3``, batch 4096, 2-core CPU: 1.33–1.39 M → 2.84 M steps/s).
    The sweeps, the paper's metrics calls and the benchmark shard their batch over the local
    devices. A planar sweep gives one device's bits (every device runs the one-device loop over
    the same lanes); a 7-DoF sweep, the paper's metrics calls and a tuning batch agree with one
    device's to float32 rounding only, so it is a choice and not the default (a sweep store's
    fingerprint holds ``XLA_FLAGS``: a resume under another count is refused, as under any
    other flag). A count of the user's own (``XLA_FLAGS`` or
    ``JAX_NUM_CPU_DEVICES``) is never touched, nor one that comes after a backend started; GPU
    and TPU runs are unaffected."""
    global devices_status
    flags = os.environ.get("XLA_FLAGS", "")
    n = host_cores() if n is None else n
    if user_sets_device_count():
        devices_status = "user"
    elif n <= 1:
        devices_status = "one-core"
    elif backend_started():
        devices_status = "too-late"
    else:
        os.environ["XLA_FLAGS"] = f"{flags} --{DEVICES_FLAG}={n}".strip()
        devices_status = "applied"
    return devices_status
