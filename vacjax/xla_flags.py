"""XLA:CPU settings vacjax applies by default: ``--xla_cpu_use_fusion_emitters=false``,
``--xla_cpu_experimental_ynn_fusion_type=`` (no YNNPACK library fusions) and, from jaxlib 0.12,
``--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=0`` (no small-loop kernels).

Why the first: with the emitters on (jaxlib 0.10's default) XLA:CPU compiles some long
elementwise fusions of MJX's general kinematics into kernels that run thousands of times slower
than the classic elemental emitter (docs/xla_cpu_fusion_emitters.md has the measurements and a
reproducer). Why the second: jaxlib 0.10 hands reductions such as a force profile's sum over its
knots (a (batch, 15, 3) → (batch, 3) reduce) to YNNPACK, whose kernel takes an eighth of the
planar step on the CPU; XLA's own loop emitter does the same reduce in a quarter of the time
(``gen3_planar3``'s closed loop runs ~1.3× faster without the library fusions; the 7-DoF arm's is
unchanged). Why the third: jaxlib 0.12 outlines a loop whose bytes it judges small — the whole
closed-loop scan of a small batch — into one kernel, and LLVM then takes minutes over the 7-DoF
step inlined whole (gen3, 2-core CPU, jaxlib 0.12.1: compile 323 s at batch 8 and 234 s at 256,
27 s and 35 s without; jaxlib 0.10.2 compiles it in 26–38 s either way and its small-loop
kernels run the planar loop faster, so it is not set there). The settings exist only as flags,
and XLA reads ``XLA_FLAGS`` once, when the process's first backend starts, so :func:`apply`
must run before that; ``import vacjax`` calls it.

Safety rules, for each setting on its own:

* XLA aborts the process on a flag it does not know, so a flag is added only under a jaxlib
  whose XLA registers it: :data:`KNOWN` lists, per flag, the jaxlib releases that do, read off
  the flag tables of the published jaxlib wheels (0.7.0 to 0.12.1; a PJRT plugin such as
  ``jax_plugins/xla_cuda12`` is released with the jaxlib of its version). Under a jaxlib newer
  than :data:`NEWEST_CHECKED`'s series nothing is added (status ``untested``): a release that
  dropped a flag would abort. The version is read from the package metadata, without importing
  jaxlib or reading its libraries.
* A setting of the user's own (any value, or a bare ``--flag``) is never touched, and other
  flags are kept: the settings are appended.
* If a backend already started before :func:`apply` ran, the settings cannot take effect in
  this process; :func:`apply` says so once with a :class:`RuntimeWarning` (and does not change
  ``XLA_FLAGS``, which would then describe a setting that is not in effect).

All three belong to XLA's CPU compiler only: GPU and TPU compilations ignore them (a backend
option named ``xla_…`` is not passed on to LLVM). ``xla_backend_extra_options`` is one map, so
a value of the user's own is left whole and nothing is added. They change the CPU programs'
fusion and so their float32 rounding: a result written under other settings (a sweep store's
fingerprint records ``XLA_FLAGS``) is not resumed under these.
"""

from __future__ import annotations

import os
import re
import sys
import warnings

FLAG = "xla_cpu_use_fusion_emitters"
YNN_FLAG = "xla_cpu_experimental_ynn_fusion_type"
# a comma-separated map of backend options: any value of the user's own wins whole
BACKEND_FLAG = "xla_backend_extra_options"
SMALL_LOOPS = "xla_cpu_small_while_loop_byte_threshold=0"
# (flag, value) in the order they are appended; an empty value clears a list-valued flag
DEFAULTS = ((FLAG, "false"), (YNN_FLAG, ""), (BACKEND_FLAG, SMALL_LOOPS))
# the first jaxlib a setting is applied under (status 'not-needed' before it): measured ones only
SINCE = {BACKEND_FLAG: (0, 12)}
SETTING = f"--{FLAG}=false"


def _user_sets(flag: str, flags: str) -> bool:
    return re.search(rf"(^|\s)--{flag}(=|\s|$)", flags) is not None


