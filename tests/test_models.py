"""Compiled facts of the MJCF models in models/ (MuJoCo C only, fast).

Units: m, kg, rad, N*m.
"""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import mujoco
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
MODELS = ROOT / "models"
PARAMS = json.loads((ROOT / "vacjax" / "data" / "gen3.json").read_text())
LINK_MASS = {b["name"]: b["inertial"]["mass"] for b in PARAMS["bodies"]}
PAYLOAD = PARAMS["end_effector_payload"]["ft300_mass"] + PARAMS["end_effector_payload"]["handle_mass"]


def _load(name: str) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_path(str(MODELS / f"{name}.xml"))


def _generate_module():
    spec = importlib.util.spec_from_file_location("vacjax_models_generate", MODELS / "generate.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _body_names(m):
    return [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, i) for i in range(m.nbody)]


def _moving_bodies(m):
    """Ids of bodies that carry at least one joint."""
    return sorted(set(int(b) for b in m.jnt_bodyid))


def _task_jacobian(m, d, q):
    """3x3 (jacp_x, jacp_y, jacr_z) Jacobian of the handle site at q."""
    d.qpos[:] = q
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    jp = np.zeros((3, m.nv))
    jr = np.zeros((3, m.nv))
    mujoco.mj_jacSite(m, d, jp, jr, m.site("handle").id)
    return np.vstack([jp[0], jp[1], jr[2]])


EXPECTED = {
    # name: (nq, joint names, torque limits N*m)
    "gen3": (7, [f"joint_{i}" for i in range(1, 8)], [105, 105, 105, 105, 52, 52, 52]),
    "gen3_planar3": (3, ["joint_1", "joint_4", "joint_6"], [105, 105, 52]),
    "planar2": (2, ["joint_1", "joint_2"], [105, 105]),
}


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_common_structure(name):
    m = _load(name)
    n, joints, limits = EXPECTED[name]
    assert (m.nq, m.nv, m.nu) == (n, n, n)
    assert len(_moving_bodies(m)) == n
    assert m.nbody == n + 1  # world + one body per moving joint (fusestatic)
    assert [m.joint(i).name for i in range(m.njnt)] == joints
    assert np.all(m.jnt_type == mujoco.mjtJoint.mjJNT_HINGE)
    # No constraints: contacts disabled, no limited joints, no friction/damping.
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
    assert np.all(m.geom_contype == 0) and np.all(m.geom_conaffinity == 0)
    assert not np.any(m.jnt_limited)
    assert np.all(m.dof_damping == 0) and np.all(m.dof_armature == 0)
    assert np.all(m.dof_frictionloss == 0)
    assert m.opt.timestep == pytest.approx(0.001)
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    np.testing.assert_allclose(m.opt.gravity, [0, 0, -9.81])
    # Actuators: one motor per joint, gear 1, limited to +-torque limit.
    assert [m.actuator(i).name for i in range(m.nu)] == [f"act_{j}" for j in joints]
    assert list(m.actuator_trnid[:, 0]) == list(range(n))
    np.testing.assert_allclose(m.actuator_gear[:, 0], 1.0)
    assert np.all(m.actuator_ctrllimited)
    np.testing.assert_allclose(m.actuator_ctrlrange, np.column_stack([-np.array(limits), limits]))
    # The handle site exists on the last moving body.
    assert m.site_bodyid[m.site("handle").id] == m.nbody - 1


def test_gen3_ranges_kept_and_masses():
    m = _load("gen3")
    for b in PARAMS["bodies"]:
        j = b["joint"]
        if j is None:
            continue
        expected = j["range"] if j["range"] is not None else [0.0, 0.0]
        np.testing.assert_allclose(m.joint(j["name"]).range, expected)
    moving = _moving_bodies(m)
    links = [b["name"] for b in PARAMS["bodies"] if b["joint"] is not None]
    assert [_body_names(m)[i] for i in moving] == links
    total = sum(LINK_MASS[n] for n in links) + PAYLOAD
    assert m.body_mass[moving].sum() == pytest.approx(total, abs=1e-9)
    assert m.body_mass[m.body("bracelet_link").id] == pytest.approx(LINK_MASS["bracelet_link"] + PAYLOAD)
    # Zero configuration: arm straight up; handle 1.274885 m above the base.
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    np.testing.assert_allclose(d.site("handle").xpos, [0.0, -0.0248501, 1.274885], atol=1e-6)


