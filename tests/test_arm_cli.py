"""Every command on a user's arm, through the CLI, from a temporary directory outside the
repository: arms written for the tests in MuJoCo Menagerie's style (meshes referenced but absent,
position servos with ctrlrange/forcerange, a home keyframe, a 2-finger gripper) and a ROS-style
URDF (fixed links, package:// meshes, effort limits). The planar arm runs every command in the
default run; the 6-DoF ones load, report and export there and simulate under -m slow (a 6-D
closed loop compiles for ~60 s on 2 cores)."""

from __future__ import annotations

import json
import math
import pathlib
import shutil

import numpy as np
import pytest
import yaml

from vacjax import cli

MODELS = pathlib.Path(__file__).parent / "models"
Q_UR = "[0.3,-1.2,1.5,-1.9,-1.57,0.4]"
ARMS = {  # file, the --set lines that name the site/task/posture
    "planar": ("arm3_planar_menagerie_style.xml",
               ["model.site=grip_site", "model.task=planar"]),
    "spatial": ("arm6_menagerie_style.xml", ["model.site=pinch"]),
    "urdf": ("arm6_ros.urdf", ["model.site=tool0", f"model.q0={Q_UR}"]),
}
# The exact-model closed loop follows its admittance velocity to this RMS (m/s) on a leading
# scenario (the file's joint friction, unknown to the controller, switched off).
TRACK_TOL = 1e-3
SHORT = ["sim.duration=0.4", "metrics.transient=0.1"]


@pytest.fixture(scope="module")
def arms(tmp_path_factory):
    folder = tmp_path_factory.mktemp("user_arms")
    return {k: (shutil.copy(MODELS / f, folder / f), sets) for k, (f, sets) in ARMS.items()}


def _sets(arm, extra=()):
    path, sets = arm
    return [x for s in [f"sim.model={path}", *sets, *extra] for x in ("--set", s)]


@pytest.mark.parametrize("kind", sorted(ARMS))
def test_arm_command_reads_the_file(arms, kind, capsys):
    path, sets = arms[kind]
    opts = {s.split("=")[0]: s.split("=", 1)[1] for s in sets}
    argv = ["--no-cache", "arm", str(path), "--site", opts["model.site"], "--json"]
    if "model.task" in opts:
        argv += ["--task", opts["model.task"]]
    if "model.q0" in opts:
        argv += ["--q0", opts["model.q0"].strip("[]")]
    assert cli.main(argv) == 0
    cap = capsys.readouterr()
    info = json.loads(cap.out)
    n = 3 if kind == "planar" else 6
    assert len(info["chain_joints"]) == n
    assert info["kinematics"].startswith("chain")  # fixed links fused: the fast path
    assert all(v > 0 for v in info["torque_limits_Nm"].values())
    src = set(info["torque_limit_sources"].values())
    assert src == ({"actuatorfrcrange"} if kind == "urdf" else {"forcerange"})
    if kind != "urdf":
        assert len(info["held_joints"]) == 2  # the gripper's fingers
        assert "servos" in cap.err  # position actuators warned about
    assert "mesh geom" in cap.err  # what the dynamics-only load skipped, said once
    assert info["manipulability"] > 1e-3
    b = info["suggested_bounds"]
    assert len(b["delta_H"]) == n and all(math.isfinite(x) and x >= 0 for x in b["delta_H"])
    assert set(info["commands"].values()) == {"yes"}
    if kind == "urdf":
        assert info["base_link"] == "base_link_inertia"  # the parent of the first chain joint


