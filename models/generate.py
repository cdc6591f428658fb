"""Generate the MJCF models of vacjax from the Kinova Gen3 parameters.

Run from anywhere as ``python models/generate.py``. It reads
``vacjax/data/gen3.json`` (relative to the repository root, i.e. the parent of
this script's folder) and writes three MJCF files into ``models/``:

``gen3.xml``
    The full 7-DoF Gen3 (spherical wrist, no gripper). ``base_link`` is welded
    to the world, the seven moving bodies carry the hinge joints ``joint_1`` ..
    ``joint_7`` (each about the body's local z axis, at the body origin), and a
    tool payload is fixed to ``bracelet_link`` at the ``tool_flange`` frame:
    a Robotiq FT-300 sensor (0.300 kg solid cylinder, radius 0.0375 m, length
    0.0375 m) and a cylindrical handle (0.27 kg solid cylinder, radius 0.015 m,
    length 0.10 m, centred 0.0375 + 0.05 m along the flange z axis). The site
    ``handle`` is at the handle centre.

``gen3_planar3.xml``
    The planar 3-DoF configuration of the seed paper (Chen & Ro 2023, Section
    3.3, Fig. 4a; vacjax SPEC section 1): joints 1, 4 and 6 move, joints 2, 3, 5,
    7 are removed and their fixed angles (+pi/2, +pi/2, 0, 0 rad) are baked into
    the child body's orientation. A hinge about local z at angle theta at the
    body origin makes the body frame ``parent * (pos, quat) * Rz(theta)``, so the
    body's quaternion becomes ``quat (x) (cos theta/2, 0, 0, sin theta/2)``. With
    these angles the three remaining axes are all parallel to world **-z** (so a
    positive joint angle turns the arm clockwise seen from above and the
    handle's yaw is psi = -(q1 + q4 + q6) + const) and the handle moves in the
    horizontal plane z = 0.29791 m. Joint_4 = 0 is only *nearly* singular: the
    Gen3's lateral offsets (0.005375 + 0.006375 = 0.01175 m between the joint-1
    and joint-4 axes, over 2 x 0.21038 = 0.42076 m) tilt the upper link by
    atan(0.01175 / 0.42076) = 0.027918 rad, so the exact straight (singular)
    configuration is Gen3 joint_4 = +0.027918 rad. The planar model measures
    joint_4 from that straight arm (the 0.027918 rad is baked into the forearm
    frame), so joint_4 = 0 is exactly singular, as SPEC section 1 states; add
    0.027918 rad to get the real arm's joint_4 reading. The singular set does not
    depend on the handle offset: det J vanishes iff the three axes are
    coplanar. Same payload and ``handle`` site as ``gen3.xml``.

``planar2.xml``
    A 2-link arm in the vertical world x-z plane, hinge axes along world -y so
    that a positive joint angle turns the link from +x towards +z and gravity
    acts in the plane of motion (G(q) is exercised). Parameters chosen here for
    the paper's Section 3.1-3.2 comparisons: link 1 length 0.40 m, mass 2.0 kg;
    link 2 length 0.35 m, mass 1.5 kg; each link a uniform rod (capsule geom,
    radius 0.03 / 0.025 m) with centre of mass at mid-length, transverse
    inertia m L^2 / 12 about its centre and a small axial inertia m r^2 / 2.
    Base (joint 1) at the world origin, height 0; at q = 0 both links point
    along +x. The ``handle`` site is at the tip of link 2.

Common to all three models:

* Every body has an explicit ``<inertial>`` (``inertiafromgeom="false"``);
  geoms are primitives for visualisation only, with ``contype="0"
  conaffinity="0"``, and contacts are disabled globally.
* Joints are hinges with ``limited="false"`` (MJX's constraint solver is not
  reverse-differentiable); the published range, where one exists, is kept in
  the ``range`` attribute (rad) so that range violations can be reported. No
  damping, armature or friction loss.
* One ``motor`` actuator per joint, ``act_<joint>``, gear 1, torque limited to
  +-105 N*m (Gen3 large actuators, joints 1-4, and both planar2 joints) or
  +-52 N*m (small actuators, joints 5-7).
* ``timestep`` 0.001 s, Euler integrator, gravity (0, 0, -9.81) m/s^2.
* ``<compiler angle="radian" fusestatic="true" autolimits="false"/>``: bodies
  without joints are fused into their parent at compile time (``base_link``
  into the world; the payload into ``bracelet_link``; in the planar model the
  bodies between two moving joints into the proximal moving body), so every
  moving link is one body in the compiled model. Compiled with MuJoCo 4.0.1,
  ``gen3`` has nbody = 8 (world + the seven jointed links; ``ft300`` and
  ``handle_body`` fused into ``bracelet_link``, 1.07 kg) and ``gen3_planar3``
  has nbody = 4 (world, ``shoulder_link``, ``forearm_link``,
  ``spherical_wrist_2_link``). The world body's mass stays 0 after
  ``base_link`` (1.697 kg) is fused into it: a welded base has no effect on
  the dynamics.

Units throughout: m, kg, kg*m^2, rad, N*m, s.

Source of the Gen3 values: Kinova URDF (BSD-3-Clause, Copyright (c) 2018 Kinova
inc.), via ``vacjax/data/gen3.json``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent
"""Repository root (the parent of ``models/``)."""

GEN3_JSON = REPO_ROOT / "vacjax" / "data" / "gen3.json"
"""Gen3 kinematic/inertial parameters (m, kg, kg*m^2, rad, N*m)."""

MODELS_DIR = REPO_ROOT / "models"
"""Where the committed MJCF files live."""

MODEL_FILES = ("gen3.xml", "gen3_planar3.xml", "planar2.xml")
"""File names written by :func:`write_models`."""

# Fixed angles (rad) of the joints removed in the planar 3-DoF configuration.
PLANAR3_FIXED = {
    "joint_2": math.pi / 2,
    "joint_3": math.pi / 2,
    "joint_5": 0.0,
    "joint_7": 0.0,
}

# Payload at the tool flange (Robotiq FT-300 sensor + cylindrical handle).
FT300_RADIUS = 0.0375  # m
FT300_LENGTH = 0.0375  # m
HANDLE_RADIUS = 0.015  # m
HANDLE_LENGTH = 0.10  # m

# planar2 parameters: (name, length m, mass kg, capsule radius m).
PLANAR2_LINKS = (
    ("link_1", 0.40, 2.0, 0.03),
    ("link_2", 0.35, 1.5, 0.025),
)
PLANAR2_TORQUE = 105.0  # N*m

# Visual capsule radius (m) per Gen3 body; purely cosmetic (no contacts, and
# inertia never comes from geoms).
GEN3_GEOM_RADIUS = {
    "base_link": 0.05,
    "shoulder_link": 0.045,
    "half_arm_1_link": 0.045,
    "half_arm_2_link": 0.045,
    "forearm_link": 0.04,
    "spherical_wrist_1_link": 0.035,
    "spherical_wrist_2_link": 0.035,
    "bracelet_link": 0.035,
}

HEADER = (
    "<!-- Generated by models/generate.py; do not edit by hand.\n"
    "     Source: Kinova Gen3 URDF values (BSD-3-Clause, Copyright (c) 2018 Kinova inc.)\n"
    "     via vacjax/data/gen3.json. Units: m, kg, kg*m^2, rad, N*m, s.\n"
)


# --------------------------------------------------------------------------
# small helpers
# --------------------------------------------------------------------------


def _num(x: float) -> str:
    """Format a number compactly and reproducibly (12 significant digits)."""
    s = format(float(x), ".12g")
    return "0" if s in ("-0", "0") else s


def _vec(v) -> str:
    """Format a sequence of numbers as an MJCF vector attribute."""
    return " ".join(_num(x) for x in v)


def _quat_mul(a, b):
    """Hamilton product a (x) b of quaternions (w, x, y, z)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def _quat_normalise(q):
    """Unit quaternion with the direction of q."""
    n = math.sqrt(sum(c * c for c in q))
    return tuple(c / n for c in q)


