"""A user's own arm (sim.model = an MJCF/URDF path with a [model] table) on two arms the project
does not ship: Kinova Gen3 from Menagerie's body frames and inertials, and a UR5e from its
published DH parameters (tests/models/)."""

from __future__ import annotations

import pathlib

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import vacjax
from vacjax.plant import dynamics as plant_lib
from vacjax.plant import models
from vacjax.setup import randomize

HERE = pathlib.Path(__file__).parent / "models"
ARMS = {
    "gen3_menagerie": {"sim.model": str(HERE / "gen3_menagerie.xml"), "model.site": "pinch_site"},
    "ur5e_dh": {
        "sim.model": str(HERE / "ur5e_dh.xml"), "model.site": "flange",
        "model.q0": [0.3, -1.2, 1.5, -1.9, -1.57, 0.4],
    },
}
# Same tolerances as tests/test_plant.py: the two pipelines and MuJoCo C run the same algorithms
# in float64, so only summation order separates them.
TOL_MASS_MATRIX = 1e-10  # relative to max |H|
TOL_BIAS = 1e-9  # N·m
TOL_JACOBIAN = 1e-11  # m/rad
N_STATES = 8
TRACK_TOL = 1e-3  # m/s: the exact-model closed loop follows its admittance
# A push that starts at once, so a short horizon moves the arm (N on x).
PUSH = {"force.profile": "step", "force.params": {"value": -4.0, "t0": 0.02, "rise": 0.05}}


def _cfg(arm, scenario=None, **extra):
    return vacjax.load_config(scenario, overrides={**ARMS[arm], **extra})


def _mj_scaled(mj: mujoco.MjModel, links: np.ndarray, scale: np.ndarray) -> mujoco.MjModel:
    """A copy of the C model with link masses and inertias scaled (centre of mass kept)."""
    m = mj.__copy__()
    for b, s in zip(links, scale):
        m.body_mass[b] *= s
        m.body_inertia[b] *= s
    return m


@pytest.mark.parametrize("arm", sorted(ARMS))
@pytest.mark.parametrize("kinematics", ["chain", "mjx"])
def test_dynamics_equal_mujoco_c(arm, kinematics):
    """H(q), C q̇ + G and J of either path equal MuJoCo C, at nominal and scaled link masses."""
    cfg = _cfg(arm)
    spec = cfg.spec
    with jax.enable_x64(True):
        plant = plant_lib.load_plant(spec, kinematics)
        assert (plant.chain is not None) == (kinematics == "chain")
        mj = models.load_mj_model(spec)
        rng = np.random.default_rng(0)
        scale = rng.uniform(0.6, 1.6, plant.n_links)
        terms = jax.jit(lambda q, qd, s: plant_lib.state_terms(plant, q, qd, s[None]))
        for k in range(N_STATES):
            s = np.ones(plant.n_links) if k == 0 else scale
            m = _mj_scaled(mj, plant.link_bodies, s)
            d = mujoco.MjData(m)
            d.qpos[:] = rng.uniform(-np.pi, np.pi, m.nq)
            d.qvel[:] = rng.uniform(-2, 2, m.nv)
            mujoco.mj_forward(m, d)
            H = np.zeros((m.nv, m.nv))
            mujoco.mj_fullM(m, d, H)
            jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
            mujoco.mj_jacSite(m, d, jacp, jacr, m.site(spec.site).id)
            kin, (dyn,) = terms(d.qpos.copy(), d.qvel.copy(), jnp.asarray(s))
            np.testing.assert_allclose(dyn.H, H, atol=TOL_MASS_MATRIX * np.abs(H).max())
            np.testing.assert_allclose(dyn.bias, d.qfrc_bias, atol=TOL_BIAS)
            np.testing.assert_allclose(kin.J, np.vstack([jacp, jacr])[list(spec.rows)],
                                       atol=TOL_JACOBIAN)


