"""vacjax's XLA:CPU settings (fusion emitters off, no YNNPACK library fusions, no small-loop
kernels from jaxlib 0.12): in effect after
``import vacjax`` in a fresh interpreter, never over a user's own choice, and reported when they
came too late.

Each check runs in a subprocess (XLA reads XLA_FLAGS once per process) and reads the
``*.debug_options`` file XLA dumps for a compiled program: the options actually in effect, not
just the environment variable."""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys

import pytest

from vacjax import xla_flags

ROOT = pathlib.Path(__file__).resolve().parents[1]

PROBE = """
import sys, warnings
warnings.simplefilter("always")
if sys.argv[1] == "late":
    import jax
    jax.devices()  # starts the CPU backend before vacjax is imported
import vacjax
import jax, jax.numpy as jnp
jax.jit(lambda x: jnp.sin(x) * 2.0).lower(jnp.ones(8)).compile()
# a force profile's knot sum: jaxlib 0.10 makes this reduce a YNNPACK fusion by default
x, w = jnp.ones((4096, 15, 3)), jnp.ones((4096, 15))
hlo = jax.jit(lambda x, w: jnp.sum(w[:, :, None] * x, axis=1)).lower(x, w).compile().as_text()
from vacjax import xla_flags
print("STATUS", xla_flags.status)
print("YNN", xla_flags.statuses.get(xla_flags.YNN_FLAG), hlo.count("__ynn"))
"""