def bake_hinge_angle(quat, theta: float):
    """Body quaternion with a z-hinge at angle ``theta`` (rad) frozen into it.

    A hinge about the body's local z axis at the body origin, at angle theta,
    places the body at ``parent * (pos, quat) * Rz(theta)``; the equivalent
    fixed body has quaternion ``quat (x) (cos theta/2, 0, 0, sin theta/2)``.
    Returns the unit quaternion (w, x, y, z); for theta = 0 returns ``quat``
    unchanged (not normalised) so that the source value is kept verbatim.
    """
    if theta == 0.0:
        return tuple(quat)
    rz = (math.cos(theta / 2), 0.0, 0.0, math.sin(theta / 2))
    return _quat_normalise(_quat_mul(_quat_normalise(quat), rz))


def cylinder_inertia(mass: float, radius: float, length: float):
    """Principal inertia (kg*m^2) of a solid cylinder about its centre.

    Axis along local z: (m(3r^2+L^2)/12, m(3r^2+L^2)/12, m r^2/2).
    """
    ixx = mass * (3 * radius**2 + length**2) / 12
    return (ixx, ixx, mass * radius**2 / 2)


def rod_inertia(mass: float, length: float, radius: float):
    """Principal inertia (kg*m^2) of a thin uniform rod along local x.

    Transverse m L^2/12 about the centre; axial m r^2/2 (small, keeps the
    inertia positive definite).
    """
    it = mass * length**2 / 12
    return (mass * radius**2 / 2, it, it)