def test_planar3_lumped_bodies():
    m = _load("gen3_planar3")
    assert _body_names(m) == ["world", "shoulder_link", "forearm_link", "spherical_wrist_2_link"]
    np.testing.assert_allclose(m.body_mass[1:], [3.70, 1.61, 1.75], atol=0.01)
    np.testing.assert_allclose(m.body_mass[1:], [3.7045, 1.6083, 1.7481], atol=1e-9)
    np.testing.assert_allclose(m.joint("joint_4").range, [-2.57, 2.57])
    np.testing.assert_allclose(m.joint("joint_6").range, [-2.09, 2.09])


def test_planar3_axes_vertical_and_handle_planar():
    m = _load("gen3_planar3")
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    z = []
    for q in rng.uniform(-math.pi, math.pi, size=(25, 3)):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        np.testing.assert_allclose(np.abs(d.xaxis[:, 2]), 1.0, atol=1e-12)
        np.testing.assert_allclose(d.xaxis[:, :2], 0.0, atol=1e-12)
        z.append(d.site("handle").xpos[2])
    np.testing.assert_allclose(z, z[0], atol=1e-12)
    assert z[0] == pytest.approx(0.2979101, abs=1e-6)


def _straight_q4():
    """Joint-4 angle (rad) at which the planar arm is straight, from gen3.json.

    Lateral offset of the joint-4 axis from the joint-1 axis (shoulder and
    half-arm-2 y offsets) over the in-plane distance (two half-arm lengths).
    """
    pos = {b["name"]: b["pos"] for b in PARAMS["bodies"]}
    lateral = pos["half_arm_1_link"][1] + pos["forearm_link"][1]
    length = -pos["half_arm_2_link"][1] - pos["forearm_link"][2]
    return math.atan2(lateral, length)


def test_planar3_singularity():
    m = _load("gen3_planar3")
    d = mujoco.MjData(m)
    q4s = _straight_q4()
    assert q4s == pytest.approx(0.027918, abs=1e-6)
    rng = np.random.default_rng(1)
    for q1, q6 in rng.uniform(-math.pi, math.pi, size=(5, 2)):
        # joint_4 is measured from the straight arm (offset baked into forearm_link).
        s_straight = np.linalg.svd(_task_jacobian(m, d, [q1, 0.0, q6]), compute_uv=False)
        assert s_straight[-1] < 1e-9
        # the real arm's joint_4 = 0 (here -q4s) is only near-singular.
        s0 = np.linalg.svd(_task_jacobian(m, d, [q1, -q4s, q6]), compute_uv=False)
        assert 1e-3 < s0[-1] < 1e-2
        for q4 in (-1.0, 1.0):
            s = np.linalg.svd(_task_jacobian(m, d, [q1, q4, q6]), compute_uv=False)
            assert s[-1] > 0.1 and s[0] / s[-1] < 30


def test_planar2_vertical_plane_gravity():
    m = _load("planar2")
    d = mujoco.MjData(m)
    np.testing.assert_allclose(m.body_mass[1:], [2.0, 1.5])
    np.testing.assert_allclose(m.jnt_axis, [[0, -1, 0], [0, -1, 0]])
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(d.site("handle").xpos, [0.75, 0.0, 0.0], atol=1e-12)
    # Horizontal links at rest: gravity torque m g r (positive q lifts the arm).
    g = 9.81
    np.testing.assert_allclose(
        d.qfrc_bias, [g * (2.0 * 0.2 + 1.5 * (0.4 + 0.175)), g * 1.5 * 0.175], rtol=1e-9
    )
    # Vertical arm: no gravity torque; the handle stays in the x-z plane.
    rng = np.random.default_rng(2)
    for q in rng.uniform(-math.pi, math.pi, size=(10, 2)):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        assert abs(d.site("handle").xpos[1]) < 1e-12
    d.qpos[:] = [math.pi / 2, 0.0]
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(d.qfrc_bias, 0.0, atol=1e-12)


def test_generated_files_up_to_date(tmp_path):
    gen = _generate_module()
    paths = gen.write_models(tmp_path)
    assert sorted(p.name for p in paths) == sorted(gen.MODEL_FILES)
    for p in paths:
        committed = (MODELS / p.name).read_text(encoding="utf-8")
        assert p.read_text(encoding="utf-8") == committed, f"{p.name} is stale: run python models/generate.py"