def _probe(tmp_path, xla_flags_env: str, mode: str = "fresh"):
    dump = tmp_path / "dump"
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["XLA_FLAGS"] = f"{xla_flags_env} --xla_dump_to={dump}".strip()
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    r = subprocess.run([sys.executable, "-c", PROBE, mode], env=env, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    status = [ln.split()[1] for ln in r.stdout.splitlines() if ln.startswith("STATUS")][0]
    options = "".join(p.read_text() for p in dump.glob("*.debug_options"))
    assert options, "XLA dumped no debug options"
    if mode == "ynn":
        ynn = [ln.split()[1:] for ln in r.stdout.splitlines() if ln.startswith("YNN")][0]
        return ynn[0], int(ynn[1])
    return status, options, r.stderr


needs_flag = pytest.mark.skipif(not xla_flags.flag_known(),
                                reason="this jaxlib does not know the flag")


@needs_flag
def test_in_effect_in_a_fresh_interpreter(tmp_path):
    status, options, _ = _probe(tmp_path, "")
    assert status == "applied"
    assert f"{xla_flags.FLAG}: false" in options


@needs_flag
def test_other_user_flags_are_kept(tmp_path):
    status, options, _ = _probe(tmp_path, "--xla_cpu_enable_fast_math=true")
    assert status == "applied"
    assert f"{xla_flags.FLAG}: false" in options
    assert "xla_cpu_enable_fast_math: true" in options


@needs_flag
def test_users_true_wins(tmp_path):
    status, options, _ = _probe(tmp_path, f"--{xla_flags.FLAG}=true")
    assert status == "user"
    assert f"{xla_flags.FLAG}: false" not in options  # true is XLA's default: not dumped


@needs_flag
def test_started_backend_is_reported(tmp_path):
    status, options, err = _probe(tmp_path, "", mode="late")
    assert status == "too-late"
    assert "cannot take effect" in err and err.count("cannot take effect") == 1
    assert f"{xla_flags.FLAG}: false" not in options


needs_ynn_flag = pytest.mark.skipif(not xla_flags.flag_known(xla_flags.YNN_FLAG),
                                    reason="this jaxlib does not know the YNNPACK flag")


@needs_ynn_flag
def test_no_ynnpack_fusions_by_default_and_the_users_choice_wins(tmp_path):
    assert _probe(tmp_path / "default", "", mode="ynn") == ("applied", 0)
    status, fusions = _probe(tmp_path / "user", f"--{xla_flags.YNN_FLAG}=reduce", mode="ynn")
    assert status == "user" and fusions > 0  # the reduce is YNNPACK's again


def _apply_here(monkeypatch, flags: str) -> dict[str, str]:
    """apply() in this process, as if no backend had started, without keeping what it did."""
    for name in ("status", "statuses", "_warned"):
        monkeypatch.setattr(xla_flags, name, getattr(xla_flags, name))
    monkeypatch.setattr(xla_flags, "statuses", {})
    monkeypatch.setattr(xla_flags, "backend_started", lambda: False)
    monkeypatch.setenv("XLA_FLAGS", flags)
    return xla_flags.apply()


def test_user_setting_is_recognised_in_every_spelling(monkeypatch):
    monkeypatch.setattr(xla_flags, "flag_known", lambda flag=None, version=None: True)
    monkeypatch.setattr(xla_flags, "jaxlib_version", lambda: (0, 12, 1))
    for flag, value in xla_flags.DEFAULTS:
        for flags in (f"--{flag}", f"--{flag}=true", f"-x --{flag}=0", f"--{flag}= -y"):
            found = _apply_here(monkeypatch, flags)
            assert found[flag] == "user"
            others = [f"--{f}={v}" for f, v in xla_flags.DEFAULTS if f != flag]
            assert os.environ["XLA_FLAGS"] == " ".join([flags] + others)
        assert not xla_flags._user_sets(flag, f"--{flag}_other=1 --x{flag}=1")
    assert _apply_here(monkeypatch, "") == {f: "applied" for f, _ in xla_flags.DEFAULTS}
    assert os.environ["XLA_FLAGS"] == " ".join(f"--{f}={v}" for f, v in xla_flags.DEFAULTS)


def test_unknown_flag_is_never_added(monkeypatch):
    monkeypatch.setattr(xla_flags, "flag_known", lambda flag=None, version=None: flag == xla_flags.FLAG)
    monkeypatch.setattr(xla_flags, "jaxlib_version", lambda: (0, 12, 1))
    found = _apply_here(monkeypatch, "--xla_dump_to=/nowhere")
    assert found == {xla_flags.FLAG: "applied", xla_flags.YNN_FLAG: "unsupported",
                     xla_flags.BACKEND_FLAG: "unsupported"}
    assert os.environ["XLA_FLAGS"] == f"--xla_dump_to=/nowhere {xla_flags.SETTING}"
    monkeypatch.setattr(xla_flags, "flag_known", lambda flag=None, version=None: False)
    assert set(_apply_here(monkeypatch, "--xla_dump_to=/nowhere").values()) == {"unsupported"}
    assert os.environ["XLA_FLAGS"] == "--xla_dump_to=/nowhere"


@pytest.mark.parametrize("version, status", [((0, 10, 2), "not-needed"), ((0, 11, 2), "not-needed"),
                                             ((0, 12, 0), "applied"), ((1, 0), "untested")])
def test_small_loop_kernels_are_turned_off_from_jaxlib_0_12(monkeypatch, version, status):
    monkeypatch.setattr(xla_flags, "flag_known", lambda flag=None, version=None: True)
    monkeypatch.setattr(xla_flags, "jaxlib_version", lambda: version)
    assert _apply_here(monkeypatch, "")[xla_flags.BACKEND_FLAG] == status
    setting = f"--{xla_flags.BACKEND_FLAG}={xla_flags.SMALL_LOOPS}"
    assert (setting in os.environ["XLA_FLAGS"].split()) is (status == "applied")
    # backend options of the user's own are left whole: no second map after them
    for own in (f"--{xla_flags.BACKEND_FLAG}=xla_cpu_small_while_loop_byte_threshold=65536",
                f"--{xla_flags.BACKEND_FLAG}=xla_cpu_disable_loop_unrolling=true"):
        assert _apply_here(monkeypatch, own)[xla_flags.BACKEND_FLAG] == "user"
        assert os.environ["XLA_FLAGS"].count(xla_flags.BACKEND_FLAG) == 1


@pytest.mark.parametrize("flag, version, known", [
    (xla_flags.FLAG, (0, 7, 0), True), (xla_flags.FLAG, (0, 11, 0), True),
    (xla_flags.FLAG, (0, 11, 1), False), (xla_flags.FLAG, (0, 12, 1), False),
    (xla_flags.YNN_FLAG, (0, 8, 0), False), (xla_flags.YNN_FLAG, (0, 8, 1), True),
    (xla_flags.YNN_FLAG, (0, 12, 1), True), (xla_flags.BACKEND_FLAG, (0, 12, 1), True),
    (xla_flags.BACKEND_FLAG, (0, 13, 0), False), (xla_flags.FLAG, (), False),
])
def test_a_flag_is_known_by_the_jaxlib_version(flag, version, known):
    # the release table read off the published wheels; a newer series than the newest checked
    # is not trusted with any flag (XLA aborts on one it does not know)
    assert xla_flags.flag_known(flag, version) is known


def test_a_jaxlib_newer_than_the_checked_ones_gets_no_setting(monkeypatch):
    monkeypatch.setattr(xla_flags, "jaxlib_version", lambda: (0, 13, 0))
    assert set(_apply_here(monkeypatch, "--xla_dump_to=/nowhere").values()) == {"untested"}
    assert os.environ["XLA_FLAGS"] == "--xla_dump_to=/nowhere"


def test_jaxlib_version_is_read_as_integers(monkeypatch):
    from importlib import metadata

    for text, expected in (("0.12.1", (0, 12, 1)), ("0.12.1.dev20261201", (0, 12, 1)),
                           ("1.0rc1", (1, 0)), ("unknown", ())):
        with monkeypatch.context() as m:
            m.setattr(metadata, "version", lambda name, t=text: t)
            assert xla_flags.jaxlib_version() == expected
    v = xla_flags.jaxlib_version()
    assert len(v) >= 2 and all(isinstance(p, int) for p in v)
    import jaxlib

    assert jaxlib.__version__.startswith(".".join(map(str, v)))


@pytest.mark.skipif(xla_flags.jaxlib_version() < xla_flags.SINCE[xla_flags.BACKEND_FLAG],
                    reason="small-loop kernels are kept before jaxlib 0.12")
def test_small_loop_kernels_off_in_a_fresh_interpreter(tmp_path):
    _, options, _ = _probe(tmp_path, "")
    assert "xla_cpu_small_while_loop_byte_threshold" in options


# --- one XLA:CPU device per core, for the vacjax command --------------------------------------

DEVICES_PROBE = """
import sys
from vacjax import xla_flags
if sys.argv[1] == "late":
    import jax
    jax.devices()
print("STATUS", xla_flags.apply_cpu_devices(int(sys.argv[2])))
import jax
print("DEVICES", jax.local_device_count())
"""


def _devices_probe(xla_flags_env: str, n: int, mode: str = "fresh", extra_env=None):
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_NUM_CPU_DEVICES")}
    env.update({"XLA_FLAGS": xla_flags_env, "JAX_PLATFORMS": "cpu", **(extra_env or {})})
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    r = subprocess.run([sys.executable, "-c", DEVICES_PROBE, mode, str(n)], env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    out = dict(ln.split()[:2] for ln in r.stdout.splitlines() if ln.split())
    return out["STATUS"], int(out["DEVICES"])


@pytest.mark.parametrize("flags, env, n, status, devices", [
    ("", {}, 3, "applied", 3),
    ("--xla_cpu_enable_fast_math=true", {}, 2, "applied", 2),
    ("--xla_force_host_platform_device_count=1", {}, 4, "user", 1),
    ("", {"JAX_NUM_CPU_DEVICES": "1"}, 4, "user", 1),
    ("", {}, 1, "one-core", 1),
])
def test_cpu_devices_one_per_core_unless_the_user_chose(flags, env, n, status, devices):
    assert _devices_probe(flags, n, extra_env=env) == (status, devices)


def test_cpu_devices_after_the_backend_started_change_nothing():
    assert _devices_probe("", 3, mode="late") == ("too-late", 1)


@pytest.mark.parametrize("flags, env, status, cores, hint", [
    ("", {}, None, 4, True),
    ("", {}, None, 1, False),  # one core: nothing idle
    ("", {}, "applied", 4, False),  # --cpu-devices N
    ("", {"JAX_NUM_CPU_DEVICES": "1"}, None, 4, False),
    ("--xla_force_host_platform_device_count=1", {}, None, 4, False),
])
def test_a_sweep_on_one_device_of_several_cores_suggests_all_cores(monkeypatch, flags, env,
                                                                   status, cores, hint):
    """`vacjax sweep` names `--cpu-devices 0` when it runs one XLA:CPU device with cores idle
    and the user chose no device count."""
    from vacjax.studies.sweep import command

    monkeypatch.setenv("XLA_FLAGS", flags)
    monkeypatch.delenv("JAX_NUM_CPU_DEVICES", raising=False)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    monkeypatch.setattr(xla_flags, "devices_status", status)
    monkeypatch.setattr(xla_flags, "host_cores", lambda: cores)
    assert command.idle_cores() is hint