def load_params(path: Path = GEN3_JSON) -> dict:
    """Read gen3.json (see its "about" fields for units and conventions)."""
    with open(path, encoding="utf-8") as f:
        return json.load(f)


def _torque_limits(params: dict) -> dict:
    """Map joint name -> torque limit (N*m) from gen3.json "actuators"."""
    out = {}
    for group in params["actuators"].values():
        for j in group["joints"]:
            out[j] = float(group["torque_limit"])
    return out


def _inertial(ind: str, inertial: dict) -> str:
    """``<inertial>`` element from a dict with pos, quat, mass, diaginertia."""
    quat = inertial.get("quat")
    quat_attr = f' quat="{_vec(quat)}"' if quat is not None else ""
    return (
        f'{ind}<inertial pos="{_vec(inertial["pos"])}"{quat_attr} '
        f'mass="{_num(inertial["mass"])}" '
        f'diaginertia="{_vec(inertial["diaginertia"])}"/>\n'
    )


def _geom_capsule(ind: str, name: str, p0, p1, radius: float, rgba: str) -> str:
    """Visual-only capsule geom from p0 to p1 (m, body frame)."""
    return (
        f'{ind}<geom name="{name}" type="capsule" '
        f'fromto="{_vec(tuple(p0) + tuple(p1))}" size="{_num(radius)}" '
        f'contype="0" conaffinity="0" rgba="{rgba}"/>\n'
    )


def _joint(ind: str, name: str, rng, axis=(0, 0, 1)) -> str:
    """Unlimited hinge joint, published range kept as an attribute."""
    range_attr = f' range="{_vec(rng)}"' if rng is not None else ""
    return (
        f'{ind}<joint name="{name}" type="hinge" axis="{_vec(axis)}" '
        f'limited="false"{range_attr} damping="0" armature="0" frictionloss="0"/>\n'
    )


def _header(description: str) -> str:
    """XML comment that opens every generated file."""
    return HEADER + description.rstrip() + "\n-->\n"


def _preamble(model_name: str) -> str:
    """``<mujoco>`` opening, compiler and option elements."""
    return (
        f'<mujoco model="{model_name}">\n'
        '  <compiler angle="radian" fusestatic="true" autolimits="false" '
        'inertiafromgeom="false"/>\n'
        '  <option timestep="0.001" integrator="Euler" gravity="0 0 -9.81">\n'
        '    <flag contact="disable"/>\n'
        "  </option>\n"
    )


