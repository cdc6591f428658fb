"""Recorded force data (force.profile = "file"): a CSV of a built-in profile reproduces that
profile's trajectory, per-instance warp and scale act on it as on the built-in profiles, and bad
files fail at load with one line naming the file."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import vacjax
from vacjax.setup import randomize
from vacjax.setup import profiles
from vacjax.sim import forces

STEP = {"value": -8.0, "t0": 0.02, "rise": 0.03}
BASE = {"sim.model": "planar2", "sim.duration": 0.15, "sim.record_every": 1}
# The CSV holds the built-in profile's float64 values at the step times; the run is float32, so
# only the last bits of the force (float32 step times: the built-in ramp starts ~1e-7 of its
# height early) and what they do over 150 steps may differ.
TRAJ_RTOL, TRAJ_ATOL_FRAC = 1e-5, 1e-5  # atol as a fraction of the signal's peak


def _write_csv(path, times, fx, extra=""):
    lines = ["t, fx, tz" + extra] + [f"{float(t)!r}, {float(f)!r}, 0.0" for t, f in zip(times, fx)]
    path.write_text("\n".join(lines) + "\n")
    return str(path)


def _builtin_samples(times):
    with jax.enable_x64(True):
        p = profiles.make_profile("step", 2, axis=0, **STEP)
        return [float(forces.evaluate(p, t)[0]) for t in times]


@pytest.fixture(scope="module")
def csv_file(tmp_path_factory):
    times = np.arange(0, 151) * 1e-3
    return _write_csv(tmp_path_factory.mktemp("f") / "push.csv", times, _builtin_samples(times))


def test_csv_reproduces_builtin_trajectory(csv_file):
    a = vacjax.load_config(None, overrides={**BASE, "force.profile": "step", "force.params": STEP})
    b = vacjax.load_config(None, overrides={**BASE, "force.profile": "file", "force.file": csv_file})
    (ma, ta), (mb, tb) = (vacjax.simulate_batch(*vacjax.from_config(c)) for c in (a, b))
    for key in ("x", "xdot", "f_h", "tau"):
        atol = TRAJ_ATOL_FRAC * float(np.abs(np.asarray(ta[key])).max())
        np.testing.assert_allclose(tb[key], ta[key], rtol=TRAJ_RTOL, atol=atol, err_msg=key)
    assert np.abs(np.asarray(ta["x"])[-1, 0] - np.asarray(ta["x"])[0, 0]) > 1e-4  # it moved
    # both ~1e-7 m/s (exact model): equal to float32 rounding of that error
    np.testing.assert_allclose(mb["vel_rmse"], ma["vel_rmse"], rtol=1e-4, atol=1e-8)


def test_csv_is_resampled_to_the_step(tmp_path):
    """A coarse (10 ms) recording is interpolated linearly to every 1 ms step."""
    f = _write_csv(tmp_path / "coarse.csv", [0.0, 0.01, 0.02], [0.0, -2.0, -2.0])
    p = profiles.file_profile(f, ("x", "z"), 1e-3, 0.05)
    got = np.array([forces.evaluate(p, k * 1e-3)[0] for k in range(0, 50)])
    want = np.interp(np.arange(50) * 1e-3, [0.0, 0.01, 0.02], [0.0, -2.0, -2.0])
    np.testing.assert_allclose(got, want, atol=1e-6)


def test_warp_and_scale_act_as_on_builtin_profiles(csv_file):
    """[random] force = "perturb" on a file profile: each instance's push is scaled by 1 + ε,
    |ε| ≤ amplitude jitter, and its edge moves by at most the time jitter (the warp of
    profiles.perturb_profile, applied to the samples)."""
    tj, aj = 0.01, 0.2
    dist = {"force": "perturb", "force_time_jitter": tj, "force_amplitude_jitter": aj}
    cfg = vacjax.load_config(None, overrides={**BASE, "force.profile": "file", "force.file": csv_file})
    prof = randomize.draw_batch(cfg, dist, jax.random.split(jax.random.key(3), 8)).profile
    ts = jnp.arange(0, 150) * 1e-3
    f = np.asarray(jax.vmap(lambda p: jax.vmap(lambda t: forces.evaluate(p, t))(ts))(prof))[..., 0]
    nominal = np.asarray(_builtin_samples(np.asarray(ts, np.float64)))
    ratio = f[:, -1] / nominal[-1]
    assert np.all(np.abs(ratio - 1) <= aj + 1e-6) and np.ptp(ratio) > 0.01

    def half_time(x):  # first time the push passes half its final value, s
        return float(ts[np.argmax(np.abs(x) >= 0.5 * abs(x[-1]))])

    shifts = np.array([half_time(fi) for fi in f]) - half_time(nominal)
    assert np.all(np.abs(shifts) <= tj + 2e-3) and np.ptp(shifts) > 0  # ± one sample


@pytest.mark.parametrize(
    "content, needle",
    [
        (None, "file not found"),
        ("t, fx\n0, 1\n", "at least two samples"),
        ("time, fx\n0, 1\n1, 2\n", "expected a 't' column"),
        ("t, fq\n0, 1\n1, 2\n", "unknown: ['fq']"),
        ("t, fx\n0, 1\n1, nan\n", "NaN or infinite value in column 'fx'"),
        ("t, fx\n0, 1\n1, 2\n0.5, 3\n", "time not increasing at data row 3"),
        ("t, fx\n0, 1\n1, abc\n", "not a number"),
        ("t, ty\n0, 1\n1, 2\n", "no column for the model's task axes"),
        (b"\xff\xfe\x00t", "unreadable"),
    ],
)
def test_bad_files_fail_at_load(tmp_path, content, needle):
    f = tmp_path / "bad.csv"
    if isinstance(content, bytes):
        f.write_bytes(content)
    elif content is not None:
        f.write_text(content)
    with pytest.raises(vacjax.ConfigError) as e:
        vacjax.load_config(None, overrides={**BASE, "force.profile": "file", "force.file": str(f)})
    msg = str(e.value)
    assert needle in msg and "bad.csv" in msg and "\n" not in msg, msg


def test_file_profile_needs_a_file():
    with pytest.raises(vacjax.ConfigError, match="force.file"):
        vacjax.load_config(None, overrides={**BASE, "force.profile": "file"})


WRENCH_MSGDEF = """std_msgs/Header header
geometry_msgs/Wrench wrench
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
================================================================================
MSG: geometry_msgs/Wrench
Vector3 force
Vector3 torque
================================================================================
MSG: geometry_msgs/Vector3
float64 x
float64 y
float64 z
"""


def _write_bag(path, times, fx, t_offset_ns=1_700_000_000_123_456_789):
    writer_mod = pytest.importorskip("mcap_ros2.writer")
    with open(path, "wb") as f:
        w = writer_mod.Writer(f)
        schema = w.register_msgdef("geometry_msgs/msg/WrenchStamped", WRENCH_MSGDEF)
        for t, v in zip(times, fx):
            ns = t_offset_ns + int(round(t * 1e9))
            sec, nanosec = divmod(ns, 1_000_000_000)
            msg = {"header": {"stamp": {"sec": sec, "nanosec": nanosec},
                              "frame_id": "ft"},
                   "wrench": {"force": {"x": v, "y": 0.0, "z": 0.0},
                              "torque": {"x": 0.0, "y": 0.0, "z": 0.0}}}
            w.write_message("/ft/wrench", schema, msg, log_time=ns, publish_time=ns)
        w.finish()
    return str(path)


def test_mcap_bag_equals_csv(tmp_path, csv_file):
    """A WrenchStamped bag of the same samples (epoch stamps) gives the CSV's table."""
    times = np.arange(0, 151) * 1e-3
    bag = _write_bag(tmp_path / "push.mcap", times, _builtin_samples(times))
    a = profiles.file_profile(csv_file, ("x", "z"), 1e-3, 0.15)
    b = profiles.file_profile(bag, ("x", "z"), 1e-3, 0.15, "/ft/wrench")
    slope = abs(STEP["value"]) / STEP["rise"]  # N/s: a 1 ns stamp rounding moves f by slope·1e-9
    np.testing.assert_allclose(b.table, a.table, atol=slope * 1e-8)
    with pytest.raises(vacjax.ConfigError, match="force.topic = '/other'"):
        profiles.file_profile(bag, ("x", "z"), 1e-3, 0.15, "/other")
    bad = tmp_path / "broken.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n garbage")
    with pytest.raises(vacjax.ConfigError, match="broken.mcap.*unreadable bag"):
        profiles.file_profile(str(bad), ("x", "z"), 1e-3, 0.15)