def test_planar_arm_simulate_every_output(arms, tmp_path, capsys):
    import xarray as xr

    out = tmp_path / "sim"
    # named like a shipped model: its outputs must still be the file's (joint names, hash)
    arm = (shutil.copy(arms["planar"][0], tmp_path / "gen3_planar3.xml"), arms["planar"][1])
    # the persistent compilation cache as the CLI uses it: the program depends on the file's
    # contents, not its path, so a warm cache skips the ~35 s compile
    assert cli.main(["simulate", *_sets(arm, SHORT + [
        "plant.mass_error_scale=0", "plant.friction_viscous=[]"]),
        "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    m = summary["metrics"]
    assert all(m[k] is not None for k in ("vel_rmse", "vel_max_abs", "chatter_tv"))
    assert m["diverged"] == 0 and m["vel_rmse"] < TRACK_TOL
    assert summary["files"]["model"]["path"] == str(arm[0])
    assert len(summary["files"]["model"]["sha256"]) == 64
    assert "bounds" in summary["arm"]["chosen"]
    ds = xr.open_dataset(out / "trajectory.nc", engine="h5netcdf")
    assert list(ds.joint.values) == ["j1", "j2", "j3"]  # the file's names, not a shipped arm's
    assert np.isfinite(ds["xdot"].values).all()
    assert (out / "figure.png").stat().st_size > 1000
    np.testing.assert_allclose(ds["q"].values[0], [0.0, 1.6, 0.8], atol=1e-3)  # home keyframe


SWEEP = """[sweep]
scenario = "paper-fig8-leading"
instances = 2
seed = 1
chunk = 2
[config]
sim.duration = 0.3
metrics.transient = 0.05
[axes]
"plant.mass_error_scale" = [0.0, 1.0]
"controller.delta_scale" = [0.5, 1.0]
"""


@pytest.mark.parametrize("kind", ["planar", pytest.param("spatial", marks=pytest.mark.slow),
                                  pytest.param("urdf", marks=pytest.mark.slow)])
def test_arm_sweep_report_heatmap_verify(arms, kind, tmp_path, capsys):
    spec = tmp_path / "arm.toml"
    spec.write_text(SWEEP if kind == "planar" else
                    SWEEP.replace("paper-fig8-leading", "gen3-spatial-leading"))
    store = tmp_path / "arm.zarr"
    assert cli.main(["sweep", str(spec), *_sets(arms[kind]),
                     "--out", str(store), "--no-progress"]) == 0
    from vacjax.studies import sweep

    ds = sweep.open_store(store)
    assert np.isfinite(ds["vel_rmse"].values).all()
    fp = json.loads(ds.attrs["fingerprint"])
    assert fp["dynamics"] == [f"{arms[kind][0]}:chain"]
    assert list(fp["files"]) == [f"model:{arms[kind][0]}"]  # with its sha256
    assert cli.main(["--no-cache", "report", str(store), "--metrics", "vel_rmse"]) == 0
    png = tmp_path / "h.png"
    assert cli.main(["--no-cache", "heatmap", str(store), "--x", "plant.mass_error_scale",
                     "--y", "controller.delta_scale", "--metric", "vel_rmse",
                     "--out", str(png)]) == 0
    assert png.stat().st_size > 1000
    assert cli.main(["--no-cache", "verify", str(store)]) == 0


@pytest.mark.parametrize("kind", sorted(ARMS))
def test_export_ros2_on_user_arm(arms, kind, tmp_path):
    out = tmp_path / "adm.yaml"
    assert cli.main(["--no-cache", "export-ros2", "--scenario",
                     "gen3-spatial-leading" if kind != "planar" else "paper-fig8-leading",
                     *_sets(arms[kind], ["model.payload=0.5"]), "--out", str(out)]) == 0
    p = yaml.safe_load(out.read_text())["admittance_controller"]["ros__parameters"]
    n = 3 if kind == "planar" else 6
    assert len(p["joints"]) == n
    assert p["kinematics"]["base"] == {"planar": "world", "spatial": "base",
                                       "urdf": "base_link_inertia"}[kind]
    assert p["gravity_compensation"]["CoG"]["force"] == pytest.approx(0.5 * 9.81)
    assert 0 < p["ft_sensor"]["filter_coefficient"] <= 1 and p["kinematics"]["alpha"] > 0
    assert "leading-mode" in out.read_text() or "human-leading" in out.read_text()


BAD = {
    "missing": (None, "file not found"),
    "unparsable": ("<mujoco><worldbody><body>", "does not parse"),
    "mesh-only body": ("""<mujoco><asset><mesh name="m" file="absent.stl"/></asset><worldbody>
      <body name="a"><joint name="j" axis="0 0 1"/><geom type="mesh" mesh="m"/>
      <site name="handle"/></body></worldbody></mujoco>""", "no <inertial>"),
    "site not on the chain": ("""<mujoco><worldbody><site name="handle"/><body name="a">
      <joint axis="0 0 1"/><geom size=".05" mass="1"/></body></worldbody></mujoco>""",
                              "which no joint moves"),
    "closed loop": ("""<mujoco><worldbody><body name="a"><joint axis="0 0 1"/>
      <geom size=".05" mass="1"/><site name="handle" pos=".2 0 0"/></body></worldbody>
      <equality><connect body1="a" body2="world" anchor=".2 0 0"/></equality></mujoco>""",
                    "closed loop"),
    "free joint": ("""<mujoco><worldbody><body name="a"><freejoint/><geom size=".05" mass="1"/>
      <site name="handle"/></body></worldbody></mujoco>""", "free joint"),
    "ball joint": ("""<mujoco><worldbody><body name="a"><joint type="ball"/>
      <geom size=".05" mass="1"/><site name="handle"/></body></worldbody></mujoco>""",
                   "ball joint"),
    "missing site": ("""<mujoco><worldbody><body name="a"><joint axis="0 0 1"/>
      <geom size=".05" mass="1"/><site name="tip" pos=".2 0 0"/></body></worldbody></mujoco>""",
                     "sites: tip"),  # the available sites are listed
    "negative limit": ("""<mujoco><worldbody><body name="a"><joint name="j" axis="0 0 1"/>
      <geom size=".05" mass="1"/><site name="handle" pos=".2 0 0"/></body></worldbody>
      <actuator><motor joint="j" ctrlrange="-3 -0.07"/></actuator></mujoco>""", "limit <= 0"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_arm_file_one_line_exit_2(case, tmp_path, capsys):
    text, needle = BAD[case]
    f = tmp_path / "arm.xml"
    if text is not None:
        f.write_text(text)
    out = tmp_path / "out"
    for argv in (["simulate", "--set", f"sim.model={f}", "--set", "model.task=planar",
                  "--out", str(out)], ["arm", str(f), "--task", "planar"]):
        assert cli.main(["--no-cache", *argv]) == 2, case
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0] and str(f) in err[0], err
        assert not out.exists()


# paper-fig5-proposed: no acceleration feedback, which the computed-torque law does not take
COMPARE = SWEEP.replace('"controller.delta_scale" = [0.5, 1.0]\n', "").replace(
    "paper-fig8-leading", "paper-fig5-proposed") + """
[compare]
baseline = "smc"
metrics = ["vel_rmse", "chatter_tv"]
bootstrap = 100

[[compare.law]]
label = "smc"
"controller.law" = "smc"

[[compare.law]]
label = "admittance-ct"
"controller.law" = "admittance-ct"
"""


@pytest.mark.slow
def test_planar_arm_compare(arms, tmp_path):
    spec = tmp_path / "cmp.toml"
    spec.write_text(COMPARE)
    out = tmp_path / "cmp"
    assert cli.main(["compare", str(spec), *_sets(arms["planar"]), "--out", str(out),
                     "--no-progress"]) == 0
    assert "admittance-ct" in (out / "REPORT.md").read_text()


@pytest.mark.slow
def test_planar_arm_tune(arms, tmp_path):
    import tomllib

    tiny = (pathlib.Path(__file__).resolve().parents[1] / "sweeps" / "tune_tiny.toml")
    raw = tiny.read_text()
    for line in ('"plant.true_masses" = [3.70, 1.61, 1.75]\n',
                 '"plant.model_masses" = [2.3, 1.61, 0.65]\n'):
        raw = raw.replace(line, "")
    raw = raw.replace("steps = 6", "steps = 2").replace("batch = 4", "batch = 2")
    path, sets = arms["planar"]
    raw = raw.replace("[config]\n", f'[config]\n"sim.model" = "{path}"\n' + "".join(
        f'"{s.split("=")[0]}" = "{s.split("=")[1]}"\n' for s in sets))
    tomllib.loads(raw)
    spec = tmp_path / "tune.toml"
    spec.write_text(raw)
    out = tmp_path / "tune"
    assert cli.main(["--no-cache", "tune", str(spec), "--out", str(out), "--no-progress"]) == 0
    assert any(out.iterdir())


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["spatial", "urdf"])
def test_spatial_arm_simulate_tracks(arms, kind, tmp_path):
    out = tmp_path / "sim"
    assert cli.main(["--no-cache", "simulate", "--scenario", "gen3-spatial-leading",
                     *_sets(arms[kind], SHORT + ["plant.mass_error_scale=0",
                                                 "plant.friction_viscous=[]",
                                                 "plant.friction_coulomb=[]"]),
                     "--out", str(out)]) == 0
    m = json.loads((out / "summary.json").read_text())["metrics"]
    assert m["diverged"] == 0 and m["vel_rmse"] < TRACK_TOL
    assert (out / "trajectory.nc").exists() and (out / "figure.png").exists()