@pytest.mark.slow
@pytest.mark.parametrize("arm", sorted(ARMS))
def test_exact_model_tracks_admittance(arm):
    """With the exact model (s = 0) the closed loop follows the admittance under a push (the 6-D
    gains of the shipped spatial scenario; the posture is the arm's own)."""
    cfg = _cfg(arm, "gen3-spatial-leading", **PUSH,
               **{"sim.duration": 0.4, "plant.mass_error_scale": 0.0, "sim.q0": []})
    setup, params, inst = vacjax.from_config(cfg, record_every=100)
    assert setup.model_spec == cfg.spec
    m, traj = vacjax.simulate_batch(setup, params, inst)
    assert not bool(m["diverged"])
    assert float(m["vel_rmse"]) < TRACK_TOL
    moved = np.abs(np.asarray(traj["x"])[-1, :3] - np.asarray(traj["x"])[0, :3]).max()
    assert moved > 1e-3  # m: the push did move the handle, so the bound is not vacuous


def test_link_randomisation_and_payload():
    """model.links picks the randomised bodies; the payload adds its mass to the plant."""
    links = ["forearm_link", "bracelet_link"]
    cfg = _cfg("gen3_menagerie", **{"model.links": links, "model.payload": 0.8})
    assert cfg.facts.n_links == 2
    np.testing.assert_allclose(cfg.facts.nominal_masses, [0.9302, 0.5])
    mj = models.load_mj_model(cfg.spec)
    base = models.load_mj_model(_cfg("gen3_menagerie").spec)
    assert mj.body_mass.sum() == pytest.approx(base.body_mass.sum() + 0.8)
    inst = randomize.draw_batch(cfg, {"true_mass_jitter": 0.3}, jax.random.split(jax.random.key(1), 4))
    assert inst.true_scale.shape == (4, 2)
    assert np.all(np.abs(np.asarray(inst.true_scale) - 1) <= 0.3) and np.ptp(inst.true_scale) > 0


NON_PARALLEL = """<mujoco><worldbody><body><joint name="a" axis="0 0 1"/><geom size=".05" mass="1"/>
  <body pos=".3 0 0"><joint name="b" axis="0 1 0"/><geom size=".05" mass="1"/>
  <site name="handle" pos=".3 0 0"/></body></body></worldbody></mujoco>"""
PLANAR = NON_PARALLEL.replace('axis="0 1 0"', 'axis="0 0 1"')


def test_planar_task_from_parallel_axes(tmp_path):
    f = tmp_path / "planar.xml"
    f.write_text(PLANAR)
    cfg = vacjax.load_config(None, overrides={"sim.model": str(f), "model.task": "planar"})
    assert cfg.spec.axes == ("x", "y") and cfg.spec.dynamics == "inverse"


@pytest.mark.parametrize(
    "text, extra, needle",
    [
        (None, {}, "file not found"),
        ("<mujoco><worldbody><body>", {}, "does not parse"),
        (PLANAR, {"model.site": "tip"}, "no site or body of that name"),
        (NON_PARALLEL, {"model.task": "planar"}, "not parallel"),
        (PLANAR, {"model.task": "spatial"}, "a 6-D task needs"),
        (PLANAR, {"model.task": "planar", "model.links": ["nope"]}, "no body 'nope'"),
        (PLANAR, {"model.task": "planar", "model.q0": [0.1]}, "expected 2 joint angles"),
    ],
)
def test_bad_models_fail_at_load(tmp_path, text, extra, needle):
    f = tmp_path / "arm.xml"
    if text is not None:
        f.write_text(text)
    with pytest.raises(vacjax.ConfigError) as e:
        vacjax.load_config(None, overrides={"sim.model": str(f), **extra})
    msg = str(e.value)
    assert needle in msg and "\n" not in msg
    assert "arm.xml" in msg or "model." in msg


def test_model_table_needs_a_path():
    with pytest.raises(vacjax.ConfigError, match="applies only to sim.model"):
        vacjax.load_config(None, overrides={"model.site": "tip"})