def _actuators(joints_limits) -> str:
    """``<actuator>`` block: one torque-limited motor per (joint, limit N*m)."""
    s = "  <actuator>\n"
    for j, lim in joints_limits:
        s += (
            f'    <motor name="act_{j}" joint="{j}" gear="1" ctrllimited="true" '
            f'ctrlrange="{_num(-lim)} {_num(lim)}"/>\n'
        )
    return s + "  </actuator>\n"


def _payload(ind: str, params: dict, flange: dict) -> str:
    """FT-300 + handle bodies (no joints) at the tool flange, with the handle site.

    ``flange`` is the tool_flange site of bracelet_link (pos, quat in the
    bracelet frame). The flange z axis points away from the arm; the sensor
    occupies z in [0, 0.0375] m and the handle grip z in [0.0375, 0.1375] m.
    """
    pl = params["end_effector_payload"]
    m_ft, m_h = float(pl["ft300_mass"]), float(pl["handle_mass"])
    i2 = ind + "  "
    i3 = i2 + "  "
    zc_ft = FT300_LENGTH / 2
    zc_h = HANDLE_LENGTH / 2
    s = f'{ind}<body name="ft300" pos="{_vec(flange["pos"])}" quat="{_vec(flange["quat"])}">\n'
    s += _inertial(
        i2,
        {"pos": (0, 0, zc_ft), "mass": m_ft,
         "diaginertia": cylinder_inertia(m_ft, FT300_RADIUS, FT300_LENGTH)},
    )
    s += (
        f'{i2}<geom name="ft300_geom" type="cylinder" pos="0 0 {_num(zc_ft)}" '
        f'size="{_num(FT300_RADIUS)} {_num(FT300_LENGTH / 2)}" '
        f'contype="0" conaffinity="0" rgba="0.2 0.2 0.2 1"/>\n'
    )
    s += f'{i2}<body name="handle_body" pos="0 0 {_num(FT300_LENGTH)}">\n'
    s += _inertial(
        i3,
        {"pos": (0, 0, zc_h), "mass": m_h,
         "diaginertia": cylinder_inertia(m_h, HANDLE_RADIUS, HANDLE_LENGTH)},
    )
    s += (
        f'{i3}<geom name="handle_geom" type="cylinder" pos="0 0 {_num(zc_h)}" '
        f'size="{_num(HANDLE_RADIUS)} {_num(HANDLE_LENGTH / 2)}" '
        f'contype="0" conaffinity="0" rgba="0.8 0.5 0.1 1"/>\n'
    )
    s += f'{i3}<site name="handle" pos="0 0 {_num(zc_h)}" size="0.01"/>\n'
    s += f"{i2}</body>\n"
    s += f"{ind}</body>\n"
    return s


# --------------------------------------------------------------------------
# model builders
# --------------------------------------------------------------------------


def planar3_joint4_offset(params: dict) -> float:
    """Angle (rad) by which the Gen3's lateral offsets tilt the upper link in the plane:
    atan(0.01175 / 0.42076) = 0.027918. The planar model measures joint_4 from the straight
    arm, so this angle is baked into the forearm frame and joint_4 = 0 is the singular
    straight configuration (SPEC section 1)."""
    pos = {b["name"]: b["pos"] for b in params["bodies"]}
    lateral = pos["half_arm_1_link"][1] + pos["forearm_link"][1]
    length = -pos["half_arm_2_link"][1] - pos["forearm_link"][2]
    return math.atan2(lateral, length)