# What :func:`apply` found for each flag of :data:`DEFAULTS`, for provenance: 'applied', 'user'
# (the user's XLA_FLAGS sets it), 'unsupported' (this jaxlib's XLA does not know the flag),
# 'untested' (a jaxlib newer than :data:`NEWEST_CHECKED`'s series), 'not-needed' (a jaxlib
# older than :data:`SINCE` names), 'too-late' (a backend had started).
# ``status`` is the fusion emitters' entry.
statuses: dict[str, str] = {}
status: str | None = None
_warned = False


# jaxlib releases whose XLA registers each flag, [first, end) (end None: through the newest
# checked), read off the NUL-terminated names in the published wheels' flag tables: the fusion
# emitters' flag is gone from 0.11.1, YNNPACK's came in 0.8.1.
KNOWN: dict[str, tuple[tuple[int, ...], tuple[int, ...] | None]] = {
    FLAG: ((0, 7), (0, 11, 1)),
    YNN_FLAG: ((0, 8, 1), None),
    BACKEND_FLAG: ((0, 7), None),
}
NEWEST_CHECKED = (0, 12, 1)


def flag_known(flag: str = FLAG, version: tuple[int, ...] | None = None) -> bool:
    """True where the installed jaxlib (or ``version``) registers ``--flag`` (:data:`KNOWN`);
    False for a jaxlib newer than :data:`NEWEST_CHECKED`'s series, whose flags are not known."""
    version = jaxlib_version() if version is None else version
    if not version or version[:2] > NEWEST_CHECKED[:2]:
        return False
    first, end = KNOWN[flag]
    return first <= version and (end is None or version < end)


def jaxlib_version() -> tuple[int, ...]:
    """The installed jaxlib's version as integers (``0.12.1`` → (0, 12, 1)), read without
    importing it; () where it is not installed."""
    from importlib import metadata

    try:
        text = metadata.version("jaxlib")
    except metadata.PackageNotFoundError:
        return ()
    m = re.match(r"\d+(?:\.\d+)*", text)  # 0.12.1.dev20261201 → (0, 12, 1)
    return tuple(int(p) for p in m.group().split(".")) if m else ()


def backend_started() -> bool:
    """Whether this process already created an XLA backend (XLA_FLAGS is read then)."""
    xb = sys.modules.get("jax._src.xla_bridge")
    return bool(getattr(xb, "_backends", None))


def apply() -> dict[str, str]:
    """Append each setting of :data:`DEFAULTS` to ``XLA_FLAGS`` where it is safe and the user
    did not choose; returns (and stores in :data:`statuses`) what happened, flag by flag."""
    global status, _warned
    flags = os.environ.get("XLA_FLAGS", "")
    found, add = {}, []
    version = jaxlib_version()
    for flag, value in DEFAULTS:
        if _user_sets(flag, flags):
            found[flag] = "user"
        elif version < SINCE.get(flag, ()):
            found[flag] = "not-needed"
        elif version[:2] > NEWEST_CHECKED[:2]:
            found[flag] = "untested"
        elif not flag_known(flag, version):
            found[flag] = "unsupported"
        elif backend_started():
            found[flag] = "too-late"
        else:
            found[flag] = "applied"
            add.append(f"--{flag}={value}")
    late = [f"--{f}={v}" for f, v in DEFAULTS if found[f] == "too-late"]
    if late and not _warned:
        _warned = True
        warnings.warn(
            "vacjax: a JAX backend started before `import vacjax`, so "
            f"{' '.join(late)} (XLA:CPU's fast path for vacjax's programs) cannot take effect in "
            "this process; import vacjax first or set it in XLA_FLAGS yourself",
            RuntimeWarning, stacklevel=3,
        )
    if add:
        os.environ["XLA_FLAGS"] = " ".join([flags] + add).strip()
    statuses.clear()
    statuses.update(found)
    status = found[FLAG]
    return dict(found)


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