def test_urdf_through_mujocos_compiler():
    """A URDF loads through MuJoCo's URDF compiler; its fixed tool link stays addressable as the
    site, the planar task follows from the z joint axes, and the chain path's H and C q̇ + G equal
    MuJoCo C."""
    cfg = vacjax.load_config(None, overrides={
        "sim.model": str(HERE / "planar2_link.urdf"), "model.task": "planar", "model.site": "tip",
        "model.q0": [0.5, 1.0]})
    assert cfg.spec.axes == ("x", "y") and cfg.facts.nominal_masses == (2.0, 1.0)
    with jax.enable_x64(True):
        plant = plant_lib.load_plant(cfg.spec, "chain")
        mj = models.load_mj_model(cfg.spec)
        d = mujoco.MjData(mj)
        d.qpos[:], d.qvel[:] = [0.4, -1.1], [0.7, -0.3]
        mujoco.mj_forward(mj, d)
        H = np.zeros((2, 2))
        mujoco.mj_fullM(mj, d, H)
        kin, (dyn,) = plant_lib.state_terms(plant, jnp.asarray(d.qpos), jnp.asarray(d.qvel),
                                            jnp.ones((1, 2)))
        np.testing.assert_allclose(dyn.H, H, atol=TOL_MASS_MATRIX * np.abs(H).max())
        np.testing.assert_allclose(dyn.bias, d.qfrc_bias, atol=TOL_BIAS)
        np.testing.assert_allclose(kin.x, d.site_xpos[mj.site("tip").id][:2], atol=1e-12)


# The shipped gen3 and the same Gen3 written in Menagerie's style from the reference parameters
# (tests/models/gen3_menagerie_style.xml: servos, absent meshes, the FT-300 and handle lumped as
# a 0.57 kg payload at the handle's site) under one scenario, one posture and one set of bounds.
SAME_ARM = ["--scenario", "gen3-spatial-leading", "--set", "sim.duration=1.5",
            "--set", "sim.q0=[-0.1802,0.7932,0.0253,0.7952,-0.0113,1.5123,1.4084]",
            *[x for k, v in (("delta_H", 2.0), ("delta_H_rot", 0.01), ("delta_S", 1.0),
                             ("delta_S_rot", 0.01), ("delta_G", 2.0), ("delta_G_rot", 0.05))
              for x in ("--set", f"controller.{k}={v}")]]
MENAGERIE_STYLE = ["--set", f"sim.model={HERE / 'gen3_menagerie_style.xml'}",
                   "--set", "model.site=pinch_site", "--set", "model.payload=0.57"]
# Measured (2-core CPU, float32, 1.5 s): handle velocities agree to 4e-7 m/s (of 0.02 m/s),
# chatter_tv to 2e-6 relative (5.2607 N/s both), vel_rmse 2.1e-8 vs 2.9e-8 m/s (both float32
# rounding of exact tracking), joint torques to 0.026 N·m of a 22 N·m peak. The two differ only
# in how the sensor and handle are modelled (two distributed bodies vs a point mass at the site:
# 0.3 kg moved 6.9 cm outward, ~5e-4 kg·m² of rotational inertia dropped), which moves the torque
# the law asks for, not the admittance it tracks. Tolerances: ~20x the measured differences.
SAME_ARM_VEL = 1e-5  # m/s
SAME_ARM_RTOL = 1e-4  # chatter_tv
SAME_ARM_TAU = 0.01  # |Δτ| relative to the peak torque


@pytest.mark.slow
def test_shipped_gen3_and_menagerie_style_gen3_agree(tmp_path):
    import json
    import xarray as xr

    from vacjax import cli

    out = {}
    for name, extra in (("shipped", []), ("menagerie", MENAGERIE_STYLE)):
        out[name] = tmp_path / name
        assert cli.main(["simulate", *SAME_ARM, *extra, "--out", str(out[name])]) == 0
    m = {k: json.loads((p / "summary.json").read_text())["metrics"] for k, p in out.items()}
    for k in ("vel_rmse", "vel_max_abs", "chatter_tv"):
        a, b = m["shipped"][k], m["menagerie"][k]
        assert a is not None and b is not None
        print(f"{k}: shipped {a:.4g}, menagerie-style {b:.4g}")
    assert m["shipped"]["diverged"] == m["menagerie"]["diverged"] == 0
    v = {k: xr.open_dataset(p / "trajectory.nc", engine="h5netcdf")["xdot"].values
         for k, p in out.items()}
    assert np.abs(v["shipped"] - v["menagerie"]).max() < SAME_ARM_VEL
    assert m["menagerie"]["chatter_tv"] == pytest.approx(m["shipped"]["chatter_tv"],
                                                         rel=SAME_ARM_RTOL)
    tau = {k: xr.open_dataset(p / "trajectory.nc", engine="h5netcdf")["tau"].values
           for k, p in out.items()}
    peak = np.abs(tau["shipped"]).max()
    assert np.abs(tau["shipped"] - tau["menagerie"]).max() < SAME_ARM_TAU * peak