def _gen3_tree(params: dict, fixed: dict, offsets: dict | None = None) -> tuple[str, list]:
    """Kinematic tree of the Gen3 with payload as MJCF text.

    ``fixed`` maps joint names to frozen angles (rad): those joints are
    omitted and their angle baked into the body quaternion. Returns the body
    XML (indented for ``<worldbody>``) and the list of (joint, torque limit)
    of the joints kept, in tree order.
    """
    bodies = params["bodies"]
    limits = _torque_limits(params)
    children = {b["name"]: [c for c in bodies if c["parent"] == b["name"]] for b in bodies}
    kept = []

    def emit(body: dict, depth: int) -> str:
        ind = "  " * depth
        i2 = ind + "  "
        name = body["name"]
        quat = body["quat"]
        jnt = body["joint"]
        if jnt is not None and jnt["name"] in fixed:
            quat = bake_hinge_angle(quat, fixed[jnt["name"]])
        if jnt is not None and offsets and jnt["name"] in offsets:
            quat = bake_hinge_angle(quat, offsets[jnt["name"]])
        s = f'{ind}<body name="{name}" pos="{_vec(body["pos"])}" quat="{_vec(quat)}">\n'
        if jnt is not None and jnt["name"] in fixed:
            s += f'{i2}<!-- {jnt["name"]} removed, fixed at {_num(fixed[jnt["name"]])} rad -->\n'
        s += _inertial(i2, body["inertial"])
        if jnt is not None and jnt["name"] not in fixed:
            s += _joint(i2, jnt["name"], jnt["range"])
            kept.append((jnt["name"], limits[jnt["name"]]))
        kids = children[name]
        sites = body.get("sites", [])
        flange = next((st for st in sites if st["name"] == "tool_flange"), None)
        # Visual capsule from the body origin to the next joint (or the flange).
        if kids:
            tip = kids[0]["pos"]
        elif flange is not None:
            tip = flange["pos"]
        else:
            tip = (0, 0, 0.05)
        rgba = "0.6 0.6 0.65 1" if depth % 2 else "0.75 0.75 0.8 1"
        s += _geom_capsule(i2, f"{name}_geom", (0, 0, 0), tip, GEN3_GEOM_RADIUS[name], rgba)
        for st in sites:
            s += f'{i2}<site name="{st["name"]}" pos="{_vec(st["pos"])}" quat="{_vec(st["quat"])}" size="0.005"/>\n'
        for c in kids:
            s += emit(c, depth + 1)
        if flange is not None:
            s += _payload(i2, params, flange)
        s += f"{ind}</body>\n"
        return s

    root = next(b for b in bodies if b["parent"] is None)
    return emit(root, 2), kept


def build_gen3(params: dict) -> str:
    """MJCF text of the full 7-DoF Gen3 with FT-300 + handle payload."""
    tree, kept = _gen3_tree(params, {})
    desc = (
        "\n     gen3: full 7-DoF Kinova Gen3 (spherical wrist), base_link welded to the world\n"
        "     (fused into it by fusestatic), joints joint_1..joint_7 (hinge about body z,\n"
        "     unlimited; range attribute = published limit, rad). Tool payload at the\n"
        "     tool_flange: Robotiq FT-300 (0.300 kg solid cylinder r 0.0375 m, L 0.0375 m)\n"
        "     and handle (0.27 kg solid cylinder r 0.015 m, L 0.10 m); fused into\n"
        "     bracelet_link. Site 'handle' at the handle centre. Motors +-105 N*m\n"
        "     (joints 1-4), +-52 N*m (joints 5-7). Contacts off, inertia from <inertial>.\n"
    )
    return (
        _header(desc)
        + _preamble("gen3")
        + "  <worldbody>\n"
        + tree
        + "  </worldbody>\n"
        + _actuators(kept)
        + "</mujoco>\n"
    )


def build_gen3_planar3(params: dict) -> str:
    """MJCF text of the planar 3-DoF Gen3 (joints 1, 4, 6; others baked in)."""
    offset = planar3_joint4_offset(params)
    tree, kept = _gen3_tree(params, PLANAR3_FIXED, {"joint_4": offset})
    desc = (
        "\n     gen3_planar3: the seed paper's planar 3-DoF Gen3 (Sec. 3.3, Fig. 4a). Joints\n"
        "     joint_1, joint_4, joint_6 move; joint_2 = joint_3 = +pi/2 and joint_5 =\n"
        "     joint_7 = 0 are removed and baked into the child body quaternion\n"
        "     (quat * (cos t/2, 0, 0, sin t/2)). The moving axes are all parallel to world\n"
        "     -z and the handle moves in the horizontal plane z = 0.29791 m. joint_4 is\n"
        "     measured from the straight (singular) arm: the Gen3's lateral offsets tilt the\n"
        "     upper link by atan(0.01175/0.42076) = 0.027918 rad, baked into forearm_link,\n"
        "     so joint_4 = 0 here is Gen3 joint_4 = +0.027918 rad (singular, SPEC 1).\n"
        "     fusestatic leaves three moving bodies: shoulder_link\n"
        "     (3.7045 kg), forearm_link (1.6083 kg), spherical_wrist_2_link with bracelet\n"
        "     and payload (1.7481 kg). Motors +-105, +-105, +-52 N*m.\n"
    )
    return (
        _header(desc)
        + _preamble("gen3_planar3")
        + "  <worldbody>\n"
        + tree
        + "  </worldbody>\n"
        + _actuators(kept)
        + "</mujoco>\n"
    )


def build_planar2() -> str:
    """MJCF text of the vertical-plane 2-link arm (see module docstring)."""
    desc = (
        "\n     planar2: 2-link arm in the vertical world x-z plane; hinge axes along world -y\n"
        "     (positive angle turns a link from +x towards +z), so gravity acts in-plane.\n"
        "     Chosen parameters (not from the Gen3): link_1 length 0.40 m, mass 2.0 kg;\n"
        "     link_2 length 0.35 m, mass 1.5 kg. Each link is a uniform rod: centre of mass\n"
        "     at mid-length, transverse inertia m L^2/12, axial m r^2/2 (r = 0.03 / 0.025 m,\n"
        "     the capsule radius). Joint 1 at the origin (height 0); q = 0 is both links\n"
        "     along +x (horizontal). Site 'handle' at the tip of link_2. Motors +-105 N*m.\n"
    )
    s = _header(desc) + _preamble("planar2") + "  <worldbody>\n"
    ind = "    "
    closers = []
    pos = 0.0
    joints = []
    for k, (name, length, mass, radius) in enumerate(PLANAR2_LINKS):
        i2 = ind + "  "
        jname = f"joint_{k + 1}"
        s += f'{ind}<body name="{name}" pos="{_num(pos)} 0 0">\n'
        s += _inertial(
            i2,
            {"pos": (length / 2, 0, 0), "mass": mass,
             "diaginertia": rod_inertia(mass, length, radius)},
        )
        s += _joint(i2, jname, None, axis=(0, -1, 0))
        s += _geom_capsule(i2, f"{name}_geom", (0, 0, 0), (length, 0, 0), radius,
                           "0.6 0.6 0.65 1" if k % 2 == 0 else "0.75 0.75 0.8 1")
        joints.append((jname, PLANAR2_TORQUE))
        closers.append(f"{ind}</body>\n")
        ind = i2
        pos = length
    s += f'{ind}<site name="handle" pos="{_num(PLANAR2_LINKS[-1][1])} 0 0" size="0.01"/>\n'
    s += "".join(reversed(closers))
    s += "  </worldbody>\n" + _actuators(joints) + "</mujoco>\n"
    return s


def build_models(params: dict | None = None) -> dict[str, str]:
    """All three models as {file name: MJCF text}."""
    if params is None:
        params = load_params()
    return {
        "gen3.xml": build_gen3(params),
        "gen3_planar3.xml": build_gen3_planar3(params),
        "planar2.xml": build_planar2(),
    }


def write_models(out_dir: Path | str = MODELS_DIR, params: dict | None = None) -> list[Path]:
    """Write the three MJCF files into ``out_dir``; return their paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for fname, text in build_models(params).items():
        p = out_dir / fname
        p.write_text(text, encoding="utf-8")
        paths.append(p)
    return paths


if __name__ == "__main__":
    for path in write_models():
        print(f"wrote {path}")
